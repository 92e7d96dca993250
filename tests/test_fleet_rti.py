"""The fleet's one-call real-time iteration (controllers/fleet_rti.py) against RealTimeIteration.step, to the bit."""

from __future__ import annotations

import dataclasses
import math

import numpy as np
import pytest
from mjtestbed.controllers.base import FleetReference, SolverStatus
from mjtestbed.controllers.fleet_rti import fleet_of
from mjtestbed.controllers.hpipm import STATUS
from mjtestbed.controllers.nmpc import NMPCConfig, NMPCController, build_problem
from mjtestbed.controllers.ocp import MultipleShootingOCP
from mjtestbed.controllers.state import FleetState

from mjtestbed.flight.world import quadrotor


@pytest.fixture(scope="module")
def params():
    return quadrotor.default_params()


@pytest.fixture(scope="module")
def rti(params):
    rti = MultipleShootingOCP(build_problem(params, NMPCConfig()), solver="rti", max_iter=1, jit=True).function
    if fleet_of(rti) is None:
        pytest.skip("no compiler: the fleet's one-call step is not built (each robot steps on its own)")
    return rti


def _batch(params, problem):
    """Iterates and references of 6 robots: near hover, moving, a far reference (the unbounded QP step
    leaves the input bounds: the boxed solve runs), a NaN state, a huge velocity, a tilted attitude."""
    n, nx, nu, ny = problem.horizon, problem.nx, problem.nu, problem.ny
    rng = np.random.default_rng(7)
    hover = params.mass * params.gravity
    grids, refs = np.zeros((6, n + 1, nx + nu)), np.zeros((6, n + 1, ny))
    for i in range(6):
        X = np.tile([0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0], (n + 1, 1))
        X[:, :6] += 0.02 * rng.standard_normal((n + 1, 6))
        grids[i, :, :nx], grids[i, :n, nx:] = X, np.tile([hover, 0.0, 0.0, 0.0], (n, 1))
        refs[i, :, 0:3], refs[i, :, 6], refs[i, :, 10] = [0.0, 0.0, 1.0], 1.0, hover
    refs[1, :, 0:3] += np.linspace(0, 0.4, n + 1)[:, None] * [1.0, -0.5, 0.2]
    refs[1, :, 3:6] = [0.5, -0.25, 0.1]
    refs[2, :, 0:3] = [3.0, -2.0, 2.5]  # far: the free minimiser asks for more thrust and rate than allowed
    grids[3, 0, 0] = math.nan
    grids[4, 0, 3:6] = [40.0, -30.0, 25.0]
    grids[5, 0, 6:10] = np.array([0.8, 0.5, -0.3, 0.1]) / np.linalg.norm([0.8, 0.5, -0.3, 0.1])
    return grids, refs


@pytest.mark.parametrize("max_iter", [1, 2])
def test_fleet_step_equals_each_robots_step_to_the_bit(max_iter, params, rti):
    problem = build_problem(params, NMPCConfig())
    grids, refs = _batch(params, problem)
    fleet = fleet_of(rti)
    clock = fleet.qp_clock = [0.0]
    try:
        out, cost, status, done, feasible, seconds = fleet.step_many(grids, refs, max_iter)
    finally:
        fleet.qp_clock = None
    assert clock[0] > 0 and (seconds > 0).all()
    boxed_calls = []
    boxed = rti.qp._boxed.solve
    rti.qp._boxed.solve = lambda *a: boxed_calls.append(len(boxed_calls)) or boxed(*a)
    try:
        for i in range(len(grids)):
            boxed_before = len(boxed_calls)
            rti.grid[:] = grids[i]
            rti.references[:] = refs[i]
            steps, new = 0, None
            for it in range(max_iter):  # ocp.py's _solve_rti
                if it:
                    rti.grid[:] = new
                new, c, ok, qp_status = rti.step()
                steps += 1
                if not ok:
                    break
            assert np.array_equal(new, out[i], equal_nan=True), i
            assert (np.signbit(new) == np.signbit(out[i])).all(), i
            assert (c == cost[i]) or (math.isnan(c) and math.isnan(cost[i])), i
            assert qp_status == STATUS[status[i]] and ok == feasible[i] and steps == done[i], i
            if i == 2:  # the far reference: input bounds active, the boxed solve ran
                assert len(boxed_calls) > boxed_before and ok
                du = new[:-1, problem.nx:] - grids[2, :-1, problem.nx:]
                assert (np.isclose(du, rti.qp.lbu[:-1], atol=1e-6) | np.isclose(du, rti.qp.ubu[:-1], atol=1e-6)).any()
            if i == 3:  # a NaN state: HPIPM's nan_sol, the step unusable
                assert not ok and qp_status == "nan_sol"
    finally:
        del rti.qp._boxed.solve
    assert feasible[[0, 1, 2, 5]].all()
    if max_iter == 2:  # the huge velocity's second QP: HPIPM at its iteration limit, the step infeasible
        assert STATUS[status[4]] == "max_iter" and not feasible[4] and done[4] == 2


