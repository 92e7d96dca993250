"""Nearest-waypoint assignment of the quadrature grid and the per-cell sums, compiled with numba.

The Voronoi moments are the planner's largest cost: every iteration assigns each of the G grid points
to the nearest of W waypoints and sums the basis functions over each cell. In numpy that is a k-d tree
query plus sparse products (~3.5 ms on the paper scenario); here it is two passes over the grid
(~0.25 ms, BENCHMARKS.md).

The assignment sorts the points and the waypoints into the same square buckets. For each bucket's
bounding box, the smallest farthest-corner distance to a waypoint of the nearest buckets that hold
any bounds every point's nearest distance, so only waypoints no farther than that from the box are
candidates (found among the buckets within that reach, not by a scan of all W: at N = 16, W = 320,
the scan of all waypoints per bucket was most of the assignment); each point then scans its bucket's
few candidates in index order. Ties go to the lower waypoint index, as in the brute-force scan
`assign_plain` (the reference in tests), so the answer does not depend on the buckets.
"""

from __future__ import annotations

import math

import numba
import numpy as np


@numba.njit(cache=True)
def _buckets(points: np.ndarray, size: int):
    """Point indices sorted by bucket of a size x size grid over Q (CSR): (starts (size^2 + 1,), members (G,))."""
    count = np.zeros(size * size + 1, dtype=np.int64)
    bucket = np.empty(len(points), dtype=np.int64)
    for g in range(len(points)):
        bx = min(max(int(points[g, 0] * size), 0), size - 1)
        by = min(max(int(points[g, 1] * size), 0), size - 1)
        bucket[g] = by * size + bx
        count[bucket[g] + 1] += 1
    starts = np.cumsum(count)
    fill = starts[:-1].copy()
    members = np.empty(len(points), dtype=np.int64)
    for g in range(len(points)):
        members[fill[bucket[g]]] = g
        fill[bucket[g]] += 1
    return starts, members


@numba.njit(cache=True)
def _cell_of(v, size):
    """The bucket column (or row) of coordinate v, clipped to the grid as _buckets clips."""
    return min(max(int(math.floor(v * size)), 0), size - 1)


@numba.njit(cache=True)
def _assign(points, starts, members, waypoints, size):
    """Nearest waypoint of each point, the points sorted into buckets by _buckets(points, size)."""
    w_starts, w_members = _buckets(waypoints, size)
    labels = np.empty(len(points), dtype=np.int64)
    squared = np.empty(len(points))
    candidates = np.empty(len(waypoints), dtype=np.int64)
    for b in range(size * size):
        if starts[b] == starts[b + 1]:
            continue
        x0 = y0 = np.inf
        x1 = y1 = -np.inf
        for k in range(starts[b], starts[b + 1]):
            g = members[k]
            x0, x1 = min(x0, points[g, 0]), max(x1, points[g, 0])
            y0, y1 = min(y0, points[g, 1]), max(y1, points[g, 1])
        bx, by = b % size, b // size
        # an upper bound on every point's nearest distance: the least farthest-corner distance over
        # the waypoints of the nearest rings of buckets that hold any (two rings: a tighter bound)
        bound = np.inf
        found_ring = -1
        for ring in range(size):
            if found_ring >= 0 and ring > found_ring + 1:
                break
            for cy in range(max(by - ring, 0), min(by + ring, size - 1) + 1):
                for cx in range(max(bx - ring, 0), min(bx + ring, size - 1) + 1):
                    if max(abs(cx - bx), abs(cy - by)) != ring:
                        continue
                    c = cy * size + cx
                    for k in range(w_starts[c], w_starts[c + 1]):
                        i = w_members[k]
                        fx = max(waypoints[i, 0] - x0, x1 - waypoints[i, 0])
                        fy = max(waypoints[i, 1] - y0, y1 - waypoints[i, 1])
                        bound = min(bound, fx * fx + fy * fy)
                        if found_ring < 0:
                            found_ring = ring
        bound *= 1.0 + 1e-9
        reach = math.sqrt(bound) * (1.0 + 1e-9)
        n_candidates = 0
        for cy in range(_cell_of(y0 - reach, size), _cell_of(y1 + reach, size) + 1):
            for cx in range(_cell_of(x0 - reach, size), _cell_of(x1 + reach, size) + 1):
                c = cy * size + cx
                for k in range(w_starts[c], w_starts[c + 1]):
                    i = w_members[k]
                    gx = max(x0 - waypoints[i, 0], waypoints[i, 0] - x1, 0.0)
                    gy = max(y0 - waypoints[i, 1], waypoints[i, 1] - y1, 0.0)
                    if gx * gx + gy * gy <= bound:
                        candidates[n_candidates] = i
                        n_candidates += 1
        # ascending indices: the scan below keeps the lower index on ties
        for a in range(1, n_candidates):
            v = candidates[a]
            j = a - 1
            while j >= 0 and candidates[j] > v:
                candidates[j + 1] = candidates[j]
                j -= 1
            candidates[j + 1] = v
        for k in range(starts[b], starts[b + 1]):
            g = members[k]
            x, y = points[g, 0], points[g, 1]
            best, best_d2 = -1, np.inf
            for c in range(n_candidates):
                i = candidates[c]
                dx, dy = x - waypoints[i, 0], y - waypoints[i, 1]
                d2 = dx * dx + dy * dy
                if d2 < best_d2:
                    best, best_d2 = i, d2
            labels[g], squared[g] = best, best_d2
    return labels, squared


