"""The rotors layout's forces as generalized forces: rotor thrusts, yaw reaction torques and linear drag
written to `mjData.qfrc_applied` by our code before each `mj_step`, the motor lag run in code.

Why not MuJoCo's actuators: for a site transmission MuJoCo computes the site's Jacobian over all
nv = 6 N degrees of freedom, so the 7 actuators of each of N robots cost O(N^2) in `mj_transmission`
(47% of the step at N = 16, 58% at N = 32; `mjtestbed bench mujoco-stages`). These kernels are the one
definition of that arithmetic: `Arena.step` (Python) and the compiled per-physics-step loop
(flight/stepping.py `fly_steps`) both call them, so both give the same bits.

The mapping, from MuJoCo's free-joint Jacobian: qvel[0:3] is the body origin's world-frame velocity,
qvel[3:6] the body-frame angular velocity w, and the Jacobian of a point p = x + R s of the body is
jacp = [I, -R [s]x] (rotational dof i moves p by (R e_i) x (R s)), jacr = [0, R]. A body-frame force F at
s and a body-frame torque T give qfrc = jacp^T R F + jacr^T R T:

    qfrc[0:3] = R F,    qfrc[3:6] = T + s x F,

summed over the forces. Here: rotor i pushes f_i along body z at its site s_i, with the reaction torque
k_i f_i about body z (k_i the gear's 6th entry, signed by the spin); drag d = b * (air - v_imu) along
the body axes at the imu site s_imu, with v_imu = R^T v + w x s_imu the site's body-frame velocity
(MuJoCo's `actuator_velocity` of the drag actuators) and `air` the wind in the body frame.
tests/test_applied_forces.py checks this against MuJoCo's own actuator model (qfrc_actuator).

The lag: MuJoCo's filterexact with actearly="false": the force of step k is that of act_k, then
act_{k+1} = act_k + (ctrl_k - act_k) (1 - exp(-dt / tau)).

The drag's velocity term, implicit as MuJoCo's implicitfast integrator took it: with the drag actuators,
MuJoCo's step was v_{k+1} = v_k + h (M - h D)^-1 f, D = -R diag(b) R^T on the translational dofs (the
drag's -b v), so every translational acceleration (thrust, drag and gravity alike) was scaled by
m / (m + h b_i) along body axis i: 4.6e-4 less at h = 2 ms (b = 6.3e-3 N s/m, m = 27 g). An explicit
drag (a known force during the step) flies a different flight by that much (measured: 0.5 mm after 2 s
of tumbling commands), and the path shaping amplifies it: tests/test_life_long.py's changing field
ended with a negative flown margin in 6 of 12 runs (seeds and 1e-9 perturbations), against 0 of 11
with the actuators and 1 of 5 of those 6 with this implicit form (BENCHMARKS.md). So the force written
is f' = f - k (f + G), k_i = h b_i / (m + h b_i), G the weight in the body frame: M^-1 (f' + G) is
MuJoCo's implicit acceleration, and the flight is the actuator
model's to ~1e-13 m (tests/test_applied_forces.py). Exact for the drag at the CoM (imu at the body
origin: then D does not couple into the rotation) and no contact force (the implicit scaling of a contact
is not reproduced; a robot touching anything counts as crashed). What differs: the accelerometer, which
reads M^-1 (f' + G) where MuJoCo's read the explicit M^-1 (f + G): by k |a| (a the net acceleration;
4.6e-4 of it, ~5e-5 m/s^2 in hover-class flight).

Compiled on first use and cached (`cache=True`).
"""

from __future__ import annotations

import numba
import numpy as np


@numba.njit(cache=True)
def robot_forces(qpos, qvel, qfrc, quat_idx, dof_idx, thrusts, air, rotor_pos, yaw, drag, imu_pos, implicit, weight):
    """Writes one robot's generalized force to qfrc[dof_idx] (6,) from its pose and velocity (qpos at
    quat_idx (4,), qvel at dof_idx), its rotors' thrusts (4,) N, its body-frame air velocity (3,) m/s, and
    the constants: rotor sites' positions (4, 3) m, signed yaw coefficients (4,) m, drag gains (3,)
    N/(m/s), the imu site's position (3,) m (all in the body frame), the implicit drag's k (3,) (0: the
    explicit force, the actuators' qfrc_actuator) and the weight m g, N."""
    qw, qx, qy, qz = qpos[quat_idx[0]], qpos[quat_idx[1]], qpos[quat_idx[2]], qpos[quat_idx[3]]
    vx, vy, vz = qvel[dof_idx[0]], qvel[dof_idx[1]], qvel[dof_idx[2]]
    wx, wy, wz = qvel[dof_idx[3]], qvel[dof_idx[4]], qvel[dof_idx[5]]
    # the body-frame velocity R^T v: v + w t + u x t, t = 2 u x v, u = -q_vec
    ux, uy, uz = -qx, -qy, -qz
    tx = 2.0 * (uy * vz - uz * vy)
    ty = 2.0 * (uz * vx - ux * vz)
    tz = 2.0 * (ux * vy - uy * vx)
    bx = vx + qw * tx + (uy * tz - uz * ty)
    by = vy + qw * ty + (uz * tx - ux * tz)
    bz = vz + qw * tz + (ux * ty - uy * tx)
    # the imu site's velocity, and the drag: gain * air + bias * velocity, bias = -gain (the actuators' affine form)
    sx, sy, sz = imu_pos[0], imu_pos[1], imu_pos[2]
    fx = drag[0] * air[0] - drag[0] * (bx + (wy * sz - wz * sy))
    fy = drag[1] * air[1] - drag[1] * (by + (wz * sx - wx * sz))
    fz = drag[2] * air[2] - drag[2] * (bz + (wx * sy - wy * sx))
    # torques about the body origin: s_imu x drag, each rotor's s x (0, 0, f) and its reaction torque k f
    mx = sy * fz - sz * fy
    my = sz * fx - sx * fz
    mz = sx * fy - sy * fx
    thrust = 0.0
    for i in range(4):
        f = thrusts[i]
        thrust += f
        mx += rotor_pos[i, 1] * f
        my -= rotor_pos[i, 0] * f
        mz += yaw[i] * f
    fz += thrust
    # the implicit drag: f' = f - k (f + G), G = R^T (0, 0, -m g) the weight in the body frame
    gz = -weight
    tx = 2.0 * (uy * gz)
    ty = -2.0 * (ux * gz)
    gx = qw * tx - uz * ty
    gy = qw * ty + uz * tx
    gz = gz + (ux * ty - uy * tx)
    fx -= implicit[0] * (fx + gx)
    fy -= implicit[1] * (fy + gy)
    fz -= implicit[2] * (fz + gz)
    # the world-frame force R F: u = +q_vec
    tx = 2.0 * (qy * fz - qz * fy)
    ty = 2.0 * (qz * fx - qx * fz)
    tz = 2.0 * (qx * fy - qy * fx)
    qfrc[dof_idx[0]] = fx + qw * tx + (qy * tz - qz * ty)
    qfrc[dof_idx[1]] = fy + qw * ty + (qz * tx - qx * tz)
    qfrc[dof_idx[2]] = fz + qw * tz + (qx * ty - qy * tx)
    qfrc[dof_idx[3]] = mx
    qfrc[dof_idx[4]] = my
    qfrc[dof_idx[5]] = mz


