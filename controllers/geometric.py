"""Geometric tracking control on SE(3) (Lee, Leok, McClamroch, CDC 2010), the baseline controller.

In the world frame with z up (the paper has z down; the signs of g e3 flip accordingly):

    F   = -k_x e_x - k_v e_v + m g e3 + m a_d          (desired force, world)
    f   = F . R e3                                       (collective thrust)
    R_d = [b1_d, b2_d, b3_d],  b3_d = F / |F|,  b2_d = b3_d x b1_c / |.|,  b1_d = b2_d x b3_d
    e_R = 1/2 vee(R_d^T R - R^T R_d),   e_W = W - R^T R_d W_d    (W_d = 0: no jerk reference)
    M   = -k_R e_R - k_W e_W + W x J W

with b1_c = (cos yaw, sin yaw, 0). The whole law runs in `actuate`, at the physics rate, on the
reference interpolated at the time elapsed since the last `update` (a polyline reference is
piecewise linear, so that is exact between corners). The wrench goes through the shared mixer.
Corners: the reference velocity jumps there and there is no preview; the position and velocity
errors simply pull the robot round. The desired force is limited to `max_tilt` and to the rotors'
total thrust so that saturation tilts less instead of flipping.
"""

from __future__ import annotations

from collections.abc import Sequence
from dataclasses import dataclass

import numpy as np
from mjtestbed.controllers.base import (
    ControllerCounts,
    ControllerStats,
    TrackingReference,
    as_triple,
    check_rates,
    cross3,
)
from mjtestbed.controllers.inner import BodyRateLoop
from mjtestbed.controllers.mixer import Mixer
from mjtestbed.controllers.state import FleetState, RobotState, quat_to_rotation

__all__ = ["SE3Config", "SE3Controller"]


@dataclass(frozen=True)
class SE3Config:
    """SE(3) controller settings (a scenario's [controller] section with kind = "se3").

    Attributes:
      control_dt: period of `update`, s.
      physics_dt: period of `actuate`, s (control_dt an integer multiple of it).
      position_gain: (3,) k_x / m, 1/s^2 (world x, y, z).
      velocity_gain: (3,) k_v / m, 1/s.
      attitude_gain: (3,) k_R / J, 1/s^2 (body axes).
      rate_gain: (3,) k_W / J, 1/s.
      max_tilt: largest tilt of the desired thrust from vertical, rad, in (0, pi/2).
      lag_compensation: motor-lag lead, >= 0 (see controllers/inner.py).
    """

    control_dt: float = 0.02
    physics_dt: float = 0.002
    position_gain: tuple = (16.0, 16.0, 25.0)
    velocity_gain: tuple = (7.0, 7.0, 9.0)
    attitude_gain: tuple = (300.0, 300.0, 100.0)
    rate_gain: tuple = (30.0, 30.0, 15.0)
    max_tilt: float = 0.6
    lag_compensation: float = 1.0

    def __post_init__(self):
        check_rates(self.control_dt, self.physics_dt, owner="se3")
        for name in ("position_gain", "velocity_gain", "attitude_gain", "rate_gain"):
            object.__setattr__(self, name, as_triple(getattr(self, name), f"se3.{name}"))
        if not (0 < self.max_tilt < np.pi / 2):
            raise ValueError(f"se3.max_tilt must be in (0, pi/2) rad, got {self.max_tilt!r}")
        if not (np.isfinite(self.lag_compensation) and self.lag_compensation >= 0):
            raise ValueError(f"se3.lag_compensation must be >= 0, got {self.lag_compensation!r}")


def _vee(m: np.ndarray) -> np.ndarray:
    return np.array([m[2, 1], m[0, 2], m[1, 0]])