def test_step_many_checks_its_arrays(rti):
    grids = np.zeros((2, 3, 14))
    with pytest.raises(ValueError):
        fleet_of(rti).step_many(grids, np.zeros((2, 3, 14)), 1)


def update_each_on_its_own(controllers, states, reference) -> None:
    """`NMPCController.update_many` with the RealTimeIteration's one-call step switched off: every robot
    updated by its own path (the reference the fleet step is held to)."""
    rti = controllers[0].ocp.function
    saved, rti._fleet = rti._fleet, None
    try:
        NMPCController.update_many(controllers, states, reference)
    finally:
        rti._fleet = saved


@pytest.mark.parametrize("sqp_iterations", [1, 2])
def test_update_many_on_the_fleet_step_equals_the_per_robot_path(sqp_iterations, params, rti):
    """NMPCController.update_many through the fleet step and through each robot's _update (the fleet step
    switched off) leave the controllers alike: plans, commands, counters, statuses, messages, fallbacks;
    with a robot whose state turns NaN (failed, then its previous plan flown, then SE(3)) and one far away."""
    config = NMPCConfig(sqp_iterations=sqp_iterations)
    fleets = [[NMPCController(params, config) for _ in range(4)] for _ in range(2)]
    assert all(c.ocp.function is fleets[0][0].ocp.function for fleet in fleets for c in fleet)
    one_call = fleet_of(fleets[0][0].ocp.function)
    assert one_call is not None
    start = np.array([[0.5, 0.5, 1.0], [1.5, 0.5, 1.0], [1.0, 1.5, 1.0], [1.0, 1.0, 1.0]])
    times = fleets[0][0].reference_times
    for k in range(10):
        position = start.copy()
        position[3] += 0.01 * k
        quaternion = np.tile([1.0, 0.0, 0.0, 0.0], (4, 1))
        if 3 <= k < 9:
            position[1, 0] = math.nan
        states = FleetState(position, np.zeros((4, 3)), quaternion, np.zeros((4, 3)),
                            np.full((4, 4), params.hover_thrust))
        ref_position = start[:, None, :] + np.array([0.3, -0.1, 0.05]) * times[:, None]
        ref_position[2] += [2.0, -1.5, 1.0]  # far: input bounds active
        velocity = np.broadcast_to([0.3, -0.1, 0.05], ref_position.shape).copy()
        reference = FleetReference(times, ref_position, velocity)
        NMPCController.update_many(fleets[0], states, reference)
        update_each_on_its_own(fleets[1], states, reference)
        for batched, single in zip(*fleets):
            assert batched._mode == single._mode and batched.counts == single.counts
            assert np.array_equal(batched._command, single._command)
            assert batched._last_status == single._last_status and batched._last_message == single._last_message
            assert (batched.plan is None) == (single.plan is None)
            if batched.plan is not None:
                assert np.array_equal(batched.plan.X, single.plan.X) and np.array_equal(batched.plan.U, single.plan.U)
            a, b = batched.last_solve, single.last_solve
            assert np.array_equal(a.w, b.w, equal_nan=True) and a.status == b.status
            assert a.iterations == b.iterations and a.return_status == b.return_status
            assert a.cost == b.cost or (math.isnan(a.cost) and math.isnan(b.cost))
            ra, rb = batched.fallback._reference, single.fallback._reference
            assert np.array_equal(ra.position, rb.position) and np.array_equal(ra.velocity, rb.velocity)
            assert batched.fallback.counts == single.fallback.counts
    robot1 = fleets[0][1].counts
    assert robot1.failures == 6 and robot1.fallback_se3 >= 1 and robot1.fallback_plan >= 1
    assert fleets[0][1].last_solve.status in (SolverStatus.RTI_STEP,)


