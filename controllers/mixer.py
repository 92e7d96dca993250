"""The mixer: a body wrench (collective thrust, torques) to four rotor thrusts within their limits.

Shared by every controller so that the same wrench gives the same rotor commands. The allocation
matrix comes from `QuadrotorParams.allocation_matrix()`, i.e. from the MJCF model.
"""

from __future__ import annotations

import numpy as np

__all__ = ["Mixer"]


class Mixer:
    """Maps [T, tau_x, tau_y, tau_z] (N, N m, body frame) to rotor thrusts (4,) in [thrust_min, thrust_max].

    When the wrench cannot be produced it keeps, in order of priority, the roll/pitch torques, then
    the collective thrust, then the yaw torque (why: roll/pitch turn the thrust vector, which is what
    keeps the robot upright and on its path; yaw matters least): roll/pitch torques are scaled down
    only if they alone span more than the thrust band, the collective thrust is moved only as far as
    roll/pitch need, and the yaw torque is scaled down to fit what is left. The final clip only
    removes rounding.
    """

    def __init__(self, params):
        self.allocation = np.asarray(params.allocation_matrix(), dtype=float)
        self.inverse = np.linalg.inv(self.allocation)
        self.thrust_min = float(params.thrust_min)
        self.thrust_max = float(params.thrust_max)

    def wrench(self, thrusts: np.ndarray) -> np.ndarray:
        """The wrench (4,) [T, tau_x, tau_y, tau_z] that rotor thrusts (4,) produce."""
        return self.allocation @ np.asarray(thrusts, dtype=float)

    def thrusts(self, wrench: np.ndarray) -> np.ndarray:
        """Rotor thrusts (4,) for a wrench (4,) [T, tau_x, tau_y, tau_z]; always finite and in limits."""
        wrench = np.asarray(wrench, dtype=float)
        if not np.isfinite(wrench).all():
            raise ValueError(f"mixer got a non-finite wrench {wrench}")
        return self.thrusts_many(wrench[None])[0]

    def thrusts_many(self, wrenches: np.ndarray) -> np.ndarray:
        """Rotor thrusts (n, 4) for n wrenches (n, 4) at once; a row whose wrench is not finite is NaN."""
        lo, hi = self.thrust_min, self.thrust_max
        exact = wrenches @ self.inverse.T
        if lo <= exact.min() and exact.max() <= hi:  # the common case: nothing to give up (False for NaN)
            return exact
        for i in np.flatnonzero(~((exact.min(axis=1) >= lo) & (exact.max(axis=1) <= hi))):
            exact[i] = self._saturated(wrenches[i]) if np.isfinite(wrenches[i]).all() else np.nan
        return exact

    def _saturated(self, wrench: np.ndarray) -> np.ndarray:
        """Rotor thrusts (4,) for a finite wrench (4,) that the rotors cannot produce exactly."""
        lo, hi = self.thrust_min, self.thrust_max
        collective = self.inverse[:, 0] * wrench[0]
        roll_pitch = self.inverse[:, 1:3] @ wrench[1:3]
        yaw = self.inverse[:, 3] * wrench[3]

        # 3. roll/pitch alone must fit in the band [lo, hi] (spread <= hi - lo).
        spread = roll_pitch.max() - roll_pitch.min()
        if spread > hi - lo:
            roll_pitch = roll_pitch * ((hi - lo) / spread)
        # 2. move the collective thrust (equal on all rotors) as little as possible.
        base = collective + roll_pitch
        shift = max(0.0, lo - base.min()) - max(0.0, base.max() - hi)
        base = base + shift
        # 1. the largest yaw fraction s in [0, 1] with lo <= base + s * yaw <= hi.
        scale = 1.0
        for b, y in zip(base, yaw):
            if y > 0:
                scale = min(scale, (hi - b) / y)
            elif y < 0:
                scale = min(scale, (lo - b) / y)
        return np.minimum(np.maximum(base + max(scale, 0.0) * yaw, lo), hi)
