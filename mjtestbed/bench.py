"""`mjtestbed bench NAME`: the benchmarks, each a function returning {figure name: value}.

Figures are medians over repeats (this machine is noisy); BENCHMARKS.md lists each figure's meaning
and unit, with the command and the machine that produced it.
"""

from __future__ import annotations

import os
import platform
import tempfile
import time
from statistics import median
from typing import Callable

import numpy as np


def _machine() -> dict:
    return {"platform": platform.platform(), "processor": platform.machine(), "cpus": os.cpu_count(),
            "python": platform.python_version()}


def _planner_iteration_ms(n_robots: int, n_waypoints: int, quadrature: int, *, iterations: int) -> dict:
    """Median ms of one path-shaping iteration (planner step + the iteration's metrics, with its true LP)."""
    from mjtestbed import scenario as scenarios
    from mjtestbed.field import grid_centres, points_of_interest
    from mjtestbed.loop import build_planner, true_field
    from mjtestbed.metrics import MetricsTracker

    scenario = scenarios.load(scenarios.default_path(), overrides=[
        "mode=kinematic", f"robots.count={n_robots}", f"robots.waypoints={n_waypoints}", f"planner.quadrature={quadrature}"])
    field = true_field(scenario)
    planner = build_planner(scenario, field.basis)
    planner.estimator.estimates[:] = field.a  # as after a successful learning phase
    candidates = grid_centres(scenario.planner.poi_grid)
    poi, phi = points_of_interest(candidates, field(candidates))
    metrics = MetricsTracker(planner, field.a, poi, phi)
    z = np.zeros(len(poi))
    step_ms, total_ms = [], []
    for _ in range(iterations):
        positions = np.stack([p[0] for p in planner.paths])
        t0 = time.perf_counter()
        step = planner.step(positions, shaping=True)
        t1 = time.perf_counter()
        metrics.row(step, accumulation=z, tracking_error=0.0)
        t2 = time.perf_counter()
        step_ms.append((t1 - t0) * 1e3)
        total_ms.append((t2 - t0) * 1e3)
    return {"planner_step_ms": median(step_ms), "iteration_ms": median(total_ms)}


def _median_ms(call: Callable[[], object], repeats: int) -> float:
    call()  # warm: numba's first call compiles or loads its cache
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        call()
        times.append(time.perf_counter() - t0)
    return 1e3 * median(times)


def _moments_split_ms(*, repeats: int = 200) -> dict:
    """The Voronoi part of a paper step: the grid's assignment (compiled, and scipy's cKDTree for
    comparison) and the whole moments, on the paper's initial waypoints."""
    from scipy.spatial import cKDTree

    from mjtestbed import scenario as scenarios
    from mjtestbed.cells import assign
    from mjtestbed.coverage import QuadratureGrid, basis_moments
    from mjtestbed.loop import initial_paths, true_field

    scenario = scenarios.load(scenarios.default_path(), overrides=["mode=kinematic"])
    grid = QuadratureGrid.build(true_field(scenario).basis, scenario.planner.quadrature)
    waypoints = np.concatenate(initial_paths(scenario))
    return {
        "paper_assign_ms": _median_ms(lambda: assign(grid.points, waypoints), repeats),
        "paper_assign_kdtree_ms": _median_ms(lambda: cKDTree(waypoints).query(grid.points), repeats),
        "paper_moments_ms": _median_ms(lambda: basis_moments(grid, waypoints, sensing_weight=scenario.planner.sensing_weight), repeats),
    }


