"""Real flight (mjtestbed/realism.py, [flight]): each effect measured on its own against an independent
reference, the estimator in hover, seeding, the ideal profile against the plain loop, bad input, and the
lab profile calibrated on the Crazyswarm figure 8 (Preiss et al., ICRA 2017: < 2 cm mean error)."""

import json

import numpy as np
import pytest
import tomllib
from mjtestbed.controllers.base import TrackingReference

from mjtestbed import profiles
from mjtestbed import scenario as scenarios
from mjtestbed.cli import main
from mjtestbed.flight import realism
from mjtestbed.flight.physics import controller_config, crazyswarm_figure8, fly_manoeuvre, one_robot_fleet
from mjtestbed.flight.sim import figure8_reference, fly
from mjtestbed.flight.world import Arena

EFFECTS = ["mocap_latency", "mocap_position_std", "attitude_std", "imu_accel_std", "imu_gyro_std",
           "imu_accel_bias", "imu_gyro_bias", "radio_latency", "mass_error", "inertia_error",
           "thrust_coef_scatter", "motor_time_constant_error", "battery_sag"]
# the lab profile with every effect off: each test switches on only the one it measures
NO_EFFECTS = [f"flight.{name}=0.0" for name in EFFECTS]
HOVER = np.array([1.0, 1.0, 1.0])


def lab(*overrides, seed=None):
    extra = [] if seed is None else [f"seed={seed}"]
    return scenarios.load(scenarios.default_path(), overrides=["flight.profile=lab", *NO_EFFECTS, *overrides, *extra])


def hover(fleet, seconds, at=HOVER):
    reference = TrackingReference.hover(at, fleet.controllers[0].reference_times)
    for _ in range(int(round(seconds * 50))):
        fleet.fly_period([reference])
        yield fleet


# -- the sensors and buffers, alone -------------------------------------------------------------

def test_motion_capture_noise_std_and_latency_are_as_configured():
    rngs = [np.random.default_rng(s) for s in np.random.SeedSequence(7).spawn(2)]
    mocap = realism.MotionCapture(every=5, delay=6, position_std=0.003, attitude_std=0.01, rngs=rngs)
    quaternions = np.tile([1.0, 0, 0, 0], (2, 1))
    delivered = {}  # step taken -> (age, measured position)
    for step in range(1, 20001):
        truth = np.full((2, 3), 0.0 if step < 10000 else 1.0)  # a 1 m step at step 10000
        mocap.sample(step, truth, quaternions)
        for age, position, _, attitude_noise in mocap.arrived(step):
            assert age == 6  # every fix arrives exactly `delay` steps after it was taken
            delivered[step - age] = (position, attitude_noise)
    taken = np.array(sorted(delivered))
    assert np.all(np.diff(taken) == 5)  # one fix per period
    positions = np.stack([delivered[s][0] for s in taken])
    before = positions[taken < 10000]
    std = before.std(axis=0)
    n = len(before)
    assert np.all(np.abs(std - 0.003) < 4 * 0.003 / np.sqrt(2 * n))  # sample std within 4 of its standard errors
    assert np.all(np.abs(before.mean(axis=0)) < 4 * 0.003 / np.sqrt(n))
    assert np.std(np.stack([delivered[s][1] for s in taken])) == pytest.approx(0.01, rel=0.03)
    # the step shows up in the fix taken at step 10000, delivered at 10006, and not before
    jumped = taken[np.mean(positions, axis=(1, 2)) > 0.5]
    assert jumped[0] == 10000


def test_normal_draws_are_each_robots_own_stream_in_order_across_blocks():
    """NormalDraws hands every robot the next values of its own Generator: the takes, concatenated,
    equal one standard_normal call per robot to the bit, across refills (a block smaller than some takes)."""
    seeds = np.random.SeedSequence(3).spawn(3)
    draws = realism.NormalDraws([np.random.default_rng(s) for s in seeds], block=50)
    counts = [30, 30, 6, 49, 1, 120, 30, 17]
    taken = [draws.take(k).copy() for k in counts]
    assert [t.shape for t in taken] == [(3, k) for k in counts]
    plain = np.stack([np.random.default_rng(s).standard_normal(sum(counts)) for s in seeds])
    assert np.concatenate(taken, axis=1).tobytes() == plain.tobytes()