def test_without_a_compiler_each_robot_steps_on_its_own(params, rti, monkeypatch, tmp_path):
    """No gcc and no library in the cache: no fleet step (None), and update_many takes the per-robot path."""
    from mjtestbed.controllers import fleet_rti
    from mjtestbed.controllers import rti as rti_module

    monkeypatch.setenv("MJTESTBED_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(rti_module, "compiler_available", lambda: False)  # build_library's check
    assert fleet_rti.FleetRTI.build(rti) is None
    saved = rti._fleet
    rti._fleet = fleet_rti.FleetRTI.build(rti)
    try:
        controllers = [NMPCController(params) for _ in range(2)]
        times = controllers[0].reference_times
        states = FleetState(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0]]), np.zeros((2, 3)),
                            np.tile([1.0, 0.0, 0.0, 0.0], (2, 1)), np.zeros((2, 3)), np.full((2, 4), params.hover_thrust))
        position = states.position[:, None, :] + np.zeros((1, len(times), 1))
        NMPCController.update_many(controllers, states, FleetReference(times, position, np.zeros(position.shape)))
        assert all(c.last_solve.status == SolverStatus.RTI_STEP for c in controllers)
    finally:
        rti._fleet = saved
    assert not list(tmp_path.rglob("*.so"))


@pytest.mark.parametrize("terminal", [True, False])
def test_a_compile_says_so_at_a_terminal_only_and_once(monkeypatch, tmp_path, terminal):
    """build_library's one line while gcc runs, on a terminal's stderr only (logs and pipes stay as they
    were), and not again once the library is in the cache."""
    import io
    import sys

    import casadi as ca
    from mjtestbed.controllers import rti as rti_module

    class Stderr(io.StringIO):
        def isatty(self):
            return terminal

    monkeypatch.setenv("MJTESTBED_CACHE_DIR", str(tmp_path))
    x = ca.SX.sym("x")
    tiny = ca.Function("mjt_test_tiny", [x], [2 * x])
    for attempt in range(2):
        stderr = Stderr()
        monkeypatch.setattr(sys, "stderr", stderr)
        assert rti_module.build_library([tiny], "tiny", what="a test function") is not None
        said = stderr.getvalue().splitlines()
        if terminal and attempt == 0:
            assert len(said) == 1 and said[0].startswith("mjtestbed: compiling a test function with gcc")
        else:
            assert said == []


def test_lane_code_that_does_not_compile_leaves_the_scalar_fleet_library(params, rti, monkeypatch, tmp_path):
    """Where the lane code does not compile, the fleet library is built without it (rti_stage_data in
    the loop, as the per-robot step runs it): the same steps, to the bit, as the library with lanes."""
    from mjtestbed.controllers import fleet_rti

    monkeypatch.setenv("MJTESTBED_CACHE_DIR", str(tmp_path))
    monkeypatch.setattr(fleet_rti, "lanes_source", lambda function, name: "#error no lanes on this platform\n")
    with pytest.warns(RuntimeWarning, match="SIMD lanes"):
        scalar = fleet_rti.FleetRTI.build(rti)
    assert scalar is not None and [p.name for p in tmp_path.rglob("fleet_rti_*.so")][0].count("_scalar") == 1
    grids, refs = _batch(params, build_problem(params, NMPCConfig()))
    # (the last output, each robot's wall seconds, is no result)
    for ours, theirs in zip(scalar.step_many(grids, refs, 2)[:-1], fleet_of(rti).step_many(grids, refs, 2)[:-1]):
        if ours.dtype.kind == "f":
            ours, theirs = np.nan_to_num(ours, nan=7.0), np.nan_to_num(theirs, nan=7.0)
            assert np.array_equal(ours.view(np.uint64), theirs.view(np.uint64))
        else:
            assert np.array_equal(ours, theirs)


