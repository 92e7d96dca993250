"""The accumulation field Z on the points of interest, eq. (9).

Z grows at phi(q) where no footprint covers q and shrinks by c for each robot whose footprint covers
q, never below zero. Over a step in which the coverage is constant the rate is constant, so
Z(t + dt) = max(0, Z(t) + (phi - c n_covering) dt) is the exact solution of (9), not an approximation.
"""

from __future__ import annotations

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
        """Advance Z by dt with the robots held at robot_positions (N, 2) over the step."""
        rate = self.growth - self.consumption_rate * covering_counts(self.points, robot_positions, self.radius)
        np.maximum(self.values + rate * dt, 0.0, out=self.values)

    @property
    def mean(self) -> float:
        return float(np.mean(self.values)) if len(self.values) else 0.0

    @property
    def max(self) -> float:
        return float(np.max(self.values)) if len(self.values) else 0.0
