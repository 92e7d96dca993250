"""The flight-controller contract, over every controller in controllers/, plus the mixer and the reference."""

from __future__ import annotations

import dataclasses
import importlib
import inspect
import pkgutil

import numpy as np
import pytest
from mjtestbed.controllers.base import FlightController, SolverStatus, TrackingReference
from mjtestbed.controllers.mixer import Mixer

from mjtestbed import controllers
from mjtestbed.flight.world import Arena, quadrotor


@pytest.fixture(scope="module")
def params():
    return quadrotor.default_params()


def _controller_classes():
    """Every class in controllers/ that declares a registry `kind` (so a new one cannot hide)."""
    found = {}
    for info in pkgutil.iter_modules(controllers.__path__):
        module = importlib.import_module(f"{controllers.__name__}.{info.name}")
        for _, cls in inspect.getmembers(module, inspect.isclass):
            if cls.__module__ == module.__name__ and isinstance(getattr(cls, "kind", None), str):
                found[cls.kind] = cls
    return found


def test_every_controller_in_the_folder_is_registered():
    classes = _controller_classes()
    assert set(classes) == set(controllers.CONTROLLERS)
    for kind, cls in classes.items():
        assert controllers.CONTROLLERS[kind][0] is cls


@pytest.mark.parametrize("kind", sorted(controllers.CONTROLLERS))
def test_controller_contract(kind, params):
    controller = controllers.make(kind, params)
    assert isinstance(controller, FlightController)
    assert controller.kind == kind
    ratio = controller.control_dt / controller.physics_dt
    assert ratio == pytest.approx(round(ratio)) and round(ratio) >= 1
    times = controller.reference_times
    assert times.ndim == 1 and times[0] == 0.0 and np.all(np.diff(times) > 0)

    arena = Arena(1, initial_positions=[[1.0, 1.0, 1.0]])
    controller.reset(arena.state(0))
    assert controller.stats.updates == 0
    # Asked to move 5 cm along +x: every command is finite, within the rotor limits, and the robot
    # moves towards the target (the first physics does something sensible).
    target = TrackingReference.hover([1.05, 1.0, 1.0], times)
    steps = round(ratio)
    for k in range(steps * 25):
        state = arena.state(0)
        if k % steps == 0:
            controller.update(state, target)
        thrusts = controller.actuate(state)
        assert thrusts.shape == (4,)
        assert np.all(np.isfinite(thrusts))
        assert np.all(thrusts >= params.thrust_min - 1e-12) and np.all(thrusts <= params.thrust_max + 1e-12)
        arena.apply_rotor_thrusts(thrusts[None])
        arena.step(1)
    assert arena.state(0).position[0] > 1.0 + 0.005
    stats = controller.stats
    assert stats.updates == 25
    assert isinstance(stats, controllers.ControllerStats)
    assert stats.fallbacks == 0 and stats.non_finite_commands == 0

    # A corrupted measurement never turns into a NaN command.
    broken = dataclasses.replace(arena.state(0), body_rates=np.full(3, np.nan))
    thrusts = controller.actuate(broken)
    assert np.all(np.isfinite(thrusts)) and np.all(thrusts <= params.thrust_max)
    assert controller.stats.non_finite_commands == 1

    # compute() is update() then actuate(): same command from the same starting point.
    controller.reset(arena.state(0))
    a = controller.compute(arena.state(0), target)
    controller.reset(arena.state(0))
    controller.update(arena.state(0), target)
    b = controller.actuate(arena.state(0))
    np.testing.assert_allclose(a, b, atol=1e-9)
    # reset() forgets the counters
    controller.reset(arena.state(0))
    assert controller.stats.updates == 0


@pytest.mark.parametrize("kind", sorted(controllers.CONTROLLERS))
def test_config_is_frozen_validated_and_maps_from_a_dict(kind, params):
    config_cls = controllers.config_class(kind)
    config = config_cls()
    assert dataclasses.is_dataclass(config)
    with pytest.raises(dataclasses.FrozenInstanceError):
        config.control_dt = 0.01
    # A scenario's [controller] table maps 1:1 onto the fields (lists become tuples).
    fields = {f.name for f in dataclasses.fields(config_cls)}
    assert {"control_dt", "physics_dt"} <= fields
    with pytest.raises(ValueError, match="control_dt"):
        config_cls(control_dt=0.003, physics_dt=0.002)  # not an integer multiple
    with pytest.raises(ValueError, match="bogus"):
        controllers.make(kind, params, {"bogus": 1})
    with pytest.raises(ValueError, match="kind"):
        controllers.make("pid", params)


