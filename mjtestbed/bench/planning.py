"""Benchmarks of the planning layer: one outer-loop iteration, its Voronoi part, the speed LP."""

from __future__ import annotations

import time
from statistics import median

import numpy as np

from mjtestbed.bench.timing import median_ms
from mjtestbed.planning.speed_lp import SpeedLP, _chord_geometry, _CoverageSums, _problem

# Robot counts of the planner's scaling figures (issue 16, "Swarms").
SCALING_ROBOTS = (1, 2, 4, 8, 16, 32)


def _bench_scenario(n_robots: int, n_waypoints: int, quadrature: int):
    """The paper scenario in kinematic mode with N robots of n waypoints each (zig-zags in N strips).

    robots.count is validated to 1..16 (mjtestbed/scenario.py); the count is set with
    dataclasses.replace, which does not validate, so the same construction serves N = 32.
    """
    import dataclasses

    from mjtestbed import scenario as scenarios

    scenario = scenarios.load(scenarios.default_path(), overrides=[
        "mode=kinematic", f"robots.waypoints={n_waypoints}", f"planner.quadrature={quadrature}"])
    return dataclasses.replace(scenario, robots=dataclasses.replace(scenario.robots, count=n_robots))


def _planner_iteration_ms(n_robots: int, n_waypoints: int, quadrature: int, *, iterations: int) -> dict:
    """Median CPU ms (time.process_time: the machine is shared, wall time is noisy) of one path-shaping
    iteration: the planner step, and the step + the iteration's metrics (its true LP solved in the
    planner's build). Estimates at the true a, as after a successful learning phase; one untimed
    step first (numba's compile or cache load)."""
    from mjtestbed.planning.field import grid_centres, points_of_interest
    from mjtestbed.runtime.loop import build_planner, true_field
    from mjtestbed.runtime.metrics import MetricsTracker

    scenario = _bench_scenario(n_robots, n_waypoints, quadrature)
    field = true_field(scenario)
    planner = build_planner(scenario, field.basis)
    planner.estimator.estimates[:] = field.a  # as after a successful learning phase
    candidates = grid_centres(scenario.planner.poi_grid)
    poi, phi = points_of_interest(candidates, field(candidates))
    metrics = MetricsTracker(planner, field.a, poi, phi)
    z = np.zeros(len(poi))
    step_ms, total_ms = [], []
    for k in range(iterations + 1):
        positions = np.stack([p[0] for p in planner.paths])
        t0 = time.process_time()
        step = planner.step(positions, shaping=True)
        t1 = time.process_time()
        metrics.row(step, accumulation=z, tracking_error=0.0)
        t2 = time.process_time()
        if k:
            step_ms.append((t1 - t0) * 1e3)
            total_ms.append((t2 - t0) * 1e3)
    return {"planner_step_ms": median(step_ms), "iteration_ms": median(total_ms)}


def planner_step_ms(n_robots: int, *, n_waypoints: int = 44, iterations: int = 20) -> float:
    """Median CPU ms of one planner step (Planner.step, path shaping) of the paper scenario with
    ``n_robots`` robots of ``n_waypoints`` waypoints each (any N >= 1; see _bench_scenario)."""
    return _planner_iteration_ms(n_robots, n_waypoints, 100, iterations=iterations)["planner_step_ms"]


def _moments_split_ms(*, repeats: int = 200) -> dict:
    """The Voronoi part of a paper step: the grid's assignment (compiled, and scipy's cKDTree for
    comparison) and the whole moments, on the paper's initial waypoints."""
    from scipy.spatial import cKDTree

    from mjtestbed import scenario as scenarios
    from mjtestbed.planning.cells import assign
    from mjtestbed.planning.coverage import QuadratureGrid, basis_moments
    from mjtestbed.runtime.loop import initial_paths, true_field

    scenario = scenarios.load(scenarios.default_path(), overrides=["mode=kinematic"])
    grid = QuadratureGrid.build(true_field(scenario).basis, scenario.planner.quadrature)
    waypoints = np.concatenate(initial_paths(scenario))
    return {
        "paper_assign_ms": median_ms(lambda: assign(grid.points, waypoints), repeats),
        "paper_assign_kdtree_ms": median_ms(lambda: cKDTree(waypoints).query(grid.points), repeats),
        "paper_moments_ms": median_ms(lambda: basis_moments(grid, waypoints, sensing_weight=scenario.planner.sensing_weight), repeats),
    }


