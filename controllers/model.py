"""casadi models of the quadrotor for the NMPC: collective thrust + body rates, and its hover linearisation.

State x (10,): position p (3,) world m, velocity v (3,) world m/s, quaternion q (4,) w,x,y,z body ->
world. Input u (4,): collective thrust T (N) along body z, body rates omega (3,) rad/s. The rates are
an input because an inner rate loop at the physics rate (controllers/inner.py) makes them follow
within a few tens of ms; DESIGN.md section 8 measured this model to track far better at 50 Hz than a
rotor-thrust model that ignores the 30 ms motor lag.

    p' = v
    v' = (T R(q) e3 - R(q) D R(q)^T v) / m - g e3          (D = diag(linear_drag), still air)
    q' = 1/2 q (x) (0, omega)

All constants come from a `QuadrotorParams` (read off the MJCF model).
"""

from __future__ import annotations

import casadi as ca
import numpy as np

__all__ = ["NX", "NU", "continuous_dynamics", "discrete_step", "hover_linearisation", "rotation"]

NX = 10
NU = 4


def rotation(q) -> ca.SX:
    """Rotation matrix body -> world (3, 3) of a quaternion (4,) w, x, y, z (casadi or numpy)."""
    w, x, y, z = q[0], q[1], q[2], q[3]
    return ca.vertcat(
        ca.horzcat(1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
        ca.horzcat(2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
        ca.horzcat(2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)),
    )


def continuous_dynamics(params) -> ca.Function:
    """f(x (10,), u (4,)) -> x' (10,) for the collective-thrust + body-rate model."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    v, q = x[3:6], x[6:10]
    thrust, omega = u[0], u[1:4]
    rot = rotation(q)
    drag = ca.diag(ca.DM(np.asarray(params.linear_drag, dtype=float)))
    accel = (thrust * rot[:, 2] - rot @ drag @ rot.T @ v) / params.mass - ca.vertcat(0, 0, params.gravity)
    qdot = 0.5 * ca.vertcat(
        -q[1] * omega[0] - q[2] * omega[1] - q[3] * omega[2],
        q[0] * omega[0] + q[2] * omega[2] - q[3] * omega[1],
        q[0] * omega[1] + q[3] * omega[0] - q[1] * omega[2],
        q[0] * omega[2] + q[1] * omega[1] - q[2] * omega[0],
    )
    return ca.Function("quadrotor_ode", [x, u], [ca.vertcat(v, accel, qdot)], ["x", "u"], ["xdot"])


def discrete_step(ode: ca.Function, dt: float, *, substeps: int = 1) -> ca.Function:
    """F(x, u) -> x after dt seconds with u held, by `substeps` classic RK4 steps."""
    nx, nu = ode.size1_in(0), ode.size1_in(1)
    x0 = ca.SX.sym("x", nx)
    u = ca.SX.sym("u", nu)
    h = dt / substeps
    x = x0
    for _ in range(substeps):
        k1 = ode(x, u)
        k2 = ode(x + h / 2 * k1, u)
        k3 = ode(x + h / 2 * k2, u)
        k4 = ode(x + h * k3, u)
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return ca.Function("rk4_step", [x0, u], [x], ["x", "u"], ["x_next"])


def hover_linearisation(params) -> tuple[np.ndarray, np.ndarray]:
    """The model linearised at hover, in reduced coordinates.

    Returns (A (9, 9), B (9, 4)) of the continuous-time system in the state (p, v, q_x, q_y, q_z)
    and input (T - m g, omega): the quaternion's w component is dropped because at hover it is
    constant to first order (keeping it would add an uncontrollable unit eigenvalue).
    """
    ode = continuous_dynamics(params)
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    jac = ca.Function("hover_jacobians", [x, u], [ca.jacobian(ode(x, u), x), ca.jacobian(ode(x, u), u)])
    x_hover = np.r_[np.zeros(6), 1.0, 0.0, 0.0, 0.0]
    u_hover = np.r_[params.mass * params.gravity, 0.0, 0.0, 0.0]
    a, b = (np.array(m) for m in jac(x_hover, u_hover))
    keep = [0, 1, 2, 3, 4, 5, 7, 8, 9]
    return a[np.ix_(keep, keep)], b[keep, :]