def test_nmpc_config_errors_name_the_field_and_allowed_values():
    with pytest.raises(ValueError, match=r"nmpc\.solver must be one of rti, sqpmethod, fatrop, ipopt"):
        controllers.NMPCConfig(solver="acados")
    with pytest.raises(ValueError, match=r"nmpc\.horizon"):
        controllers.NMPCConfig(horizon=0)
    with pytest.raises(ValueError, match=r"nmpc\.position_weight"):
        controllers.NMPCConfig(position_weight=(1.0, -1.0, 1.0))
    with pytest.raises(ValueError, match=r"se3\.max_tilt"):
        controllers.SE3Config(max_tilt=2.0)
    config = controllers.NMPCConfig(position_weight=[1, 2, 3], rate_max=5)
    assert config.position_weight == (1.0, 2.0, 3.0) and config.rate_max == (5.0, 5.0, 5.0)


def test_solver_status_messages():
    for status in SolverStatus:
        assert status.message and status.describe("fatrop").startswith("fatrop ")
    assert SolverStatus.SOLVED.ok and SolverStatus.RTI_STEP.ok
    assert not any(s.ok for s in (SolverStatus.MAX_ITER, SolverStatus.NOT_FINITE, SolverStatus.QP_FAILED))


def test_mixer_inverts_the_allocation_and_keeps_priorities(params):
    mixer = Mixer(params)
    rng = np.random.default_rng(0)
    # Feasible wrenches come back exactly (mixer.thrusts is the inverse of the MJCF allocation).
    for _ in range(20):
        thrusts = rng.uniform(params.thrust_min + 0.01, params.thrust_max - 0.01, 4)
        np.testing.assert_allclose(mixer.thrusts(mixer.wrench(thrusts)), thrusts, atol=1e-12)
    # Physics check of the allocation: a roll torque raises the +y rotors (rotors 3, 4: y > 0).
    t = mixer.thrusts([4 * params.hover_thrust, 1e-4, 0, 0])
    assert t[2] > t[1] and t[3] > t[0]
    # An infeasible yaw demand is scaled down; roll/pitch and collective thrust are kept exactly.
    hover = 4 * params.hover_thrust
    wanted = np.array([hover, 2e-4, -1e-4, 1.0])
    got = mixer.wrench(mixer.thrusts(wanted))
    np.testing.assert_allclose(got[:3], wanted[:3], atol=1e-12)
    assert 0 < got[3] < wanted[3]
    # Impossible collective thrust: clipped into the limits, roll torque kept.
    t = mixer.thrusts([10.0, 1e-4, 0, 0])
    assert np.all(t <= params.thrust_max) and np.all(t >= params.thrust_min)
    assert mixer.wrench(t)[1] == pytest.approx(1e-4, rel=1e-9)
    with pytest.raises(ValueError):
        mixer.thrusts([np.nan, 0, 0, 0])


def test_tracking_reference_validates_and_interpolates():
    times = np.array([0.0, 0.1, 0.2])
    pos = np.array([[0, 0, 1], [1, 0, 1], [2, 0, 1.0]])
    ref = TrackingReference(times, pos, np.tile([10.0, 0, 0], (3, 1)))
    np.testing.assert_allclose(ref.resample([0.05, 0.3]).position, [[0.5, 0, 1], [2, 0, 1]])
    np.testing.assert_allclose(ref.at(0.15)[0], [1.5, 0, 1])
    assert ref.at(0.15)[3] == 0.0 and np.all(ref.at(0.15)[2] == 0)
    with pytest.raises(ValueError, match="position"):
        TrackingReference(times, pos[:2], np.zeros((3, 3)))
    with pytest.raises(ValueError, match="non-decreasing"):
        TrackingReference(times[::-1], pos, np.zeros((3, 3)))
    with pytest.raises(ValueError, match="finite"):
        TrackingReference(times, pos * np.nan, np.zeros((3, 3)))


