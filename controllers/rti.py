"""The "rti" solver of controllers/ocp.py: one Gauss-Newton SQP step per call, its QP solved by HPIPM.

Per call: one evaluation of a casadi function that writes the QP's stage blocks straight into the
arrays HPIPM reads (small per-stage SX functions mapped over the horizon; generated as C and
compiled with gcc -O3 when `jit`), one HPIPM solve (controllers/hpipm.py), and one evaluation of
the step's primal residual. The casadi functions are called through casadi's buffer API, bound once
to numpy arrays: an ordinary casadi call from Python converts each argument (~20 us apiece here).

Compiled code lives in a user cache directory (`$MJTESTBED_CACHE_DIR/casadi`, else
`$XDG_CACHE_HOME/mjtestbed/casadi`, else `~/.cache/mjtestbed/casadi`, never the repository), named
by a hash of the problem, so later processes load it without compiling (a few seconds the first
time). Without gcc, or if compiling fails, the un-jitted functions run instead.
"""

from __future__ import annotations

import hashlib
import math
import os
import pathlib
import shutil
import subprocess
import sys
import warnings

import casadi as ca
import numpy as np
from mjtestbed.controllers.hpipm import StageQP
from mjtestbed.controllers.problem import OcpProblem

__all__ = ["RealTimeIteration", "cache_dir", "compiler_available"]

# Bump when the generated functions change: it is part of the compiled library's name.
_CODE_VERSION = "rti-hpipm-2"
# HPIPM's settings (the ones the NMPC used through casadi's interface): "speed_abs" was the fastest
# mode that converged (~3 iterations); the QP changes too much between calls for a warm start.
_QP_ITER_MAX = 30
# no contraction of a * b + c into one fused multiply-add where the target has one (aarch64 does,
# x86-64's baseline does not): every library then computes the IEEE operations casadi's C spells out,
# the same bits on every target (controllers/lanes.py relies on it). Part of each library's name.
_GCC_FLAGS = ("-O3", "-fPIC", "-shared", "-ffp-contract=off")
_QP_MODE = "speed_abs"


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


def build_library(functions: list[ca.Function], name: str, *, source: str = "", link: tuple[str, ...] = (),
                  what: str = "the NMPC stage functions") -> pathlib.Path | None:
    """The shared library `name`.so in cache_dir() holding casadi's C of `functions` (CodeGenerator,
    without header) followed by `source`, compiled by gcc with _GCC_FLAGS and the extra `link`
    arguments: built once and reused by later processes (`name` is a hash of what goes in; the file
    name adds one of the flags). None without a compiler or
    if compiling fails (warning that `what` runs without it)."""
    library = library_file(name)
    directory = library.parent
    if library.exists():
        return library
    if not compiler_available():
        return None
    if sys.stderr.isatty():  # a person waits at a terminal: say why the first run pauses (logs stay clean)
        print(f"mjtestbed: compiling {what} with gcc (once per machine and casadi version; up to ~10 s)",
              file=sys.stderr, flush=True)
    directory.mkdir(parents=True, exist_ok=True)
    stem = f"{name}_{os.getpid()}"
    generator = ca.CodeGenerator(f"{stem}.c", {"with_header": False})
    for f in functions:
        generator.add(f)
    generator.generate(str(directory) + os.sep)
    code, tmp = directory / f"{stem}.c", directory / f"{stem}.so"
    try:
        if source:
            code.write_text(code.read_text() + source)
        subprocess.run(["gcc", *_GCC_FLAGS, str(code), "-o", str(tmp), *link, "-lm"],
                       check=True, capture_output=True, text=True)
    except (OSError, subprocess.CalledProcessError) as error:
        warnings.warn(f"compiling {what} failed ({error}); running without it", RuntimeWarning)
        tmp.unlink(missing_ok=True)
        return None
    finally:
        code.unlink(missing_ok=True)
    os.replace(tmp, library)  # atomic: a concurrent process sees the whole library or none
    return library


