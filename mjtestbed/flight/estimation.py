"""The on-board estimator's per-period arithmetic (realism.StateEstimator), compiled: one call per period.

`StateEstimator.predict` integrates a control period's S IMU samples of N robots into S history
entries, and `correct` spreads a delayed fix over the history since it was taken (realism.py says
why, with the math). In numpy that is some 40 small array operations per call; here it is one loop
over steps and robots, and StateEstimator calls these (the one definition). `update` is a whole
period of the physics fleet's estimator in one call (16 robots: the Python around predict, the fixes'
delivery and correct cost more than their arithmetic); it calls the same two.

The order of every sum is written down, as the numpy version's BLAS and einsum calls did it on this
machine for two robots (so the default run's numbers did not move): a quaternion product or
rotation matrix is the fused multiply-add chain over the 16 products q_a q_b in index order 4a + b
against the structure tensors (realism._HAMILTON_16, _ROTATION_16); R v is
fma(R_i2, v_2, fma(R_i0, v_0, R_i1 v_1)); |q|^2 is (q_0^2 + q_2^2) + (q_1^2 + q_3^2).
"""

from __future__ import annotations

import math

import numba
import numpy as np

from mjtestbed.controllers.kernels import fma


@numba.njit(cache=True)
def _product(a, b, tensor, out):
    """out (m,) = sum_k (a_i b_j) tensor[k, c], k = 4 i + j, as a chain of FMAs in k order; m = 4 (a
    quaternion product) or 9 (a rotation matrix). The m chains advance together, k outermost, in
    locals: each output's operations and their order are those of its own chain, but the m independent
    FMAs of a k overlap in the pipeline instead of one chain's latency after the other's."""
    ab = a[0] * b[0]
    s0, s1, s2, s3 = ab * tensor[0, 0], ab * tensor[0, 1], ab * tensor[0, 2], ab * tensor[0, 3]
    if tensor.shape[1] == 4:
        for k in range(1, 16):
            ab = a[k // 4] * b[k % 4]
            s0, s1 = fma(ab, tensor[k, 0], s0), fma(ab, tensor[k, 1], s1)
            s2, s3 = fma(ab, tensor[k, 2], s2), fma(ab, tensor[k, 3], s3)
        out[0], out[1], out[2], out[3] = s0, s1, s2, s3
        return
    s4, s5, s6, s7, s8 = ab * tensor[0, 4], ab * tensor[0, 5], ab * tensor[0, 6], ab * tensor[0, 7], ab * tensor[0, 8]
    for k in range(1, 16):
        ab = a[k // 4] * b[k % 4]
        s0, s1, s2 = fma(ab, tensor[k, 0], s0), fma(ab, tensor[k, 1], s1), fma(ab, tensor[k, 2], s2)
        s3, s4, s5 = fma(ab, tensor[k, 3], s3), fma(ab, tensor[k, 4], s4), fma(ab, tensor[k, 5], s5)
        s6, s7, s8 = fma(ab, tensor[k, 6], s6), fma(ab, tensor[k, 7], s7), fma(ab, tensor[k, 8], s8)
    out[0], out[1], out[2], out[3], out[4], out[5], out[6], out[7], out[8] = s0, s1, s2, s3, s4, s5, s6, s7, s8


@numba.njit(cache=True)
def _small_rotation(theta, out):
    """out (4,) = the unit quaternion (1, theta / 2) / norm of a small rotation vector theta (3,)."""
    out[0] = 1.0
    out[1] = 0.5 * theta[0]
    out[2] = 0.5 * theta[1]
    out[3] = 0.5 * theta[2]
    norm = math.sqrt((out[0] * out[0] + out[2] * out[2]) + (out[1] * out[1] + out[3] * out[3]))
    for i in range(4):
        out[i] /= norm


@numba.njit(cache=True)
def predict(p, v, q, end, rates, accel, dt, accel_bias, gravity, hamilton, rotation):
    """Write history rows [end, end + S) of p, v (rows, N, 3) and q (rows, N, 4) from the rates (S, N, 3)
    flown on and the specific forces (S, N, 3) measured over each step (StateEstimator.predict)."""
    steps, n = rates.shape[0], rates.shape[1]
    theta = np.zeros(3)
    half = np.empty(3)
    small = np.empty(4)
    attitude = np.empty(4)
    outer = np.empty(4)
    R = np.empty(9)
    force = np.empty(3)
    for r in range(n):
        for i in range(3):
            theta[i] = 0.0
        start = q[end - 1, r].copy()
        dv_sum = np.zeros(3)
        dp_sum = np.zeros(3)
        for k in range(steps):
            for i in range(3):
                dtheta = rates[k, r, i] * dt
                theta[i] = dtheta if k == 0 else theta[i] + dtheta  # the rotation since the period's start
                half[i] = theta[i] - 0.5 * dtheta
            _small_rotation(half, small)  # the attitude at the step's middle rotates its specific force
            _product(start, small, hamilton, attitude)
            _product(attitude, attitude, rotation, R)
            for i in range(3):
                f = fma(R[3 * i + 2], accel[k, r, 2], fma(R[3 * i], accel[k, r, 0], R[3 * i + 1] * accel[k, r, 1]))
                force[i] = (f - (accel_bias[r, i] + gravity[i])) * dt  # the step's velocity change
            for i in range(3):
                dv_sum[i] = force[i] if k == 0 else dv_sum[i] + force[i]
                v[end + k, r, i] = dv_sum[i] + v[end - 1, r, i]
                mean = (force[i] * -0.5 + v[end + k, r, i]) * dt  # the mean velocity over the step, times dt
                dp_sum[i] = mean if k == 0 else dp_sum[i] + mean
                p[end + k, r, i] = dp_sum[i] + p[end - 1, r, i]
            _small_rotation(theta, small)
            _product(start, small, hamilton, outer)
            for i in range(4):
                q[end + k, r, i] = outer[i]


@numba.njit(cache=True)
def correct(p, v, q, end, age, position, attitude, attitude_noise, cp, cv, cq, kp_bias, kq_bias,
            accel_bias, gyro_bias, hamilton, conjugate):
    """Apply a fix taken `age` steps ago to history row end - 1 - age and, through the transition
    coefficients cp, cv, cq (L,), to every later row (StateEstimator.correct)."""
    n = position.shape[0]
    i0 = end - 1 - age
    y = np.empty(3)
    estimate = np.empty(4)
    error = np.empty(4)
    rotation_error = np.empty(3)
    small = np.empty(4)
    corrected = np.empty(4)
    for r in range(n):
        for i in range(3):
            y[i] = position[r, i] - p[i0, r, i]
        for j in range(age + 1):
            for i in range(3):
                p[i0 + j, r, i] += cp[j] * y[i]
                v[i0 + j, r, i] += cv[j] * y[i]
        for i in range(3):
            accel_bias[r, i] += kp_bias * y[i]
        for i in range(4):
            estimate[i] = q[i0, r, i] * conjugate[i]
        _product(estimate, attitude[r], hamilton, error)
        sign = -1.0 if error[0] < 0 else 1.0
        for i in range(3):  # body frame, estimate -> fix, plus the measurement's own error
            rotation_error[i] = 2.0 * error[1 + i] * sign + attitude_noise[r, i]
        for j in range(age + 1):
            for i in range(3):
                y[i] = cq[j] * rotation_error[i]
            _small_rotation(y, small)
            _product(q[i0 + j, r], small, hamilton, corrected)
            for i in range(4):
                q[i0 + j, r, i] = corrected[i]
        for i in range(3):
            gyro_bias[r, i] += kq_bias * rotation_error[i]


@numba.njit(cache=True)
def rate_offsets(noise, std, gyro_bias, estimated_bias, out):
    """out (S, N, 3) = std * noise + (gyro_bias - estimated_bias): the gyro error of each step of a period
    on top of the true rate (PhysicsFleet._rate_offsets); noise (N, 3 S) each robot's draws in (step, axis)
    order."""
    for k in range(out.shape[0]):
        for r in range(out.shape[1]):
            for i in range(3):
                out[k, r, i] = noise[r, 3 * k + i] * std + (gyro_bias[r, i] - estimated_bias[r, i])


@numba.njit(cache=True)
def update(p, v, q, end, rates, imu, sensor_bias, accel_noise, accel_std, dt, accel_bias, gravity, hamilton,
           rotation, step, count, taken, positions, quaternions, fix_noise, position_std, attitude_std, cp, cv, cq,
           kp_bias, kq_bias, gyro_bias, conjugate, out_p, out_v, out_q):
    """One control period of the estimator (StateEstimator.update), all robots in one call.

    The measured specific force of step k is the accelerometer sample imu[k, :, 3:] plus its bias and
    accel_std * accel_noise (each robot's (N, 3 S) draws in (step, axis) order); `predict` integrates it
    with the rates flown on. Then the first `count` pending fixes (taken[j] the step, positions[j] /
    quaternions[j] the true pose), measured with position_std / attitude_std times fix_noise (N, 6 count,
    in (fix, axis) order) are applied oldest first by `correct`.
    out_p, out_v, out_q get the current estimate. Every element is the arithmetic of the numpy formulation
    (sum, product and order), so the numbers are those of predict and correct called one by one."""
    steps, n = rates.shape[0], rates.shape[1]
    accel = np.empty((steps, n, 3))
    for k in range(steps):
        for r in range(n):
            for i in range(3):
                accel[k, r, i] = (imu[k, r, 3 + i] + sensor_bias[r, i]) + accel_noise[r, 3 * k + i] * accel_std
    predict(p, v, q, end, rates, accel, dt, accel_bias, gravity, hamilton, rotation)
    end += steps
    measured = np.empty((n, 3))
    attitude_noise = np.empty((n, 3))
    for j in range(count):
        for r in range(n):
            for i in range(3):
                measured[r, i] = positions[j, r, i] + position_std * fix_noise[r, 6 * j + i]
                attitude_noise[r, i] = attitude_std * fix_noise[r, 6 * j + 3 + i]
        correct(p, v, q, end, step - taken[j], measured, quaternions[j], attitude_noise, cp, cv, cq, kp_bias,
                kq_bias, accel_bias, gyro_bias, hamilton, conjugate)
    for r in range(n):
        for i in range(3):
            out_p[r, i] = p[end - 1, r, i]
            out_v[r, i] = v[end - 1, r, i]
        for i in range(4):
            out_q[r, i] = q[end - 1, r, i]
