"""The NMPC's per-period array work as compiled kernels: the one definition of their arithmetic.

Why: per control period a fleet's NMPC turns the references into stage references, the measured
states into state vectors and the last plans into warm starts (controllers/nmpc.py). In numpy that
is some 40 calls on arrays of a few hundred numbers, each costing microseconds of call overhead, ~11
us per robot and period at N = 16; a kernel does each in one call.

The numbers are those the numpy formulation gave (tests/test_nmpc_kernels.py keeps that formulation
as the reference, bit for bit): each element's operations in the same order, no fast-math, and the
row sums of squares in np.einsum("ij,ij->i")'s order, which the test holds them to as well: its
two-lane loop adds the even terms and the odd terms apart, then the two, so
(a0^2 + a2^2) + a1^2 for three terms and (a0^2 + a2^2) + (a1^2 + a3^2) for four.

Division as numpy's (error_model="numpy": x / 0 is an infinity or NaN, not an exception).
Imported lazily by nmpc.py (numba stays off the CLI's start-up path); compiled on first use and
cached (`cache=True`).
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True, inline="always", error_model="numpy")
def _squares3(x, y, z):
    """x^2 + y^2 + z^2 in np.einsum's order."""
    return (x * x + z * z) + y * y


@numba.njit(cache=True, inline="always", error_model="numpy")
def _squares4(w, x, y, z):
    """w^2 + x^2 + y^2 + z^2 in np.einsum's order."""
    return (w * w + y * y) + (x * x + z * z)


@numba.njit(cache=True, inline="always", error_model="numpy")
def _zero_yaw_attitude(fx, fy, fz, norm, out):
    """out[0:4] = the shortest rotation taking e3 to b3 = f / norm (|f| = norm): (1 + b3_z, -b3_y, b3_x, 0)
    normalised (flat_attitudes at zero yaw)."""
    b3x, b3y, b3z = fx / norm, fy / norm, fz / norm
    tilt_w, tilt_x, tilt_y = 1.0 + b3z, -b3y, b3x
    scale = 1.0 / math.sqrt(tilt_w * tilt_w + tilt_x * tilt_x + tilt_y * tilt_y)
    out[0], out[1], out[2], out[3] = scale * tilt_w, scale * tilt_x, scale * tilt_y, 0.0


@numba.njit(cache=True, error_model="numpy")
def zero_yaw_attitudes(thrust, out):
    """`_zero_yaw_attitude` of every thrust vector (n, 3) into out (n, 4)."""
    for r in range(thrust.shape[0]):
        fx, fy, fz = thrust[r, 0], thrust[r, 1], thrust[r, 2]
        _zero_yaw_attitude(fx, fy, fz, math.sqrt(_squares3(fx, fy, fz)), out[r])


@numba.njit(cache=True, error_model="numpy")
def reference_rows(position, velocity, acceleration, drag, mass, weight, least_lift, attitudes, out, force):
    """Stage references of R samples: position, velocity (R, 3) and acceleration (R, 3) or (0, 3) (none).

    out (R, 14) gets [p, v, q_ref, T_ref, 0, 0, 0] (q_ref only with `attitudes`: the zero-yaw attitude,
    `_zero_yaw_attitude`), force (R, 3) the thrust vector f = D v + m a + m g e3 with its z at least
    least_lift (= 0.1 m g; a NaN z stays NaN, as np.maximum keeps it); weight = m g; T_ref = |f|."""
    accelerated = acceleration.shape[0] > 0
    for r in range(position.shape[0]):
        row, f = out[r], force[r]
        for i in range(3):
            row[i] = position[r, i]
            row[3 + i] = velocity[r, i]
            f[i] = drag[i] * velocity[r, i]
            if accelerated:
                f[i] += mass * acceleration[r, i]
        lift = f[2] + weight
        f[2] = lift if (lift >= least_lift or lift != lift) else least_lift
        norm = math.sqrt(_squares3(f[0], f[1], f[2]))
        if attitudes:
            _zero_yaw_attitude(f[0], f[1], f[2], norm, row[6:10])
        else:
            row[6] = row[7] = row[8] = row[9] = 0.0
        row[10] = norm
        row[11] = row[12] = row[13] = 0.0


@numba.njit(cache=True, error_model="numpy")
def state_rows(position, velocity, quaternion, out):
    """The OCP's state vectors out (n, 10) [p, v, q] of n states (n, 3), (n, 3), (n, 4): q scaled to unit
    norm with w >= 0 (sign -1 when w < 0 or NaN), its squared norm summed ((w^2 + x^2) + y^2) + z^2; a
    zero or NaN norm gives NaN."""
    for r in range(position.shape[0]):
        row = out[r]
        for i in range(3):
            row[i] = position[r, i]
            row[3 + i] = velocity[r, i]
        w, x, y, z = quaternion[r, 0], quaternion[r, 1], quaternion[r, 2], quaternion[r, 3]
        norm = math.sqrt(((w * w + x * x) + y * y) + z * z)
        scale = ((1.0 if w >= 0 else -1.0) / norm) if norm > 0 else np.nan
        row[6], row[7], row[8], row[9] = w * scale, x * scale, y * scale, z * scale


@numba.njit(cache=True, error_model="numpy")
def shifted_rows(X, U, below, above, weight, u_index, X_out, U_out):
    """Plans X (n, N+1, nx), U (n, N, nu) advanced along one shift table (NMPCController._shift_table):
    X_out[:, k] = X[:, below_k] + weight_k (X[:, above_k] - X[:, below_k]) with the quaternions
    X_out[..., 6:10] divided by their norm, U_out[:, k] = U[:, u_index_k]."""
    for r in range(X.shape[0]):
        for k in range(X_out.shape[1]):
            lo, hi, t = below[k], above[k], weight[k]
            for j in range(X.shape[2]):
                start = X[r, lo, j]
                X_out[r, k, j] = start + t * (X[r, hi, j] - start)
            norm = math.sqrt(_squares4(X_out[r, k, 6], X_out[r, k, 7], X_out[r, k, 8], X_out[r, k, 9]))
            for j in range(6, 10):
                X_out[r, k, j] = X_out[r, k, j] / norm
        for k in range(U_out.shape[1]):
            for j in range(U.shape[2]):
                U_out[r, k, j] = U[r, u_index[k], j]