def bench_planner(*, iterations: int = 40) -> dict:
    """One outer-loop iteration of the paper scenario, its Voronoi part, and how it grows with N, n
    and the grid (the step at N = 1 ... 32 and its ratio to N = 2)."""
    figures = {}
    base = _planner_iteration_ms(2, 44, 100, iterations=iterations)
    figures["paper_planner_step_ms"] = base["planner_step_ms"]
    figures["paper_iteration_ms"] = base["iteration_ms"]
    figures.update(_moments_split_ms())
    # How the step grows with N (issue 16: at most 8x the N = 2 step at N = 16, linear growth).
    steps = {n: (base["planner_step_ms"] if n == 2 else planner_step_ms(n, iterations=iterations // 2))
             for n in SCALING_ROBOTS}
    for n, ms in steps.items():
        figures[f"planner_step_ms_N{n}"] = ms
    for n, ms in steps.items():
        figures[f"planner_step_ratio_N{n}"] = ms / steps[2]
    for n_waypoints in (22, 88):
        figures[f"iteration_ms_N2_n{n_waypoints}_q100"] = _planner_iteration_ms(2, n_waypoints, 100, iterations=iterations // 2)["iteration_ms"]
    for quadrature in (50, 200):
        figures[f"iteration_ms_N2_n44_q{quadrature}"] = _planner_iteration_ms(2, 44, quadrature, iterations=iterations // 2)["iteration_ms"]
    return figures


def bench_lp() -> dict:
    """The speed LP on a paper-sized instance (benchmark_speed_lp)."""
    return benchmark_speed_lp()


def _banded_zigzags(n_robots: int, n_waypoints: int) -> list[np.ndarray]:
    """Closed zig-zags, one horizontal band of Q per robot, that pass near every cell of the 10 x 10
    grid (unlike mjtestbed.planning.paths.zigzag_paths, whose misses would pin S and leave the LP trivial)."""
    paths = []
    half = n_waypoints // 2
    for r in range(n_robots):
        lo, hi = r / n_robots + 0.05, (r + 1) / n_robots - 0.05
        x_out = np.linspace(0.05, 0.95, half)
        y_out = np.where(np.arange(half) % 2 == 0, lo, lo + 0.6 * (hi - lo))
        x_back = np.linspace(0.95, 0.05, n_waypoints - half)
        y_back = np.full(n_waypoints - half, hi)
        paths.append(np.column_stack([np.concatenate([x_out, x_back]), np.concatenate([y_out, y_back])]))
    return paths


def benchmark_speed_lp(
    *, n_robots: int = 2, n_waypoints: int = 44, n_poi: int = 52, repeats: int = 50, seed: int = 0
) -> dict:
    """Median wall times in ms of the speed LP on a paper-sized instance (zig-zag paths, points of
    interest on cells of the 10 x 10 grid), each repeat after every waypoint moved ~1e-3 (one
    outer-loop step).

    ``cold_ms``: a fresh SpeedLP (new HiGHS instance), no gradients; ``warm_ms``: a re-solve on the
    same SpeedLP; ``warm_nowarm_ms``: that re-solve with warm_start=False; ``warm_with_gradients_ms``:
    the warm re-solve including dS/dp; ``fields_ms``: one outer-loop iteration's N + 1 fields (the
    truth and N estimates) through solve_fields, with gradients; ``gradient_ms``: dS/dp alone;
    ``chord_ms``: the chord geometry alone; and the median simplex iterations cold and warm.
    """
    rng = np.random.default_rng(seed)
    grid = (np.arange(10) + 0.5) / 10.0
    cells = np.stack(np.meshgrid(grid, grid), axis=-1).reshape(-1, 2)
    poi = cells[rng.choice(len(cells), size=min(n_poi, len(cells)), replace=False)]
    phi = rng.uniform(0.5, 1.5, len(poi))
    phis = np.vstack([phi, phi * rng.uniform(0.7, 1.3, (n_robots, len(poi)))])  # truth + estimates
    kw = dict(rho=0.12, consumption_rate=60.0, v_min=0.05, v_max=0.5)
    base = _banded_zigzags(n_robots, n_waypoints)

    def median_ms(step):
        """Median time of step(paths) over the repeats, and all the outputs."""
        times, outs = [], []
        for _ in range(repeats):
            paths = [p + rng.normal(scale=1e-3, size=p.shape) for p in base]
            t0 = time.perf_counter()
            outs.append(step(paths))
            times.append((time.perf_counter() - t0) * 1e3)
        return float(np.median(times)), outs

    def median_iterations(profiles):
        return float(np.median([p.simplex_iterations for p in profiles]))

    figures = {}
    figures["cold_ms"], outs = median_ms(lambda p: SpeedLP(**kw).solve(p, poi, phi, gradients=False))
    figures["cold_iterations"] = median_iterations(outs)
    variants = (("warm_ms", True, False), ("warm_nowarm_ms", False, False), ("warm_with_gradients_ms", True, True))
    for name, warm, grads in variants:
        lp = SpeedLP(**kw, warm_start=warm)
        lp.solve(base, poi, phi)
        figures[name], outs = median_ms(lambda p: lp.solve(p, poi, phi, gradients=grads))
        if name == "warm_ms":
            figures["warm_iterations"] = median_iterations(outs)
    lp_fields = SpeedLP(**kw)
    lp_fields.solve_fields(base, poi, phis)
    figures["fields_ms"], _ = median_ms(lambda p: lp_fields.solve_fields(p, poi, phis))
    # The pieces alone, on the base instance.
    prob = _problem(base, poi)
    geo = _chord_geometry(prob.starts, prob.ends, prob.poi, lp.rho)
    c_seg = np.repeat(lp._robot_consumption(prob), prob.sizes)
    lp._load(prob, geo, _CoverageSums(geo.chord, prob.offsets, prob.sizes), c_seg)
    vertex, *_ = lp._run(prob, np.where(phi > 0, phi, -np.inf), 0)
    y, row_dual = lp._speeds(prob, geo, vertex.values[None])[0], vertex.row_duals
    figures["gradient_ms"], _ = median_ms(lambda p: lp._margin_gradients(prob, geo, c_seg, y, row_dual))
    figures["chord_ms"], _ = median_ms(lambda p: _chord_geometry(prob.starts, prob.ends, prob.poi, lp.rho))
    return {
        **figures,
        "n_robots": n_robots,
        "n_waypoints": n_waypoints,
        "n_poi": int(len(poi)),
        "n_fields": int(len(phis)),
    }
