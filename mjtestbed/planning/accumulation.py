"""The accumulation field Z on the points of interest, eq. (9).

Z grows at phi(q) where no footprint covers q and shrinks by c for each robot whose footprint covers
q, never below zero. Over a step in which the coverage is constant the rate is constant, so
Z(t + dt) = max(0, Z(t) + (phi - c n_covering) dt) is the exact solution of (9), not an approximation.
"""

from __future__ import annotations

import functools

import numpy as np


def covering_counts(points: np.ndarray, robot_positions: np.ndarray, radius: float) -> np.ndarray:
    """How many footprints of ``radius`` cover each point: points (m, 2), robot_positions (N, 2) -> (m,)."""
    dx = points[:, 0:1] - robot_positions[:, 0]  # (m, N) each: fewer, smaller temporaries than (m, N, 2);
    dy = points[:, 1:2] - robot_positions[:, 1]  # dx^2 + dy^2 is the sum of the squares exactly
    return np.count_nonzero(dx * dx + dy * dy <= radius**2, axis=1)


class AccumulationField:
    """Z on a fixed set of points, consumed by circular footprints of a fixed radius.

    Args:
      points: (m, 2) points of interest, environment units.
      growth: (m,) true growth rates phi(q) > 0.
      consumption_rate: c, the rate at which one covering footprint lowers Z.
      radius: the consuming footprint radius (the planning rho inflated, DESIGN.md section 4).
    """

    def __init__(self, points: np.ndarray, growth: np.ndarray, *, consumption_rate: float, radius: float):
        self.points = np.asarray(points, dtype=float)
        self.growth = np.asarray(growth, dtype=float)
        self.consumption_rate = float(consumption_rate)
        self.radius = float(radius)
        self.values = np.zeros(len(self.points))

    def step(self, robot_positions: np.ndarray, dt: float) -> None:
        """Advance Z by dt with the robots held at robot_positions (N, 2) over the step: Z = max(0, Z +
        (phi - c n_covering) dt), n_covering as `covering_counts` counts it, in one compiled pass (it runs
        every control period; tests/test_accumulation.py holds it to that numpy formulation, to the bit)."""
        _compiled_step()(self.points, np.ascontiguousarray(robot_positions, dtype=float), float(self.radius**2),
                         self.growth, self.consumption_rate, float(dt), self.values)

    @property
    def mean(self) -> float:
        return float(np.mean(self.values)) if len(self.values) else 0.0

    @property
    def max(self) -> float:
        return float(np.max(self.values)) if len(self.values) else 0.0


def _step_kernel(points, robots, radius2, growth, consumption_rate, dt, values):  # pragma: no cover (compiled)
    """AccumulationField.step element by element: point q's covering count (dx^2 + dy^2 <= rho^2, dx as
    covering_counts takes it), its rate phi - c n, and Z + rate dt clipped at 0 as np.maximum does
    (NaN kept; a tie of signed zeros keeps Z + rate dt)."""
    for q in range(len(points)):
        count = 0
        for r in range(len(robots)):
            dx, dy = points[q, 0] - robots[r, 0], points[q, 1] - robots[r, 1]
            if dx * dx + dy * dy <= radius2:
                count += 1
        z = values[q] + (growth[q] - consumption_rate * count) * dt
        values[q] = z if z >= 0.0 or z != z else 0.0


@functools.cache
def _compiled_step():
    """`_step_kernel` compiled by numba on first use (cached on disk), not at import."""
    import numba

    return numba.njit(cache=True)(_step_kernel)
