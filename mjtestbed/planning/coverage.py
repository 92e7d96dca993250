"""Voronoi moments of all robots' waypoints over a quadrature grid on Q = [0, 1]^2.

One Voronoi partition over every waypoint of every robot (eq. 1). The integrals of eqs. (2), (6), (7)
and (19) are midpoint sums over a g x g grid of cells. Because phi = K^T a is linear in a, the moments
are computed per basis function once per waypoint configuration (``BasisMoments``), and then give
M, L, C for any parameter vector (each robot's estimate and the truth) by one matrix product.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Sequence

import numba
import numpy as np

from mjtestbed.planning.cells import SparseBasis, assign, bucket_points
from mjtestbed.planning.field import Basis, grid_centres
from mjtestbed.planning.informative import closed_neighbours


@dataclass(frozen=True)
class QuadratureGrid:
    """Midpoints of a g x g grid over Q with the basis evaluated there once."""

    points: np.ndarray  # (G, 2)
    cell_area: float
    basis_values: np.ndarray  # (G, m)
    sparse_basis: SparseBasis  # the same values without their zeros, for the per-cell sums

    @classmethod
    def build(cls, basis: Basis, resolution: int) -> "QuadratureGrid":
        if resolution < 2:
            raise ValueError(f"planner.quadrature must be >= 2, got {resolution}")
        points = grid_centres(resolution)
        points.setflags(write=False)  # point_buckets keeps their buckets
        values = basis(points)
        return cls(points=points, cell_area=1.0 / resolution**2, basis_values=values, sparse_basis=SparseBasis(values))

    def point_buckets(self, size: int) -> tuple[np.ndarray, np.ndarray]:
        """cells.bucket_points(points, size), kept per size: the grid's points never move, and sorting
        them into buckets was a third of each assignment (G = 10^4)."""
        cache = self.__dict__.setdefault("_point_buckets", {})
        if size not in cache:
            starts, members = bucket_points(self.points, size)
            starts.setflags(write=False)
            members.setflags(write=False)
            cache[size] = starts, members
        return cache[size]


@dataclass(frozen=True)
class BasisMoments:
    """Per-waypoint moments of every basis function over its Voronoi cell, weighted by W_s.

    mass[i, j] = int_{V_i} W_s K_j dq; first[i, j] = int_{V_i} W_s K_j q dq; second_about[i, j] =
    int_{V_i} W_s K_j |q - p_i|^2 dq. With these, M_i = mass[i] @ a, L_i = first[i] @ a and the
    sensing part of H is 1/2 sum_i second_about[i] @ a.
    """

    waypoints: np.ndarray  # (W, 2), all robots' waypoints stacked
    labels: np.ndarray  # (G,) index of the waypoint whose cell holds each grid point
    mass: np.ndarray  # (W, m)
    first: np.ndarray  # (W, m, 2)
    second_about: np.ndarray  # (W, m)

    def mass_of(self, a: np.ndarray) -> np.ndarray:
        """M_i for parameters a (m,): shape (W,)."""
        return self.mass @ a

    def centroids(self, a: np.ndarray, cells: slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
        """(M (W,), C (W, 2)) for parameters a (m,), of the waypoints ``cells`` only if given (one
        robot's: each robot's law needs its own cells under its own estimate, and all W cells for
        each of N robots would grow as N^2). Zero-mass cells get C = p (so e = 0)."""
        # M over all cells, then sliced: a matrix-vector product of a slice may round differently
        # (BLAS blocking); the einsum's sums do not depend on the rows around them.
        mass = (self.mass @ a)[cells]
        first = np.einsum("imk,m->ik", self.first[cells], a)
        return mass, _centroids(mass, first, self.waypoints[cells])

    def fleet_centroids(self, estimates: np.ndarray, sizes: Sequence[int]) -> tuple[np.ndarray, np.ndarray]:
        """(M (W,), C (W, 2)) of every robot's cells under its own estimate: the r-th block of ``sizes``
        waypoints under estimates[r] (N, m). The numbers of ``centroids(estimates[r], cells of r)`` for
        every r (one matrix-vector product per robot, as there), the rest in one call for the fleet;
        the einsum over robots of equal waypoint counts sums each cell as the per-robot one does
        (tests/test_coverage.py)."""
        ends = np.cumsum(sizes)
        starts = ends - np.asarray(sizes)
        mass = np.concatenate([(self.mass @ a)[s:e] for a, s, e in zip(estimates, starts, ends)])
        if len(set(sizes)) == 1:
            first = _fleet_first_moments(self.first, np.ascontiguousarray(estimates, dtype=float), sizes[0])
        else:
            first = np.concatenate([np.einsum("imk,m->ik", self.first[s:e], a)
                                    for a, s, e in zip(estimates, starts, ends)])
        return mass, _centroids(mass, first, self.waypoints)

    def b_matrices(self) -> np.ndarray:
        """int_{V_i} W_s K(q) (q - p_i)^T dq for every waypoint: shape (W, m, 2) (eq. 19)."""
        return self.first - self.mass[:, :, None] * self.waypoints[:, None, :]

    def b_velocities(self, velocity: np.ndarray) -> np.ndarray:
        """b_matrices()[i] @ velocity[i] for every waypoint (W, m): the per-waypoint terms of eq. (19)
        for waypoint velocities (W, 2), without the (W, m, 2) temporaries (compiled; the bits of
        ``np.einsum("imk,ik->im", b_matrices(), velocity)``, tests/test_coverage.py)."""
        return _b_velocities(self.first, self.mass, self.waypoints, np.ascontiguousarray(velocity, dtype=float))

    def sensing_cost(self, a: np.ndarray) -> float:
        """sum_i int_{V_i} W_s/2 |q - p_i|^2 phi(q) dq for parameters a (m,)."""
        return 0.5 * float(np.sum(self.second_about @ a))


@numba.njit(cache=True)
def _fleet_first_moments(first, estimates, n):
    """(W, 2) first[i] @ estimates[r] for the waypoints i of robot r (the r-th block of n): each a
    sum over the basis from 0 in order, as numpy's einsum "rimk,rm->rik" sums it (its summed axis
    is strided); no fast-math (tests/test_coverage.py holds it to that einsum, bit for bit)."""
    n_rob, n_basis = estimates.shape
    out = np.empty((n_rob * n, 2))
    for r in range(n_rob):
        for i in range(r * n, (r + 1) * n):
            for k in range(2):
                total = 0.0
                for j in range(n_basis):
                    total += first[i, j, k] * estimates[r, j]
                out[i, k] = total
    return out


@numba.njit(cache=True)
def _b_velocities(first, mass, waypoints, velocity):
    """(W, m) sum_k (first[i, j, k] - mass[i, j] p_ik) v_ik, summed over k = 0, 1 from 0 in that
    order, as numpy's einsum does; no fast-math."""
    n_waypoints, n_basis = mass.shape
    out = np.empty((n_waypoints, n_basis))
    for i in range(n_waypoints):
        vx, vy = velocity[i, 0], velocity[i, 1]
        px, py = waypoints[i, 0], waypoints[i, 1]
        for j in range(n_basis):
            total = 0.0
            total += (first[i, j, 0] - mass[i, j] * px) * vx
            total += (first[i, j, 1] - mass[i, j] * py) * vy
            out[i, j] = total
    return out


