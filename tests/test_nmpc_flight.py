"""The controllers flying the MuJoCo quadrotor (real model, real physics): hover, circle, zig-zag, faults."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from mjtestbed.controllers.base import TrackingReference
from mjtestbed.controllers.nmpc import NMPCConfig, NMPCController
from mjtestbed.controllers.state import RobotState

from mjtestbed import controllers
from mjtestbed.bench.flight import benchmark_nmpc
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.flight.sim import PathReference, circle_reference, fly
from mjtestbed.flight.world import Arena, quadrotor
from mjtestbed.planning import field
from mjtestbed.planning.paths import PathFollower, zigzag_paths
from mjtestbed.planning.speed_lp import solve_speed_lp

CENTER = np.array([1.0, 1.0, 1.0])
RADIUS, SPEED = 0.5, 1.0
LAP = 2 * np.pi * RADIUS / SPEED


@pytest.fixture(scope="module")
def params():
    return quadrotor.default_params()


def _hold(position):
    position = np.asarray(position, dtype=float)
    return lambda t, times: TrackingReference.hover(position, times)


def test_nmpc_hover_holds_within_1cm(params):
    arena = Arena(1, initial_positions=[CENTER])
    controller = NMPCController(params)
    log = fly(arena, controller, _hold(CENTER), 2.0)
    assert not log.crashed
    assert log.errors().max() < 0.01
    # Displaced 5 cm: back within 1 cm after 1.5 s and held there.
    target = CENTER + [0.03, -0.03, 0.03]
    log = fly(arena, controller, _hold(target), 3.0)
    print(f"hover: max error after settling {1e3 * log.errors(after=1.5).max():.2f} mm")
    assert log.errors(after=1.5).max() < 0.01
    assert log.stats.failures == 0


def test_nmpc_tracks_a_1m_per_s_circle_within_3cm_rms(params):
    arena = Arena(1, initial_positions=[CENTER + [RADIUS, 0, 0]])
    controller = NMPCController(params)
    log = fly(arena, controller, circle_reference(center=CENTER, radius=RADIUS, speed=SPEED), 2.0 * LAP)
    rms = log.rms(after=LAP)
    print(f"circle r=0.5 m at 1 m/s: RMS after the first lap {1e3 * rms:.2f} mm, "
          f"solve median {log.stats.solve_time_median_ms:.2f} ms")
    assert not log.crashed
    assert rms < 0.03
    assert log.stats.failures == 0 and log.stats.fallbacks == 0


def _zigzag_speeds(path: np.ndarray, paths: list[np.ndarray]) -> tuple[np.ndarray, str]:
    """The speed LP's speeds for robot 0 on the paper's field, else the alternating stand-in."""
    basis = field.paper_basis()
    phi_field = field.SensoryField(basis, field.parameters_from_active(basis.size, field.PAPER_ACTIVE,
                                                                       field.PAPER_VALUE))
    grid = (np.arange(10) + 0.5) / 10
    cells = np.stack(np.meshgrid(grid, grid), axis=-1).reshape(-1, 2)
    phi = phi_field(cells)
    poi, poi_phi = field.points_of_interest(cells, phi)
    profile = solve_speed_lp(paths, poi, poi_phi, rho=0.12, consumption_rate=1200.0,
                             v_min=0.05, v_max=0.5, gradients=False)
    if profile.ok:
        return profile.speeds(0), "LP"
    return np.where(np.arange(len(path)) % 2 == 0, 0.05, 0.5), "stand-in"


@pytest.mark.slow
def test_zigzag_at_lp_speeds_nmpc_beats_se3(params):
    paths = zigzag_paths(2, 44)
    speeds, source = _zigzag_speeds(paths[0], paths)
    frame = WorldFrame()
    duration = 12.0  # about 1.4 laps of robot 0's zig-zag at 1 m/s: every kind of corner
    results = {}
    for kind in ("nmpc", "se3"):
        follower = PathFollower(paths[0], speeds)
        arena = Arena(1, initial_positions=[frame.to_world(follower.position)])
        log = fly(arena, controllers.make(kind, params), PathReference(follower, frame), duration)
        assert not log.crashed, kind
        results[kind] = (log.rms(after=1.0), log.errors(after=1.0).max())
    print(f"zig-zag ({source} speeds {2 * speeds.min():.2f}-{2 * speeds.max():.2f} m/s, {duration} s): "
          f"NMPC RMS {1e3 * results['nmpc'][0]:.1f} mm (max {1e3 * results['nmpc'][1]:.1f}), "
          f"SE(3) RMS {1e3 * results['se3'][0]:.1f} mm (max {1e3 * results['se3'][1]:.1f})")
    assert results["nmpc"][1] < 0.25  # not lost: within a quarter metre at the sharpest corners
    assert results["nmpc"][0] < results["se3"][0]


def test_forced_solver_failure_falls_back_to_se3_and_keeps_flying(params):
    arena = Arena(1, initial_positions=[CENTER + [RADIUS, 0, 0]])
    controller = NMPCController(params, NMPCConfig(solver="fatrop", max_iter=0, jit=False))
    log = fly(arena, controller, circle_reference(center=CENTER, radius=RADIUS, speed=SPEED), 2.0)
    stats = log.stats
    assert not log.crashed
    assert stats.failures == stats.updates == stats.fallback_se3 > 0
    assert stats.last_status.code == "max_iter" and "SE(3) fallback" in stats.last_message
    assert np.all(np.isfinite(log.thrusts))
    assert log.rms(after=1.0) < 0.05  # the SE(3) controller flies the circle meanwhile


def test_injected_nan_flies_the_shifted_plan(params):
    """A NaN in the measured state every 10th update: the shifted previous plan bridges it."""
    arena = Arena(1, initial_positions=[CENTER + [RADIUS, 0, 0]])
    controller = NMPCController(params)
    source = circle_reference(center=CENTER, radius=RADIUS, speed=SPEED)
    steps = round(controller.control_dt / arena.physics_dt)
    controller.reset(arena.state(0))
    errors, injected = [], 0
    for k in range(round(1.5 * LAP / arena.physics_dt)):
        state = arena.state(0)
        if k % steps == 0:
            update = k // steps
            measured = state
            if update % 10 == 9:
                measured = dataclasses.replace(state, position=np.array([np.nan, 0.0, 0.0]))
                injected += 1
            controller.update(measured, source(arena.time, controller.reference_times))
        thrusts = controller.actuate(state)
        assert np.all(np.isfinite(thrusts))
        arena.apply_rotor_thrusts(thrusts[None])
        arena.step(1)
        if arena.time > LAP:
            errors.append(np.linalg.norm(arena.state(0).position - source(arena.time, np.zeros(1)).position[0]))
    stats = controller.stats
    assert not arena.crashed()[0]
    assert stats.failures == stats.fallback_plan == injected > 0
    assert stats.fallback_se3 == 0
    assert "previous plan" in stats.last_message
    assert np.sqrt(np.mean(np.square(errors))) < 0.03


def test_benchmark_reports_its_figures(params):
    figures = benchmark_nmpc(solver="rti", repeats=5, warmup=2, params=params)
    assert figures["failures"] == 0 and figures["iterations_mean"] == 1.0
    assert 0 < figures["median_ms"] <= figures["p99_ms"]


def test_se3_feedforward_of_a_reference_without_acceleration_is_its_velocity_change_over_the_window(params):
    controller = controllers.SE3Controller(params)
    window = controller.config.acceleration_window
    times = controller.reference_times
    assert times[-1] == pytest.approx(2 * controller.control_dt + window)
    v1, v2 = np.array([1.0, 0.0, 0.0]), np.array([0.0, 1.0, 0.0])  # a right-angle corner 0.1 s ahead
    velocity = np.where((times < 0.1 - 1e-9)[:, None], v1, v2)
    position = np.cumsum(velocity, axis=0) * controller.control_dt
    state = RobotState(position[0], v1, np.array([1.0, 0, 0, 0]), np.zeros(3), np.full(4, params.hover_thrust))
    controller.reset(state)
    controller.update(state, TrackingReference(times, position, velocity))
    flown = controller.reference_acceleration()
    # every sample within 0.1 s of the corner sees the whole change v2 - v1 spread over W
    np.testing.assert_allclose(flown[:3], np.tile((v2 - v1) / window, (3, 1)), atol=1e-12)
    # ... which is what the law flies: the batch's table
    controller.actuate(state)
    assert np.array_equal(controller._batch.acceleration[0], flown)
    given = np.full((len(times), 3), 0.3)  # a reference's own acceleration is flown as it is
    controller.update(state, TrackingReference(times, position, velocity, given))
    controller.actuate(state)
    assert np.array_equal(controller.reference_acceleration(), given)
    assert np.array_equal(controller._batch.acceleration[0], given)


def test_se3_on_a_polyline_curve_does_not_lag_by_its_centripetal_acceleration(params):
    """A 0.3 m circle as a 24-gon at 0.5 m/s: without feedforward (the reference's acceleration given
    as zero) the PD law's steady lag on a circle flown at angular rate w is
    a_c / |k_x/m - w^2 + i w k_v/m| (the error turns with the reference); with the velocity-change
    feedforward the robot follows the polygon, more than five times closer."""
    radius, speed, frame = 0.15, 0.25, WorldFrame()  # environment units: 0.3 m, 0.5 m/s
    theta = np.linspace(0.0, 2 * np.pi, 25)[:-1]
    polygon = np.c_[0.5 + radius * np.cos(theta), 0.5 + radius * np.sin(theta)]

    def flown(zero_acceleration: bool) -> float:
        follower = PathFollower(polygon, np.full(len(polygon), speed))
        source = PathReference(follower, frame)
        if zero_acceleration:
            plain = source
            source = lambda t, times: dataclasses.replace(plain(t, times), acceleration=np.zeros((len(times), 3)))  # noqa: E731
        arena = Arena(1, initial_positions=[frame.to_world(follower.position)])
        log = fly(arena, controllers.make("se3", params), source, 8.0)
        assert not log.crashed
        return log.rms(after=3.0)

    config = controllers.SE3Config()
    rate = speed / radius  # rad/s
    lag = (frame.scale * speed) * rate / abs(config.position_gain[0] - rate**2 + 1j * rate * config.velocity_gain[0])
    without, with_feedforward = flown(True), flown(False)
    print(f"polyline circle 0.3 m at 0.5 m/s: SE(3) RMS {1e3 * without:.1f} mm without feedforward "
          f"(the PD law: {1e3 * lag:.1f} mm), {1e3 * with_feedforward:.1f} mm with")
    assert 0.85 * lag < without < 1.15 * lag
    assert with_feedforward < without / 5


def test_se3_window_need_not_be_a_multiple_of_the_control_period():
    """A 30 ms control period (0.2 s is 6.67 periods) builds, the NMPC's fallback too, and the
    reference reaches W beyond the period's end, where the feedforward reads the velocity."""
    config = controllers.SE3Config(control_dt=0.03, physics_dt=0.002)
    times = controllers.SE3Controller(quadrotor.default_params(), config).reference_times
    assert times[-1] >= 2 * config.control_dt + config.acceleration_window - 1e-12
    NMPCController(quadrotor.default_params(), NMPCConfig(control_dt=0.03, physics_dt=0.002))
    with pytest.raises(ValueError, match=r"se3\.acceleration_window"):
        controllers.SE3Config(acceleration_window=0.0)


