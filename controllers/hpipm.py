"""HPIPM's interior-point OCP-QP solver, called directly (ctypes) for the NMPC's real-time iteration.

Why not casadi's `conic("hpipm")`: on this QP its call cost ~0.1 ms more than HPIPM's own work.
It re-derives HPIPM's stage blocks from the sparse QP, bounds every variable (casadi's interface
replaces infinite bounds by +-`inf`, adding 2 x 100 state constraints here), and creates HPIPM's
workspace anew on each call. Here the workspace is created once, the stage data are written straight
into the numpy arrays HPIPM reads (by the compiled QP-data function of controllers/ocp.py), and only
the inputs are bounded. The library is the one casadi ships (its hpipm plugin loads the same file);
the ctypes signatures are those of that build (casadi is pinned in pyproject.toml).

The QP, in the step (du_k, dx_k) of a multiple-shooting OCP whose initial state is fixed (dx_0 = 0
is eliminated: HPIPM's stage 0 has no state):

    min  sum_k 1/2 [du_k; dx_k]^T [R_k S_k; S_k^T Q_k] [du_k; dx_k] + r_k^T du_k + q_k^T dx_k
    s.t. dx_{k+1} = A_k dx_k + B_k du_k + b_k,     lbu_k <= du_k <= ubu_k      (k < N)
"""

from __future__ import annotations

import ctypes
import functools
import pathlib

import numpy as np

__all__ = ["StageQP", "STATUS"]

# hpipm_status, in HPIPM's order
STATUS = ("success", "max_iter", "min_step", "nan_sol", "incons_eq")
_MODES = {"speed_abs": 0, "speed": 1, "balance": 2, "robust": 3}
_DOUBLE_P = ctypes.POINTER(ctypes.c_double)
_INT_P = ctypes.POINTER(ctypes.c_int)


@functools.cache
def _library() -> ctypes.CDLL:
    import casadi

    folder = pathlib.Path(casadi.__file__).parent
    for name in ("libhpipm.so", "libhpipm.dylib", "hpipm.dll", "libhpipm.dll"):
        if (folder / name).exists():
            lib = ctypes.CDLL(str(folder / name))
            break
    else:
        raise RuntimeError(f"HPIPM's library was not found next to casadi in {folder} (casadi's wheels ship it): "
                           "the NMPC's 'rti' solver needs it; set controller.options.solver to 'sqpmethod' "
                           "or 'fatrop' instead")
    for name in ("d_ocp_qp_dim_strsize", "d_ocp_qp_dim_memsize", "d_ocp_qp_strsize", "d_ocp_qp_memsize",
                 "d_ocp_qp_sol_strsize", "d_ocp_qp_sol_memsize", "d_ocp_qp_ipm_arg_strsize",
                 "d_ocp_qp_ipm_arg_memsize", "d_ocp_qp_ipm_ws_strsize", "d_ocp_qp_ipm_ws_memsize"):
        getattr(lib, name).restype = ctypes.c_size_t
    return lib


def _pointers(rows) -> ctypes.Array:
    """A C array of double* to the first element of each (contiguous) numpy row."""
    return (_DOUBLE_P * len(rows))(*[row.ctypes.data_as(_DOUBLE_P) for row in rows])


class _Solver:
    """HPIPM's QP, solution, options and workspace for one set of dimensions (input bounds or none)."""

    def __init__(self, n: int, nx: int, nu: int, *, bounded: bool, iter_max: int, mode: str):
        lib = self._lib = _library()
        buffer = lambda size: ctypes.create_string_buffer(int(size))  # noqa: E731  (kept alive on self)
        self.dim, self._dim_mem = buffer(lib.d_ocp_qp_dim_strsize()), buffer(lib.d_ocp_qp_dim_memsize(n))
        lib.d_ocp_qp_dim_create(n, self.dim, self._dim_mem)
        for k in range(n + 1):
            lib.d_ocp_qp_dim_set_nx(k, 0 if k == 0 else nx, self.dim)
            lib.d_ocp_qp_dim_set_nu(k, nu if k < n else 0, self.dim)
            lib.d_ocp_qp_dim_set_nbu(k, nu if k < n and bounded else 0, self.dim)
        self.qp, self._qp_mem = buffer(lib.d_ocp_qp_strsize()), buffer(lib.d_ocp_qp_memsize(self.dim))
        lib.d_ocp_qp_create(self.dim, self.qp, self._qp_mem)
        self.sol, self._sol_mem = buffer(lib.d_ocp_qp_sol_strsize()), buffer(lib.d_ocp_qp_sol_memsize(self.dim))
        lib.d_ocp_qp_sol_create(self.dim, self.sol, self._sol_mem)
        self.arg, self._arg_mem = buffer(lib.d_ocp_qp_ipm_arg_strsize()), buffer(lib.d_ocp_qp_ipm_arg_memsize(self.dim))
        lib.d_ocp_qp_ipm_arg_create(self.dim, self.arg, self._arg_mem)
        lib.d_ocp_qp_ipm_arg_set_default(_MODES[mode], self.arg)
        lib.d_ocp_qp_ipm_arg_set_iter_max(ctypes.byref(ctypes.c_int(int(iter_max))), self.arg)
        lib.d_ocp_qp_ipm_arg_set_warm_start(ctypes.byref(ctypes.c_int(0)), self.arg)
        self.ws = buffer(lib.d_ocp_qp_ipm_ws_strsize())
        self._ws_mem = buffer(lib.d_ocp_qp_ipm_ws_memsize(self.dim, self.arg))
        lib.d_ocp_qp_ipm_ws_create(self.dim, self.arg, self.ws, self._ws_mem)
        self._status, self._iterations = ctypes.c_int(), ctypes.c_int()

    def solve(self, set_all: tuple, get_all: tuple) -> tuple[str, int]:
        lib = self._lib
        lib.d_ocp_qp_set_all(*set_all, self.qp)
        lib.d_ocp_qp_ipm_solve(self.qp, self.sol, self.arg, self.ws)
        lib.d_ocp_qp_sol_get_all(self.sol, *get_all)
        lib.d_ocp_qp_ipm_get_status(self.ws, ctypes.byref(self._status))
        lib.d_ocp_qp_ipm_get_iter(self.ws, ctypes.byref(self._iterations))
        return STATUS[self._status.value], self._iterations.value


