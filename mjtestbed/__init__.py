"""mjtestbed: a MuJoCo physics-in-the-loop quadrotor testbed for life-long informative paths."""

import os

# One BLAS/OpenMP thread: the work is many small solves (speed LP, NMPC QP, 25 x 25 systems) where a
# second thread only contends for the other core (HPIPM ran 5x slower than its CPU time without it).
# This must happen before numpy or casadi are first imported; a user's own setting wins.
for _variable in ("OMP_NUM_THREADS", "OPENBLAS_NUM_THREADS", "MKL_NUM_THREADS"):
    os.environ.setdefault(_variable, "1")
# MuJoCo reads MUJOCO_GL once, when first imported; headless machines have EGL (or
# Mesa's software EGL), not a display for GLFW. Here, because every mjtestbed module's import runs
# this file first, whatever it imports after. setdefault: a user's MUJOCO_GL still wins.
os.environ.setdefault("MUJOCO_GL", "egl")

__version__ = "0.1.0"

# The front door, imported on first use (PEP 562) so that `import mjtestbed` and the CLI's start-up
# stay light: name -> the module that defines it.
_EXPORTS = {
    "load_scenario": "mjtestbed.scenario",
    "Scenario": "mjtestbed.scenario",
    "run": "mjtestbed.api",
    "Result": "mjtestbed.api",
    "run_scenario": "mjtestbed.runtime.assembly",
    "render_run": "mjtestbed.output.redraw",
    "run_study": "mjtestbed.study",
    "MjtestbedError": "mjtestbed.errors",
    "InputError": "mjtestbed.errors",
    "ScenarioError": "mjtestbed.errors",
}
__all__ = ["__version__", *_EXPORTS]


def __getattr__(name: str):
    if name in _EXPORTS:
        import importlib

        return getattr(importlib.import_module(_EXPORTS[name]), name)
    raise AttributeError(f"module 'mjtestbed' has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted(__all__)
