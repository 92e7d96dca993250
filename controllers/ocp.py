"""A multiple-shooting optimal control problem, compiled once per process, solved by fatrop, ipopt or SQP-RTI.

    minimise   sum_{k<N} 1/2 r(x_k, u_k, y_k)^T W r(...) + 1/2 r_N(x_N, y_N)^T W_N r_N(...)
    subject to x_{k+1} - F(x_k, u_k) = 0,   x_0 = x_init,   lbu <= u_k <= ubu

F is one RK4 step of the model, y_k the reference of stage k (a parameter). The decision vector is
interleaved per stage (x_0, u_0, x_1, u_1, ..., x_N) and each gap is written x_next - F: fatrop's
structure detection needs both. x_init enters as equal bounds on x_0 (no extra constraint rows), so
HPIPM gets the plain stage structure N/nx/nu with ng = 0.

Solvers (`SOLVERS`):
  * "rti": our real-time iteration: one Gauss-Newton SQP step per call (constant-structure Hessian
    J_r^T W J_r, no line search, full step from the shifted plan), the QP solved by HPIPM on the
    stage structure. The QP data come from small per-stage SX functions mapped over the horizon,
    generated as C and compiled with gcc -O3 (cached on disk, see below), so a call costs one
    compiled evaluation plus one HPIPM solve;
  * "sqpmethod": casadi's `sqpmethod` doing the same (max_iter 1, the Gauss-Newton Hessian given as
    `hess_lag`, HPIPM as qpsol, no line search) on the flat SX NLP;
  * "fatrop": interior point on the OCP structure (Riccati), exact Hessian;
  * "ipopt": the general interior-point reference (MUMPS), exact Hessian.

Compilation: every solver is built once per process for each (problem key, options) and kept in
`_CACHE`. With `jit=True`, "rti" generates C for its QP-data function and compiles it with
gcc -O3 into a shared library in a user cache directory (`$MJTESTBED_CACHE_DIR/casadi`, else
`$XDG_CACHE_HOME/mjtestbed/casadi`, else `~/.cache/mjtestbed/casadi`, never the repository), named by
a hash of the problem, so later processes load it without compiling (a few seconds the first
time). Without gcc, or if compiling fails, it runs the un-jitted Function. The nlpsol solvers run
un-jitted: casadi's `jit` of the flat NLP was measured at ~6 min of gcc -O3 for "sqpmethod" (for
0.7 ms less per call), and did not finish in 20 min for "fatrop"; and casadi cannot deserialise
HPIPM, so a jitted "sqpmethod" could not even be cached across processes.
"""

from __future__ import annotations

import hashlib
import os
import pathlib
import shutil
import subprocess
import time
import warnings
from dataclasses import dataclass

import casadi as ca
import numpy as np

from controllers.base import SolverStatus

__all__ = ["SOLVERS", "OcpProblem", "OcpSolution", "MultipleShootingOCP", "cache_dir", "compiler_available"]

SOLVERS = ("rti", "sqpmethod", "fatrop", "ipopt")

_CACHE: dict[str, ca.Function] = {}


def cache_dir() -> pathlib.Path:
    """Where compiled solver artifacts live (never the repository)."""
    root = os.environ.get("MJTESTBED_CACHE_DIR")
    if root:
        return pathlib.Path(root) / "casadi"
    xdg = os.environ.get("XDG_CACHE_HOME")
    base = pathlib.Path(xdg) if xdg else pathlib.Path.home() / ".cache"
    return base / "mjtestbed" / "casadi"


def compiler_available() -> bool:
    return shutil.which("gcc") is not None