def library_file(name: str) -> pathlib.Path:
    """Where `build_library` keeps the library `name` (whether built yet or not)."""
    return cache_dir() / f"{name}_{hashlib.sha1(' '.join(_GCC_FLAGS).encode()).hexdigest()[:6]}.so"


def _compiled(functions: list[ca.Function], name: str) -> list[ca.Function]:
    """The functions compiled by gcc -O3 into one shared library in cache_dir(), loaded as externals
    (`build_library`); without a compiler, or if compiling fails, the functions unchanged (un-jitted)."""
    library = build_library(functions, name)
    if library is None:
        return functions
    return [ca.external(f.name(), str(library)) for f in functions]


def _bind(function: ca.Function, inputs: list[np.ndarray], outputs: list[np.ndarray]):
    """`function` with its inputs and outputs bound to C-contiguous float arrays: returns a callable.

    Each array holds its argument's nonzeros in casadi's (column-major) order.
    """
    buffer, evaluate = function.buffer()
    for bind, arrays, sizes in ((buffer.set_arg, inputs, function.nnz_in), (buffer.set_res, outputs, function.nnz_out)):
        for i, array in enumerate(arrays):
            if array.dtype != np.float64 or not array.flags.c_contiguous or array.size != sizes(i):
                raise ValueError(f"{function.name()}: argument {i} needs {sizes(i)} contiguous doubles")
            bind(i, memoryview(array.reshape(-1)))

    def call(_buffer=buffer):  # holds the buffer, and so the bindings, for as long as the callable lives
        evaluate()

    return call


def _stage_functions(problem: OcpProblem) -> tuple[ca.Function, ca.Function, ca.Function]:
    """The per-stage pieces of the Gauss-Newton QP, as HPIPM's blocks (small SX functions).

    stage_lin(x, u) -> F, dF/dx, dF/du;
    stage_qp(x, u, y) -> Q, S, R, q, r, 1/2 r^T W r with [Q S^T; S R] = J^T W J, [q; r] = J^T W r
      (J = dr/d(x, u), the Gauss-Newton Hessian and the gradient);
    terminal_qp(x, y) -> Q, q, 1/2 r_N^T W_N r_N for r_N in x.
    """
    nx, nu, ny = problem.nx, problem.nu, problem.ny
    x, u, y = ca.SX.sym("x", nx), ca.SX.sym("u", nu), ca.SX.sym("y", ny)
    x_next = problem.step(x, u)
    lin = ca.Function("stage_lin", [x, u], [x_next, ca.jacobian(x_next, x), ca.jacobian(x_next, u)])
    r = problem.stage_residual(x, u, y)
    jac = ca.jacobian(r, ca.vertcat(x, u))
    w = ca.sparsify(ca.DM(problem.stage_weight))
    hessian, gradient = ca.mtimes([jac.T, w, jac]), ca.mtimes([jac.T, w, r])
    qp = ca.Function("stage_qp", [x, u, y], [hessian[:nx, :nx], hessian[nx:, :nx], hessian[nx:, nx:],
                                             gradient[:nx], gradient[nx:], 0.5 * ca.dot(r, ca.mtimes(w, r))])
    r_n = problem.terminal_residual(x, y)
    jac_n = ca.jacobian(r_n, x)
    w_n = ca.sparsify(ca.DM(problem.terminal_weight))
    terminal = ca.Function("terminal_qp", [x, y], [ca.mtimes([jac_n.T, w_n, jac_n]), ca.mtimes([jac_n.T, w_n, r_n]),
                                                   0.5 * ca.dot(r_n, ca.mtimes(w_n, r_n))])
    return lin, qp, terminal


def _dense(*blocks) -> ca.MX:
    return ca.densify(ca.horzcat(*blocks))