@numba.njit(cache=True)
def _cell_sums(points, labels, squared, n_waypoints, basis_starts, basis_index, basis_value, n_basis, weight):
    mass = np.zeros((n_waypoints, n_basis))
    first = np.zeros((n_waypoints, n_basis, 2))
    second = np.zeros((n_waypoints, n_basis))
    for g in range(len(points)):
        i = labels[g]
        x, y, d2 = points[g, 0], points[g, 1], squared[g]
        for k in range(basis_starts[g], basis_starts[g + 1]):
            j = basis_index[k]
            v = weight * basis_value[k]
            mass[i, j] += v
            first[i, j, 0] += v * x
            first[i, j, 1] += v * y
            second[i, j] += v * d2
    return mass, first, second


def bucket_count(n_points: int, n_waypoints: int = 1) -> int:
    """Buckets per side: about 64 points per bucket (a few candidate waypoints each), and at most
    about one waypoint per bucket (so that a bucket's candidates stay few as W grows)."""
    return max(1, int(math.sqrt(n_points / 64.0)), int(math.sqrt(n_waypoints)))


def assign(points: np.ndarray, waypoints: np.ndarray, *, point_buckets=None) -> tuple[np.ndarray, np.ndarray]:
    """Nearest waypoint of each point: (labels (G,), squared distances (G,)).

    Args:
      points: (G, 2) query points in Q = [0, 1]^2.
      waypoints: (W, 2) waypoints in Q, W >= 1.
      point_buckets: a function of the bucket count giving bucket_points(points, count), for points
        that stay the same from call to call (QuadratureGrid.point_buckets keeps them).
    """
    points = np.ascontiguousarray(points, dtype=float)
    waypoints = np.ascontiguousarray(waypoints, dtype=float)
    if len(waypoints) == 0 or not (np.isfinite(waypoints).all() and np.isfinite(points).all()):
        raise ValueError("assign needs at least one waypoint, and finite points and waypoints")
    size = bucket_count(len(points), len(waypoints))
    starts, members = bucket_points(points, size) if point_buckets is None else point_buckets(size)
    return _assign(points, starts, members, waypoints, size)


def bucket_points(points: np.ndarray, size: int) -> tuple[np.ndarray, np.ndarray]:
    """The points' indices by bucket of a size x size grid over Q (CSR: starts (size^2 + 1,), members (G,))."""
    return _buckets(np.ascontiguousarray(points, dtype=float), size)


def assign_plain(points: np.ndarray, waypoints: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The brute-force reference of `assign`: all G x W distances, the first minimum."""
    squared = np.sum((np.asarray(points)[:, None, :] - np.asarray(waypoints)[None]) ** 2, axis=-1)
    labels = np.argmin(squared, axis=1)
    return labels, squared[np.arange(len(labels)), labels]


class SparseBasis:
    """The basis values on the grid points, kept row by row without the zeros (CSR).

    Args:
      values: (G, m) K_j at each grid point; truncated Gaussians are zero at most of them.
    """

    def __init__(self, values: np.ndarray):
        values = np.asarray(values, dtype=float)
        nonzero = values != 0.0
        self.n_basis = values.shape[1]
        self.starts = np.concatenate([[0], np.cumsum(nonzero.sum(axis=1))]).astype(np.int64)
        rows, cols = np.nonzero(nonzero)
        self.index = cols.astype(np.int64)
        self.value = values[rows, cols]

    def cell_sums(self, points: np.ndarray, labels: np.ndarray, squared: np.ndarray, n_waypoints: int,
                  weight: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Per-cell sums: (mass (W, m), first (W, m, 2), second_about (W, m)), each times ``weight``.

        mass[i, j] = weight sum_{g in V_i} K_j(q_g); first adds a factor q_g, second_about a factor
        |q_g - p_i|^2 (``squared``). points (G, 2), labels (G,), squared (G,).
        """
        return _cell_sums(np.ascontiguousarray(points, dtype=float), labels, squared, n_waypoints,
                          self.starts, self.index, self.value, self.n_basis, float(weight))
