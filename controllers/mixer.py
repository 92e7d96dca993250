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
        self.inverse = np.ascontiguousarray(np.linalg.inv(self.allocation))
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
        """Rotor thrusts (n, 4) for n wrenches (n, 4) at once; a row whose wrench is not finite is NaN.

        The arithmetic is controllers/kernels.py's `mix_row` (compiled; the fleet's fused loop runs
        the same), which gives up the wrench in the order of the class docstring."""
        from mjtestbed.controllers import kernels

        wrenches = np.ascontiguousarray(wrenches, dtype=float)
        out = np.empty((len(wrenches), 4))
        kernels.mix_rows(wrenches, self.inverse, self.thrust_min, self.thrust_max, out)
        return out
