"""The inner body-rate loop, run at the physics rate: (collective thrust, body rates) -> rotor thrusts.

    tau = J K (omega_des - omega) + omega x J omega

then the shared mixer. The rotors follow their commands with a first-order lag (motor_time_constant,
30 ms on the Crazyflie model), so the loop's gain K is kept well below 1 / motor_time_constant
(phase margin), and the lag is partly pre-compensated: the command is the wanted thrust plus
`lag_compensation` times the difference between it and the thrust the rotor produces now
(RobotState.rotor_thrusts), which speeds the rotor up without the noise of a derivative.

Every method has a `_many` form over n robots with the same loop (arrays with a leading robot
axis), which is what the fleet runs at the physics rate; the one-robot forms call it with n = 1.
The arithmetic is compiled, per robot, in controllers/kernels.py (`rate_loop_row`), which the
fleet's fused per-physics-step loop runs too.
"""

from __future__ import annotations

import numpy as np
from mjtestbed.controllers.mixer import Mixer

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
        self._inertia_gains = self.inertia * self.gains
        # omega x J omega for a diagonal J: (J_z - J_y) w_y w_z, (J_x - J_z) w_z w_x, (J_y - J_x) w_x w_y
        j = self.inertia
        self._gyroscopic = np.array([j[2] - j[1], j[0] - j[2], j[1] - j[0]])
        m = self.mixer
        # loops with equal keys compute the same thrusts from the same inputs (see `thrusts_many`)
        self.key = (tuple(j), tuple(self.gains), self.lag_compensation, m.thrust_min, m.thrust_max,
                    m.allocation.tobytes())

    def thrusts(self, collective: float, rates_des: np.ndarray, state) -> np.ndarray:
        """Rotor thrust commands (4,) N for a collective thrust (N) and desired body rates (3,) rad/s.

        NaN where the state's rates or rotor thrusts are not finite (the mixer cannot mix those).
        """
        setpoint = np.empty((1, 4))
        setpoint[0, 0] = collective
        setpoint[0, 1:] = rates_des
        return self.thrusts_many(setpoint, np.reshape(state.body_rates, (1, 3)),
                                 np.reshape(state.rotor_thrusts, (1, 4)))[0]

    def thrusts_many(self, setpoints: np.ndarray, rates: np.ndarray, rotor_thrusts: np.ndarray) -> np.ndarray:
        """Rotor thrust commands (n, 4) N for n robots (controllers/kernels.py's `rate_loop_row` each).

        Args:
          setpoints: (n, 4) [collective thrust N, desired body rates (3,) rad/s].
          rates: (n, 3) measured body rates, rad/s.
          rotor_thrusts: (n, 4) thrusts the rotors produce now, N.
        Returns NaN rows where a robot's inputs are not finite.
        """
        from mjtestbed.controllers import kernels

        out = np.empty((len(setpoints), 4))
        kernels.rate_loop_rows(*self._contiguous(setpoints, rates, rotor_thrusts), *self.kernel_constants, out)
        return out

    @property
    def kernel_constants(self) -> tuple:
        """The loop's constants in the order `kernels.rate_loop_row` takes them after its state arguments:
        inertia x gains (3,), gyroscopic coefficients (3,), the mixer's inverse (4, 4), thrust_min,
        thrust_max, lag_compensation (for a compiled loop that runs this one, e.g. the fleet's)."""
        m = self.mixer
        return (self._inertia_gains, self._gyroscopic, m.inverse, m.thrust_min, m.thrust_max, self.lag_compensation)

    def compensate(self, wanted: np.ndarray, state) -> np.ndarray:
        """Motor-lag lead: wanted (4,) + c (wanted - produced), clipped to the rotor limits."""
        if self.lag_compensation == 0.0:
            return wanted
        return self.compensate_many(np.reshape(wanted, (1, 4)), np.reshape(state.rotor_thrusts, (1, 4)))[0]

    def compensate_many(self, wanted: np.ndarray, produced: np.ndarray) -> np.ndarray:
        """`compensate` for n robots: wanted and produced thrusts (n, 4) -> commands (n, 4) (kernels.lead_row)."""
        if self.lag_compensation == 0.0:
            return wanted
        from mjtestbed.controllers import kernels

        command, produced = self._contiguous(wanted, produced)
        command = command.copy() if command is wanted else command
        kernels.lead_rows(command, produced, self.mixer.thrust_min, self.mixer.thrust_max, self.lag_compensation)
        return command

    @staticmethod
    def _contiguous(*arrays: np.ndarray) -> tuple[np.ndarray, ...]:
        """C-contiguous float copies only where needed (the kernels are compiled for them)."""
        return tuple(np.ascontiguousarray(a, dtype=float) for a in arrays)