def test_warm_starts_read_from_the_fleet_records_equal_the_gathered_plans(params, rti):
    """After all-ok fleet steps every robot's plan is a row of the last new iterates (_FleetRecords): _shifted_plans
    reads them there, the same numbers as gathering each controller's plan; a plan replaced since is gathered again."""
    controllers = [NMPCController(params) for _ in range(3)]
    times = controllers[0].reference_times
    states = FleetState(np.array([[0.0, 0.0, 1.0], [1.0, 0.0, 1.0], [0.0, 1.0, 1.2]]), np.zeros((3, 3)),
                        np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)), np.zeros((3, 3)), np.full((3, 4), params.hover_thrust))
    position = states.position[:, None, :] + np.linspace(0, 0.3, len(times))[None, :, None] * [1.0, -0.5, 0.1]
    for c, state in zip(controllers, (states.robot(i) for i in range(3))):
        c.reset(state)
    for _ in range(3):
        NMPCController.update_many(controllers, states, FleetReference(times, position, np.ones(position.shape)))
    records = controllers[0]._checks.records
    assert records.missing == 0 and records.last is not None  # every robot attached
    read = NMPCController._shifted_plans(controllers)
    assert all(c.plan is not None for c in controllers)  # (each read applies its records: detached)
    assert records.missing == 3
    gathered = NMPCController._shifted_plans(controllers)
    assert all(np.array_equal(a, b) for a, b in zip(read, gathered))
    NMPCController.update_many(controllers, states, FleetReference(times, position, np.ones(position.shape)))
    read = NMPCController._shifted_plans(controllers)
    assert records.missing == 0
    controllers[1]._plan = dataclasses.replace(controllers[1]._plan, X=controllers[1]._plan.X + 1e-3)
    moved = NMPCController._shifted_plans(controllers)
    assert not np.array_equal(moved[0][1], read[0][1]) and np.array_equal(moved[0][0], read[0][0])


@pytest.mark.parametrize("limit", [3, 1000])
def test_fleet_records_applied_late_equal_each_robots_own_records(limit, params, rti, monkeypatch):
    """The records an all-ok fleet step writes for all robots at once (_FleetRecords), read only after many
    periods (and with a log short enough to be applied on its way), equal each robot's own `_record` of
    every period: counters, status counts, iteration and solve-time logs, plan, last solve, command, mode."""
    from mjtestbed.controllers.nmpc import _FleetRecords

    monkeypatch.setattr(_FleetRecords, "LIMIT", limit)
    fleets = [[NMPCController(params) for _ in range(3)] for _ in range(2)]
    times = fleets[0][0].reference_times
    start = np.array([[0.5, 0.5, 1.0], [1.5, 0.5, 1.0], [1.0, 1.5, 1.0]])
    for k in range(8):
        states = FleetState(start + 0.01 * k, np.zeros((3, 3)), np.tile([1.0, 0.0, 0.0, 0.0], (3, 1)),
                            np.zeros((3, 3)), np.full((3, 4), params.hover_thrust))
        position = start[:, None, :] + np.array([0.3, -0.1, 0.05]) * times[:, None]
        reference = FleetReference(times, position, np.broadcast_to([0.3, -0.1, 0.05], position.shape).copy())
        NMPCController.update_many(fleets[0], states, reference)
        update_each_on_its_own(fleets[1], states, reference)
    assert fleets[0][0]._records is not None  # the last periods still pending, applied by the reads below
    for batched, single in zip(*fleets):
        assert batched.counts == single.counts and batched._mode == single._mode
        assert batched._status_counts == single._status_counts and list(batched._iterations) == list(single._iterations)
        assert len(batched._solve_times) == len(single._solve_times) == 8
        assert batched._plan_age == single._plan_age and batched._consecutive_failures == single._consecutive_failures
        assert np.array_equal(batched._command, single._command) and batched._last_status == single._last_status
        assert batched.last_solve is batched.plan
        a, b = batched.last_solve, single.last_solve
        assert all(np.array_equal(getattr(a, f), getattr(b, f)) for f in ("X", "U", "w", "lam_g", "lam_x"))
        assert (a.status, a.iterations, a.cost, a.return_status) == (b.status, b.iterations, b.cost, b.return_status)