def test_mixer_batch_matches_one_at_a_time(params):
    mixer = Mixer(params)
    rng = np.random.default_rng(1)
    hover = 4 * params.hover_thrust
    # feasible, saturating (thrust and torques) and non-finite wrenches in one batch
    wrenches = np.column_stack([hover * rng.uniform(0.2, 2.5, 40), rng.normal(size=(40, 3)) * 3e-3])
    wrenches[7, 2] = np.nan
    batch = mixer.thrusts_many(wrenches.copy())
    assert np.isnan(batch[7]).all()
    for i in np.flatnonzero(np.isfinite(wrenches).all(axis=1)):
        np.testing.assert_allclose(batch[i], mixer.thrusts(wrenches[i]), atol=1e-15)


def test_batched_nmpc_actuate_matches_each_robots_own(params):
    """NMPCController.actuate_many (the fleet's path) = each controller's actuate, fallbacks included."""
    arena = Arena(3, initial_positions=[[0.5, 0.5, 1.0], [1.5, 0.5, 1.0], [1.0, 1.5, 1.0]])
    states = arena.fleet_state()
    fleets = []
    for _ in range(2):  # two identical fleets: actuate moves the SE(3) fallback's clock
        fleet = [controllers.NMPCController(params) for _ in range(3)]
        for r, controller in enumerate(fleet):
            controller.reset(states.robot(r))
            measured = states.robot(r)
            if r == 2:  # a non-finite measurement before any plan: robot 2 flies the SE(3) fallback
                measured = dataclasses.replace(measured, position=np.full(3, np.nan))
            controller.update(measured, TrackingReference.hover(states.position[r] + [0.05, 0.0, 0.02],
                                                                controller.reference_times))
        fleets.append(fleet)
    assert [c.command is None for c in fleets[0]] == [False, False, True]
    rates = states.body_rates.copy()
    rates[1] = np.nan  # robot 1's measurement is corrupted: hover thrust, counted
    corrupted = dataclasses.replace(states, body_rates=rates)
    batched = controllers.NMPCController.actuate_many(fleets[0], corrupted)
    for r, controller in enumerate(fleets[1]):
        np.testing.assert_allclose(batched[r], controller.actuate(corrupted.robot(r)), atol=1e-15)
    assert np.isfinite(batched).all()
    assert [c.stats.non_finite_commands for c in fleets[0]] == [0, 1, 0]


@pytest.mark.parametrize("kind", sorted(controllers.CONTROLLERS))
def test_every_controllers_actuate_many_matches_each_robots_own(kind, params):
    """Every plug-in's actuate_many (what the physics fleet calls) = each instance's own actuate."""
    arena = Arena(2, initial_positions=[[0.5, 0.5, 1.0], [1.5, 0.5, 1.0]])
    states = arena.fleet_state()
    fleets = []
    for _ in range(2):  # two identical fleets, one flown batched, one robot by robot
        fleet = [controllers.make(kind, params) for _ in range(2)]
        for r, controller in enumerate(fleet):
            controller.reset(states.robot(r))
            controller.update(states.robot(r), TrackingReference.hover(states.position[r] + [0.05, -0.03, 0.02],
                                                                       controller.reference_times))
        fleets.append(fleet)
    batched = type(fleets[0][0]).actuate_many(fleets[0], states)
    assert batched.shape == (2, 4)
    single = np.stack([c.actuate(states.robot(r)) for r, c in enumerate(fleets[1])])
    np.testing.assert_allclose(batched, single, atol=1e-15)
    assert not np.allclose(batched, params.hover_thrust)  # asked to move: not merely hovering


@pytest.mark.parametrize("kind", sorted(controllers.CONTROLLERS))
def test_counts_are_the_stats_counters(kind, params):
    """`counts` (read by the health checks every iteration) says what `stats` says, without the sort."""
    arena = Arena(1, initial_positions=[[1.0, 1.0, 1.0]])
    controller = controllers.make(kind, params)
    controller.reset(arena.state(0))
    target = TrackingReference.hover([1.05, 1.0, 1.0], controller.reference_times)
    for k in range(50):
        if k % 10 == 0:
            controller.update(arena.state(0), target)
        arena.apply_rotor_thrusts(controller.actuate(arena.state(0))[None])
        arena.step(1)
    controller.actuate(dataclasses.replace(arena.state(0), body_rates=np.full(3, np.nan)))  # one counted
    counts, stats = dataclasses.asdict(controller.counts), controller.stats
    assert counts == {name: getattr(stats, name) for name in counts}
    assert counts["updates"] == 5 and counts["non_finite_commands"] == 1