def bench_planner(*, iterations: int = 40) -> dict:
    """One outer-loop iteration of the paper scenario, its Voronoi part, and how it grows with N, n
    and the grid."""
    figures = {}
    base = _planner_iteration_ms(2, 44, 100, iterations=iterations)
    figures["paper_planner_step_ms"] = base["planner_step_ms"]
    figures["paper_iteration_ms"] = base["iteration_ms"]
    figures.update(_moments_split_ms())
    for n_robots in (4, 8):
        figures[f"iteration_ms_N{n_robots}_n44_q100"] = _planner_iteration_ms(n_robots, 44, 100, iterations=iterations // 2)["iteration_ms"]
    for n_waypoints in (22, 88):
        figures[f"iteration_ms_N2_n{n_waypoints}_q100"] = _planner_iteration_ms(2, n_waypoints, 100, iterations=iterations // 2)["iteration_ms"]
    for quadrature in (50, 200):
        figures[f"iteration_ms_N2_n44_q{quadrature}"] = _planner_iteration_ms(2, 44, quadrature, iterations=iterations // 2)["iteration_ms"]
    return figures


def bench_kinematic() -> dict:
    """Wall time of the whole kinematic paper run (no recording, no pictures)."""
    from mjtestbed import scenario as scenarios
    from mjtestbed.runner import run_scenario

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
    from mjtestbed.runner import run_scenario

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


def bench_lp() -> dict:
    from mjtestbed.speed_lp import benchmark_speed_lp

    return benchmark_speed_lp()


def bench_physics() -> dict:
    from mjtestbed.world.bench import benchmark_physics

    figures = {}
    for n in (2, 8):
        for key, value in benchmark_physics(n).items():
            figures[f"N{n}_{key}"] = value
    return figures


def bench_recording() -> dict:
    from mjtestbed.recording import benchmark_recording

    with tempfile.TemporaryDirectory() as tmp:
        return benchmark_recording(os.path.join(tmp, "bench.rrd"))


def bench_nmpc() -> dict:
    """Per-call solve time of the NMPC for each solver, on the closed-loop circle of benchmark_nmpc."""
    from controllers import NMPCConfig, benchmark_nmpc

    figures = {}
    for solver, jit, repeats in (("rti", True, 300), ("rti", False, 300), ("sqpmethod", False, 200),
                                 ("fatrop", False, 60), ("ipopt", False, 60)):
        name = solver + ("_jit" if jit else "")
        result = benchmark_nmpc(solver=solver, repeats=repeats, config=NMPCConfig(solver=solver, jit=jit))
        for key in ("median_ms", "p99_ms", "iterations_mean", "failures"):
            figures[f"{name}_{key}"] = result[key]
    return figures


def bench_render() -> dict:
    from mjtestbed.render import benchmark_render

    return benchmark_render()


def bench_figure8() -> dict:
    """Tracking of the Crazyswarm figure 8 on each [flight] profile (mm), and its wall time (s)."""
    import time

    from mjtestbed.physics import crazyswarm_figure8

    figures = {}
    for profile in ("ideal", "lab", "outdoor"):
        start = time.perf_counter()
        flight = crazyswarm_figure8(profile)
        figures[f"{profile}_mean_mm"] = 1e3 * flight["mean_m"]
        figures[f"{profile}_rms_mm"] = 1e3 * flight["rms_m"]
        figures[f"{profile}_estimate_rms_mm"] = 1e3 * flight["rms_estimate_m"]
        figures[f"{profile}_wall_s"] = time.perf_counter() - start
    return figures


BENCHMARKS: dict[str, tuple[Callable[[], dict], str]] = {
    "planner": (bench_planner, "one outer-loop iteration (ms) for the paper scenario and its scaling"),
    "kinematic": (bench_kinematic, "the whole kinematic paper run (s)"),
    "lp": (bench_lp, "the speed LP: cold, warm and gradient times (ms)"),
    "physics": (bench_physics, "MuJoCo physics steps per second for N = 2 and 8"),
    "recording": (bench_recording, "rerun logging throughput and file size"),
    "nmpc": (bench_nmpc, "NMPC solve time per call (ms) and iterations for rti, sqpmethod, fatrop, ipopt"),
    "render": (bench_render, "offscreen EGL snapshot time (ms) at 640x480 and 1280x960"),
    "run": (bench_run, "physics run of the paper scenario, shortened: real-time factor and wall-time split"),
    "run-full": (bench_run_full, "the whole default physics run: real-time factor and wall-time split"),
    "figure8": (bench_figure8, "Crazyswarm figure-8 tracking error (mm) on the ideal, lab and outdoor profiles"),
}


def run_benchmark(name: str, *, command: str) -> dict:
    function, _ = BENCHMARKS[name]
    figures = function()
    return {"figures": {k: float(v) if isinstance(v, (int, float, np.number)) else v for k, v in figures.items()},
            "machine": _machine(), "command": command}


def format_table(result: dict) -> str:
    width = max(len(k) for k in result["figures"])
    lines = [f"{'figure':<{width}}  value", f"{'-' * width}  -----"]
    for key, value in result["figures"].items():
        lines.append(f"{key:<{width}}  {value:.4g}" if isinstance(value, float) else f"{key:<{width}}  {value}")
    lines.append(f"\nmachine: {result['machine']}\ncommand: {result['command']}")
    return "\n".join(lines)