@numba.njit(cache=True)
def fleet_forces(qpos, qvel, qfrc, quat_idx, dof_idx, thrusts, air, rotor_pos, yaw, drag, imu_pos, implicit, weight):
    """`robot_forces` for every robot: quat_idx (N, 4), dof_idx (N, 6), thrusts (N, 4), air (N, 3)."""
    for r in range(quat_idx.shape[0]):
        robot_forces(qpos, qvel, qfrc, quat_idx[r], dof_idx[r], thrusts[r], air[r], rotor_pos, yaw, drag, imu_pos,
                     implicit, weight)


@numba.njit(cache=True)
def advance_rotors(thrusts, commands, lag):
    """One step of every rotor's lag in place: thrusts (N, 4) += (commands - thrusts) * lag, lag = 1 - exp(-dt/tau)."""
    for r in range(thrusts.shape[0]):
        for i in range(4):
            thrusts[r, i] += (commands[r, i] - thrusts[r, i]) * lag


class RotorForces:
    """A rotors-layout robot's constants for `robot_forces`, read off the robot's MJCF actuators (the
    compiled robot file alone, names without prefix): rotor site positions, signed yaw gears, drag gains,
    the imu site's position, and the lag per step of `physics_dt` (1 - exp(-dt/tau) for filterexact, dt/tau
    for filter, as MuJoCo integrates them)."""

    def __init__(self, model, physics_dt: float):
        import mujoco

        from mjtestbed.errors import ModelError
        from mjtestbed.flight.world import quadrotor

        params = quadrotor.read_params(model)  # checks the layout (ModelError otherwise)
        site = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, name)  # noqa: E731
        actuator = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, name)  # noqa: E731
        sites = [site(name) for name in (*quadrotor.ROTOR_SITES, quadrotor.IMU_SITE)]
        for s in sites:
            if not np.allclose(model.site_quat[s], [1, 0, 0, 0], atol=1e-12):
                raise ModelError(f"site {model.site(s).name!r}: must have the body's axes (no rotation)")
        thrusts = [actuator(a) for a in quadrotor.THRUST_ACTUATORS]
        for a in thrusts:
            if (model.actuator_gaintype[a] != int(mujoco.mjtGain.mjGAIN_FIXED) or model.actuator_gainprm[a, 0] != 1.0
                    or model.actuator_biastype[a] != int(mujoco.mjtBias.mjBIAS_NONE) or model.actuator_actearly[a]):
                raise ModelError(f"actuator {model.actuator(a).name!r}: must be force = act (gain 1, no bias, "
                                 f"actearly false)")
        exact = model.actuator_dyntype[thrusts[0]] == int(mujoco.mjtDyn.mjDYN_FILTEREXACT)
        self.params = params
        self.rotor_pos = np.ascontiguousarray(model.site_pos[sites[:4]], dtype=float)
        self.yaw = np.ascontiguousarray(model.actuator_gear[thrusts, 5])
        self.drag = np.ascontiguousarray(model.actuator_gainprm[[actuator(a) for a in quadrotor.DRAG_ACTUATORS], 0])
        self.imu_pos = np.ascontiguousarray(model.site_pos[sites[4]], dtype=float)
        tau = params.motor_time_constant  # filterexact integrates exactly, filter with Euler (MuJoCo's)
        self.lag = float(1.0 - np.exp(-physics_dt / tau)) if exact else float(physics_dt / tau)
        self.implicit = np.ascontiguousarray(physics_dt * self.drag / (params.mass + physics_dt * self.drag))
        self.weight = float(params.mass * params.gravity)

    def constants(self, *, implicit: bool = True) -> tuple:
        """(rotor_pos, yaw, drag, imu_pos, implicit k, weight): the constant arguments of `robot_forces`;
        implicit=False: k = 0, the explicit force (= the actuators' qfrc_actuator)."""
        k = self.implicit if implicit else np.zeros(3)
        return self.rotor_pos, self.yaw, self.drag, self.imu_pos, k, self.weight