def test_zero_yaw_attitudes_equal_the_general_formula():
    """stage_references' zero-yaw fast path (every path reference has no yaw) gives exactly the
    general formula's quaternions at yaw 0, unit and with body z along the thrust."""
    from mjtestbed.controllers.nmpc import flat_attitudes
    from mjtestbed.controllers.state import quat_to_rotation

    rng = np.random.default_rng(7)
    thrust = rng.normal(size=(500, 3))
    thrust[:, 2] = np.abs(thrust[:, 2]) + 0.1
    fast, general = flat_attitudes(thrust, None), flat_attitudes(thrust, np.zeros(len(thrust)))
    assert np.array_equal(fast, general)
    np.testing.assert_allclose(np.linalg.norm(fast, axis=1), 1.0, atol=1e-12)
    for q, t in zip(fast[:20], thrust[:20]):
        np.testing.assert_allclose(quat_to_rotation(q)[:, 2], t / np.linalg.norm(t), atol=1e-12)


def _plain_se3(controller, state, elapsed: float):
    """The SE(3) law for one robot written plainly in numpy (the module docstring's equations, as the
    one-robot law was before it was batched): an implementation independent of the compiled kernel.
    Returns (thrusts (4,), tilt limited?, thrust capped?)."""
    from mjtestbed.controllers.state import quat_to_rotation

    p, c = controller.params, controller.config
    reference = controller._reference
    acceleration = controller.reference_acceleration()
    reference = TrackingReference(reference.times, reference.position, reference.velocity, acceleration,
                                  reference.yaw)
    position, velocity, acc, yaw = reference.at(elapsed)
    if not all(np.isfinite(v).all() for v in dataclasses.astuple(state)):
        return np.full(4, p.hover_thrust), False, False
    rot = quat_to_rotation(state.quaternion)
    force = (-p.mass * np.array(c.position_gain) * (state.position - position)
             - p.mass * np.array(c.velocity_gain) * (state.velocity - velocity) + p.mass * acc
             + [0, 0, p.mass * p.gravity])
    force[2] = max(force[2], 0.2 * p.mass * p.gravity)
    h_max = force[2] * np.tan(c.max_tilt)
    tilted = np.linalg.norm(force[:2]) > h_max
    if tilted:
        force[:2] *= h_max / np.linalg.norm(force[:2])
    capped = np.linalg.norm(force) > 4 * p.thrust_max
    if capped:
        force *= 4 * p.thrust_max / np.linalg.norm(force)
    b3 = force / np.linalg.norm(force)
    b2 = np.cross(b3, [np.cos(yaw), np.sin(yaw), 0.0])
    b2 /= np.linalg.norm(b2)
    rot_d = np.column_stack([np.cross(b2, b3), b2, b3])
    skew = rot_d.T @ rot - rot.T @ rot_d
    e_r = 0.5 * np.array([skew[2, 1], skew[0, 2], skew[1, 0]])
    inertia, omega = np.asarray(p.inertia), state.body_rates
    moment = (-inertia * np.array(c.attitude_gain) * e_r - inertia * np.array(c.rate_gain) * omega
              + np.cross(omega, inertia * omega))
    wanted = Mixer(p).thrusts(np.r_[force @ rot[:, 2], moment])
    command = wanted + c.lag_compensation * (wanted - state.rotor_thrusts)
    return np.clip(command, p.thrust_min, p.thrust_max), tilted, capped