def _centroids(mass: np.ndarray, first: np.ndarray, waypoints: np.ndarray) -> np.ndarray:
    """C = L / M per cell, and C = p where the cell has no mass (so e = 0 there)."""
    has_mass = mass > 1e-12
    return np.where(has_mass[:, None], first / np.where(has_mass, mass, 1.0)[:, None], waypoints)


def basis_moments(grid: QuadratureGrid, waypoints: np.ndarray, *, sensing_weight: float) -> BasisMoments:
    """Assign the grid to the nearest waypoint and integrate every basis function over each cell.

    Args:
      grid: the quadrature grid.
      waypoints: (W, 2) all robots' waypoints stacked.
      sensing_weight: W_s, integrated inside the moments as in the paper.
    """
    waypoints = np.asarray(waypoints, dtype=float)
    labels, squared = assign(grid.points, waypoints, point_buckets=grid.point_buckets)
    mass, first, second_about = grid.sparse_basis.cell_sums(grid.points, labels, squared, len(waypoints),
                                                            weight=sensing_weight * grid.cell_area)
    return BasisMoments(waypoints=waypoints, labels=labels, mass=mass, first=first, second_about=second_about)


def neighbour_cost(paths: list[np.ndarray], *, neighbour_weight: float) -> float:
    """sum_r sum_i W_n/2 |p_i - p_{i+1}|^2 over each robot's closed path (the second term of eq. 2).

    Each robot's sum as np.sum of its (n, 2) squares, the robots' sums added in order; for robots of
    equal waypoint counts in one call (rows of the (N, 2n) squares: the same pairwise sums).
    """
    sizes = [len(p) for p in paths]
    if len(set(sizes)) == 1:
        stacked = np.concatenate(paths)
        squares = ((stacked[closed_neighbours(tuple(sizes))[0]] - stacked) ** 2).reshape(len(paths), -1)
        per_robot = squares.sum(axis=1).tolist()
    else:
        per_robot = [float(np.sum((np.roll(p, -1, axis=0) - p) ** 2)) for p in paths]
    return 0.5 * neighbour_weight * sum(per_robot)


def cost(moments: BasisMoments, paths: list[np.ndarray], a: np.ndarray, *, neighbour_weight: float) -> float:
    """The locational cost H of eq. (2) for parameters a (m,)."""
    return moments.sensing_cost(a) + neighbour_cost(paths, neighbour_weight=neighbour_weight)
