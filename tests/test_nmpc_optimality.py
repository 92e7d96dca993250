"""The NMPC's transcription and solvers against known optima: discrete LQR, and solver against solver."""

from __future__ import annotations

import casadi as ca
import numpy as np
import pytest
import scipy.linalg
from mjtestbed.controllers.hpipm import StageQP
from mjtestbed.controllers.model import discrete_step, hover_linearisation
from mjtestbed.controllers.nmpc import NMPCConfig, build_problem, stage_references
from mjtestbed.controllers.ocp import SOLVERS, MultipleShootingOCP, OcpProblem

from mjtestbed.flight.sim import circle_reference
from mjtestbed.flight.world import quadrotor

CONFIG = NMPCConfig(jit=False)


@pytest.fixture(scope="module")
def params():
    return quadrotor.default_params()


@pytest.fixture(scope="module")
def lqr_problem(params):
    """The hover-linearised model in the NMPC's OCP machinery, with the DARE terminal cost."""
    a, b = hover_linearisation(params)
    nx, nu = b.shape
    x, u, y = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("y", nx + nu)
    ode = ca.Function("linear_ode", [x, u], [ca.mtimes(a, x) + ca.mtimes(b, u)])
    step = discrete_step(ode, CONFIG.dt)
    jac = ca.Function("step_jacobians", [x, u], [ca.jacobian(step(x, u), x), ca.jacobian(step(x, u), u)])
    a_d, b_d = (np.array(m) for m in jac(np.zeros(nx), np.zeros(nu)))  # RK4 of a linear ODE is linear
    c = CONFIG
    q = np.diag(np.r_[c.position_weight, c.velocity_weight, c.attitude_weight])
    r = np.diag(np.r_[c.thrust_weight, c.rate_weight])
    p = scipy.linalg.solve_discrete_are(a_d, b_d, q, r)
    k = np.linalg.solve(r + b_d.T @ p @ b_d, b_d.T @ p @ a_d)
    stage = ca.Function("stage", [x, u, y], [ca.vertcat(x - y[:nx], u - y[nx:])])
    terminal = ca.Function("terminal", [x, y], [x - y[:nx]])
    # The real input bounds, shifted to deviations from hover: inactive for the small offset below.
    lbu = np.r_[4 * params.thrust_min - params.mass * params.gravity, -np.asarray(c.rate_max)]
    ubu = np.r_[4 * params.thrust_max * c.thrust_headroom - params.mass * params.gravity, np.asarray(c.rate_max)]
    problem = OcpProblem(f"test-lqr|{params.mass}|{c.dt}|{c.horizon}", c.horizon, step, stage, terminal,
                         scipy.linalg.block_diag(q, r), p, lbu, ubu)
    return problem, a_d, b_d, k


@pytest.mark.parametrize("solver", SOLVERS)
def test_first_move_matches_discrete_lqr(solver, lqr_problem):
    problem, a_d, b_d, k = lqr_problem
    n, nx, nu = problem.horizon, problem.nx, problem.nu
    x0 = np.array([0.02, -0.015, 0.01, 0.01, 0.0, -0.01, 0.002, -0.001, 0.003])
    ocp = MultipleShootingOCP(problem, solver=solver, max_iter=100, tol=1e-10, jit=False)
    sol = ocp.solve(x0, np.zeros((n + 1, nx + nu)), X_guess=np.zeros((n + 1, nx)), U_guess=np.zeros((n, nu)))
    assert sol.status.ok, sol.return_status
    # No active constraints: every input strictly inside its bounds.
    assert np.all(sol.U > problem.lbu + 1e-3) and np.all(sol.U < problem.ubu - 1e-3)
    u_lqr = -k @ x0
    assert np.abs(u_lqr).max() > 1e-3  # the comparison is not between two zeros
    np.testing.assert_allclose(sol.U[0], u_lqr, rtol=1e-5, atol=1e-8 * np.abs(u_lqr).max())
    # With the DARE terminal cost the whole finite-horizon plan is the LQR closed loop.
    x = x0
    for i in range(n):
        np.testing.assert_allclose(sol.U[i], -k @ x, rtol=1e-4, atol=1e-6 * np.abs(u_lqr).max())
        x = a_d @ x + b_d @ (-k @ x)


@pytest.fixture(scope="module")
def nonlinear_case(params):
    """The real NMPC problem from a state 10 cm off a 1 m/s circle, tilted and yawed a little."""
    problem = build_problem(params, CONFIG)
    source = circle_reference(center=(1.0, 1.0, 1.0), radius=0.5, speed=1.0)
    times = np.arange(CONFIG.horizon + 1) * CONFIG.dt
    y = stage_references(params, source(0.0, times))
    tilt = np.array([np.cos(0.05), np.sin(0.05) * 0.6, np.sin(0.05) * 0.8, 0.0])
    x0 = np.r_[1.6, 0.05, 0.95, 0.1, 0.8, 0.05, tilt]
    X = np.tile(x0, (CONFIG.horizon + 1, 1))
    U = np.tile([params.mass * params.gravity, 0, 0, 0], (CONFIG.horizon, 1))
    return problem, x0, y, X, U


def _solve(problem, solver, x0, y, X, U, max_iter=100):
    ocp = MultipleShootingOCP(problem, solver=solver, max_iter=max_iter, tol=1e-9, jit=False)
    return ocp.solve(x0, y, X_guess=X, U_guess=U)