class StageQP:
    """One HPIPM OCP QP of fixed size with its workspaces; fill the data arrays, then `solve`.

    Data arrays (float64, written in place; a matrix is stored column-major as HPIPM reads it, so
    the numpy array holds its transpose):
      A (N, nx, nx): A[k] = A_k^T;  B (N, nu, nx): B[k] = B_k^T;  b (N, nx).
      Q (N+1, nx, nx); S (N+1, nx, nu): S[k] = S_k^T (S_k is nu x nx); R (N+1, nu, nu);
      q (N+1, nx); r (N+1, nu); lbu, ubu (N+1, nu).
    Stage 0 has no state (its A, Q, S, q are not read) and stage N no input (its B-side rows are
    not read).

    Solution: `step` (N+1, nx + nu), row k = [dx_k, du_k] (dx_0 = 0; du_N = 0), i.e. the step of
    the OCP's interleaved decision vector (x_0, u_0, ..., x_N) once flattened.

    Args:
      horizon, nx, nu: N and the stage sizes.
      iter_max: HPIPM's iteration limit.
      mode: HPIPM's preset ("speed_abs", "speed", "balance", "robust").
    """

    def __init__(self, horizon: int, nx: int, nu: int, *, iter_max: int = 30, mode: str = "speed_abs"):
        n = self.horizon = int(horizon)
        self.nx, self.nu = int(nx), int(nu)
        # The same QP twice: without bounds HPIPM solves the KKT system in one Riccati recursion
        # (~1/4 of the interior-point iterations' cost), and when that minimiser keeps within the
        # bounds it is the solution; only otherwise does the bounded interior-point solve run.
        self._free = _Solver(n, nx, nu, bounded=False, iter_max=iter_max, mode=mode)
        self._boxed = _Solver(n, nx, nu, bounded=True, iter_max=iter_max, mode=mode)

        self.A, self.B, self.b = np.zeros((n, nx, nx)), np.zeros((n, nu, nx)), np.zeros((n, nx))
        self.Q, self.S, self.R = np.zeros((n + 1, nx, nx)), np.zeros((n + 1, nx, nu)), np.zeros((n + 1, nu, nu))
        self.q, self.r = np.zeros((n + 1, nx)), np.zeros((n + 1, nu))
        self.lbu, self.ubu = np.zeros((n + 1, nu)), np.zeros((n + 1, nu))
        self.step = np.zeros((n + 1, nx + nu))

        # Pointer tables, built once: HPIPM reads the arrays above through them on every solve.
        unused = np.zeros(max(nx, nu) ** 2)  # read for the blocks this QP does not have (size 0)
        scratch = np.zeros(2 * (nx + nu))  # written with the multipliers, which are not used
        none, discard = _pointers([unused] * (n + 1)), _pointers([scratch] * (n + 1))
        self._input_index = (ctypes.c_int * nu)(*range(nu))
        self._no_index = (ctypes.c_int * max(nx, nu))()
        idxbu = (_INT_P * (n + 1))(*[ctypes.cast(self._input_index, _INT_P)] * (n + 1))
        no_idx = (_INT_P * (n + 1))(*[ctypes.cast(self._no_index, _INT_P)] * (n + 1))
        self._keep = (unused, scratch)
        self._set_all = (
            _pointers(self.A), _pointers(self.B), _pointers(self.b), _pointers(self.Q), _pointers(self.S),
            _pointers(self.R), _pointers(self.q), _pointers(self.r),
            no_idx, none, none,  # idxbx, lbx, ubx: no state bounds
            idxbu, _pointers(self.lbu), _pointers(self.ubu),  # (not read by the unbounded QP)
            none, none, none, none,  # C, D, lg, ug: no general constraints
            none, none, none, none, no_idx, no_idx, none, none)  # Zl, Zu, zl, zu, idxs, idxs_rev, ls, us
        self._get_all = (_pointers(self.step[:, nx:]), _pointers(self.step[:, :nx]),
                         *[discard] * 9)  # ls, us, pi, lam_lb, lam_ub, lam_lg, lam_ug, lam_ls, lam_us
        self._du = self.step[:n, nx:]
        self._lbu, self._ubu = self.lbu[:-1], self.ubu[:-1]  # the bounds of the stages with an input

    def solve(self) -> tuple[str, int]:
        """Solve the QP held in the data arrays into `step`; returns (status, interior-point iterations).

        status is one of `STATUS`; "success" means exact (the unbounded minimiser was feasible,
        0 iterations) or HPIPM met its tolerances.
        """
        status, iterations = self._free.solve(self._set_all, self._get_all)
        du = self._du
        if status == "success" and ((du >= self._lbu) & (du <= self._ubu)).all():
            return status, iterations
        return self._boxed.solve(self._set_all, self._get_all)
