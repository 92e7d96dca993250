import os

# MUJOCO_GL is read once, when mujoco is first imported: set it before anything imports mujoco.
os.environ.setdefault("MUJOCO_GL", "egl")
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import pytest  # noqa: E402

import mjtestbed  # noqa: E402,F401  (first, so its thread settings precede numpy's import)


@pytest.fixture(scope="session")
def kinematic_paper_run(tmp_path_factory):
    """scenarios/paper.toml in kinematic mode, run once for every test that reads it: (run dir, summary)."""
    from mjtestbed import scenario as scenarios
    from mjtestbed.runtime.assembly import run_scenario

    out = tmp_path_factory.mktemp("kinematic") / "run"
    scenario = scenarios.load(scenarios.default_path(), overrides=["mode=kinematic"])
    return out, run_scenario(scenario, out, progress=False, render=True, record=False)


@pytest.fixture(scope="session")
def physics_paper_run(tmp_path_factory):
    """The default run: scenarios/paper.toml in physics mode, with its recording: (run dir, summary)."""
    from mjtestbed import scenario as scenarios
    from mjtestbed.runtime.assembly import run_scenario

    out = tmp_path_factory.mktemp("physics") / "run"
    scenario = scenarios.load(scenarios.default_path())
    return out, run_scenario(scenario, out, progress=False, render=False, record=True)
