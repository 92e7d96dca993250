"""The inner body-rate loop, run at the physics rate: (collective thrust, body rates) -> rotor thrusts.

    tau = J K (omega_des - omega) + omega x J omega

then the shared mixer. The rotors follow their commands with a first-order lag (motor_time_constant,
30 ms on the Crazyflie model), so the loop's gain K is kept well below 1 / motor_time_constant
(phase margin), and the lag is partly pre-compensated: the command is the wanted thrust plus
`lag_compensation` times the difference between it and the thrust the rotor produces now
(RobotState.rotor_thrusts), which speeds the rotor up without the noise of a derivative.
"""

from __future__ import annotations

import numpy as np

from controllers.base import cross3
from controllers.mixer import Mixer

__all__ = ["BodyRateLoop"]


class BodyRateLoop:
    """Body-rate tracking with the rigid-body inertia of `params`.

    Args:
      params: QuadrotorParams.
      gains: (3,) rate gains K, 1/s.
      lag_compensation: >= 0, fraction of (wanted - current rotor thrust) added to the command.
      mixer: the Mixer to use (default: one made from params).
    """

    def __init__(self, params, gains, *, lag_compensation: float = 0.0, mixer: Mixer | None = None):
        self.inertia = np.asarray(params.inertia, dtype=float)
        self.gains = np.asarray(gains, dtype=float)
        self.lag_compensation = float(lag_compensation)
        self.mixer = Mixer(params) if mixer is None else mixer

    def torque(self, rates_des: np.ndarray, rates: np.ndarray) -> np.ndarray:
        """Body torque (3,) N m for desired and measured body rates (3,) rad/s."""
        j_omega = self.inertia * rates
        return self.inertia * self.gains * (rates_des - rates) + cross3(rates, j_omega)

    def thrusts(self, collective: float, rates_des: np.ndarray, state) -> np.ndarray:
        """Rotor thrust commands (4,) N for a collective thrust (N) and desired body rates (3,) rad/s."""
        torque = self.torque(np.asarray(rates_des), state.body_rates)
        wanted = self.mixer.thrusts(np.array([collective, torque[0], torque[1], torque[2]]))
        return self.compensate(wanted, state)

    def compensate(self, wanted: np.ndarray, state) -> np.ndarray:
        """Motor-lag lead: wanted (4,) + c (wanted - produced), clipped to the rotor limits."""
        if self.lag_compensation == 0.0:
            return wanted
        command = wanted + self.lag_compensation * (wanted - np.asarray(state.rotor_thrusts, dtype=float))
        return np.clip(command, self.mixer.thrust_min, self.mixer.thrust_max)
