"""The state of one quadrotor as the controllers see it."""

from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass(frozen=True, eq=False)
class RobotState:
    """Kinematic and motor state of one quadrotor at one instant.

    Attributes:
        position: (3,) centre of mass in the world frame, m (the body origin is the CoM).
        velocity: (3,) CoM velocity in the world frame, m/s.
        quaternion: (4,) w, x, y, z, rotating body-frame vectors into the world frame.
        body_rates: (3,) angular velocity in the body frame, rad/s.
        rotor_thrusts: (4,) thrust each rotor produces now (after the motor lag), N.
    """

    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    body_rates: np.ndarray
    rotor_thrusts: np.ndarray

    def rotation_matrix(self) -> np.ndarray:
        """(3, 3) body-to-world rotation matrix R, so that v_world = R @ v_body."""
        w, x, y, z = self.quaternion
        return np.array([
            [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
            [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
            [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
        ])
