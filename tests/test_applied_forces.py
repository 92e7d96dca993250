"""The rotors layout's forces written to qfrc_applied (mjtestbed/flight/world/forces.py) against MuJoCo's
own actuator model of quadrotor.xml (site transmissions, filterexact lag, affine drag), the reference.

The Arena flies without actuators; the reference is the same arena composed with the robots' actuators
and stepped by MuJoCo alone (ctrl = thrust commands and the body-frame air velocity, act = the lag).
The rotor forces, torques and lag are the same arithmetic, and the drag's velocity term is taken implicitly
as implicitfast took it (forces.py: f' = f - k (f + G)), so the flights agree to ~1e-13: positions,
velocities, attitudes, rates, thrusts. The accelerometer differs by k |a| (a the net acceleration): MuJoCo's
read the explicit acceleration M^-1 (f + G) while it integrated the implicit one.

Flown with the explicit drag instead (k = 0, the force MuJoCo's actuators apply), the flights differ as
the implicit scaling says: a step's velocity change h M^-1 f against h (M - h D)^-1 f, D = -R diag(b) R^T,
i.e. every translational acceleration scaled by 1 / (1 + h b_i / m) along body axis i, so

    |dv(t)| <= h a sum_k |v_{k+1} - v_k| (the velocity's path length), |dx(T)| <= sum_k h |dv(t_k)|,

to first order in h a (a = max b_i / m, h a = 4.6e-4; the drag's damping only shrinks dv).
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest

from mjtestbed.flight.world import Arena, WindParams, quadrotor
from mjtestbed.flight.world.arena import _rotate_into_body
from mjtestbed.flight.world.compose import compose, robot_prefix
from mjtestbed.flight.world.forces import RotorForces, fleet_forces
from mjtestbed.flight.world.loading import compile_mjcf, compile_xml
from mjtestbed.flight.world.wind import Gusts

DT = 0.002


def _variant(tmp_path, name, *replacements) -> str:
    text = quadrotor.QUADROTOR_XML.read_text()
    for old, new in replacements:
        assert old in text
        text = text.replace(old, new)
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def no_drag(tmp_path) -> str:
    return _variant(tmp_path, "no_drag.xml", *[(f'gainprm="{b}" biasprm="0 0 -{b}"', 'gainprm="0" biasprm="0 0 0"')
                                               for b in ("5.565e-3", "6.252e-3")])


def offset_sites(tmp_path) -> str:
    """The imu off the CoM and the rotors above it: every term of the mapping (s x F, w x s) is nonzero."""
    return _variant(tmp_path, "offset.xml", ('<site name="imu" pos="0 0 0"/>', '<site name="imu" pos="0.011 -0.007 0.004"/>'),
                    ('<site name="rotor1" pos=" 0.032527 -0.032527 0"/>', '<site name="rotor1" pos=" 0.032527 -0.032527 0.009"/>'),
                    ('<site name="rotor3" pos="-0.032527  0.032527 0"/>', '<site name="rotor3" pos="-0.032527  0.032527 -0.004"/>'))


class Reference:
    """The arena's robots under MuJoCo's actuator model: the same world composed with the actuators."""

    def __init__(self, arena: Arena, model_xml, wind: WindParams | None = None, seed: int = 0):
        root = compose(arena.n_robots, arena_size=arena.arena_size, physics_dt=arena.physics_dt, quadrotor_xml=model_xml)
        self.model = compile_mjcf(root, origin="reference")
        self.data = mujoco.MjData(self.model)
        assert self.model.nq == arena.model.nq and self.model.nu == 7 * arena.n_robots and arena.model.nu == 0
        actuator = lambda r, name: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_ACTUATOR, robot_prefix(r) + name)  # noqa: E731
        self.thrust = np.array([[actuator(r, a) for a in quadrotor.THRUST_ACTUATORS] for r in range(arena.n_robots)])
        self.drag = np.array([[actuator(r, a) for a in quadrotor.DRAG_ACTUATORS] for r in range(arena.n_robots)])
        self.act = self.model.actuator_actadr[self.thrust]
        self.quat_idx = arena._quat_idx
        self.gusts = Gusts(wind, arena.n_robots, arena.physics_dt, np.random.default_rng(seed)) if wind else None
        if self.gusts is not None:
            self.gusts.reset()
        self.data.qpos[:] = arena.data.qpos
        self.data.ctrl[self.thrust] = self.data.act[self.act] = arena.params.hover_thrust
        mujoco.mj_forward(self.model, self.data)

    def step(self, commands: np.ndarray) -> None:
        self.data.ctrl[self.thrust] = commands
        if self.gusts is not None:
            self.gusts.advance()
            self.data.ctrl[self.drag] = _rotate_into_body(self.data.qpos[self.quat_idx], self.gusts.velocities())
        mujoco.mj_step(self.model, self.data)


def fly_both(model_xml, n_robots: int, seconds: float, wind: WindParams | None = None, seed: int = 3, *,
             implicit: bool = True):
    """Arena (qfrc_applied; implicit=False: the explicit drag) and Reference (actuators) flown with the same
    random thrust commands (new ones every 10 ms); the largest differences over the flight of position,
    attitude, velocity, rates, accelerometer, thrusts; the explicit drag's bounds (module docstring) and
    the largest net acceleration |v_{k+1} - v_k| / h."""
    rng = np.random.default_rng(seed)
    arena = Arena(n_robots, physics_dt=DT, wind=wind, rng=np.random.default_rng(seed), model_xml=model_xml)
    if not implicit:
        arena._force_constants = RotorForces(compile_xml(model_xml), DT).constants(implicit=False)
    reference = Reference(arena, model_xml, wind, seed)
    hover = arena.params.hover_thrust
    a, b = arena.data, reference.data
    accel = [arena.model.sensor_adr[arena.model.sensor(robot_prefix(r) + "body_linacc").id] + np.arange(3)
             for r in range(n_robots)]
    worst = dict.fromkeys(("position", "attitude", "velocity", "rates", "accelerometer", "thrusts"), 0.0)
    contacts, path, dv_bound, dx_bound, acceleration = 0, np.zeros(n_robots), 0.0, 0.0, 0.0
    a_max = np.max(arena.params.linear_drag) / arena.params.mass
    for k in range(int(round(seconds / DT))):
        if k % 5 == 0:
            commands = np.clip(hover + 0.0005 * rng.standard_normal((n_robots, 4)), 0.0, arena.params.thrust_max)
        arena.apply_rotor_thrusts(commands)
        before = a.qvel[arena._vel_idx]
        arena.step(1)
        change = np.linalg.norm(a.qvel[arena._vel_idx] - before, axis=1)
        path += change
        acceleration = max(acceleration, change.max() / DT)
        dv_bound = DT * a_max * path.max()
        dx_bound += DT * dv_bound
        reference.step(np.clip(commands, arena.params.thrust_min, arena.params.thrust_max))
        contacts += a.ncon + b.ncon
        for name, x, y in (("position", a.qpos[arena._pos_idx], b.qpos[arena._pos_idx]),
                           ("attitude", a.qpos[arena._quat_idx], b.qpos[arena._quat_idx]),
                           ("velocity", a.qvel[arena._vel_idx], b.qvel[arena._vel_idx]),
                           ("rates", a.qvel[arena._rate_idx], b.qvel[arena._rate_idx]),
                           ("accelerometer", a.sensordata[accel], b.sensordata[accel]),
                           ("thrusts", arena.rotor_thrusts(), b.act[reference.act])):
            worst[name] = max(worst[name], float(np.abs(x - y).max()))
    assert contacts == 0 and not arena.crashed().any()  # free flight throughout
    moved = np.abs(a.qpos[arena._quat_idx][:, 1:]).max()
    worst["dv_bound"], worst["dx_bound"], worst["acceleration"] = dv_bound, dx_bound, acceleration
    return worst, arena, moved


@pytest.mark.parametrize("xml", ["stock", "offset"])
def test_generalized_force_is_mujocos_qfrc_actuator(tmp_path, xml):
    """A random pose, velocity, thrusts and air velocity for 3 robots: forces.fleet_forces with the explicit
    drag (k = 0) gives MuJoCo's qfrc_actuator of the actuator model, and mj_applyFT's mapping of the same
    body-frame forces; with the implicit k, the translational acceleration M^-1 (f' + G) is
    (M - h D)^-1 (f + G) with MuJoCo's M and the drag actuators' D = moment^T diag(-b) moment."""
    model_xml = str(quadrotor.QUADROTOR_XML) if xml == "stock" else offset_sites(tmp_path)
    n = 3
    arena = Arena(n, model_xml=model_xml)
    reference = Reference(arena, model_xml)
    constants = RotorForces(compile_xml(model_xml), DT).constants(implicit=False)
    rng = np.random.default_rng(7)
    m, d = reference.model, reference.data
    for trial in range(20):
        quats = rng.standard_normal((n, 4))
        d.qpos[arena._quat_idx] = quats / np.linalg.norm(quats, axis=1, keepdims=True)
        d.qvel[:] = rng.standard_normal(m.nv)
        thrusts = rng.uniform(0.0, arena.params.thrust_max, (n, 4))
        air = rng.standard_normal((n, 3))
        d.act[reference.act] = thrusts
        d.ctrl[reference.drag] = air
        mujoco.mj_forward(m, d)
        ours = np.zeros(m.nv)
        fleet_forces(d.qpos, d.qvel, ours, arena._quat_idx, arena._dof_idx, thrusts, air, *constants)
        np.testing.assert_allclose(ours, d.qfrc_actuator, rtol=0, atol=1e-14)  # forces ~0.1 N, torques ~1e-3 N m
        assert np.abs(d.qfrc_actuator).max() > 0.05

        # mj_applyFT: each force at its site's world position, the reaction torques as torques
        rotor_pos, yaw, drag, imu_pos, _, _ = constants
        applied = np.zeros(m.nv)
        for r in range(n):
            body = arena._body_ids[r]
            R = d.xmat[body].reshape(3, 3)
            x = d.xpos[body]
            v_body = R.T @ d.qvel[arena._vel_idx[r]] + np.cross(d.qvel[arena._rate_idx[r]], imu_pos)
            for s, f, k in zip(rotor_pos, thrusts[r], yaw):
                mujoco.mj_applyFT(m, d, R @ [0, 0, f], R @ [0, 0, k * f], x + R @ s, body, applied)
            mujoco.mj_applyFT(m, d, R @ (drag * (air[r] - v_body)), np.zeros(3), x + R @ imu_pos, body, applied)
        np.testing.assert_allclose(ours, applied, rtol=0, atol=1e-14)

        # the implicit drag against MuJoCo's implicit step: (M - h D) qacc = f + qfrc_passive - qfrc_bias
        if xml == "stock":  # (exact for the drag at the CoM)
            implicit = RotorForces(compile_xml(model_xml), DT).constants()
            scaled = np.zeros(m.nv)
            fleet_forces(d.qpos, d.qvel, scaled, arena._quat_idx, arena._dof_idx, thrusts, air, *implicit)
            M = np.zeros((m.nv, m.nv))
            mujoco.mj_fullM(m, d, M)
            moment = np.zeros((m.nu, m.nv))  # the actuators' moment arms, sparse in mjData
            mujoco.mju_sparse2dense(moment, d.actuator_moment, d.moment_rownnz, d.moment_rowadr, d.moment_colind)
            b = m.actuator_biasprm[:, 2]  # dforce / dvelocity: -b for the drag actuators, 0 for the rotors
            D = moment.T @ np.diag(b) @ moment
            rhs = d.qfrc_actuator - d.qfrc_bias
            want = np.linalg.solve(M - DT * D, rhs)
            got = np.linalg.solve(M, scaled - d.qfrc_bias)
            trans = arena._vel_idx.ravel()  # the rotations may feel gyroscopic terms implicitfast drops: the same in both
            np.testing.assert_allclose(got[trans], want[trans], rtol=0, atol=1e-12)
            np.testing.assert_allclose(scaled[arena._rate_idx.ravel()], ours[arena._rate_idx.ravel()], rtol=0, atol=0)


@pytest.mark.parametrize("n_robots, windy", [(1, False), (3, True)])
def test_without_drag_the_flight_is_the_actuator_models(tmp_path, n_robots, windy):
    """Drag gain 0: the lag and the force mapping are exact, so 2 s of random commands (and wind, which
    then has no effect) fly the actuator model's flight to rounding, the accelerometer (cacc, which
    includes qfrc_applied) too."""
    wind = WindParams(mean=np.array([1.0, -0.5, 0.2]), gust_std=0.3) if windy else None
    worst, arena, moved = fly_both(no_drag(tmp_path), n_robots, 2.0, wind)
    assert moved > 0.05  # the random commands really turned the robots
    assert np.all(arena.params.linear_drag == 0)
    for name, bound in (("position", 1e-12), ("attitude", 1e-12), ("velocity", 1e-12), ("rates", 1e-11),
                        ("accelerometer", 1e-11), ("thrusts", 1e-15)):
        assert worst[name] < bound, (name, worst[name])


@pytest.mark.parametrize("n_robots, windy", [(1, False), (3, True)])
def test_with_drag_the_flight_is_the_actuator_models(n_robots, windy):
    """The stock model, 2 s of random commands (and gusty wind): the implicit drag flies MuJoCo's implicitfast
    flight to rounding (measured 2e-13 m, 3e-13 m/s); the accelerometer within k |a| of MuJoCo's (measured
    0.9-1.0 of that bound: 1.4e-3 m/s^2 at accelerations of 3 m/s^2)."""
    wind = WindParams(mean=np.array([1.0, -0.5, 0.2]), gust_std=0.3) if windy else None
    worst, arena, _ = fly_both(str(quadrotor.QUADROTOR_XML), n_robots, 2.0, wind)
    k = RotorForces(compile_xml(quadrotor.QUADROTOR_XML), DT).implicit.max()
    for name, bound in (("position", 1e-12), ("attitude", 1e-12), ("velocity", 1e-12), ("rates", 1e-11),
                        ("thrusts", 1e-15)):
        assert worst[name] < bound, (name, worst[name])
    assert 0.2 * k * worst["acceleration"] < worst["accelerometer"] < 1.05 * k * worst["acceleration"], worst


@pytest.mark.parametrize("n_robots, windy", [(1, False), (3, True)])
def test_the_explicit_drag_differs_by_the_implicit_scaling(n_robots, windy):
    """The explicit drag (k = 0), for the record of why forces.py takes it implicitly: velocities and
    positions within the bound of the module docstring (measured 0.62-0.73 of it: 0.5-0.65 mm and
    0.9-1.0 mm/s after 2 s of these commands, which tumble the robots to 2.5-2.8 m/s), attitudes, rates
    and thrusts to rounding (the drag acts at the CoM)."""
    wind = WindParams(mean=np.array([1.0, -0.5, 0.2]), gust_std=0.3) if windy else None
    worst, arena, _ = fly_both(str(quadrotor.QUADROTOR_XML), n_robots, 2.0, wind, implicit=False)
    assert worst["velocity"] < 1.05 * worst["dv_bound"], worst
    assert worst["position"] < 1.05 * worst["dx_bound"], worst
    assert worst["position"] > 0.2 * worst["dx_bound"]  # the bound is the difference's size, not loose
    assert worst["attitude"] < 1e-12 and worst["rates"] < 1e-11 and worst["thrusts"] < 1e-15, worst