def test_motion_capture_fix_noise_is_one_draw_per_robot_and_delivery():
    """The fixes' noise, drawn ahead in blocks, is what one standard_normal((count, 6)) per robot and
    delivery (the plain formulation) would give, to the bit."""
    seeds = np.random.SeedSequence(5).spawn(4)
    mocap = realism.MotionCapture(every=2, delay=3, position_std=0.01, attitude_std=0.02,
                                  rngs=[np.random.default_rng(s) for s in seeds])
    plain_rngs = [np.random.default_rng(s) for s in seeds]
    rng = np.random.default_rng(0)
    delivered, history = 0, {}  # step taken -> (true position, true attitude)
    for step in range(1, 3000):
        truth, attitude = rng.normal(size=(4, 3)), rng.normal(size=(4, 4))
        mocap.sample(step, truth, attitude)
        history[step] = (truth, attitude)
        fixes = mocap.arrived(step) if step % 7 else []  # some periods deliver several fixes at once
        if not fixes:
            continue
        noise = np.stack([r.standard_normal((len(fixes), 6)) for r in plain_rngs])
        for j, (age, position, quaternion, attitude_noise) in enumerate(fixes):
            taken = step - age
            assert position.tobytes() == (history[taken][0] + 0.01 * noise[:, j, :3]).tobytes()
            assert quaternion.tobytes() == history[taken][1].tobytes()
            assert attitude_noise.tobytes() == (0.02 * noise[:, j, 3:]).tobytes()
            delivered += 1
    assert delivered > 1000


def drifting_fixes(n_robots: int, steps: int, *, drift_std: float, drift_time: float, position_std: float = 0.0):
    """(fixes, N, 3) position errors of a MotionCapture with a GNSS drift, every 50 steps of 2 ms (10 Hz)
    at zero latency, the truth at 0; and the same fixes' errors without the drift (the same white streams)."""
    seeds = np.random.SeedSequence(11).spawn(2 * n_robots)
    make = lambda drift: realism.MotionCapture(  # noqa: E731
        every=50, delay=0, position_std=position_std, attitude_std=0.0,
        rngs=[np.random.default_rng(s) for s in seeds[:n_robots]], drift_std=drift, drift_time=drift_time,
        drift_rngs=[np.random.default_rng(s) for s in seeds[n_robots:]], physics_dt=0.002)
    errors = []
    for mocap in (make(drift_std), make(0.0)):
        zeros, level = np.zeros((n_robots, 3)), np.tile([1.0, 0, 0, 0], (n_robots, 1))
        fixes = []
        for step in range(1, steps + 1):
            mocap.sample(step, zeros, level)
            fixes += [position for _, position, _, _ in mocap.arrived(step)]
        errors.append(np.stack(fixes))
    return errors


def test_gnss_drift_is_a_gauss_markov_error_of_its_std_and_correlation_time():
    """The fix's slowly varying error against the first-order Gauss-Markov law it implements: std
    drift_std at every fix (it starts stationary) and autocorrelation exp(-lag / drift_time), here at
    lags of 0.1 s, 1 s and 3 s for a 1 s correlation time; 300 robots x 3 axes of independent chains."""
    std, tau = 0.01, 1.0
    drift, _ = drifting_fixes(300, 5000, drift_std=std, drift_time=tau)  # 100 fixes, 10 s
    chains = drift.reshape(len(drift), -1)  # (fixes, 900)
    assert chains[0].std() == pytest.approx(std, rel=0.08)  # stationary from the first fix
    assert chains.std(axis=1).mean() == pytest.approx(std, rel=0.05)
    for lag in (1, 10, 30):  # fixes, 0.1 s apart
        correlation = np.mean(chains[:-lag] * chains[lag:]) / np.mean(chains**2)
        assert correlation == pytest.approx(np.exp(-0.1 * lag / tau), abs=0.04)


