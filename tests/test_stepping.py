"""The compiled per-physics-step loop (mjtestbed/flight/stepping.py) against the Python loop it replaces,
the compiled mixer / rate loop (controllers/kernels.py) and estimator (flight/estimation.py) against
plain implementations.

The fused loop must give the Python loop's numbers to the last bit (same arithmetic, same random
draws): every comparison here is exact equality of MuJoCo's state, the estimate, the motor model,
the radio FIFO, the motion-capture queue and the controllers' counters.
"""

from __future__ import annotations

from fractions import Fraction

import numpy as np
import pytest
from mjtestbed.controllers.base import TrackingReference
from mjtestbed.controllers.kernels import mix_rows
from mjtestbed.controllers.mixer import Mixer
from mjtestbed.controllers.state import FleetState

from mjtestbed import scenario as scenarios
from mjtestbed.flight import realism, stepping
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.flight.physics import PhysicsFleet
from mjtestbed.flight.world import quadrotor
from mjtestbed.flight.world.wind import Gusts, WindParams
from mjtestbed.planning.paths import zigzag_paths


def fleets(*overrides: str, robots: int = 2):
    """The same scenario flown twice: fused (compiled steps) and the Python loop."""
    scenario = scenarios.load(scenarios.default_path(), overrides=[f"robots.count={robots}", *overrides])
    frame = WorldFrame(scenario.world.scale, scenario.world.altitude)
    paths = zigzag_paths(robots, scenario.robots.waypoints, crossings=scenario.robots.zigzag_crossings)
    return [PhysicsFleet(scenario, paths, scenario.speeds.learning, frame, fused=fused) for fused in (True, False)]


def assert_same_flight(fused: PhysicsFleet, python: PhysicsFleet) -> None:
    for name in ("qpos", "qvel", "qfrc_applied", "sensordata", "time"):
        assert np.array_equal(getattr(fused.arena.data, name), getattr(python.arena.data, name)), name
    for name in ("_rotors", "_rotor_commands", "_air"):  # the rotors' lag state, commands, body-frame air
        assert np.array_equal(getattr(fused.arena, name), getattr(python.arena, name)), name
    assert fused.counts() == python.counts()
    if fused.has_estimator:
        for name in ("position", "velocity", "quaternion", "body_rates", "rotor_thrusts"):
            assert np.array_equal(getattr(fused._estimate, name), getattr(python._estimate, name)), name
        assert np.array_equal(fused.estimator.gyro_bias, python.estimator.gyro_bias)
        assert fused.radio.ring_state()[1] == python.radio.ring_state()[1]
        assert np.array_equal(fused.radio.ring_state()[0], python.radio.ring_state()[0])
        assert fused._step == python._step
        assert [s for s, _, _ in fused.mocap.pending()] == [s for s, _, _ in python.mocap.pending()]
        for (_, p1, q1), (_, p2, q2) in zip(fused.mocap.pending(), python.mocap.pending()):
            assert np.array_equal(p1, p2) and np.array_equal(q1, q2)


@pytest.mark.parametrize("overrides, robots", [
    ((), 2),  # the default: lab profile
    (("flight.profile=ideal",), 2),  # the true state, no estimator
    (("flight.profile=outdoor",), 2),  # GNSS fixes, a gusty default wind
    (("world.wind_speed=0.6", "flight.radio_latency=0.0"), 3),  # steady wind, no radio delay
])
def test_fused_steps_fly_the_python_loops_numbers(overrides, robots):
    fused, python = fleets(*overrides, robots=robots)
    assert fused._fused is not None and python._fused is None
    for k in range(60):  # 1.2 s along the paths, the fused loop from the second period on
        fused.advance(0.02)
        python.advance(0.02)
        if k in (0, 1, 59):
            assert_same_flight(fused, python)
    assert fused._fused_batch() is not None  # it really flew the compiled loop


def test_fused_steps_saturate_and_replace_non_finite_commands_as_the_python_loop():
    """A reference 0.3 m off saturates the mixer (the priorities of `saturated_row`); a NaN setpoint on
    robot 1 for some periods is replaced by hover thrust and counted, in both loops alike."""
    fused, python = fleets("flight.profile=lab")
    times = fused.controllers[0].reference_times
    far = [TrackingReference.hover(p, times) for p in fused.positions() + [[0.3, 0.0, 0.2], [0.0, -0.3, -0.2]]]
    for fleet in (fused, python):  # after the fleet's batched update (update_many) of every robot
        original = fleet._update

        def update(states, references, controller=fleet.controllers[1], original=original):
            original(states, references)
            if 3 <= controller.counts.updates <= 5:
                controller._command = np.full(4, np.nan)

        fleet._update = update
    saturated = 0
    for _ in range(15):
        for fleet in (fused, python):
            fleet.fly_period(far)
        commands = fused.arena.rotor_commands()
        saturated += int(np.any(commands <= fused.arena.params.thrust_min)
                         or np.any(commands >= fused.arena.params.thrust_max))
        assert_same_flight(fused, python)
    assert saturated > 0
    assert fused.counts()["robot_1"]["non_finite_commands"] == 3 * 10 - 0  # three periods of 10 steps
    assert fused.counts()["robot_0"]["non_finite_commands"] == 0


