"""Benchmarks of the flight layer: MuJoCo steps per second for N quadrotors, and the NMPC per call."""

from __future__ import annotations

import platform
import time
from dataclasses import asdict

import mujoco
import numpy as np

from mjtestbed.controllers.fleet_rti import fleet_of
from mjtestbed.controllers.model import continuous_dynamics, discrete_step
from mjtestbed.controllers.nmpc import NMPCConfig, NMPCController
from mjtestbed.controllers.state import RobotState
from mjtestbed.flight.sim import circle_reference
from mjtestbed.flight.world import quadrotor
from mjtestbed.flight.world.arena import Arena
from mjtestbed.flight.world.wind import WindParams


def benchmark_physics(n_robots: int, *, seconds: float = 5.0, physics_dt: float = 0.002,
                      wind: bool = False, seed: int = 0) -> dict:
    """Times `seconds` of simulated flight of `n_robots` hovering quadrotors.

    Three figures, each in physics steps per second (wall clock): `steps_per_second_single`
    calls `Arena.step(1)` with fresh noisy thrust commands every step (the cost seen by an inner
    loop at the physics rate); `steps_per_second_batched` calls `Arena.step(n)` once per 10 ms
    control period; `realtime_factor` is simulated over wall time in the single-step mode.

    Args:
        n_robots: number of quadrotors.
        seconds: simulated time per mode, s.
        physics_dt: physics step, s.
        wind: fly in a gusty wind (per-step Python work for the gusts).
        seed: seed of the commands' noise and of the gusts.
    """
    rng = np.random.default_rng(seed)
    wind_params = WindParams(mean=np.array([0.5, 0.0, 0.0]), gust_std=0.3) if wind else None
    arena = Arena(n_robots, physics_dt=physics_dt, wind=wind_params, rng=rng)
    n_steps = max(1, int(round(seconds / physics_dt)))
    hover = arena.params.hover_thrust
    noise = 0.002 * rng.standard_normal((n_steps, n_robots, 4))

    start = time.perf_counter()
    for k in range(n_steps):
        arena.apply_rotor_thrusts(hover + noise[k])
        arena.step(1)
    single = time.perf_counter() - start

    arena.reset()
    per_period = max(1, int(round(0.01 / physics_dt)))
    n_periods = max(1, n_steps // per_period)
    start = time.perf_counter()
    for k in range(n_periods):
        arena.apply_rotor_thrusts(hover + noise[k])
        arena.step(per_period)
    batched = time.perf_counter() - start

    return {
        "n_robots": n_robots,
        "physics_dt": physics_dt,
        "wind": wind,
        "steps": n_steps,
        "steps_per_second_single": n_steps / single,
        "steps_per_second_batched": n_periods * per_period / batched,
        "realtime_factor": n_steps * physics_dt / single,
        "mujoco": mujoco.__version__,
        "machine": f"{platform.machine()}, {platform.processor() or platform.system()}",
    }


def benchmark_nmpc(*, solver: str = "rti", repeats: int = 200, config: NMPCConfig | None = None,
                   params=None, warmup: int = 20, radius: float = 0.5, speed: float = 1.0) -> dict:
    """Per-call solve time of the NMPC, warm-started, on a closed loop round a circle.

    The plant is the NMPC's own RK4 model stepped at control_dt (so the figures do not depend on
    MuJoCo); the robot starts on the circle. `warmup` solves are not timed.

    Returns:
      dict with solver, median_ms, p99_ms, mean_ms, iterations_mean, repeats, failures, horizon,
      dt, jit, build_s (first construction in this process, including any compilation).
    """
    if params is None:
        params = quadrotor.default_params()
    base = NMPCConfig() if config is None else config
    config = NMPCConfig(**(asdict(base) | {"solver": solver}))
    start = time.perf_counter()
    controller = NMPCController(params, config)
    build_s = time.perf_counter() - start
    plant = discrete_step(continuous_dynamics(params), config.control_dt)
    circle = circle_reference(center=(0.0, 0.0, 1.0), radius=radius, speed=speed)
    x = np.r_[radius, 0.0, 1.0, 0.0, speed, 0.0, 1.0, 0.0, 0.0, 0.0]

    times, iterations, failures = [], [], 0
    for i in range(warmup + repeats):
        ref = circle(i * config.control_dt, controller.reference_times)
        state = RobotState(x[0:3], x[3:6], x[6:10], np.zeros(3), np.full(4, params.hover_thrust))
        controller.update(state, ref)
        solve = controller.last_solve
        if i >= warmup:
            times.append(solve.solve_time * 1e3)
            iterations.append(solve.iterations)
            failures += int(not solve.status.ok)
        u = controller.command
        u = np.array([params.mass * params.gravity, 0.0, 0.0, 0.0]) if u is None else u
        x = np.array(plant(x, u)).reshape(-1)
        x[6:10] /= np.linalg.norm(x[6:10])
    times = np.array(times)
    return {"solver": solver, "median_ms": float(np.median(times)), "p99_ms": float(np.percentile(times, 99)),
            "mean_ms": float(np.mean(times)), "iterations_mean": float(np.mean(iterations)),
            "repeats": int(repeats), "failures": int(failures), "horizon": config.horizon, "dt": config.dt,
            "jit": bool(config.jit and solver != "sqpmethod"), "build_s": build_s}


def benchmark_steps(n_robots: int, *, overrides=(), periods: int = 100, blocks: int = 5) -> dict:
    """The physics fleet's per-physics-step loop, compiled (flight/stepping.py) against the Python loop.

    Two fleets of the default scenario with `n_robots` robots (lab profile unless `overrides` say
    otherwise) fly their zig-zag paths side by side in one process, in alternating blocks of
    `periods` control periods (the machine's load hits both alike). Per control period, medians over
    the blocks of process CPU time: `steps_ms` the physics steps alone (the fleet's step methods,
    timed here), `period_ms` the whole `advance` (reference sampling, NMPC updates, steps, estimator).
    `same_flight`: both fleets ended in the same MuJoCo state, to the bit.
    """
    from mjtestbed import scenario as scenarios
    from mjtestbed.flight.frames import WorldFrame
    from mjtestbed.flight.physics import PhysicsFleet
    from mjtestbed.planning.paths import zigzag_paths

    scenario = scenarios.load(scenarios.default_path(), overrides=[f"robots.count={n_robots}", *overrides])
    frame = WorldFrame(scenario.world.scale, scenario.world.altitude)
    paths = zigzag_paths(n_robots, scenario.robots.waypoints, crossings=scenario.robots.zigzag_crossings)
    fleets = {name: PhysicsFleet(scenario, paths, scenario.speeds.learning, frame, fused=name == "fused")
              for name in ("fused", "python")}
    spent = {name: [0.0] for name in fleets}
    for name, fleet in fleets.items():
        for method in ("_steps_fused", "_steps_python", "_steps_true"):
            def timed(*args, _call=getattr(fleet, method), _spent=spent[name]):
                start = time.process_time()
                _call(*args)
                _spent[0] += time.process_time() - start
            setattr(fleet, method, timed)
    samples = {name: {"steps_ms": [], "period_ms": []} for name in fleets}
    dt = scenario.control_dt
    for fleet in fleets.values():
        for _ in range(20):  # past the first period (always the Python loop) and numba's first call
            fleet.advance(dt)
    for _ in range(blocks):
        for name, fleet in fleets.items():
            spent[name][0] = 0.0
            start = time.process_time()
            for _ in range(periods):
                fleet.advance(dt)
            samples[name]["period_ms"].append(1e3 * (time.process_time() - start) / periods)
            samples[name]["steps_ms"].append(1e3 * spent[name][0] / periods)
    figures = {f"{name}_{key}": float(np.median(values)) for name in samples for key, values in samples[name].items()}
    figures["steps_speedup"] = figures["python_steps_ms"] / figures["fused_steps_ms"]
    figures["same_flight"] = bool(np.array_equal(fleets["fused"].arena.data.qpos, fleets["python"].arena.data.qpos))
    return figures


def bench_steps() -> dict:
    """The per-physics-step loop, compiled vs Python, per control period: N = 2 and 8 (lab), N = 2 ideal."""
    figures = {}
    for label, n, overrides in (("N2", 2, ()), ("N8", 8, ()), ("N2_ideal", 2, ("flight.profile=ideal",))):
        for key, value in benchmark_steps(n, overrides=overrides).items():
            figures[f"{label}_{key}"] = value
    return figures


def bench_physics() -> dict:
    figures = {}
    for n in (2, 8):
        for key, value in benchmark_physics(n).items():
            figures[f"N{n}_{key}"] = value
    return figures


def bench_nmpc() -> dict:
    """Per-call solve time of the NMPC for each solver, on the closed-loop circle of benchmark_nmpc."""
    figures = {}
    for solver, jit, repeats in (("rti", True, 300), ("rti", False, 300), ("sqpmethod", False, 200),
                                 ("fatrop", False, 60), ("ipopt", False, 60)):
        name = solver + ("_jit" if jit else "")
        result = benchmark_nmpc(solver=solver, repeats=repeats, config=NMPCConfig(solver=solver, jit=jit))
        for key in ("median_ms", "p99_ms", "iterations_mean", "failures"):
            figures[f"{name}_{key}"] = result[key]
    return figures


def bench_figure8() -> dict:
    """Tracking of the Crazyswarm figure 8 on each [flight] profile (mm), and its wall time (s)."""
    from mjtestbed.flight.physics import crazyswarm_figure8

    figures = {}
    for profile in ("ideal", "lab", "outdoor"):
        start = time.perf_counter()
        flight = crazyswarm_figure8(profile)
        figures[f"{profile}_mean_mm"] = 1e3 * flight["mean_m"]
        figures[f"{profile}_rms_mm"] = 1e3 * flight["rms_m"]
        figures[f"{profile}_estimate_rms_mm"] = 1e3 * flight["rms_estimate_m"]
        figures[f"{profile}_wall_s"] = time.perf_counter() - start
    return figures


# -- the update side of a control period, per robot (issue "swarms") --------------------------------------


def _real_time_iterations(fleet) -> list:
    """The controllers' real-time iterations that hold an HPIPM QP (none for the SE(3) baseline)."""
    found = (getattr(getattr(c, "ocp", None), "function", None) for c in fleet.controllers)
    return list({id(q): q for q in found if hasattr(q, "qp")}.values())


def _time_hpipm(fleet) -> list[float]:
    """Time every HPIPM solve of the fleet's controllers where the RTI calls it (an instance attribute
    over the method) and inside the fleet's one-call step (controllers/fleet_rti.py times its HPIPM
    calls and bound check, what StageQP.solve covers, with the same process CPU clock): returns the
    one-element list the process CPU seconds add up in."""
    spent = [0.0]
    for rti in _real_time_iterations(fleet):
        def timed(solve=rti.qp.solve):
            start = time.process_time()
            result = solve()
            spent[0] += time.process_time() - start
            return result
        rti.qp.solve = timed
        one_call = fleet_of(rti)
        if one_call is not None:
            one_call.qp_clock = spent
    return spent


def _untime_hpipm(fleet) -> None:
    for rti in _real_time_iterations(fleet):
        del rti.qp.solve
        one_call = fleet_of(rti)
        if one_call is not None:
            one_call.qp_clock = None


def swarm_of(n_robots: int) -> tuple[str, list[str]]:
    """The swarm scenario for n_robots and its overrides: swarm16's 4 m arena up to 16 robots, swarm32's
    6 m one above (the separation check refuses starts closer than the filter distance), robots.count =
    n_robots in zig-zag rows as square as N allows."""
    rows = max(r for r in range(1, int(n_robots**0.5) + 1) if n_robots % r == 0)
    return ("swarm16" if n_robots <= 16 else "swarm32"), [f"robots.count={n_robots}", f"robots.zigzag_rows={rows}"]


def swarm_scenario(n_robots: int, overrides=()):
    """`swarm_of(n_robots)` loaded, with further `overrides`."""
    from mjtestbed import scenario as scenarios

    name, sized = swarm_of(n_robots)
    return scenarios.load_scenario(name, overrides=[*sized, *overrides])


def flight_cost_per_robot(n_robots: int, kind: str = "nmpc", profile: str = "lab", *, periods: int = 200,
                          warmup: int = 30, block: int = 25) -> dict:
    """CPU microseconds per robot per control period of the physics fleet's whole flight, next to its floors.

    Two fleets of the swarm scenario (`swarm_scenario`) fly `warmup` + `periods` control periods of
    their learning-lap paths side by side, in alternating blocks of `block` periods (the machine's
    load hits both alike); their flights are the same to the bit (the same states, the same QPs). One
    is timed alone: `flight_us` is the process CPU time of its `PhysicsFleet.advance` (reference
    sampling, separation, updates, the physics steps, the estimator, the crash check) per robot and
    period. The other, the twin, carries the floors' clocks, which the flight does not pay otherwise
    (the HPIPM clock reads the process CPU time twice per robot and period, a system call each: ~2.5
    us per robot and period more on a fleet timed with it, measured). The floors: `solve_us`, the
    twin's HPIPM solves alone (timed where the RTI calls them, inside the fleet's one-call step once
    that runs: HPIPM's calls and the bound check, without the ctypes wrapper the Python path's timer
    includes; 0 for SE(3)); `mujoco_us`, MuJoCo's `mj_step` alone on
    the states flown: each period's start state (mjSTATE_INTEGRATION, the rotors' qfrc_applied
    included) restored and stepped as many times as a period has physics steps (twice, the second
    timed: the first warms the caches, which the flight's other work leaves cold). `mujoco_hover_us`:
    the same arena at its start, at rest at hover thrust, stepped as often (the floor this benchmark
    took before: identity attitudes and zero rates step ~8% cheaper than a flight's states).
    `over_floor` = flight_us / (solve_us + mujoco_us).
    """
    import mujoco

    from mjtestbed.flight.frames import WorldFrame
    from mjtestbed.flight.physics import PhysicsFleet
    from mjtestbed.runtime.loop import initial_paths

    scenario = swarm_scenario(n_robots, [f"controller.kind={kind}", f"flight.profile={profile}"])
    frame = WorldFrame(scenario.world.scale, scenario.world.altitude)
    fleet, twin = (PhysicsFleet(scenario, initial_paths(scenario), scenario.speeds.learning, frame) for _ in range(2))
    dt, clock = scenario.control_dt, time.process_time
    for _ in range(warmup):  # numba's first calls, the NMPC's first iterations
        fleet.advance(dt)
        twin.advance(dt)
    model, spec = twin.arena.model, mujoco.mjtState.mjSTATE_INTEGRATION
    starts = np.empty((periods, mujoco.mj_stateSize(model, spec)))
    flight = solve = 0.0
    done = 0
    while done < periods:
        count = min(block, periods - done)
        start = clock()
        for _ in range(count):
            fleet.advance(dt)
        flight += clock() - start
        solves = _time_hpipm(twin)  # (the fleets' controllers share their RTI: timed only around the twin)
        try:
            for k in range(done, done + count):
                mujoco.mj_getState(model, twin.arena.data, starts[k], spec)
                twin.advance(dt)
        finally:
            _untime_hpipm(twin)
        solve += solves[0]
        done += count
    steps, data = scenario.physics_steps_per_control, mujoco.MjData(model)
    physics = 0.0
    for state in starts:  # each period's steps twice, the second timed: in caches warm for them
        for timed in (False, True):
            mujoco.mj_setState(model, data, state, spec)
            start = clock()
            for _ in range(steps):
                mujoco.mj_step(model, data)
            physics += (clock() - start) if timed else 0.0
    arena = Arena(n_robots, physics_dt=scenario.world.physics_dt,
                  initial_positions=frame.to_world(np.stack([p[0] for p in initial_paths(scenario)])),
                  arena_size=2 * frame.scale)
    arena.apply_rotor_thrusts(np.full((n_robots, 4), arena.params.hover_thrust))
    start = clock()
    for _ in range(periods * steps):
        mujoco.mj_step(arena.model, arena.data)
    hover = clock() - start
    per = 1e6 / (periods * n_robots)
    figures = {"n_robots": n_robots, "kind": kind, "profile": profile, "flight_us": flight * per,
               "solve_us": solve * per, "mujoco_us": physics * per, "mujoco_hover_us": hover * per,
               "same_flight": bool(np.array_equal(fleet.arena.data.qpos, twin.arena.data.qpos))}
    figures["over_floor"] = figures["flight_us"] / (figures["solve_us"] + figures["mujoco_us"])
    return figures


def mujoco_stage_costs(n_robots: int, *, steps: int = 2000) -> dict:
    """CPU microseconds of MuJoCo's step on the swarm arena of n_robots hovering quadrotors, and of the
    parts of it that grow faster than N.

    The arena and start of `swarm_scenario(n_robots)`, rotors at hover thrust; `step_us` is one
    `mj_step` (all robots), `per_robot_us` that over N; `transmission_us` is `mj_transmission` alone
    (each actuator's moment arm: for a site transmission MuJoCo computes the site's Jacobian over all
    nv = 6 N degrees of freedom, so 7 N actuators would cost O(N^2); the arena has none since the rotors'
    forces go to qfrc_applied, flight/world/forces.py), `forces_us` those forces (`forces.fleet_forces`,
    all robots), `collision_us` `mj_collision` (its broad phase pairs every body's bounding volume). Each
    timed over `steps` calls on the same state.
    """
    from mjtestbed.flight.frames import WorldFrame
    from mjtestbed.flight.world import forces
    from mjtestbed.runtime.loop import initial_paths

    scenario = swarm_scenario(n_robots)
    frame = WorldFrame(scenario.world.scale, scenario.world.altitude)
    arena = Arena(n_robots, physics_dt=scenario.world.physics_dt,
                  initial_positions=frame.to_world(np.stack([p[0] for p in initial_paths(scenario)])),
                  arena_size=2 * frame.scale)
    arena.apply_rotor_thrusts(np.full((n_robots, 4), arena.params.hover_thrust))
    model, data = arena.model, arena.data

    def cpu_us(function) -> float:
        start = time.process_time()
        for _ in range(steps):
            function(model, data)
        return (time.process_time() - start) / steps * 1e6

    mujoco.mj_step(model, data)
    step = cpu_us(mujoco.mj_step)
    force_args = (data.qpos, data.qvel, data.qfrc_applied, arena._quat_idx, arena._dof_idx, arena._rotors,
                  arena._air, *arena._force_constants)
    return {"n_robots": n_robots, "nv": model.nv, "nu": model.nu, "step_us": step, "per_robot_us": step / n_robots,
            "transmission_us": cpu_us(mujoco.mj_transmission),
            "forces_us": cpu_us(lambda m, d: forces.fleet_forces(*force_args)),
            "collision_us": cpu_us(mujoco.mj_collision)}


def bench_mujoco_stages() -> dict:
    """`mujoco_stage_costs` for N = 1 ... 32, and each N's per-robot step over N = 2's."""
    figures = {}
    for n in (1, 2, 4, 8, 16, 32):
        for key, value in mujoco_stage_costs(n).items():
            if key != "n_robots":
                figures[f"N{n}_{key}"] = value
    for n in (1, 2, 4, 8, 16, 32):
        figures[f"N{n}_per_robot_over_N2"] = figures[f"N{n}_per_robot_us"] / figures["N2_per_robot_us"]
    return figures


def update_cost_per_robot(n_robots: int, kind: str = "nmpc", *, periods: int = 250, warmup: int = 50) -> dict:
    """CPU microseconds per robot per control period of the update side of the physics fleet's flight.

    The fleet of the default scenario with robots.count = n_robots and controller.kind = kind flies
    `warmup` + `periods` control periods (learning-lap paths); around each period's own work the
    process CPU time is taken: `reference_us` for sampling every robot's reference
    (PhysicsFleet.sample_references), `update_us` for that plus the controllers' updates (stage
    references, the solves and their glue), and `hpipm_us` for the HPIPM solves alone (StageQP.solve
    of the controllers' real-time iteration, timed where it is called, or inside the fleet's one-call
    step, controllers/fleet_rti.py; 0 for a controller without one).
    `ratio` = update_us / hpipm_us: how far the update side is from its floor, the QP solve.
    """
    from mjtestbed import scenario as scenarios
    from mjtestbed.flight.frames import WorldFrame
    from mjtestbed.flight.physics import PhysicsFleet
    from mjtestbed.runtime.loop import initial_paths

    scenario = scenarios.load(scenarios.default_path(), overrides=[f"robots.count={n_robots}",
                                                                   f"controller.kind={kind}"])
    frame = WorldFrame(scenario.world.scale, scenario.world.altitude)
    fleet = PhysicsFleet(scenario, initial_paths(scenario), scenario.speeds.learning, frame)
    clock = time.process_time
    hpipm = _time_hpipm(fleet)
    dt = scenario.control_dt
    reference_s = update_s = 0.0
    try:
        for k in range(warmup + periods):
            if k == warmup:
                reference_s = update_s = hpipm[0] = 0.0
            t0 = clock()
            references = fleet.sample_references()
            t1 = clock()
            states = fleet._estimate if fleet.realism.estimated else fleet.arena.fleet_state()
            fleet._update(states, references)
            t2 = clock()
            reference_s += t1 - t0
            update_s += t2 - t0
            fleet._steps()
            if fleet.realism.estimated:
                fleet._estimate_period()
            for follower in fleet.followers:
                follower.advance(dt)
    finally:
        _untime_hpipm(fleet)
    per = 1e6 / (periods * n_robots)
    figures = {"n_robots": n_robots, "kind": kind, "reference_us": reference_s * per, "update_us": update_s * per,
               "hpipm_us": hpipm[0] * per}
    figures["ratio"] = figures["update_us"] / figures["hpipm_us"] if hpipm[0] > 0 else float("nan")
    return figures


def bench_update_cost() -> dict:
    """update_cost_per_robot for N = 2, 16 (and 32 where the scenario allows it): the median of 3."""
    from statistics import median

    from mjtestbed.errors import ScenarioError

    figures = {}
    for n in (2, 16, 32):
        try:
            runs = [update_cost_per_robot(n) for _ in range(3)]
        except ScenarioError:  # robots.count above the scenario's bound
            continue
        for key in ("reference_us", "update_us", "hpipm_us", "ratio"):
            figures[f"N{n}_{key}"] = median(r[key] for r in runs)
    return figures