class SE3Controller:
    """Lee-Leok-McClamroch geometric controller. See the module docstring for the law."""

    kind = "se3"

    def __init__(self, params, config: SE3Config | None = None, *, mixer: Mixer | None = None):
        self.params = params
        self.config = SE3Config() if config is None else config
        self.control_dt = self.config.control_dt
        self.physics_dt = self.config.physics_dt
        self.mixer = Mixer(params) if mixer is None else mixer
        # The inner loop is used only for its lag compensation: the attitude law makes the torque.
        self._lag = BodyRateLoop(params, (1.0, 1.0, 1.0), lag_compensation=self.config.lag_compensation,
                                 mixer=self.mixer)
        c = self.config
        self._kx = params.mass * np.asarray(c.position_gain)
        self._kv = params.mass * np.asarray(c.velocity_gain)
        self._kr = np.asarray(params.inertia) * np.asarray(c.attitude_gain)
        self._kw = np.asarray(params.inertia) * np.asarray(c.rate_gain)
        self._thrust_cap = 4 * params.thrust_max
        self._reference: TrackingReference | None = None
        self._elapsed = 0.0
        self._updates = 0
        self._non_finite = 0

    @property
    def reference_times(self) -> np.ndarray:
        """(3,): now, one and two control periods ahead (enough to interpolate within a period)."""
        return np.arange(3) * self.control_dt

    @property
    def stats(self) -> ControllerStats:
        return ControllerStats(updates=self._updates, non_finite_commands=self._non_finite)

    @property
    def counts(self) -> ControllerCounts:
        return ControllerCounts(updates=self._updates, non_finite_commands=self._non_finite)

    def reset(self, state: RobotState) -> None:
        self._reference = TrackingReference.hover(state.position, self.reference_times)
        self._elapsed = 0.0
        self._updates = 0
        self._non_finite = 0

    def update(self, state: RobotState, reference: TrackingReference) -> None:
        self._reference = reference
        self._elapsed = 0.0
        self._updates += 1

    def actuate(self, state: RobotState) -> np.ndarray:
        if self._reference is None:
            self.reset(state)
        position, velocity, acceleration, yaw = self._reference.at(self._elapsed)
        self._elapsed += self.physics_dt
        wrench = self.wrench(state, position, velocity, acceleration, yaw)
        if not np.isfinite(wrench).all():  # a non-finite state: hover thrust, never NaN
            self._non_finite += 1
            return np.full(4, self.params.hover_thrust)
        thrusts = self._lag.compensate(self.mixer.thrusts(wrench), state)
        if not np.isfinite(thrusts).all():  # e.g. NaN rotor thrusts in the state
            self._non_finite += 1
            return np.full(4, self.params.hover_thrust)
        return thrusts

    def compute(self, state: RobotState, reference: TrackingReference) -> np.ndarray:
        self.update(state, reference)
        return self.actuate(state)

    @staticmethod
    def update_many(controllers: Sequence["SE3Controller"], states: FleetState, references) -> None:
        """Each controller's `update` on its robot's state and reference (a FleetReference or a list)."""
        for i, controller in enumerate(controllers):
            controller.update(states.robot(i), references[i])

    @staticmethod
    def actuate_many(controllers: Sequence["SE3Controller"], states: FleetState) -> np.ndarray:
        """Each controller's `actuate` on its robot's state, stacked (n, 4) N (not batched yet)."""
        return np.stack([c.actuate(states.robot(i)) for i, c in enumerate(controllers)])

    def wrench(self, state: RobotState, position: np.ndarray, velocity: np.ndarray,
               acceleration: np.ndarray, yaw: float) -> np.ndarray:
        """[f, M] (4,) for the desired position, velocity, acceleration (3,) world and yaw (rad)."""
        m, g = self.params.mass, self.params.gravity
        rot = quat_to_rotation(state.quaternion)
        omega = np.asarray(state.body_rates, dtype=float)
        force = (-self._kx * (np.asarray(state.position) - position) - self._kv * (np.asarray(state.velocity) - velocity)
                 + m * np.asarray(acceleration) + np.array([0.0, 0.0, m * g]))
        force = self._limit(force)
        b3 = force / np.linalg.norm(force)
        b1c = np.array([np.cos(yaw), np.sin(yaw), 0.0])
        b2 = cross3(b3, b1c)
        b2 /= np.linalg.norm(b2)
        rot_d = np.column_stack([cross3(b2, b3), b2, b3])
        e_r = 0.5 * _vee(rot_d.T @ rot - rot.T @ rot_d)
        moment = -self._kr * e_r - self._kw * omega + cross3(omega, np.asarray(self.params.inertia) * omega)
        return np.array([force @ rot[:, 2], moment[0], moment[1], moment[2]])

    def _limit(self, force: np.ndarray) -> np.ndarray:
        """Keep the desired force within max_tilt of vertical and within the rotors' total thrust."""
        vertical = max(force[2], 0.2 * self.params.mass * self.params.gravity)
        horizontal = force[:2]
        h_max = vertical * np.tan(self.config.max_tilt)
        h = np.linalg.norm(horizontal)
        if h > h_max:
            horizontal = horizontal * (h_max / h)
        force = np.array([horizontal[0], horizontal[1], vertical])
        norm = np.linalg.norm(force)
        return force * (self._thrust_cap / norm) if norm > self._thrust_cap else force
