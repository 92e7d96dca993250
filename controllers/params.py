"""The constants a controller is built from: a quadrotor's mass, inertia, rotor layout and limits.

Defined here, beside the controllers that read them, so that controllers/ imports nothing of mjtestbed/;
the MuJoCo side fills one in from the MJCF model.
"""

from __future__ import annotations

import dataclasses

import numpy as np

__all__ = ["QuadrotorParams"]


@dataclasses.dataclass(frozen=True, eq=False)
class QuadrotorParams:
    """Physical constants of one quadrotor, in SI units: what a controller knows of the robot it flies.

    Read off a compiled MJCF model by mjtestbed/flight/world/quadrotor.py (`read_params`), so the MJCF
    file stays the one place where a constant is written down; a realism profile may hand a controller
    perturbed ones (the controller does not know the robot exactly).

    Frames: body x forward, y left, z up; the body origin is the centre of mass and the body
    axes are its principal axes.

    Attributes:
        mass: total mass of the robot (all of its bodies), kg.
        inertia: (3,) principal moments of inertia about the CoM, kg m^2.
        rotor_positions: (4, 3) rotor sites (thrust application points) in the body frame, m.
        rotor_spin: (4,) +1/-1, the sign of rotor k's reaction torque: the yaw torque about body z
            is rotor_spin[k] * yaw_torque_coef * thrust_k. +1 is a rotor spinning clockwise seen from
            above (its angular velocity points along -z).
        yaw_torque_coef: reaction torque per newton of thrust, m.
        thrust_min: lowest thrust of one rotor, N.
        thrust_max: highest thrust of one rotor, N.
        motor_time_constant: first-order lag from commanded to produced thrust, s.
        linear_drag: (3,) body-frame linear drag coefficients, N/(m/s): the drag force along body
            axis i is -linear_drag[i] * (v_body[i] - w_body[i]), v the velocity of the CoM and w the
            wind, both expressed in the body frame.
        gravity: magnitude of gravitational acceleration, m/s^2.
    """

    mass: float
    inertia: np.ndarray
    rotor_positions: np.ndarray
    rotor_spin: np.ndarray
    yaw_torque_coef: float
    thrust_min: float
    thrust_max: float
    motor_time_constant: float
    linear_drag: np.ndarray
    gravity: float

    @property
    def hover_thrust(self) -> float:
        """Thrust per rotor that balances gravity, m g / 4, N."""
        return self.mass * self.gravity / 4.0

    @property
    def arm_length(self) -> float:
        """Distance from the CoM to a rotor axis in the body xy plane, m."""
        return float(np.mean(np.linalg.norm(self.rotor_positions[:, :2], axis=1)))

    def allocation_matrix(self) -> np.ndarray:
        """(4, 4) matrix A with [T, tau_x, tau_y, tau_z] = A @ thrusts (N, N m), body frame.

        Row 0 is the collective thrust along body z; rows 1-2 are r_k x (0, 0, f_k) (roll torque
        y_k f_k, pitch torque -x_k f_k); row 3 the rotors' reaction torques.
        """
        x, y = self.rotor_positions[:, 0], self.rotor_positions[:, 1]
        return np.stack([np.ones(4), y, -x, self.rotor_spin * self.yaw_torque_coef])
