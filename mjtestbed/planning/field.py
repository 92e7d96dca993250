"""The sensory field phi(q) = K(q)^T a: truncated Gaussian basis functions and the points of interest.

Our reading of the paper (DESIGN.md section 3), kept here in one place: the basis of Schwager et al.
(2009), K_j(q) = exp(-|q - mu_j|^2 / (2 sigma^2)) / (2 pi sigma^2) for |q - mu_j| <= rho_trunc and 0
beyond, with 25 centres mu_j on a 5 x 5 grid at 0.1, 0.3, ..., 0.9, numbered row by row from 1
(j = 1 at (0.1, 0.1), j = 5 at (0.9, 0.1), j = 6 at (0.1, 0.3), ...).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numpy as np

PAPER_SIGMA = 0.4
PAPER_RHO_TRUNC = 0.2
PAPER_GRID = 5
PAPER_ACTIVE = (3, 4, 5, 10, 15, 20, 23, 24, 25)  # 1-based indices j with a_j = PAPER_VALUE
PAPER_VALUE = 60.0


def grid_centres(n: int) -> np.ndarray:
    """Centres of an n x n grid of cells over Q = [0, 1]^2, row by row (x fastest); shape (n*n, 2)."""
    ticks = (np.arange(n) + 0.5) / n
    x, y = np.meshgrid(ticks, ticks)
    return np.stack([x.ravel(), y.ravel()], axis=1)


@dataclass(frozen=True)
class Basis:
    """Truncated Gaussian basis functions.

    Attributes:
      centres: (m, 2) centres mu_j in environment units.
      sigma: Gaussian width.
      rho_trunc: truncation radius; K_j(q) = 0 where |q - mu_j| > rho_trunc.
    """

    centres: np.ndarray
    sigma: float
    rho_trunc: float

    def __post_init__(self):
        if not self.sigma > 0:
            raise ValueError(f"field.sigma must be > 0, got {self.sigma}")
        if not self.rho_trunc > 0:
            raise ValueError(f"field.rho_trunc must be > 0, got {self.rho_trunc}")

    @property
    def size(self) -> int:
        return len(self.centres)

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """K(q) for points q of shape (..., 2); returns (..., m)."""
        return self._values(self._squared_distances(q))

    def near_truncation(self, q: np.ndarray, band: float) -> np.ndarray:
        """Whether each point q (..., 2) lies within ``band`` of some truncation circle |q - mu_j| = rho_trunc.

        K_j jumps there from exp(-rho_trunc^2 / (2 sigma^2)) of its peak to 0 (0.88 with the paper's
        sigma = 0.4, rho_trunc = 0.2: a jump of 53 phi units under a hot spot of 60), so a position
        known only to within ``band`` cannot tell which side of the jump the sensor was: K at the
        believed position and phi at the true one then disagree by up to that much (Planner.observe).
        Returns (...,) bool; band 0 gives all False.
        """
        return self._near(self._squared_distances(q), band)

    def values_near_truncation(self, q: np.ndarray, band: float) -> tuple[np.ndarray, np.ndarray]:
        """(K(q), near_truncation(q, band)) from one computation of the distances (the learning's
        per-period call)."""
        squared = self._squared_distances(q)
        return self._values(squared), self._near(squared, band)

    def _squared_distances(self, q: np.ndarray) -> np.ndarray:
        q = np.asarray(q, dtype=float)
        return np.sum((q[..., None, :] - self.centres) ** 2, axis=-1)

    def _values(self, squared: np.ndarray) -> np.ndarray:
        values = np.exp(-squared / (2 * self.sigma**2)) / (2 * np.pi * self.sigma**2)
        return np.where(squared <= self.rho_trunc**2, values, 0.0)

    def _near(self, squared: np.ndarray, band: float) -> np.ndarray:
        """|d - rho_trunc| < band from d^2: d < rho_trunc + band, and d > rho_trunc - band (always, if that is < 0)."""
        inner = self.rho_trunc - band
        near = squared < (self.rho_trunc + band) ** 2
        if inner >= 0.0:
            near &= squared > inner**2
        return np.any(near, axis=-1)


def paper_basis(*, sigma: float = PAPER_SIGMA, rho_trunc: float = PAPER_RHO_TRUNC, grid: int = PAPER_GRID) -> Basis:
    """The basis of the paper's Section IV: a grid x grid lattice of centres over Q."""
    return Basis(centres=grid_centres(grid), sigma=sigma, rho_trunc=rho_trunc)


def parameters_from_active(size: int, active: Sequence[int], value: float) -> np.ndarray:
    """The parameter vector a (size,) with a_j = value for the 1-based indices in ``active``, else 0."""
    a = np.zeros(size)
    for j in active:
        if not 1 <= j <= size:
            raise ValueError(f"field.active index {j} is outside 1..{size}")
        a[j - 1] = value
    return a


@dataclass(frozen=True)
class SensoryField:
    """phi(q) = K(q)^T a with a >= 0 (the matching condition, Assumption II.2)."""

    basis: Basis
    a: np.ndarray  # (m,)

    def __post_init__(self):
        if self.a.shape != (self.basis.size,):
            raise ValueError(f"field parameters have shape {self.a.shape}, the basis needs ({self.basis.size},)")
        if np.any(self.a < 0):
            raise ValueError("field parameters must be >= 0")

    def __call__(self, q: np.ndarray) -> np.ndarray:
        """phi at points (..., 2); returns (...)."""
        return self.basis(q) @ self.a


def points_of_interest(grid_points: np.ndarray, phi: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The points of interest: the grid points (k, 2) whose growth rate phi (k,) is positive, and
    their phi; shapes (m, 2) and (m,)."""
    interest = np.asarray(phi) > 0
    return np.asarray(grid_points)[interest], np.asarray(phi)[interest]