def test_fatrop_and_ipopt_agree_on_the_nonlinear_problem(nonlinear_case):
    problem, x0, y, X, U = nonlinear_case
    fatrop = _solve(problem, "fatrop", x0, y, X, U)
    ipopt = _solve(problem, "ipopt", x0, y, X, U)
    assert fatrop.status.ok and ipopt.status.ok, (fatrop.return_status, ipopt.return_status)
    assert fatrop.cost == pytest.approx(ipopt.cost, rel=1e-6)
    np.testing.assert_allclose(fatrop.U, ipopt.U, atol=1e-5)
    np.testing.assert_allclose(fatrop.X, ipopt.X, atol=1e-6)
    # The plan is dynamically consistent with the model and flies towards the circle.
    assert np.linalg.norm(ipopt.X[-1, :3] - y[-1, :3]) < np.linalg.norm(x0[:3] - y[0, :3])


def test_iterated_gauss_newton_rti_converges_to_the_same_optimum(nonlinear_case):
    problem, x0, y, X, U = nonlinear_case
    ipopt = _solve(problem, "ipopt", x0, y, X, U)
    rti = _solve(problem, "rti", x0, y, X, U, max_iter=40)  # 40 RTI steps = Gauss-Newton SQP
    assert rti.status.ok
    # to HPIPM's accuracy in its fastest mode (the rates sit on their bounds here: |u| up to 6);
    # measured 5e-6 since the QP has no artificial state bounds (it was 7e-5 through casadi's interface)
    np.testing.assert_allclose(rti.U, ipopt.U, atol=5e-5)
    assert rti.cost == pytest.approx(ipopt.cost, rel=1e-6)


def test_forced_iteration_limit_is_reported_as_failure(nonlinear_case):
    problem, x0, y, X, U = nonlinear_case
    for solver in ("fatrop", "rti"):
        sol = _solve(problem, solver, x0, y, X, U, max_iter=0)
        assert not sol.status.ok
        assert sol.status.code == "max_iter"


def _random_stage_qp(rng, qp: StageQP, bound: float):
    """Fill qp with a random convex OCP QP; returns it dense (h, g, a, b, is_input) in the variables
    z = (u_0, x_1, u_1, ..., x_N) (x_0 = 0 is eliminated), with the index of each u_k and x_k."""
    n, nx, nu = qp.horizon, qp.nx, qp.nu
    u_at = [np.arange(nu)] + [nu + (k - 1) * (nx + nu) + nx + np.arange(nu) for k in range(1, n)]
    x_at = [None] + [nu + (k - 1) * (nx + nu) + np.arange(nx) for k in range(1, n + 1)]
    size = n * (nx + nu)
    h, g, a, b = np.zeros((size, size)), np.zeros(size), np.zeros((n * nx, size)), np.zeros(n * nx)
    for k in range(n + 1):
        m = rng.normal(size=(nu + nx, nu + nx))
        hessian = m @ m.T + 0.1 * np.eye(nu + nx)  # [R S; S^T Q], S (nu, nx)
        R, S, Q = hessian[:nu, :nu], hessian[:nu, nu:], hessian[nu:, nu:]
        r, q = rng.normal(size=nu), rng.normal(size=nx)
        qp.R[k], qp.S[k], qp.Q[k], qp.r[k], qp.q[k] = R, S.T, Q, r, q  # column-major: the transposes
        if k < n:
            h[np.ix_(u_at[k], u_at[k])], g[u_at[k]] = R, r
        if k > 0:
            h[np.ix_(x_at[k], x_at[k])], g[x_at[k]] = Q, q
        if 0 < k < n:
            h[np.ix_(u_at[k], x_at[k])], h[np.ix_(x_at[k], u_at[k])] = S, S.T
    for k in range(n):
        A, B, gap = 0.5 * rng.normal(size=(nx, nx)), rng.normal(size=(nx, nu)), rng.normal(size=nx)
        qp.A[k], qp.B[k], qp.b[k] = A.T, B.T, gap
        rows = slice(k * nx, (k + 1) * nx)
        a[rows, x_at[k + 1]], a[rows, u_at[k]], b[rows] = np.eye(nx), -B, gap
        if k > 0:
            a[rows, x_at[k]] = -A
    qp.lbu[:], qp.ubu[:] = -bound, bound
    solution = lambda: np.concatenate([qp.step[0, nx:]] + [qp.step[k] for k in range(1, n + 1)])[:size]  # noqa: E731
    is_input = np.zeros(size, dtype=bool)
    is_input[np.concatenate(u_at)] = True
    return h, g, a, b, is_input, solution


def test_stage_qp_solves_the_ocp_qp_exactly_or_by_interior_point():
    rng = np.random.default_rng(3)
    qp = StageQP(4, 3, 2)
    # Wide bounds: the unbounded minimiser (one Riccati recursion, no iteration) is the solution.
    h, g, a, b, _, solution = _random_stage_qp(rng, qp, bound=1e3)
    assert qp.solve() == ("success", 0)
    kkt = np.block([[h, a.T], [a, np.zeros((len(a), len(a)))]])
    np.testing.assert_allclose(solution(), np.linalg.solve(kkt, np.r_[-g, b])[: len(g)], atol=1e-9)
    # Tight bounds: the interior-point solve, checked against casadi's active-set qrqp.
    h, g, a, b, is_input, solution = _random_stage_qp(rng, qp, bound=0.2)
    status, iterations = qp.solve()
    assert status == "success" and iterations > 0
    reference = ca.conic("reference", "qrqp", {"h": ca.Sparsity.dense(*h.shape), "a": ca.Sparsity.dense(*a.shape)},
                         {"print_iter": False, "print_header": False, "print_info": False})
    expected = np.array(reference(h=h, g=g, a=a, lba=b, uba=b, lbx=np.where(is_input, -0.2, -np.inf),
                                  ubx=np.where(is_input, 0.2, np.inf))["x"]).reshape(-1)
    assert np.abs(expected[is_input]).max() == pytest.approx(0.2)  # some bound is active
    np.testing.assert_allclose(solution(), expected, atol=1e-6)
