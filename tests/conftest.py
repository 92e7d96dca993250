import os

# MUJOCO_GL is read once, when mujoco is first imported: set it before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import mjtestbed  # noqa: E402,F401  (first, so its thread settings precede numpy's import)