@pytest.mark.parametrize("kind", ["nmpc", "se3"])
def test_update_cost_benchmark_reports_its_parts(kind):
    """update_cost_per_robot (issue "swarms") flies the fleet and splits its update side: the reference
    sampling and the HPIPM solves are parts of the whole, and the solves ran (the NMPC's) or not (SE(3))."""
    from mjtestbed.bench.flight import update_cost_per_robot

    figures = update_cost_per_robot(3, kind, periods=4, warmup=2)
    assert figures["n_robots"] == 3 and figures["kind"] == kind
    assert 0 < figures["reference_us"] < figures["update_us"]
    if kind == "nmpc":
        assert 0 < figures["hpipm_us"] < figures["update_us"] and figures["ratio"] > 1
    else:
        assert figures["hpipm_us"] == 0 and np.isnan(figures["ratio"])


def test_flight_cost_benchmark_times_a_twin_of_the_flight():
    """flight_cost_per_robot times the flight on one fleet and its floors on a twin: the two fly the same
    states (to the bit), the HPIPM solves and the MuJoCo steps are each less than the whole flight, and the
    floor on the flown states and the hover one are both measured."""
    from mjtestbed.bench.flight import flight_cost_per_robot

    figures = flight_cost_per_robot(2, periods=6, warmup=2, block=4)
    assert figures["same_flight"]
    assert 0 < figures["solve_us"] < figures["flight_us"] and 0 < figures["mujoco_us"] < figures["flight_us"]
    assert figures["mujoco_hover_us"] > 0
    assert figures["over_floor"] == figures["flight_us"] / (figures["solve_us"] + figures["mujoco_us"])