class RealTimeIteration:
    """One Gauss-Newton SQP step per call, the QP solved by HPIPM on the stage structure.

    With the iterate w = (x_0, u_0, ..., x_N) (x_0 the measured state) the QP in the step is
        min 1/2 dw^T H dw + g^T dw   s.t.  dx_{k+1} = A_k dx_k + B_k du_k + F(x_k, u_k) - x_{k+1},
                                          dx_0 = 0,  lbu - u_k <= du_k <= ubu - u_k
    and the new iterate is w + dw (full step, no line search: the RTI scheme of Diehl et al.).
    The states are unbounded (HPIPM is given no state bounds at all).
    """

    def __init__(self, problem: OcpProblem, *, jit: bool):
        n, nx, nu, ny = problem.horizon, problem.nx, problem.nu, problem.ny
        self.nw = (n + 1) * nx + n * nu
        self.qp = StageQP(n, nx, nu, iter_max=_QP_ITER_MAX, mode=_QP_MODE)
        data, check = self._stage_data(problem), self._primal_residual(problem)
        self.key = problem.key
        self.problem = problem
        # the two functions as compiled into the library (None when they run un-jitted): the fleet's
        # one-call step (controllers/fleet_rti.py) generates the same code from them
        self.generated: tuple[ca.Function, ca.Function] | None = None
        if jit:  # one C library for both: no MX interpreter overhead per call
            digest = hashlib.sha1(f"{problem.key}|{_CODE_VERSION}|casadi={ca.__version__}".encode()).hexdigest()[:16]
            compiled = _compiled([data, check], f"rti_{digest}")
            if compiled[0] is not data:
                self.generated = (data, check)
            data, check = compiled
        qp = self.qp
        # the iterate as HPIPM's step lays it out: row k = [x_k, u_k], u_N = 0 (never written); _w, its
        # first nw entries, is the decision vector (x_0, u_0, ..., x_N) the compiled functions read
        self.grid = np.zeros((n + 1, nx + nu))
        self._w = self.grid.reshape(-1)[: self.nw]
        self.references = np.zeros((n + 1, ny))  # the stage references y_k, row k
        self._y = self.references.reshape(-1)
        self._cost, self._primal = np.zeros(1), np.zeros(2)
        self._evaluate_data = _bind(data, [self._w, self._y],
                                    [qp.A, qp.B, qp.b, qp.Q, qp.S, qp.R, qp.q, qp.r, qp.lbu, qp.ubu, self._cost])
        self._evaluate_check = _bind(check, [qp.step, qp.A, qp.B, qp.b, qp.lbu, qp.ubu], [self._primal])

    @staticmethod
    def _stage_data(problem: OcpProblem, *, dynamics: bool = True) -> ca.Function:
        """rti_stage_data(w, y) -> A, B, b, Q, S, R, q, r, lbu, ubu, cost: StageQP's arrays, and the cost at w.

        dynamics=False: rti_stage_cost(w, y) -> Q, S, R, q, r, lbu, ubu, cost, the same without the
        linearised dynamics (b = F - x_next and stage_lin's Jacobians A, B), which the fleet's one-call
        step evaluates for all stages at once (controllers/lanes.py)."""
        n, nx, nu, ny = problem.horizon, problem.nx, problem.nu, problem.ny
        lin, qp, terminal = _stage_functions(problem)
        w, y = ca.MX.sym("w", (n + 1) * nx + n * nu), ca.MX.sym("y", ny * (n + 1))
        grid = ca.reshape(ca.vertcat(w, ca.MX(nu, 1)), nx + nu, n + 1)
        X, U, Y = grid[:nx, :], grid[nx:, :n], ca.reshape(y, ny, n + 1)
        Q, S, R, q, r, c = qp.map(n, "serial")(X[:, :n], U, Y[:, :n])
        Q_n, q_n, c_n = terminal(X[:, n], Y[:, n])
        # stage N has no input: its S, R, r, lbu, ubu columns are zeros that HPIPM does not read
        no_u = ca.MX(nu, 1)
        lbu, ubu = ca.DM(problem.lbu), ca.DM(problem.ubu)
        outputs = [_dense(Q, Q_n), _dense(S, ca.MX(nu, nx)), _dense(R, ca.MX(nu, nu)), _dense(q, q_n),
                   _dense(r, no_u), _dense(lbu - U, no_u), _dense(ubu - U, no_u), ca.sum2(c) + c_n]
        if not dynamics:
            return ca.Function("rti_stage_cost", [w, y], outputs)
        F, A, B = lin.map(n, "serial")(X[:, :n], U)
        return ca.Function("rti_stage_data", [w, y], [_dense(A), _dense(B), _dense(F - X[:, 1:]), *outputs])

    @staticmethod
    def _primal_residual(problem: OcpProblem) -> ca.Function:
        """rti_primal(step, A, B, b, lbu, ubu) -> [primal residual of the step, |b|_inf] (inf-norms)."""
        n, nx, nu = problem.horizon, problem.nx, problem.nu
        step = ca.MX.sym("step", nx + nu, n + 1)
        A, B, b = ca.MX.sym("A", nx, n * nx), ca.MX.sym("B", nx, n * nu), ca.MX.sym("b", nx, n)
        lbu, ubu = ca.MX.sym("lbu", nu, n + 1), ca.MX.sym("ubu", nu, n + 1)
        dx, du, dx_next = ca.SX.sym("dx", nx), ca.SX.sym("du", nu), ca.SX.sym("dx_next", nx)
        a, bb, gap = ca.SX.sym("A", nx, nx), ca.SX.sym("B", nx, nu), ca.SX.sym("b", nx)
        lo, hi = ca.SX.sym("lo", nu), ca.SX.sym("hi", nu)
        violation = ca.fmax(ca.norm_inf(dx_next - ca.mtimes(a, dx) - ca.mtimes(bb, du) - gap),
                            ca.fmax(ca.norm_inf(ca.fmax(lo - du, 0)), ca.norm_inf(ca.fmax(du - hi, 0))))
        stage = ca.Function("stage_primal", [dx, du, dx_next, a, bb, gap, lo, hi], [violation])
        dX, dU = step[:nx, :], step[nx:, :n]
        per_stage = stage.map(n, "serial")(dX[:, :n], dU, dX[:, 1:], A, B, b, lbu[:, :n], ubu[:, :n])
        return ca.Function("rti_primal", [step, A, B, b, lbu, ubu],
                           [ca.vertcat(ca.mmax(per_stage), ca.norm_inf(ca.vec(b)))])

    def load(self, x_init: np.ndarray, X: np.ndarray, U: np.ndarray, y: np.ndarray) -> None:
        """Set the iterate to X (N+1, nx) with x_0 = x_init (nx,), U (N, nu), and the stage references
        y (N+1, ny), in the bound buffers (no decision vector is assembled)."""
        nx, n = self.qp.nx, self.qp.horizon
        self.grid[:, :nx] = X
        self.grid[0, :nx] = x_init
        self.grid[:n, nx:] = U
        self.references[:] = y

    def step(self) -> tuple[np.ndarray, float, bool, str]:
        """One step from the loaded iterate: (the new iterate (N+1, nx + nu), rows [x_k, u_k] as `grid`,
        a new array; the cost at the loaded iterate; whether the QP step is usable; HPIPM's status).

        Usable means finite and feasible for the linearised dynamics and bounds (primal residual
        <= 1e-6 (1 + |b|)), which a step at HPIPM's iteration limit may still be.
        """
        self._evaluate_data()
        status, _ = self.qp.solve()
        self._evaluate_check()
        primal, scale = self._primal.tolist()
        ok = status != "nan_sol" and math.isfinite(primal) and primal <= 1e-6 * (1.0 + scale)
        return self.grid + self.qp.step, float(self._cost[0]), ok, status

    def __call__(self, w: np.ndarray, y: np.ndarray) -> tuple[np.ndarray, float, bool, str]:
        """One step from w (nw,) (its x_0 the measured state) for the stage references y ((N+1) ny,):
        `step` on a flat decision vector; returns (w_new (nw,), cost at w, usable, HPIPM's status)."""
        self._w[:] = w
        self._y[:] = y
        new, cost, ok, status = self.step()
        return new.reshape(-1)[: self.nw], cost, ok, status
