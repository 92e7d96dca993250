"""The quadrotor MJCF model alone: it compiles cleanly and obeys the rigid-body laws it claims.

Each check compares MuJoCo's answer with a number worked out here by hand from the published
constants (README.md beside the model), not with the model's own read-out.
"""

import math

import mujoco
import numpy as np
import pytest

from mjtestbed.flight.world import ModelError, quadrotor
from mjtestbed.flight.world.loading import compile_xml
from mjtestbed.flight.world.quadrotor import QUADROTOR_XML, SCENE_XML

# Published constants (README.md): Foerster 2015, Bitcraze data sheet.
MASS = 0.027
INERTIA = np.array([1.657171e-05, 1.665560e-05, 2.926165e-05])
ARM = 0.046
K_YAW = 0.005964552
TAU = 0.03
G = 9.81
SPIN = np.array([+1, -1, +1, -1])  # reaction-torque sign: M1, M3 clockwise; M2, M4 counter-clockwise.
HOVER = MASS * G / 4


@pytest.fixture(scope="module")
def model():
    return compile_xml(SCENE_XML)


def at_rest(model, thrusts, *, produced=True):
    """MjData at the hover pose at rest, commanding `thrusts` (4,), also produced if `produced`."""
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("hover").id)
    data.ctrl[:4] = thrusts
    if produced:
        data.act[:4] = thrusts
    mujoco.mj_forward(model, data)
    return data


def warnings(data):
    return {mujoco.mjtWarning(i).name: w.number for i, w in enumerate(data.warning) if w.number}


@pytest.mark.parametrize("path", [QUADROTOR_XML, SCENE_XML], ids=lambda p: p.name)
def test_compiles_and_steps_2s_with_noisy_controls_without_warnings(path):
    model = compile_xml(path)
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, model.key("hover").id)
    rng = np.random.default_rng(0)
    lo, hi = model.actuator_ctrlrange[:4].T
    for _ in range(int(round(2.0 / model.opt.timestep))):
        data.ctrl[:4] = np.clip(HOVER + 0.02 * rng.standard_normal(4), lo, hi)
        data.ctrl[4:] = 0.5 * rng.standard_normal(3)  # gusty air along each body axis
        mujoco.mj_step(model, data)
    assert warnings(data) == {}
    assert np.all(np.isfinite(data.qpos)) and np.all(np.isfinite(data.qvel))


def test_params_are_the_published_constants():
    p = quadrotor.default_params()
    assert p.mass == pytest.approx(MASS, rel=1e-12)
    np.testing.assert_allclose(p.inertia, INERTIA, rtol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(p.rotor_positions[:, :2], axis=1), ARM, rtol=1e-5)
    np.testing.assert_array_equal(p.rotor_spin, SPIN)
    assert p.yaw_torque_coef == pytest.approx(K_YAW, rel=1e-12)
    assert p.motor_time_constant == pytest.approx(TAU)
    assert p.gravity == pytest.approx(G)
    assert p.hover_thrust == pytest.approx(HOVER, rel=1e-12)
    # A Crazyflie 2.x lifts about 2.4 times its weight at full throttle (Foerster's thrust map).
    assert 4 * p.thrust_max / (MASS * G) == pytest.approx(2.40, abs=0.01)
    assert p.thrust_min == 0.0
    # Drag: Foerster's K_aero at the hover rotor speed, bx = by < bz, a few mN per m/s.
    np.testing.assert_allclose(p.linear_drag, [5.565e-3, 5.565e-3, 6.252e-3], rtol=1e-6)