def _se3_cases(params):
    """Six robots, each in a different corner of the SE(3) law, and their references and configs."""
    from mjtestbed.controllers.state import FleetState

    hover = params.hover_thrust
    tilt = np.array([np.cos(0.2), np.sin(0.2) * 0.6, np.sin(0.2) * 0.8, 0.0])  # 0.4 rad about an oblique axis
    states = FleetState(
        position=np.array([[1.0, 1.0, 1.0], [1.0, 1.0, 1.0], [0.5, 0.5, 0.2], [1.0, 1.0, np.nan], [1.2, 0.8, 1.1],
                           [0.3, 1.7, 0.9]]),
        velocity=np.array([[0.1, -0.2, 0.0], [0.0, 0.0, 0.0], [0.0, 0.0, -1.0], [0, 0, 0], [0.3, 0.2, 0.1],
                           [-0.4, 0.1, 0.05]]),
        quaternion=np.array([[1.0, 0, 0, 0], tilt, [1.0, 0, 0, 0], [1.0, 0, 0, 0], [0.9, 0.1, -0.2, 0.3],
                             [1.0, 0, 0, 0]]),
        body_rates=np.array([[0.1, -0.3, 0.2], [1.0, 2.0, -0.5], [0, 0, 0], [0, 0, 0], [-0.5, 0.4, 0.3],
                             [0.2, 0.1, -0.1]]),
        rotor_thrusts=np.array([[hover] * 4, [hover * 0.8] * 4, [hover] * 4, [hover] * 4,
                                [hover, hover * 1.1, hover * 0.9, hover], [hover, np.nan, hover, hover]]))
    configs = [{}, {}, {}, {}, {"position_gain": (9.0, 9.0, 16.0), "lag_compensation": 0.5}, {}]
    offsets = [[0.05, -0.03, 0.02],  # 0: plain tracking
               [2.0, 1.5, 0.0],      # 1: 2.5 m off sideways, tilted: the force is tilt-limited
               [0.0, 0.0, 3.0],      # 2: 3 m below, falling: the force is capped at the rotors' total thrust
               [0.0, 0.0, 0.0],      # 3: NaN position: hover thrust, counted
               [0.1, 0.2, -0.1],     # 4: other gains and lag lead (a second mixer / lag group); a yawed reference
               [0.0, 0.1, 0.0]]      # 5: NaN rotor thrust: hover thrust, counted
    return states, configs, offsets