def test_gnss_drift_adds_to_the_white_noise_draw_for_draw():
    """With a drift the white noise is the same draws (its own streams); the difference is the drift alone,
    which changes little from one fix to the next at a correlation time of minutes: a stationary
    Gauss-Markov error moves by std sqrt(2 (1 - a)) per fix, 0.58 mm for the outdoor 14 mm and 115 s."""
    with_drift, white = drifting_fixes(10, 3000, drift_std=0.014, drift_time=115.0, position_std=0.005)
    drift = with_drift - white
    assert np.abs(drift).max() > 0.014  # the drift is there ...
    a = np.exp(-0.1 / 115.0)
    assert np.diff(drift, axis=0).std() == pytest.approx(0.014 * np.sqrt(2 * (1 - a)), rel=0.15)  # ... and slow
    assert np.diff(white, axis=0).std() == pytest.approx(0.005 * np.sqrt(2), rel=0.15)  # white noise is not


def test_a_drifting_fix_moves_the_estimate_and_the_robot_by_the_drift():
    """No filter can tell a slowly varying fix error from the robot being there: in hover the estimate is
    off by the drift d, and the controller, holding the estimate at the reference, puts the true robot at
    reference - d. Outdoor with only a 2 cm drift (correlation time 1000 s: constant over the 4 s; every
    other effect, the wind and the white noise off): over the last 2 s both are d to within 1.5 mm."""
    scenario = scenarios.load(scenarios.default_path(), overrides=[
        "flight.profile=outdoor", *NO_EFFECTS, "flight.wind_speed=0", "flight.gust_intensity=0",
        "flight.gnss_position_std=0", "flight.gnss_drift_std=0.02", "flight.gnss_drift_time=1000"])
    fleet = one_robot_fleet(scenario, HOVER)
    estimate_error, offset = [], []
    for k, _ in enumerate(hover(fleet, 4.0)):
        if k >= 100:
            drift = fleet.mocap.drift[0]
            estimate_error.append(fleet.estimated_positions()[0] - fleet.positions()[0] - drift)
            offset.append(fleet.positions()[0] - HOVER + drift)
    assert np.linalg.norm(fleet.mocap.drift[0]) > 0.01  # a drift well above the 1.5 mm
    assert np.all(np.abs(np.mean(estimate_error, axis=0)) < 0.0015)
    assert np.all(np.abs(np.mean(offset, axis=0)) < 0.0015)


def _plain_rate_offsets(fleet):
    """The gyro error of a period in numpy: the reference of PhysicsFleet._rate_offsets."""
    r, S = fleet.realism, fleet.steps_per_control
    return fleet._noise("imu", (S, 3), r.imu_gyro_std).swapaxes(0, 1) + (fleet._gyro_bias - fleet.estimator.gyro_bias)


def _plain_estimate_period(fleet):
    """A period of the estimator as numpy and Python calls: the reference of PhysicsFleet._estimate_period
    (StateEstimator.update's one compiled call)."""
    r, S, est, estimate = fleet.realism, fleet.steps_per_control, fleet.estimator, fleet._estimate
    accel = fleet._imu_batch[:, :, 3:] + fleet._accel_bias + fleet._noise("imu", (S, 3), r.imu_accel_std).swapaxes(0, 1)
    est.predict(fleet._rates_batch, accel)
    for fix in fleet.mocap.arrived(fleet._step):
        est.correct(*fix)
    estimate.position[:] = est.position
    estimate.velocity[:] = est.velocity
    estimate.quaternion[:] = est.quaternion


