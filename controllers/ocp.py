"""A multiple-shooting optimal control problem, compiled once per process, solved by fatrop, ipopt or SQP-RTI.

    minimise   sum_{k<N} 1/2 r(x_k, u_k, y_k)^T W r(...) + 1/2 r_N(x_N, y_N)^T W_N r_N(...)
    subject to x_{k+1} - F(x_k, u_k) = 0,   x_0 = x_init,   lbu <= u_k <= ubu

F is one RK4 step of the model, y_k the reference of stage k (a parameter). The decision vector is
interleaved per stage (x_0, u_0, x_1, u_1, ..., x_N) and each gap is written x_next - F: fatrop's
structure detection needs both. x_init enters as equal bounds on x_0 (no extra constraint rows), so
HPIPM gets the plain stage structure N/nx/nu with ng = 0.

Solvers (`SOLVERS`):
  * "rti": our real-time iteration (controllers/rti.py): one Gauss-Newton SQP step per call
    (constant-structure Hessian J_r^T W J_r, no line search, full step from the shifted plan), the
    QP solved by HPIPM on the stage structure (called directly: controllers/hpipm.py). The QP data
    come from small per-stage SX functions mapped over the horizon, generated as C and compiled with
    gcc -O3 (cached on disk), so a call costs one compiled evaluation plus one HPIPM solve; a fleet's
    controllers (one shared RealTimeIteration) step all robots in one compiled call instead
    (controllers/fleet_rti.py, used by NMPCController.update_many);
  * "sqpmethod": casadi's `sqpmethod` doing the same (max_iter 1, the Gauss-Newton Hessian given as
    `hess_lag`, HPIPM as qpsol, no line search) on the flat SX NLP;
  * "fatrop": interior point on the OCP structure (Riccati), exact Hessian;
  * "ipopt": the general interior-point reference (MUMPS), exact Hessian.

Compilation: every solver is built once per process for each (problem key, options) and kept in
`_CACHE`. With `jit=True`, "rti" compiles its functions into a shared library in a user cache
directory (`cache_dir()`; controllers/rti.py). The nlpsol solvers run un-jitted: casadi's `jit` of
the flat NLP was measured at ~6 min of gcc -O3 for "sqpmethod" (for 0.7 ms less per call), and did
not finish in 20 min for "fatrop"; and casadi cannot deserialise HPIPM, so a jitted "sqpmethod"
could not even be cached across processes.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np
from mjtestbed.controllers.base import SolverStatus
from mjtestbed.controllers.problem import OcpProblem, OcpSolution
from mjtestbed.controllers.rti import RealTimeIteration, cache_dir, compiler_available

__all__ = ["SOLVERS", "OcpProblem", "OcpSolution", "MultipleShootingOCP", "cache_dir", "compiler_available"]

SOLVERS = ("rti", "sqpmethod", "fatrop", "ipopt")

_CACHE: dict[str, ca.Function] = {}
_NO_MULTIPLIERS = np.empty(0)
_NO_MULTIPLIERS.setflags(write=False)


def _nlp(problem: OcpProblem):
    n, nx, nu, ny = problem.horizon, problem.nx, problem.nu, problem.ny
    xs = [ca.SX.sym(f"x{k}", nx) for k in range(n + 1)]
    us = [ca.SX.sym(f"u{k}", nu) for k in range(n)]
    y = ca.SX.sym("y", ny, n + 1)
    w, gaps, residuals, weights = [], [], [], []
    for k in range(n):
        w += [xs[k], us[k]]
        gaps.append(xs[k + 1] - problem.step(xs[k], us[k]))
        residuals.append(problem.stage_residual(xs[k], us[k], y[:, k]))
        weights.append(problem.stage_weight)
    w.append(xs[n])
    residuals.append(problem.terminal_residual(xs[n], y[:, n]))
    weights.append(problem.terminal_weight)
    w, r = ca.vertcat(*w), ca.vertcat(*residuals)
    big_w = ca.sparsify(ca.DM(_block_diag(weights)))  # structural zeros keep the stage structure
    cost = 0.5 * ca.dot(r, ca.mtimes(big_w, r))
    return {"x": w, "p": ca.vec(y), "f": cost, "g": ca.vertcat(*gaps)}, r, big_w


def _block_diag(blocks) -> np.ndarray:
    size = sum(b.shape[0] for b in blocks)
    out = np.zeros((size, size))
    i = 0
    for b in blocks:
        out[i:i + b.shape[0], i:i + b.shape[0]] = b
        i += b.shape[0]
    return out


def _gauss_newton_hessian(nlp, residual, weight) -> ca.Function:
    """sqpmethod's hess_lag: lam_f * J_r^T W J_r, independent of the constraint multipliers."""
    jr = ca.jacobian(residual, nlp["x"])
    lam_f = ca.SX.sym("lam_f")
    lam_g = ca.SX.sym("lam_g", nlp["g"].shape[0])
    hess = lam_f * ca.mtimes([jr.T, weight, jr])  # sqpmethod wants the full symmetric matrix
    return ca.Function("gn_hess_lag", [nlp["x"], nlp["p"], lam_f, lam_g], [hess],
                       ["x", "p", "lam_f", "lam_g"], ["hess_gamma_x_x"])