def _se3_fleet(params, states, configs, offsets):
    fleet = [controllers.make("se3", params, options) for options in configs]
    for r, controller in enumerate(fleet):
        times = controller.reference_times
        start = np.nan_to_num(states.position[r], nan=1.0)
        velocity = np.tile([0.5 * np.cos(r), 0.5 * np.sin(r), 0.0], (len(times), 1))
        velocity[len(times) // 2:] *= -1  # a corner ahead: the feedforward is not zero
        yaw = np.full(len(times), 0.7) if r == 4 else None
        acceleration = np.full((len(times), 3), 0.3) if r == 0 else None  # robot 0 brings its own
        reference = TrackingReference(times, start + offsets[r] + times[:, None] * velocity, velocity,
                                      acceleration, yaw)
        measured = dataclasses.replace(states.robot(r), position=start)  # (a NaN position cannot be held)
        controller.reset(measured)
        controller.update(measured, reference)
    return fleet


def test_batched_se3_is_the_one_robot_law_in_every_regime(params):
    """SE3Controller.actuate_many over six robots (plain, tilt-limited, thrust-capped, NaN position,
    other gains with a yawed reference, NaN rotor thrust) equals each robot's own `actuate`, step
    after step: the law's wrenches bit for bit (one compiled loop whose rows do not depend on n), the
    thrusts to 1e-15 (the mixer's `wrenches @ inverse.T` is BLAS, whose kernels for 1 row and for n
    rows round differently by an ulp); and a plain numpy implementation of the law to 1e-12 (another
    arithmetic order: np.cross, matrix products)."""
    from mjtestbed.controllers.geometric import _wrenches

    states, configs, offsets = _se3_cases(params)
    batched_fleet, single_fleet = (_se3_fleet(params, states, configs, offsets) for _ in range(2))
    regimes = [_plain_se3(c, states.robot(r), 0.0)[1:] for r, c in enumerate(batched_fleet)]
    assert regimes[1] == (True, False) and regimes[2][1] and regimes[0] == (False, False)
    for step in range(12):  # past a control period (10 steps): the clock runs past the second sample
        elapsed = step * batched_fleet[0].physics_dt
        plain = np.stack([_plain_se3(c, states.robot(r), elapsed)[0] for r, c in enumerate(single_fleet)])
        batched = controllers.SE3Controller.actuate_many(batched_fleet, states)
        single = np.stack([c.actuate(states.robot(r)) for r, c in enumerate(single_fleet)])
        np.testing.assert_allclose(batched, single, rtol=0, atol=1e-15)
        np.testing.assert_allclose(batched, plain, rtol=0, atol=1e-12)
        b = batched_fleet[0]._batch
        inputs = [b.times, b.lengths, b.position, b.velocity, b.acceleration, b.yaw, b.elapsed - b.physics_dt,
                  states.position, states.velocity, states.quaternion, states.body_rates, b.constants]
        together, alone = np.empty((6, 4)), np.empty((6, 4))
        _wrenches(*inputs, together)
        for r in range(6):
            _wrenches(*(a[r:r + 1] for a in inputs), alone[r:r + 1])
        assert np.array_equal(together, alone, equal_nan=True)
    assert np.isfinite(batched).all() and np.all(batched[[3, 5]] == params.hover_thrust)
    assert [c.counts.non_finite_commands for c in batched_fleet] == [0, 0, 0, 12, 0, 12]
    assert [c.counts.non_finite_commands for c in single_fleet] == [0, 0, 0, 12, 0, 12]


def test_se3_clocks_survive_changing_batches(params):
    """A controller flown in a batch, then alone, then in another batch, then updated, keeps one clock
    (time since its update): the same commands as robots flown one by one throughout."""
    states, configs, offsets = _se3_cases(params)
    a, b = (_se3_fleet(params, states, configs[:3], offsets[:3]) for _ in range(2))
    sequence = [[0, 1, 2]] * 3 + [[1]] * 2 + [[2, 0]] * 2 + ["update 1"] + [[0, 1, 2]] * 4 + [[1, 2]]
    for rows in sequence:
        if rows == "update 1":
            for fleet in (a, b):
                fleet[1].update(states.robot(1), fleet[1]._reference)
            continue
        sub = _rows(states, rows)
        batched = controllers.SE3Controller.actuate_many([a[r] for r in rows], sub)
        single = np.stack([b[r].actuate(states.robot(r)) for r in rows])
        np.testing.assert_allclose(batched, single, rtol=0, atol=1e-15, err_msg=str(rows))


def _rows(states, rows):
    """The FleetState of some of the robots, in the order given."""
    from mjtestbed.controllers.state import FleetState

    return FleetState(*(getattr(states, f.name)[rows] for f in dataclasses.fields(FleetState)))


def _plain_stage_references(params, position, velocity, acceleration=None, yaw=None) -> np.ndarray:
    """Per-stage references written out stage by stage from DESIGN.md's flatness: thrust vector
    f = D v + m a + m g e3 (its z at least 0.1 m g), q_ref the yaw rotation after the shortest
    rotation taking e3 to f / |f|, T_ref = |f|, omega_ref = 0."""
    from mjtestbed.controllers.state import quat_to_rotation

    rows = []
    for k in range(len(position)):
        a = np.zeros(3) if acceleration is None else acceleration[k]
        f = np.asarray(params.linear_drag, dtype=float) * velocity[k] + params.mass * a
        f[2] = max(f[2] + params.mass * params.gravity, 0.1 * params.mass * params.gravity)
        psi = 0.0 if yaw is None else float(yaw[k])
        b3 = f / np.linalg.norm(f)
        local = quat_to_rotation([np.cos(psi / 2), 0, 0, np.sin(psi / 2)]).T @ b3  # b3 in the yawed frame
        tilt = np.array([1 + local[2], -local[1], local[0], 0.0])
        tilt /= np.linalg.norm(tilt)
        w, z = np.cos(psi / 2), np.sin(psi / 2)  # (w, 0, 0, z) (x) tilt
        q = np.array([w * tilt[0] - z * tilt[3], w * tilt[1] - z * tilt[2], w * tilt[2] + z * tilt[1],
                      w * tilt[3] + z * tilt[0]])
        rows.append(np.r_[position[k], velocity[k], q, np.linalg.norm(f), 0.0, 0.0, 0.0])
    return np.array(rows)


@pytest.mark.parametrize("with_extras", [False, True])
def test_fleet_stage_references_equal_each_robots_and_the_plain_formula(with_extras, params):
    """stage_references of a FleetReference (one batch for all robots, the fleet's path) equals each
    robot's own stage_references bit for bit, and a plain stage-by-stage implementation of the
    flatness formulas to rounding; the quaternion's body z is along the thrust vector."""
    from mjtestbed.controllers.base import FleetReference
    from mjtestbed.controllers.nmpc import stage_references
    from mjtestbed.controllers.state import quat_to_rotation

    rng = np.random.default_rng(3)
    n, h = 4, 11
    position, velocity = rng.normal(size=(n, h, 3)), rng.normal(size=(n, h, 3))
    acceleration = 3 * rng.normal(size=(n, h, 3)) if with_extras else None
    yaw = rng.uniform(-3, 3, size=(n, h)) if with_extras else None
    if with_extras:
        acceleration[0, 0] = [0.0, 0.0, -30.0]  # asks for thrust down: clamped to 0.1 m g up
    fleet = FleetReference(np.arange(h) * 0.08, position, velocity, acceleration, yaw)
    batched = stage_references(params, fleet)
    assert batched.shape == (n, h, 14)
    for r in range(n):
        assert np.array_equal(batched[r], stage_references(params, fleet[r]))
        plain = _plain_stage_references(params, position[r], velocity[r], None if acceleration is None else
                                        acceleration[r], None if yaw is None else yaw[r])
        np.testing.assert_allclose(batched[r], plain, rtol=1e-12, atol=1e-12)
        for row in batched[r]:
            force_dir = quat_to_rotation(row[6:10])[:, 2]
            assert force_dir[2] > 0 and abs(np.linalg.norm(row[6:10]) - 1) < 1e-12
    if with_extras:
        vertical = batched[0, 0, 10] * quat_to_rotation(batched[0, 0, 6:10])[2, 2]  # T_ref's world z part
        np.testing.assert_allclose(vertical, 0.1 * params.mass * params.gravity, rtol=1e-9)


@pytest.mark.parametrize("kind", sorted(controllers.CONTROLLERS))
def test_every_controllers_update_many_matches_each_robots_own(kind, params):
    """update_many on a FleetReference (the physics fleet's path) leaves every controller as its own
    `update` does: the same commands and plans, bit for bit, over several periods of a moving reference."""
    from mjtestbed.controllers.base import FleetReference

    arena = Arena(3, initial_positions=[[0.5, 0.5, 1.0], [1.5, 0.5, 1.0], [1.0, 1.5, 1.0]])
    states = arena.fleet_state()
    fleets = [[controllers.make(kind, params) for _ in range(3)] for _ in range(2)]
    for fleet in fleets:
        for r, controller in enumerate(fleet):
            controller.reset(states.robot(r))
    times = fleets[0][0].reference_times
    for k in range(4):
        position = states.position[:, None, :] + np.array([0.3, -0.1, 0.05]) * (times[:, None] + 0.02 * k)
        velocity = np.broadcast_to([0.3, -0.1, 0.05], position.shape).copy()
        fleet_reference = FleetReference(times, position, velocity)
        type(fleets[0][0]).update_many(fleets[0], states, fleet_reference)
        for r, controller in enumerate(fleets[1]):
            controller.update(states.robot(r), TrackingReference(times, position[r], velocity[r]))
        for batched, single in zip(*fleets):
            assert np.array_equal(batched.actuate(states.robot(0)), single.actuate(states.robot(0)))
            if kind == "nmpc":
                assert np.array_equal(batched.plan.X, single.plan.X) and np.array_equal(batched.plan.U, single.plan.U)
    assert all(c.counts.updates == 4 for c in fleets[0])


def test_fleet_reference_stacks_and_indexes():
    from mjtestbed.controllers.base import FleetReference

    times = np.arange(3) * 0.1
    one = TrackingReference(times, np.ones((3, 3)), np.zeros((3, 3)))
    two = TrackingReference(times, 2 * np.ones((3, 3)), np.ones((3, 3)), yaw=np.full(3, 0.5))
    fleet = FleetReference.stack([one, two])
    assert len(fleet) == 2 and fleet.acceleration is None
    assert np.array_equal(fleet[1].position, two.position) and np.array_equal(fleet.yaw, [[0, 0, 0], [0.5] * 3])
    assert FleetReference.stack([one, TrackingReference(times * 2, one.position, one.velocity)]) is None