@dataclass(frozen=True, eq=False)
class OcpProblem:
    """A symbolic OCP. `key` must identify everything below (it names the compiled solver).

    Attributes:
      key: a string that changes whenever any function, weight, bound or size changes.
      horizon: N, the number of shooting intervals.
      step: F(x (nx,), u (nu,)) -> x_next (nx,).
      stage_residual: r(x (nx,), u (nu,), y (ny,)) -> (nr,).
      terminal_residual: r_N(x (nx,), y (ny,)) -> (nrN,).
      stage_weight: (nr, nr) symmetric positive semidefinite W.
      terminal_weight: (nrN, nrN) symmetric positive semidefinite W_N.
      lbu, ubu: (nu,) input bounds.
    """

    key: str
    horizon: int
    step: ca.Function
    stage_residual: ca.Function
    terminal_residual: ca.Function
    stage_weight: np.ndarray
    terminal_weight: np.ndarray
    lbu: np.ndarray
    ubu: np.ndarray

    @property
    def nx(self) -> int:
        return self.step.size1_in(0)

    @property
    def nu(self) -> int:
        return self.step.size1_in(1)

    @property
    def ny(self) -> int:
        return self.stage_residual.size1_in(2)


@dataclass(frozen=True)
class OcpSolution:
    """One solve. X (N+1, nx), U (N, nu); w, lam_g, lam_x the raw vectors for warm starts."""

    X: np.ndarray
    U: np.ndarray
    status: SolverStatus
    iterations: int
    solve_time: float
    cost: float
    w: np.ndarray
    lam_g: np.ndarray
    lam_x: np.ndarray
    return_status: str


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


# casadi's HPIPM interface bounds every variable, replacing infinite bounds by `inf`: its default
# (1e8) left HPIPM at its iteration limit on this problem, 1e4 (far beyond any state or step here)
# converges in ~6 iterations. "speed_abs" was the fastest mode that still converged.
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
    """The compiled solver (an nlpsol Function, or a _RealTimeIteration for "rti"), cached per process."""
    key = f"{problem.key}|{solver}|{max_iter}|{tol}"
    if solver == "rti":
        key = f"{problem.key}|rti|jit={jit}"  # the iteration count is applied per call
    if key in _CACHE:
        return _CACHE[key]
    if solver == "rti":
        _CACHE[key] = _RealTimeIteration(problem, jit=jit)
        return _CACHE[key]
    nlp, residual, weight = _nlp(problem)
    opts = _solver_options(problem, solver, max_iter, tol)
    if solver == "sqpmethod":
        opts["hess_lag"] = _gauss_newton_hessian(nlp, residual, weight)
    # No casadi `jit` here (see the module docstring): on the flat NLP it costs minutes of gcc.
    function = ca.nlpsol(f"nmpc_{solver}", _PLUGIN[solver], nlp, opts)
    _CACHE[key] = function
    return function


def _stage_functions(problem: OcpProblem) -> list[ca.Function]:
    """The per-stage pieces of the Gauss-Newton QP (small SX functions, mapped over the horizon).

    stage_lin(x, u) -> F, dF/dx, dF/du;  stage_qp(x, u, y) -> J^T W J, J^T W r, 1/2 r^T W r
    (J = dr/d(x, u));  terminal_qp(x, y) -> the same for r_N in x.
    """
    nx, nu, ny = problem.nx, problem.nu, problem.ny
    x, u, y = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("y", ny)
    x_next = problem.step(x, u)
    lin = ca.Function("stage_lin", [x, u], [x_next, ca.jacobian(x_next, x), ca.jacobian(x_next, u)])
    r = problem.stage_residual(x, u, y)
    jac = ca.jacobian(r, ca.vertcat(x, u))
    w = ca.sparsify(ca.DM(problem.stage_weight))
    qp = ca.Function("stage_qp", [x, u, y], [ca.mtimes([jac.T, w, jac]), ca.mtimes([jac.T, w, r]),
                                             0.5 * ca.dot(r, ca.mtimes(w, r))])
    r_n = problem.terminal_residual(x, y)
    jac_n = ca.jacobian(r_n, x)
    w_n = ca.sparsify(ca.DM(problem.terminal_weight))
    terminal = ca.Function("terminal_qp", [x, y], [ca.mtimes([jac_n.T, w_n, jac_n]), ca.mtimes([jac_n.T, w_n, r_n]),
                                                   0.5 * ca.dot(r_n, ca.mtimes(w_n, r_n))])
    return [lin, qp, terminal]