@pytest.mark.parametrize("profile, extra", [("lab", ()), ("outdoor", ()), ("lab", ("flight.mocap_latency=0.017",))])
def test_compiled_estimator_period_is_the_plain_one_bit_for_bit(profile, extra):
    """Three robots fly 80 periods (the history moves to the front past 64) twice, one fleet with the
    compiled estimator period and gyro offsets, the other with the plain numpy formulation: the same
    estimates, biases, pending fixes and noise streams to the bit."""
    from mjtestbed.flight.frames import WorldFrame
    from mjtestbed.flight.physics import PhysicsFleet
    from mjtestbed.planning.paths import zigzag_paths

    scenario = scenarios.load(scenarios.default_path(), overrides=["robots.count=3", f"flight.profile={profile}", *extra])
    frame = WorldFrame(scenario.world.scale, scenario.world.altitude)
    paths = zigzag_paths(3, scenario.robots.waypoints, crossings=scenario.robots.zigzag_crossings)
    compiled, plain = (PhysicsFleet(scenario, paths, scenario.speeds.learning, frame) for _ in range(2))
    plain._estimate_period = lambda: _plain_estimate_period(plain)
    plain._rate_offsets = lambda: _plain_rate_offsets(plain)
    for _ in range(80):
        compiled.advance(scenario.control_dt)
        plain.advance(scenario.control_dt)
        for name in ("position", "velocity", "quaternion", "body_rates"):
            assert getattr(compiled._estimate, name).tobytes() == getattr(plain._estimate, name).tobytes(), name
        for name in ("p", "v", "q", "accel_bias", "gyro_bias"):
            assert getattr(compiled.estimator, name).tobytes() == getattr(plain.estimator, name).tobytes(), name
        assert compiled.estimator.end == plain.estimator.end
        assert [s for s, _, _ in compiled.mocap.pending()] == [s for s, _, _ in plain.mocap.pending()]
        assert compiled._draws("imu").take(1).tobytes() == plain._draws("imu").take(1).tobytes()
        assert compiled.mocap.noise(1).tobytes() == plain.mocap.noise(1).tobytes()
    assert np.abs(compiled.estimator.gyro_bias).max() > 0  # fixes arrived and were applied


def test_radio_latency_delays_commands_by_its_steps():
    buffer = realism.LatencyBuffer(3, np.zeros(4))
    out = [buffer.push(np.full(4, float(k)))[0] for k in range(10)]
    assert out == [0.0, 0.0, 0.0, 0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0]  # k - 3, the initial value before
    scenario = lab("flight.radio_latency=0.006")
    assert one_robot_fleet(scenario, HOVER).radio.delay == 3  # 6 ms at the 2 ms physics step


def test_radio_latency_in_flight_applies_the_command_of_delay_steps_ago():
    """Records what the controller sends (the radio's input) and what MuJoCo is given (the arena's
    input) while the robot climbs 5 cm, so that the commands change from step to step (the Python loop,
    whose radio and arena calls can be watched; tests/test_stepping.py holds the compiled one to it)."""
    fleet = one_robot_fleet(lab("flight.radio_latency=0.01"), HOVER, fused=False)
    sent, applied = [], []
    push, apply = fleet.radio.push, fleet.arena.apply_checked_rotor_thrusts
    fleet.radio.push = lambda commands: (sent.append(commands.copy()), push(commands))[1]
    fleet.arena.apply_checked_rotor_thrusts = lambda thrusts: (applied.append(np.array(thrusts)), apply(thrusts))[1]
    for _ in hover(fleet, 0.4, at=HOVER + [0, 0, 0.05]):
        pass
    sent, applied = np.array(sent), np.array(applied)
    assert np.allclose(applied[5:], sent[:-5] * fleet.rotor_gains * fleet.battery.gain(0.0), rtol=1e-3)
    assert not np.allclose(applied[5:], sent[5:], rtol=1e-6)  # it is really late, not on time


def test_battery_sag_lowers_the_thrust_per_command_over_time():
    assert realism.BatterySag(0.1, 10.0).gain(5.0) == pytest.approx(0.95)
    assert realism.BatterySag(0.1, 10.0).gain(50.0) == pytest.approx(0.9)  # the whole sag, then flat
    fleet = one_robot_fleet(lab("flight.battery_sag=0.1", "flight.battery_sag_duration=10"), HOVER)
    ratios, times = [], []
    for f in hover(fleet, 6.0):
        ratios.append(f.arena.rotor_thrusts().sum() / f.motor_model.thrusts.sum())  # produced / commanded
        times.append(f.arena.time - 0.02)  # the gain of a period is the one at its start
    ratios, times = np.array(ratios), np.array(times)
    late = times > 1.0  # past the first second's transient
    assert np.allclose(ratios[late], 1 - 0.1 * times[late] / 10.0, atol=2e-3)
    assert np.linalg.norm(fleet.positions()[0] - HOVER) < 0.03  # the controller still holds the hover, a little low


