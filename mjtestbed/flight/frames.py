"""Conversions between the planner's environment units and the world's metres, and quaternion order.

The planner works on Q = [0, 1]^2 ("environment units"); the world is Q scaled by ``scale`` metres per
unit, flown at a fixed ``altitude``: world (x, y, z) = (scale * q_x, scale * q_y, altitude). MuJoCo
stores quaternions as (w, x, y, z), rerun as (x, y, z, w).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class WorldFrame:
    """Maps environment units to world metres.

    Attributes:
      scale: metres per environment unit (> 0).
      altitude: flight altitude in metres (> 0).
    """

    scale: float = 2.0
    altitude: float = 1.0

    def __post_init__(self):
        if not (np.isfinite(self.scale) and self.scale > 0):
            raise ValueError(f"world.scale must be a positive number, got {self.scale!r}")
        if not (np.isfinite(self.altitude) and self.altitude > 0):
            raise ValueError(f"world.altitude must be a positive number, got {self.altitude!r}")

    def to_world(self, q: np.ndarray, *, z: float | None = None) -> np.ndarray:
        """Points in environment units, shape (..., 2), to world metres, shape (..., 3)."""
        q = np.asarray(q, dtype=float)
        height = self.altitude if z is None else z
        return np.concatenate([self.scale * q, np.full(q.shape[:-1] + (1,), height)], axis=-1)

    def to_env(self, x: np.ndarray) -> np.ndarray:
        """World points, shape (..., 3) or (..., 2), to environment units, shape (..., 2)."""
        return np.asarray(x, dtype=float)[..., :2] / self.scale


def wxyz_to_xyzw(quaternion: np.ndarray) -> np.ndarray:
    """MuJoCo (w, x, y, z) quaternions, shape (..., 4), to rerun's (x, y, z, w)."""
    return np.roll(np.asarray(quaternion, dtype=float), -1, axis=-1)


def xyzw_to_wxyz(quaternion: np.ndarray) -> np.ndarray:
    """rerun (x, y, z, w) quaternions, shape (..., 4), to MuJoCo's (w, x, y, z)."""
    return np.roll(np.asarray(quaternion, dtype=float), 1, axis=-1)