def _compiled(functions: list[ca.Function], name: str) -> list[ca.Function]:
    """The functions compiled by gcc -O3 into one shared library in cache_dir(), loaded as externals.

    The library is built once (named by `name`, a hash of the problem) and reused by later
    processes. Without a compiler, or if compiling fails, the functions are returned unchanged.
    """
    directory = cache_dir()
    library = directory / f"{name}.so"
    if not library.exists():
        if not compiler_available():
            return functions
        directory.mkdir(parents=True, exist_ok=True)
        stem = f"{name}_{os.getpid()}"
        generator = ca.CodeGenerator(f"{stem}.c", {"with_header": False})
        for f in functions:
            generator.add(f)
        generator.generate(str(directory) + os.sep)
        tmp = directory / f"{stem}.so"
        try:
            subprocess.run(["gcc", "-O3", "-fPIC", "-shared", str(directory / f"{stem}.c"), "-o", str(tmp), "-lm"],
                           check=True, capture_output=True, text=True)
        except (OSError, subprocess.CalledProcessError) as error:
            warnings.warn(f"compiling the NMPC stage functions failed ({error}); running them un-jitted",
                          RuntimeWarning)
            return functions
        finally:
            (directory / f"{stem}.c").unlink(missing_ok=True)
        os.replace(tmp, library)  # atomic: a concurrent process sees the whole library or none
    return [ca.external(f.name(), str(library)) for f in functions]


class _RealTimeIteration:
    """One Gauss-Newton SQP step per call, the QP solved by HPIPM on the stage structure.

    qp_data(w, y) -> H, g, A, b is one function over the mapped stage functions (generated as C and
    compiled with gcc -O3 when `jit`): no derivative is taken at run time. The QP is in the step dw:
        min 1/2 dw^T H dw + g^T dw   s.t.  dx_{k+1} - A_k dx_k - B_k du_k = F(x_k, u_k) - x_{k+1},
                                          lbw - w <= dw <= ubw - w
    and the new iterate is w + dw (full step, no line search: the RTI scheme of Diehl et al.).
    """

    def __init__(self, problem: OcpProblem, *, jit: bool):
        n, nx, nu, ny = problem.horizon, problem.nx, problem.nu, problem.ny
        nz = nx + nu
        nw = (n + 1) * nx + n * nu
        lin, qp, terminal = _stage_functions(problem)
        w = ca.MX.sym("w", nw)
        y = ca.MX.sym("y", ny, n + 1)
        grid = ca.reshape(ca.vertcat(w, ca.MX(nu, 1)), nz, n + 1)
        X, U = grid[:nx, :], grid[nx:, :n]
        F, A, B = lin.map(n, "serial")(X[:, :n], U)
        H, g, c = qp.map(n, "serial")(X[:, :n], U, y[:, :n])
        H_n, g_n, c_n = terminal(X[:, n], y[:, n])
        hessian = ca.diagcat(*[H[:, k * nz:(k + 1) * nz] for k in range(n)], H_n)
        rows = []
        for k in range(n):
            rows.append(ca.horzcat(ca.MX(nx, k * nz), -A[:, k * nx:(k + 1) * nx], -B[:, k * nu:(k + 1) * nu],
                                   ca.MX.eye(nx), ca.MX(nx, nw - (k + 1) * nz - nx)))
        constraints = ca.vertcat(*rows)
        gap = ca.vec(F - X[:, 1:])
        self.qp_data = ca.Function("rti_qp_data", [w, ca.vec(y)],
                                   [hessian, ca.vertcat(ca.vec(g), g_n), constraints, gap, ca.sum2(c) + c_n])
        if jit:  # one C function for the whole QP data: no MX interpreter overhead per call
            digest = hashlib.sha1(f"{problem.key}|casadi={ca.__version__}".encode()).hexdigest()[:16]
            self.qp_data = _compiled([self.qp_data], f"rti_qp_data_{digest}")[0]
        options = {"N": n, "nx": [nx] * (n + 1), "nu": [nu] * n + [0], "ng": [0] * (n + 1),
                   "error_on_fail": False, **_HPIPM}
        self.qp = ca.conic("rti_qp", "hpipm", {"h": hessian.sparsity(), "a": constraints.sparsity()}, options)
        # The whole step as one casadi Function: each call from Python costs ~0.1 ms, so one, not three.
        wi, yi, lbw, ubw = ca.MX.sym("w", nw), ca.MX.sym("y", ny * (n + 1)), ca.MX.sym("lbw", nw), ca.MX.sym("ubw", nw)
        h_, g_, a_, b_, c_ = self.qp_data(wi, yi)
        sol = self.qp(h=h_, g=g_, a=a_, lba=b_, uba=b_, lbx=lbw - wi, ubx=ubw - wi)
        dw = sol["x"]
        # The QP's status is not visible from inside a Function (and casadi's HPIPM interface returns
        # no usable multipliers), so check the step's primal residual (linearised dynamics, bounds)
        # here; __call__ rejects steps that are not finite or not feasible.
        primal = ca.fmax(ca.norm_inf(ca.mtimes(a_, dw) - b_),
                         ca.fmax(ca.norm_inf(ca.fmax(lbw - wi - dw, 0)), ca.norm_inf(ca.fmax(dw - ubw + wi, 0))))
        # lam_a/lam_x are outputs only because casadi's HPIPM interface writes them unchecked:
        # leaving them unrequested (null) crashes it
        self.step = ca.Function("rti_step", [wi, yi, lbw, ubw],
                                [wi + dw, c_, primal, ca.norm_inf(b_), sol["lam_a"], sol["lam_x"]])

    def __call__(self, w: np.ndarray, y: np.ndarray, lbw: np.ndarray, ubw: np.ndarray) -> tuple[np.ndarray, float, bool]:
        """One step from w (nw,); returns (w_new, cost at w, whether the QP step is feasible)."""
        w_new, cost, primal, scale, _, _ = self.step(w, y, lbw, ubw)
        w_new = np.array(w_new).reshape(-1)
        ok = bool(np.isfinite(float(primal)) and float(primal) <= 1e-6 * (1.0 + float(scale)))
        return w_new, float(cost), ok