def test_mass_mismatch_changes_the_hover_thrust_the_controller_commands():
    fleet = one_robot_fleet(lab("flight.mass_error=0.1"), HOVER)
    true_mass, model_mass = fleet.arena.params.mass, fleet.controller_params.mass
    assert abs(model_mass / true_mass - 1) == pytest.approx(0.1)
    next(hover(fleet, 0.02))  # one solve from rest at the reference
    collective = fleet.controllers[0].command[0]
    weight = true_mass * fleet.arena.params.gravity
    assert collective / weight == pytest.approx(model_mass / true_mass, abs=0.01)
    for _ in hover(fleet, 3.0):
        pass
    # without integral action the rotors end up carrying the true weight, paid for by a height error:
    # a controller that thinks the robot lighter than it is hangs below the reference
    offset = fleet.positions()[0, 2] - HOVER[2]
    assert np.sign(offset) == np.sign(model_mass - true_mass) and abs(offset) > 0.005


# -- the estimator -------------------------------------------------------------------------------

def test_estimator_in_hover_is_unbiased_and_better_than_the_fix():
    std = 0.002
    scenario = scenarios.load(scenarios.default_path(), overrides=[f"flight.mocap_position_std={std}"])
    source = lambda t, times: TrackingReference.hover(HOVER, times)  # noqa: E731
    flight = fly_manoeuvre(scenario, source, 6.0, after=1.0)
    error = (flight["estimate"] - flight["position"])[flight["time"] >= 1.0]
    n_independent = len(error) / 5  # 50 Hz samples, correlated over ~0.1 s
    assert np.all(np.abs(error.mean(axis=0)) < 4 * std / np.sqrt(n_independent))
    assert np.all(error.std(axis=0) < std)
    assert np.all(error.std(axis=0) > 0)


def test_outdoor_flies_on_gnss_with_a_bounded_estimate():
    scenario = scenarios.load(scenarios.default_path(), overrides=["flight.profile=outdoor"])
    resolved = scenario.flight.resolved()
    assert resolved.positioning == "gnss" and resolved.wind_speed > 0
    source = lambda t, times: TrackingReference.hover(HOVER, times)  # noqa: E731
    flight = fly_manoeuvre(scenario, source, 4.0, after=1.0)
    # the 3D estimate error against the fix's per-axis std (drift and white): its slowly varying part
    # passes into the estimate whole (test_a_drifting_fix_moves_the_estimate_and_the_robot_by_the_drift)
    assert flight["rms_estimate_m"] < 3 * resolved.fix_error_std()
    assert 0.002 < flight["rms_m"] < 0.1


# -- seeding and the ideal profile ---------------------------------------------------------------

def test_same_seed_same_lab_flight_bit_for_bit_and_another_seed_differs():
    reference = figure8_reference()
    runs = [fly_manoeuvre(scenarios.load(scenarios.default_path(), overrides=[f"seed={seed}"]), reference, 1.0)
            for seed in (0, 0, 1)]
    for key in ("position", "estimate"):
        assert np.array_equal(runs[0][key], runs[1][key])
        assert not np.array_equal(runs[0][key], runs[2][key])


def test_ideal_profile_is_the_plain_loop_on_the_true_state():
    """The fleet on `ideal` against controllers/sim.fly, the plain loop that reads the truth: bit for bit."""
    from mjtestbed import controllers
    scenario = scenarios.load(scenarios.default_path(), overrides=["flight.profile=ideal"])
    reference = figure8_reference()
    flight = fly_manoeuvre(scenario, reference, 2.0)
    arena = Arena(1, physics_dt=scenario.world.physics_dt, initial_positions=reference(0.0, np.zeros(1)).position)
    controller = controllers.make("nmpc", arena.params, controller_config(scenario))
    log = fly(arena, controller, reference, 2.0)
    after_periods = log.position[10::10]  # sim.fly logs before each step; the fleet after each period
    assert len(after_periods) == len(flight["position"]) - 1
    assert np.array_equal(flight["position"][:-1], after_periods)
    assert np.array_equal(flight["estimate"], flight["position"])