def test_fused_steps_apply_where_they_can(tmp_path):
    from test_menagerie_model import _write

    lab, _ = fleets()
    assert stepping.ArenaSteps.applies(lab.arena)
    cf2 = _write(tmp_path / "cf2.xml")
    fleet, _ = fleets(f"world.model={str(cf2)!r}", robots=1)
    assert fleet.arena.layout == "wrench" and fleet._fused is None  # its rotor lag lives in Arena.step
    fleet.advance(0.02)


def test_gust_draws_at_once_are_the_draws_step_by_step():
    params = WindParams(mean=np.array([0.5, 0.0, 0.0]), gust_std=0.3)
    one, other = (Gusts(params, 3, 0.002, np.random.default_rng(11)) for _ in range(2))
    draws = one.draws(10)
    rng = np.random.default_rng(11)
    assert np.array_equal(draws, np.stack([rng.standard_normal((3, 3)) for _ in range(10)]))
    assert Gusts(WindParams(mean=np.ones(3)), 3, 0.002, np.random.default_rng(1)).draws(10).shape == (0, 3, 3)


def _fma_chain(a, b) -> float:
    """sum_k a_k b_k as fma(a3, b3, fma(a2, b2, fma(a1, b1, a0 b0))), each step rounded once (exact rationals)."""
    s = Fraction(float(Fraction(a[0]) * Fraction(b[0])))
    for k in range(1, 4):
        s = Fraction(float(Fraction(a[k]) * Fraction(b[k]) + s))
    return float(s)


def _saturated_plain(mixer: Mixer, wrench: np.ndarray) -> np.ndarray:
    """The mixer's priorities in plain numpy (roll/pitch, then collective, then yaw), as it was before the kernel."""
    lo, hi, inverse = mixer.thrust_min, mixer.thrust_max, mixer.inverse
    collective, roll_pitch, yaw = inverse[:, 0] * wrench[0], inverse[:, 1:3] @ wrench[1:3], inverse[:, 3] * wrench[3]
    spread = roll_pitch.max() - roll_pitch.min()
    if spread > hi - lo:
        roll_pitch = roll_pitch * ((hi - lo) / spread)
    base = collective + roll_pitch
    base = base + max(0.0, lo - base.min()) - max(0.0, base.max() - hi)
    scale = 1.0
    for b, y in zip(base, yaw):
        if y > 0:
            scale = min(scale, (hi - b) / y)
        elif y < 0:
            scale = min(scale, (lo - b) / y)
    return np.minimum(np.maximum(base + max(scale, 0.0) * yaw, lo), hi)


def test_mixer_kernel_is_index_order_fma_inside_the_band_and_keeps_the_priorities_outside():
    mixer = Mixer(quadrotor.default_params())
    rng = np.random.default_rng(5)
    hover = 4 * quadrotor.default_params().hover_thrust
    inside = np.column_stack([hover * (1 + 0.05 * rng.standard_normal(200)), 2e-5 * rng.standard_normal((200, 2)),
                              2e-6 * rng.standard_normal(200)])
    out = np.empty_like(inside)
    mix_rows(inside, mixer.inverse, mixer.thrust_min, mixer.thrust_max, out)
    exact = np.array([[_fma_chain(mixer.inverse[i], w) for i in range(4)] for w in inside])
    assert np.array_equal(out, exact)
    np.testing.assert_allclose(out, np.linalg.solve(mixer.allocation, inside.T).T, rtol=1e-12)
    outside = np.column_stack([hover * rng.uniform(0.0, 2.5, 300), 3e-3 * rng.standard_normal((300, 2)),
                               3e-3 * rng.standard_normal(300)])
    out = np.empty_like(outside)
    mix_rows(outside, mixer.inverse, mixer.thrust_min, mixer.thrust_max, out)
    within = (mixer.inverse @ outside.T).T
    saturating = ~((within >= mixer.thrust_min) & (within <= mixer.thrust_max)).all(axis=1)
    assert saturating.sum() > 100
    for w, got in zip(outside[saturating], out[saturating]):
        np.testing.assert_allclose(got, _saturated_plain(mixer, w), rtol=0, atol=1e-12)
    bad = np.array([[np.nan, 0, 0, 0], [hover, np.inf, 0, 0]])
    assert np.isnan(mixer.thrusts_many(bad)).all()


# -- the estimator's compiled arithmetic against its numpy form -------------------------------------

def _quat_multiply(a, b):
    outer = a[..., :, None] * b[..., None, :]
    return outer.reshape(outer.shape[:-2] + (16,)) @ realism._HAMILTON_16


def _small_rotation(theta):
    q = np.empty(theta.shape[:-1] + (4,))
    q[..., 0] = 1.0
    q[..., 1:] = 0.5 * theta
    return q / np.sqrt(np.einsum("...i,...i->...", q, q))[..., None]