# sqpmethod's qpsol. casadi's HPIPM interface bounds every variable, replacing infinite bounds by
# `inf`: its default (1e8) left HPIPM at its iteration limit on this problem, 1e4 (far beyond any
# state or step here) converges in ~6 iterations. "speed_abs" was the fastest mode that converged.
_HPIPM = {"inf": 1e4, "hpipm": {"iter_max": 30, "mode": "speed_abs", "warm_start": 0}}


def _solver_options(problem: OcpProblem, solver: str, max_iter: int, tol: float) -> dict:
    n, nx, nu = problem.horizon, problem.nx, problem.nu
    common = {"print_time": False, "error_on_fail": False}
    if solver == "fatrop":
        return common | {"structure_detection": "auto", "equality": [True] * (n * nx), "expand": True,
                         "fatrop": {"print_level": 0, "max_iter": max_iter, "tol": tol, "mu_init": 1e-1}}
    if solver == "ipopt":
        return common | {"expand": True, "ipopt": {"print_level": 0, "max_iter": max_iter, "tol": tol,
                                                  "sb": "yes", "mu_init": 1e-1}}
    if solver == "sqpmethod":
        qp = {"N": n, "nx": [nx] * (n + 1), "nu": [nu] * n + [0], "ng": [0] * (n + 1),
              "error_on_fail": False, **_HPIPM}
        return common | {"qpsol": "hpipm", "qpsol_options": qp, "max_iter": max_iter, "max_iter_ls": 0,
                         "print_header": False, "print_iteration": False, "print_status": False,
                         "tol_pr": tol, "tol_du": tol}
    raise ValueError(f"nmpc.solver must be one of {', '.join(SOLVERS)}, got {solver!r}")


def _build(problem: OcpProblem, solver: str, max_iter: int, tol: float, jit: bool):
    """The compiled solver (an nlpsol Function, or a RealTimeIteration for "rti"), cached per process."""
    key = f"{problem.key}|{solver}|{max_iter}|{tol}"
    if solver == "rti":
        key = f"{problem.key}|rti|jit={jit}"  # the iteration count is applied per call
    if key in _CACHE:
        return _CACHE[key]
    if solver == "rti":
        _CACHE[key] = RealTimeIteration(problem, jit=jit)
        return _CACHE[key]
    nlp, residual, weight = _nlp(problem)
    opts = _solver_options(problem, solver, max_iter, tol)
    if solver == "sqpmethod":
        opts["hess_lag"] = _gauss_newton_hessian(nlp, residual, weight)
    # No casadi `jit` here (see the module docstring): on the flat NLP it costs minutes of gcc.
    function = ca.nlpsol(f"nmpc_{solver}", _PLUGIN[solver], nlp, opts)
    _CACHE[key] = function
    return function