def test_kinematic_mode_ignores_flight_and_estimates_are_the_truth(tmp_path):
    from mjtestbed.runtime.assembly import run_scenario

    scenario = scenarios.load(scenarios.default_path(), overrides=[
        "mode=kinematic", "loop.learning_laps=0.1", "loop.shaping_iterations=2", "loop.settle_periods=0"])
    summary = run_scenario(scenario, tmp_path / "run", progress=False, render=False, record=False)
    assert summary["flight"]["profile"] is None
    trajectory = np.load(tmp_path / "run" / "trajectory.npz")
    assert np.array_equal(trajectory["estimate"], trajectory["position"])


# -- scenario and CLI ----------------------------------------------------------------------------

def test_flight_overrides_resolve_and_round_trip():
    s = scenarios.load(scenarios.default_path(), overrides=["flight.mocap_latency=0.02"])
    resolved = s.flight.resolved()
    assert resolved.profile == "lab" and resolved.mocap_latency == 0.02
    assert resolved.mass_error == profiles.PROFILE_CONSTANTS["lab"]["mass_error"]  # unset: the profile's
    assert scenarios.from_dict(tomllib.loads(scenarios.to_toml(s))) == s
    assert "mocap_latency = 0.02" in scenarios.to_toml(s) and "mass_error" not in scenarios.to_toml(s)
    ideal = scenarios.load(scenarios.default_path(), overrides=["flight.profile=ideal"]).flight.resolved()
    assert not ideal.estimated and all(getattr(ideal, name) == 0 for name in EFFECTS)


BAD = {
    "unknown profile": ("flight.profile=space", "flight.profile must be one of ideal, lab, outdoor"),
    "negative std": ("flight.mocap_position_std=-0.001", "flight.mocap_position_std must be a number in [0, 0.1] m"),
    "huge latency": ("flight.radio_latency=2", "flight.radio_latency must be a number in [0, 0.5] s"),
    "unknown key": ("flight.mocap_jitter=1", "flight.mocap_jitter is not a known setting"),
    "not a number": ("flight.mass_error='big'", "flight.mass_error must be a number"),
    "rate": ("flight.mocap_rate=120", "flight.mocap_rate must divide the physics rate"),
    "no drift time": ("flight.gnss_drift_time=0", "flight.gnss_drift_time must be a number in [0.1, 100000] s"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_flight_setting_gives_one_line_exit_2_and_no_files(case, tmp_path, capsys):
    override, message = BAD[case]
    out = tmp_path / "run"
    assert main(["run", "--set", override, "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()


# -- calibration and the default run ---------------------------------------------------------------

@pytest.mark.slow
def test_lab_tracks_the_crazyswarm_figure8_in_the_published_range():
    """Preiss et al. 2017: < 2 cm mean position error on this figure 8 under Vicon; a lab profile that
    does much better (below 0.5 cm) flatters itself; the ideal profile must do better than the lab."""
    lab_flight, ideal_flight = crazyswarm_figure8("lab"), crazyswarm_figure8("ideal")
    print(f"figure 8: lab mean {lab_flight['mean_m'] * 1e3:.1f} mm, RMS {lab_flight['rms_m'] * 1e3:.1f} mm, "
          f"estimate RMS {lab_flight['rms_estimate_m'] * 1e3:.2f} mm; ideal mean {ideal_flight['mean_m'] * 1e3:.2f} mm")
    assert 0.005 < lab_flight["mean_m"] < 0.02
    assert ideal_flight["mean_m"] < 0.005 and ideal_flight["mean_m"] < lab_flight["mean_m"] / 3


@pytest.mark.slow
def test_default_run_flies_lab_and_records_flight_and_estimates(physics_paper_run):
    out, summary = physics_paper_run
    assert summary["flight"]["profile"] == "lab" and summary["flight"]["positioning"] == "mocap"
    assert summary["flight"]["mocap_latency"] == profiles.PROFILE_CONSTANTS["lab"]["mocap_latency"]
    assert json.loads((out / "summary.json").read_text())["flight"] == summary["flight"]
    trajectory = np.load(out / "trajectory.npz")
    assert trajectory["estimate"].shape == trajectory["position"].shape
    gap = np.linalg.norm(trajectory["estimate"] - trajectory["position"], axis=-1)
    assert 0 < np.median(gap) < 0.005  # estimates, not the truth, and close to it