_PLUGIN = {"fatrop": "fatrop", "ipopt": "ipopt", "sqpmethod": "sqpmethod"}

_IPOPT_OK = {"Solve_Succeeded", "Solved_To_Acceptable_Level"}
_IPOPT_INFEASIBLE = {"Infeasible_Problem_Detected", "Restoration_Failed"}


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
        x_init = np.asarray(x_init, dtype=float)
        lbw, ubw = self._lbw.copy(), self._ubw.copy()
        lbw[:nx] = ubw[:nx] = x_init
        X_guess = np.array(X_guess, dtype=float)
        X_guess[0] = x_init
        args = {"x0": self.pack(X_guess, U_guess), "p": np.asarray(y_ref, dtype=float).reshape(-1),
                "lbx": lbw, "ubx": ubw, "lbg": 0.0, "ubg": 0.0}
        if lam_g is not None:
            args["lam_g0"] = lam_g
        if lam_x is not None:
            args["lam_x0"] = lam_x
        if self.solver == "rti":
            return self._solve_rti(args)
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

    def _solve_rti(self, args: dict) -> OcpSolution:
        start = time.perf_counter()
        w, cost = args["x0"], float("nan")
        status, return_status, done = SolverStatus.MAX_ITER, "no iteration taken", 0
        for _ in range(self.max_iter):
            w, cost, feasible = self.function(w, args["p"], args["lbx"], args["ubx"])
            done += 1
            if not feasible:
                status, return_status = SolverStatus.QP_FAILED, "QP step infeasible or not finite"
                break
            status, return_status = SolverStatus.RTI_STEP, "QP step taken"
        elapsed = time.perf_counter() - start
        if status.ok and not np.all(np.isfinite(w)):
            status = SolverStatus.NOT_FINITE
        X, U = self.unpack(w)
        # no multipliers: casadi's HPIPM interface does not return usable ones, and RTI needs none
        return OcpSolution(X, U, status, done, elapsed, cost, w, np.empty(0), np.empty(0), return_status)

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
