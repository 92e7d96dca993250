"""Benchmarks of whole runs: the kinematic paper run and the physics run (shortened and whole)."""

from __future__ import annotations

import os
import tempfile
import time


def bench_kinematic() -> dict:
    """Wall time of the whole kinematic paper run (no recording, no pictures)."""
    from mjtestbed import scenario as scenarios
    from mjtestbed.runtime.assembly import run_scenario

    scenario = scenarios.load(scenarios.default_path(), overrides=["mode=kinematic"])
    with tempfile.TemporaryDirectory() as tmp:
        t0 = time.perf_counter()
        summary = run_scenario(scenario, os.path.join(tmp, "run"), progress=False, render=False, record=False)
        wall = time.perf_counter() - t0
    iterations = summary["iterations"]["learning"] + summary["iterations"]["shaping"]
    return {"kinematic_run_wall_s": wall, "kinematic_run_sim_s": summary["sim_time"], "iterations": iterations,
            "ms_per_iteration": 1e3 * wall / iterations}


SHORT_RUN = ["loop.shaping_iterations=150", "loop.settle_periods=0", "render.snapshot_iterations=[0, 20]"]


def _physics_run(overrides: list[str]) -> dict:
    """Real-time factor of a physics run of the paper scenario, with recording, and its wall-time split."""
    from mjtestbed import scenario as scenarios
    from mjtestbed.runtime.assembly import run_scenario

    scenario = scenarios.load(scenarios.default_path(), overrides=overrides)
    with tempfile.TemporaryDirectory() as tmp:
        summary = run_scenario(scenario, os.path.join(tmp, "run"), progress=False, render=False, record=True)
    wall = summary["wall_time"]
    figures = {"sim_time_s": summary["sim_time"], "wall_time_s": wall, "real_time_factor": summary["sim_time"] / wall}
    for part, seconds in sorted(summary["timing"].items()):
        figures[f"share_{part}"] = seconds / wall
    for robot, stats in summary["fleet"].items():
        figures[f"{robot}_solve_median_ms"] = stats["solve_time_median_ms"]
    return figures


def bench_run() -> dict:
    """The paper scenario in physics mode, shortened: the learning lap and 150 shaping iterations."""
    return _physics_run(SHORT_RUN)


def bench_run_full() -> dict:
    """The whole default physics run of the paper scenario (several minutes)."""
    return _physics_run([])


SWARM_RUN = ["loop.learning_laps=0.5", "loop.shaping_iterations=30", "loop.settle_periods=0",
             "render.snapshot_iterations=[0]"]


def bench_swarm() -> dict:
    """swarm16 and swarm32 (separation on) in physics, shortened (half the learning lap and 30 shaping
    iterations): real-time factor, planner ms per iteration, the filter's activations and closest approach."""
    from mjtestbed import scenario as scenarios
    from mjtestbed.runtime.assembly import run_scenario

    figures = {}
    for name in ("swarm16", "swarm32"):
        scenario = scenarios.load_scenario(name, overrides=SWARM_RUN)
        with tempfile.TemporaryDirectory() as tmp:
            summary = run_scenario(scenario, os.path.join(tmp, "run"), progress=False, render=False, record=False)
        iterations = summary["iterations"]["learning"] + summary["iterations"]["shaping"]
        figures[f"{name}_real_time_factor"] = summary["sim_time"] / summary["wall_time"]
        figures[f"{name}_planner_ms_per_iteration"] = 1e3 * summary["timing"]["planner"] / iterations
        figures[f"{name}_separation_activations"] = summary["separation"]["activations"]
        figures[f"{name}_closest_approach_m"] = summary["separation"]["closest_approach_m"]
    return figures