_PLUGIN = {"fatrop": "fatrop", "ipopt": "ipopt", "sqpmethod": "sqpmethod"}

_IPOPT_OK = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
_IPOPT_INFEASIBLE = {"Infeasible_Problem_Detected", "Restoration_Failed"}


def rti_outcome(feasible: bool, qp_status: str, finite: bool) -> tuple[SolverStatus, str]:
    """The status and message of one or more real-time iterations, from the last step taken: whether
    its QP step was usable (RealTimeIteration.step), HPIPM's status, and whether the new iterate is finite."""
    if not feasible:
        return SolverStatus.QP_FAILED, f"QP step infeasible or not finite (HPIPM: {qp_status})"
    return (SolverStatus.RTI_STEP if finite else SolverStatus.NOT_FINITE), "QP step taken"


class MultipleShootingOCP:
    """The compiled OCP of `problem` for one solver. Cheap to construct after the first time."""

    def __init__(self, problem: OcpProblem, *, solver: str = "fatrop", max_iter: int = 50,
                 tol: float = 1e-6, jit: bool = False):
        if solver not in SOLVERS:
            raise ValueError(f"nmpc.solver must be one of {', '.join(SOLVERS)}, got {solver!r}")
        if max_iter < 0:
            raise ValueError(f"nmpc.max_iter must be >= 0, got {max_iter}")
        self.problem = problem
        self.solver = solver
        self.max_iter = max_iter
        self.function = _build(problem, solver, max_iter, tol, jit)
        n, nx, nu = problem.horizon, problem.nx, problem.nu
        self._nw = (n + 1) * nx + n * nu
        lbw = np.full((n + 1, nx + nu), -np.inf)
        ubw = np.full((n + 1, nx + nu), np.inf)
        lbw[:, nx:] = problem.lbu
        ubw[:, nx:] = problem.ubu
        self._lbw = lbw.reshape(-1)[: self._nw]
        self._ubw = ubw.reshape(-1)[: self._nw]

    def pack(self, X: np.ndarray, U: np.ndarray) -> np.ndarray:
        """Interleave X (N+1, nx) and U (N, nu) into the decision vector."""
        n, nx, nu = self.problem.horizon, self.problem.nx, self.problem.nu
        w = np.zeros((n + 1, nx + nu))
        w[:, :nx] = X
        w[:n, nx:] = U
        return w.reshape(-1)[: self._nw]

    def unpack(self, w: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        n, nx, nu = self.problem.horizon, self.problem.nx, self.problem.nu
        full = np.concatenate([np.asarray(w, dtype=float).reshape(-1), np.zeros(nu)]).reshape(n + 1, nx + nu)
        return full[:, :nx].copy(), full[:n, nx:].copy()

    def solve(self, x_init: np.ndarray, y_ref: np.ndarray, *, X_guess: np.ndarray, U_guess: np.ndarray,
              lam_g: np.ndarray | None = None, lam_x: np.ndarray | None = None) -> OcpSolution:
        """Solve from x_init (nx,) for the stage references y_ref (N+1, ny), warm-started at the guess.

        X_guess (N+1, nx), U_guess (N, nu); lam_g/lam_x multipliers of a previous solve (SQP uses them).
        """
        n, nx = self.problem.horizon, self.problem.nx
        if self.solver == "rti":  # x_init is fixed through the iterate's x_0 (RealTimeIteration eliminates it)
            return self._solve_rti(x_init, X_guess, U_guess, y_ref)
        x_init = np.asarray(x_init, dtype=float)
        X_guess = np.array(X_guess, dtype=float)
        X_guess[0] = x_init
        w0, p = self.pack(X_guess, U_guess), np.asarray(y_ref, dtype=float).reshape(-1)
        lbw, ubw = self._lbw.copy(), self._ubw.copy()
        lbw[:nx] = ubw[:nx] = x_init
        args = {"x0": w0, "p": p, "lbx": lbw, "ubx": ubw, "lbg": 0.0, "ubg": 0.0}
        if lam_g is not None:
            args["lam_g0"] = lam_g
        if lam_x is not None:
            args["lam_x0"] = lam_x
        start = time.perf_counter()
        try:
            out = self.function(**args)
            stats = self.function.stats()
            error = None
        except RuntimeError as exc:  # casadi raises on e.g. NaN in its inputs
            out, stats, error = None, {}, exc
        elapsed = time.perf_counter() - start
        if out is None:
            nan = np.full(self._nw, np.nan)
            X, U = self.unpack(nan)
            return OcpSolution(X, U, SolverStatus.ERROR, 0, elapsed, float("nan"), nan,
                               np.full(n * nx, np.nan), nan, str(error))
        w = np.array(out["x"]).reshape(-1)
        X, U = self.unpack(w)
        iterations = int(stats.get("iter_count", 0))
        return_status = str(stats.get("return_status", ""))
        status = self._status(stats, iterations, return_status)
        if status.ok and not (np.all(np.isfinite(w)) and np.isfinite(float(out["f"]))):
            status = SolverStatus.NOT_FINITE
        return OcpSolution(X, U, status, iterations, elapsed, float(out["f"]), w,
                           np.array(out["lam_g"]).reshape(-1), np.array(out["lam_x"]).reshape(-1), return_status)

    def _solve_rti(self, x_init: np.ndarray, X_guess: np.ndarray, U_guess: np.ndarray,
                   y_ref: np.ndarray) -> OcpSolution:
        """`max_iter` real-time iterations from the guess, in the RealTimeIteration's own buffers: the
        guess is written into them once, each step's iterate goes back into them for the next."""
        start = time.perf_counter()
        rti = self.function
        rti.load(x_init, X_guess, U_guess, y_ref)
        grid = rti.grid.copy() if self.max_iter == 0 else None  # the iterate so far (the guess, without a step)
        cost = float("nan")
        status, return_status, done = SolverStatus.MAX_ITER, "no iteration taken", 0
        for _ in range(self.max_iter):
            if done:
                rti.grid[:] = grid
            grid, cost, feasible, qp_status = rti.step()
            done += 1
            if not feasible:
                break
        elapsed = time.perf_counter() - start
        nx, n = self.problem.nx, self.problem.horizon
        w = grid.reshape(-1)[: self._nw]
        if done:
            status, return_status = rti_outcome(feasible, qp_status, bool(feasible and np.isfinite(w).all()))
        # X, U: views of the step's own new array (the next solve allocates another); no multipliers: RTI needs none
        return OcpSolution(grid[:, :nx], grid[:n, nx:], status, done, elapsed, cost, w, _NO_MULTIPLIERS,
                           _NO_MULTIPLIERS, return_status)

    def _status(self, stats: dict, iterations: int, return_status: str) -> SolverStatus:
        if self.solver == "sqpmethod":
            if return_status in ("Solve_Succeeded", "Search_Direction_Becomes_Too_Small"):
                return SolverStatus.SOLVED  # the second: the step fell below tolerance, i.e. converged
            if return_status == "Maximum_Iterations_Exceeded":
                # one QP step was taken: that is what RTI means; zero steps is no plan at all
                return SolverStatus.RTI_STEP if iterations >= 1 else SolverStatus.MAX_ITER
            return SolverStatus.QP_FAILED
        if stats.get("success", False):
            return SolverStatus.SOLVED
        if return_status in _IPOPT_OK:
            return SolverStatus.SOLVED
        if return_status in _IPOPT_INFEASIBLE:
            return SolverStatus.INFEASIBLE
        if return_status == "Maximum_Iterations_Exceeded" or iterations >= self.max_iter:
            return SolverStatus.MAX_ITER
        return SolverStatus.ERROR
