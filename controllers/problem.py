"""The optimal control problem as data, and one solve's result: what every solver of controllers/ocp.py
takes and gives back (acados' pattern: the model in its own module, the OCP declared as data).

    minimise   sum_{k<N} 1/2 r(x_k, u_k, y_k)^T W r(...) + 1/2 r_N(x_N, y_N)^T W_N r_N(...)
    subject to x_{k+1} - F(x_k, u_k) = 0,   x_0 = x_init,   lbu <= u_k <= ubu
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import casadi as ca
import numpy as np
from mjtestbed.controllers.base import SolverStatus

__all__ = ["OcpProblem", "OcpSolution"]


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

    # cached: a casadi query costs ~2 us, and the sizes are read on every solve
    @functools.cached_property
    def nx(self) -> int:
        return self.step.size1_in(0)

    @functools.cached_property
    def nu(self) -> int:
        return self.step.size1_in(1)

    @functools.cached_property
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

    @classmethod
    def of_fields(cls, X, U, status, iterations, solve_time, cost, w, lam_g, lam_x, return_status) -> "OcpSolution":
        """OcpSolution(X, U, ...) without the frozen dataclass's __init__ (ten object.__setattr__ calls,
        ~2 us: a fleet's NMPC builds one per robot per control period); the same object, every field
        set (tests/test_nmpc_kernels.py compares the two field by field)."""
        solution = object.__new__(cls)
        solution.__dict__.update(X=X, U=U, status=status, iterations=iterations, solve_time=solve_time, cost=cost,
                                 w=w, lam_g=lam_g, lam_x=lam_x, return_status=return_status)
        return solution