def _rotate(q, v):
    outer = q[..., :, None] * q[..., None, :]
    R = (outer.reshape(outer.shape[:-2] + (16,)) @ realism._ROTATION_16).reshape(q.shape[:-1] + (3, 3))
    return (R @ v[..., None])[..., 0]


def _predict_numpy(est, rates, accel):
    """StateEstimator.predict as numpy array operations (the estimator before it was compiled)."""
    S, dt, end = est.S, est.dt, est.end
    dtheta = rates * dt
    theta = np.cumsum(dtheta, axis=0)
    q = _quat_multiply(est.q[end - 1], _small_rotation(np.concatenate([theta - 0.5 * dtheta, theta])))
    dv = (_rotate(q[:S], accel) - (est.accel_bias + est._gravity)) * dt
    v = np.cumsum(dv, axis=0) + est.v[end - 1]
    p = np.cumsum((dv * -0.5 + v) * dt, axis=0) + est.p[end - 1]
    est.p[end : end + S], est.v[end : end + S], est.q[end : end + S] = p, v, q[S:]
    est.end = end + S


def _correct_numpy(est, age, position, attitude, attitude_noise):
    end = est.end
    i = end - 1 - age
    y = position - est.p[i]
    est.p[i:end] += est._cp[: age + 1, None, None] * y
    est.v[i:end] += est._cv[: age + 1, None, None] * y
    est.accel_bias += est.Kp[2] * y
    error = _quat_multiply(est.q[i] * realism._CONJUGATE, attitude)
    error = 2.0 * error[:, 1:] * np.where(error[:, :1] < 0, -1.0, 1.0) + attitude_noise
    est.q[i:end] = _quat_multiply(est.q[i:end], _small_rotation(est._cq[: age + 1, None, None] * error))
    est.gyro_bias += est.Kq[1] * error


@pytest.mark.parametrize("robots", [1, 2, 5])
def test_compiled_estimator_is_the_numpy_estimator(robots):
    """Twenty periods of tumbling IMU samples and delayed fixes: the compiled predict and correct give
    the numpy operations' numbers (to rounding: the order of a sum may differ from BLAS's)."""
    import copy

    rng = np.random.default_rng(robots)
    truth = FleetState(rng.uniform(0, 2, (robots, 3)), np.zeros((robots, 3)), np.tile([1.0, 0, 0, 0], (robots, 1)),
                       np.zeros((robots, 3)), np.zeros((robots, 4)))
    compiled = realism.StateEstimator(truth, physics_dt=0.002, steps_per_control=10, fix_steps=5, max_age=10,
                                      accel_std=0.02, gyro_std=0.002, position_std=5e-4, attitude_std=5e-3,
                                      gravity=9.81)
    numpy = copy.deepcopy(compiled)
    for k in range(20):
        rates = rng.normal(0, 2.0, (10, robots, 3))
        accel = rng.normal([0, 0, 9.81], 1.0, (10, robots, 3))
        compiled.predict(rates, accel)
        _predict_numpy(numpy, rates, accel)
        fix = (7, rng.uniform(0, 2, (robots, 3)), _small_rotation(rng.normal(0, 0.3, (robots, 3))),
               rng.normal(0, 5e-3, (robots, 3)))
        compiled.correct(*fix)
        _correct_numpy(numpy, *fix)
        assert compiled.end == numpy.end
        for name in ("p", "v", "q", "accel_bias", "gyro_bias"):
            np.testing.assert_allclose(getattr(compiled, name), getattr(numpy, name), rtol=0, atol=1e-12, err_msg=name)
    assert np.abs(compiled.q[compiled.end - 1, :, 1:]).max() > 0.05  # it really turned


def test_estimator_products_are_one_fma_chain_per_output_bit_for_bit():
    """estimation._product advances its 4 or 9 FMA chains together: each output is still the chain
    (a_0 b_0) T[0, c], then fma(a_i b_j, T[4 i + j, c], .) in k order, to the bit, for quaternion
    products and rotation matrices of random (unnormalised) quaternions."""
    import numba
    from mjtestbed.controllers.kernels import fma

    from mjtestbed.flight import estimation

    @numba.njit
    def one_chain_at_a_time(a, b, tensor, out):
        for c in range(tensor.shape[1]):
            s = (a[0] * b[0]) * tensor[0, c]
            for k in range(1, 16):
                s = fma(a[k // 4] * b[k % 4], tensor[k, c], s)
            out[c] = s

    rng = np.random.default_rng(11)
    for tensor in (realism._HAMILTON_16, realism._ROTATION_16):
        for _ in range(200):
            a, b = rng.normal(size=4), rng.normal(size=4)
            out, plain = np.empty(tensor.shape[1]), np.empty(tensor.shape[1])
            estimation._product(a, b, tensor, out)
            one_chain_at_a_time(a, b, tensor, plain)
            assert out.tobytes() == plain.tobytes()
