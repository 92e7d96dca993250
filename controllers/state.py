"""The state of one quadrotor, and of the whole fleet, as the controllers see them: the one definition.

The MuJoCo arena (mjtestbed/flight/world/arena.py) reads them off the simulation; a state estimator
(a real robot's view) produces the same types, so a controller never knows which it is given.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["FleetState", "RobotState", "quat_to_rotation"]


def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """Rotation matrix (3, 3), body -> world, of a unit quaternion (4,) w, x, y, z."""
    w, x, y, z = np.asarray(q, dtype=float) / np.linalg.norm(q)
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)],
        [2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)],
        [2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)],
    ])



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
        return quat_to_rotation(self.quaternion)


@dataclasses.dataclass(frozen=True, eq=False)
class FleetState:
    """The states of all N robots at one instant, read from MuJoCo at once (one read per step).

    Attributes: RobotState's, stacked on a leading robot axis: position, velocity, body_rates
    (N, 3); quaternion, rotor_thrusts (N, 4).
    """

    position: np.ndarray
    velocity: np.ndarray
    quaternion: np.ndarray
    body_rates: np.ndarray
    rotor_thrusts: np.ndarray

    def __len__(self) -> int:
        return len(self.position)

    @classmethod
    def of_robot(cls, state: RobotState) -> "FleetState":
        """One robot's state as a fleet of one (a batched call for a single robot); views, no copies."""
        return cls(np.reshape(state.position, (1, 3)), np.reshape(state.velocity, (1, 3)),
                   np.reshape(state.quaternion, (1, 4)), np.reshape(state.body_rates, (1, 3)),
                   np.reshape(state.rotor_thrusts, (1, 4)))

    def robot(self, r: int) -> RobotState:
        """Robot r's state (its arrays are views of this one's rows)."""
        return RobotState(self.position[r], self.velocity[r], self.quaternion[r], self.body_rates[r],
                          self.rotor_thrusts[r])