def test_hover_keyframe_balances_gravity_and_stays_put(model):
    key = model.key("hover")
    total_mass = model.body_subtreemass[0]  # everything in the world: the one robot
    weight = total_mass * -model.opt.gravity[2]
    assert key.ctrl[:4].sum() == pytest.approx(weight, rel=1e-12)
    np.testing.assert_array_equal(key.act, key.ctrl[:4])  # motors already at hover thrust
    np.testing.assert_allclose(key.ctrl[:4], key.ctrl[0])  # equal split: no torque
    data = mujoco.MjData(model)
    mujoco.mj_resetDataKeyframe(model, data, key.id)
    start = data.qpos.copy()
    mujoco.mj_step(model, data, nstep=int(round(2.0 / model.opt.timestep)))
    np.testing.assert_allclose(data.qpos, start, atol=1e-9)
    np.testing.assert_allclose(data.qvel, 0.0, atol=1e-9)


@pytest.mark.parametrize("collective", [0.0, 0.2, 0.35, 0.6])
def test_collective_thrust_gives_newtons_second_law(model, collective):
    data = at_rest(model, np.full(4, collective / 4))
    expected = (collective - MASS * G) / MASS
    np.testing.assert_allclose(data.qacc[:3], [0, 0, expected], atol=1e-9)
    np.testing.assert_allclose(data.qacc[3:], 0.0, atol=1e-7)
    # The accelerometer measures the specific force: thrust / m along body z.
    np.testing.assert_allclose(data.sensor("body_linacc").data, [0, 0, collective / MASS], atol=1e-9)
    # Over 50 ms (drag < 1% of the net force): v = a t; z = z0 + a t^2 / 2 up to the
    # (1 + 1/n) bias of n = 25 semi-implicit Euler steps.
    z0, t = data.qpos[2], 0.05
    n = int(round(t / model.opt.timestep))
    mujoco.mj_step(model, data, nstep=n)
    assert data.qvel[2] == pytest.approx(expected * t, rel=1e-2, abs=1e-9)
    assert data.qpos[2] - z0 == pytest.approx(0.5 * expected * t**2 * (1 + 1 / n), rel=1e-2, abs=1e-9)


def test_differential_thrust_gives_arm_cross_thrust(model):
    d, a = 0.01, ARM / math.sqrt(2)  # extra thrust (N), rotor offset along x and y (m)
    # Front pair (M1, M4 at +x) up: torque r x F about y is -a * 2d (nose up is negative pitch).
    data = at_rest(model, HOVER + d * np.array([1, -1, -1, 1]))
    tau_y = -a * 4 * d
    np.testing.assert_allclose(data.qacc[3:], [0, tau_y / INERTIA[1], 0], rtol=1e-5, atol=1e-6)
    assert data.qacc[4] < 0
    # Left pair (M3, M4 at +y) up: roll torque +a * 4d about x (right side goes down).
    data = at_rest(model, HOVER + d * np.array([-1, -1, 1, 1]))
    tau_x = a * 4 * d
    np.testing.assert_allclose(data.qacc[3:], [tau_x / INERTIA[0], 0, 0], rtol=1e-5, atol=1e-6)
    assert data.qacc[3] > 0
    # Collective unchanged: no vertical acceleration.
    assert data.qacc[2] == pytest.approx(0.0, abs=1e-9)


@pytest.mark.parametrize("rotor", range(4))
def test_yaw_torque_sign_matches_documented_spin(model, rotor):
    d = 0.01
    thrusts = np.full(4, HOVER)
    thrusts[rotor] += d
    data = at_rest(model, thrusts)
    yaw_accel = data.qacc[5]
    assert np.sign(yaw_accel) == SPIN[rotor]
    assert yaw_accel == pytest.approx(SPIN[rotor] * K_YAW * d / INERTIA[2], rel=1e-6)


def test_pure_yaw_from_alternating_pairs(model):
    d = 0.01
    data = at_rest(model, HOVER + d * SPIN)  # clockwise pair up, counter-clockwise pair down
    np.testing.assert_allclose(data.qacc[:5], 0.0, atol=1e-7)
    assert data.qacc[5] == pytest.approx(4 * K_YAW * d / INERTIA[2], rel=1e-6)


@pytest.mark.parametrize("dt", [0.002, 0.0005])
def test_motor_lag_reaches_63_percent_at_tau(dt):
    model = compile_xml(SCENE_XML)
    model.opt.timestep = dt
    step = 0.05
    data = at_rest(model, np.full(4, HOVER + step), produced=False)
    data.act[:4] = HOVER
    response = []
    for _ in range(int(round(3 * TAU / dt))):
        mujoco.mj_step(model, data)
        response.append((data.act[0] - HOVER) / step)
    at = lambda t: response[int(round(t / dt)) - 1]  # noqa: E731
    assert at(TAU) == pytest.approx(1 - math.exp(-1), abs=1e-6)  # 63.2%
    assert at(2 * TAU) == pytest.approx(1 - math.exp(-2), abs=1e-6)
    # The produced thrust, not the command, drives the body: at t = tau the lift excess is 63%.
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.act[:4], data.act[0])


def test_thrust_command_is_clamped_to_limits(model):
    data = at_rest(model, np.full(4, 10.0), produced=False)
    mujoco.mj_step(model, data, nstep=200)  # 0.4 s = 13 tau: settled
    p = quadrotor.default_params()
    np.testing.assert_allclose(data.act[:4], p.thrust_max, rtol=1e-5)


def test_linear_drag_opposes_motion_through_the_air(model):
    b = np.array([5.565e-3, 5.565e-3, 6.252e-3])
    data = at_rest(model, np.full(4, HOVER))
    v = np.array([1.0, -0.5, 0.3])
    data.qvel[:3] = v  # body axes = world axes at the hover pose
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.qacc[:3], -b * v / MASS, rtol=1e-6)
    # The drag actuators' ctrl is the air velocity: moving with the wind means no drag.
    data.ctrl[4:7] = v
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.qacc[:3], 0.0, atol=1e-9)
    # Yawed by 90 degrees, body x is world y: drag along body axes is still b * v_body.
    data.qpos[3:7] = [math.cos(math.pi / 4), 0, 0, math.sin(math.pi / 4)]
    data.ctrl[4:7] = 0.0
    data.qvel[:3] = [0.0, 0.0, 1.0]
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.qacc[:3], [0, 0, -b[2] / MASS], rtol=1e-6, atol=1e-12)


def test_gyro_reads_body_rates(model):
    data = at_rest(model, np.full(4, HOVER))
    data.qpos[3:7] = [math.cos(0.3), math.sin(0.3), 0, 0]  # rolled 0.6 rad
    data.qvel[3:6] = [0.1, -0.2, 0.3]  # a free joint's angular velocity is in the body frame
    mujoco.mj_forward(model, data)
    np.testing.assert_allclose(data.sensor("body_gyro").data, [0.1, -0.2, 0.3], atol=1e-12)
    np.testing.assert_allclose(data.sensor("body_quat").data, data.qpos[3:7], atol=1e-12)


def test_missing_file_is_a_model_error(tmp_path):
    path = tmp_path / "nowhere.xml"
    with pytest.raises(ModelError, match="nowhere.xml"):
        compile_xml(path)


def test_malformed_file_names_file_and_mujoco_message(tmp_path):
    bad = tmp_path / "bad_quadrotor.xml"
    bad.write_text(QUADROTOR_XML.read_text().replace('mass="0.027"', 'mass="heavy"'))
    with pytest.raises(ModelError) as info:
        compile_xml(bad)
    message = str(info.value)
    assert "bad_quadrotor.xml" in message and "mass" in message
    truncated = tmp_path / "truncated.xml"
    truncated.write_text(QUADROTOR_XML.read_text()[:500])
    with pytest.raises(ModelError, match="truncated.xml.*XML"):
        compile_xml(truncated)
    assert issubclass(ModelError, ValueError)


def test_params_reject_a_model_without_rotors():
    model = mujoco.MjModel.from_xml_string(
        '<mujoco><worldbody><body name="quadrotor"><freejoint/><geom size="0.05"/>'
        '</body></worldbody></mujoco>')
    with pytest.raises(ModelError, match="rotor1"):
        quadrotor.read_params(model)
