"""Geometric tracking control on SE(3) (Lee, Leok, McClamroch, CDC 2010), the baseline controller.

In the world frame with z up (the paper has z down; the signs of g e3 flip accordingly):

    F   = -k_x e_x - k_v e_v + m g e3 + m a_d          (desired force, world)
    f   = F . R e3                                       (collective thrust)
    R_d = [b1_d, b2_d, b3_d],  b3_d = F / |F|,  b2_d = b3_d x b1_c / |.|,  b1_d = b2_d x b3_d
    e_R = 1/2 vee(R_d^T R - R^T R_d),   e_W = W - R^T R_d W_d    (W_d = 0: no jerk reference)
    M   = -k_R e_R - k_W e_W + W x J W

with b1_c = (cos yaw, sin yaw, 0). The whole law runs in `actuate`, at the physics rate, on the
reference interpolated at the time elapsed since the last `update` (a polyline reference is
piecewise linear, so that is exact between corners). The wrench goes through the shared mixer and
the rate loop's motor-lag lead (controllers/inner.py, mixer.py: one definition of each).
The desired force is limited to `max_tilt` and to the rotors' total thrust so that saturation
tilts less instead of flipping.

The feedforward a_d of a reference without acceleration (a path follower's polyline: its
acceleration is zero on the segments and a Dirac impulse at each vertex) is the velocity's change
over the next `acceleration_window` W seconds, a_d(t) = (v(t + W) - v(t)) / W. Why: without it the
law flies a curve of centripetal acceleration a_c, turning at w rad/s, a_c / |k_x/m - w^2 + i w k_v/m|
off (47 mm on a 0.3 m circle at 0.5 m/s; 0.16 m at 1 m/s), and meets a corner only once it has
passed it; the difference spreads each vertex's impulse over W and starts it W early, which is the
preview the law lacks. W = 0.2 s: the 0.3 m polygon at 0.5 m/s 6 mm RMS; robot 0's zig-zag at 1 m/s
321 -> 38 mm RMS (tests/test_nmpc_flight.py).

Batched: `actuate_many` runs the law for n robots in one compiled loop over the robot axis
(`_wrenches`, numba), then the mixer and the lag lead on (n, 4) arrays; `actuate` is that call with
n = 1, so the two are one definition and agree bit for bit (each row's arithmetic is a scalar loop
that does not depend on n; tests/test_controllers_contract.py). Why compiled: the law is ~40 small
vector operations per robot, which in numpy cost ~1 us each whatever the array length; one numba
pass over 16 robots costs less than one of them (BENCHMARKS.md, "SE(3) batched").
"""

from __future__ import annotations

import itertools
import math
from collections.abc import Sequence
from dataclasses import dataclass

import numba
import numpy as np
from mjtestbed.controllers.base import (
    ControllerCounts,
    ControllerStats,
    FleetReference,
    TrackingReference,
    as_triple,
    check_rates,
)
from mjtestbed.controllers.inner import BodyRateLoop
from mjtestbed.controllers.mixer import Mixer
from mjtestbed.controllers.state import FleetState, RobotState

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
      acceleration_window: W, s, > 0: a reference without acceleration gets (v(t + W) - v(t)) / W
        (the module docstring says why). Any W: `reference_times` reaches W beyond the period's end
        (a multiple of control_dt was required once, which broke an NMPC whose loop.control_hz made
        0.2 s no multiple of its period, e.g. 12 Hz).
    """

    control_dt: float = 0.02
    physics_dt: float = 0.002
    position_gain: tuple = (16.0, 16.0, 25.0)
    velocity_gain: tuple = (7.0, 7.0, 9.0)
    attitude_gain: tuple = (300.0, 300.0, 100.0)
    rate_gain: tuple = (30.0, 30.0, 15.0)
    max_tilt: float = 0.6
    lag_compensation: float = 1.0
    acceleration_window: float = 0.2

    def __post_init__(self):
        check_rates(self.control_dt, self.physics_dt, owner="se3")
        if not (np.isfinite(self.acceleration_window) and self.acceleration_window > 0):
            raise ValueError(f"se3.acceleration_window must be > 0 s, got {self.acceleration_window!r}")
        for name in ("position_gain", "velocity_gain", "attitude_gain", "rate_gain"):
            object.__setattr__(self, name, as_triple(getattr(self, name), f"se3.{name}"))
        if not (0 < self.max_tilt < np.pi / 2):
            raise ValueError(f"se3.max_tilt must be in (0, pi/2) rad, got {self.max_tilt!r}")
        if not (np.isfinite(self.lag_compensation) and self.lag_compensation >= 0):
            raise ValueError(f"se3.lag_compensation must be >= 0, got {self.lag_compensation!r}")


# The per-robot constants of the law, one row per robot in a batch (`SE3Controller._constants`): the
# first column of each 3-vector (k_x, k_v: world x, y, z; k_R, k_W, J: body axes), then scalars.
_KX, _KV, _KR, _KW, _INERTIA = 0, 3, 6, 9, 12
_MASS, _GRAVITY, _TAN_TILT, _THRUST_CAP = 15, 16, 17, 18
_N_CONSTANTS = 19

_serials = itertools.count(1)  # every reference / batch membership gets a number never used again


@numba.njit(cache=True, error_model="numpy")
def _segment(times, length, t):
    """(i, j, f): a sampled value at t is a[i] + f (a[j] - a[i]), held beyond the ends.

    `TrackingReference.at`'s interpolation, over the first `length` entries of `times` (a batch pads
    shorter references)."""
    if length == 1 or t <= times[0]:
        return 0, min(1, length - 1), 0.0
    if t >= times[length - 1]:
        return length - 2, length - 1, 1.0
    i = 0
    while times[i + 1] <= t:  # the last i with times[i] <= t (< length - 1: t < times[length - 1])
        i += 1
    span = times[i + 1] - times[i]
    return i, i + 1, (t - times[i]) / span if span > 0 else 0.0


@numba.njit(cache=True, error_model="numpy")
def _velocity_change(times, lengths, velocity, window, out):
    """out[r, k] = (v_r(t_k + W_r) - v_r(t_k)) / W_r: the feedforward of references without acceleration.

    times (n, H), lengths (n,), velocity (n, H, 3), window (n,) s; v held beyond the last sample."""
    for r in range(times.shape[0]):
        for k in range(lengths[r]):
            i, j, f = _segment(times[r], lengths[r], times[r, k] + window[r])
            for c in range(3):
                ahead = velocity[r, i, c] + f * (velocity[r, j, c] - velocity[r, i, c])
                out[r, k, c] = (ahead - velocity[r, k, c]) / window[r]


@numba.njit(cache=True, error_model="numpy")  # (x / 0 is inf / nan, not an exception: a zero quaternion)
def _wrenches(times, lengths, ref_position, ref_velocity, ref_acceleration, ref_yaw, elapsed,
              position, velocity, quaternion, rates, constants, out):
    """The SE(3) law (module docstring) for n robots: out (n, 4) = [f, M] per robot.

    Reference (n, H, .) sampled at each robot's `elapsed` (n,) s; measured state (n, 3) / (n, 4);
    constants (n, _N_CONSTANTS). A non-finite input gives a non-finite row (the caller's fallback).
    """
    e_x, e_v, f_d, ref, A = np.empty(3), np.empty(3), np.empty(3), np.empty(10), np.empty((3, 3))
    for r in range(times.shape[0]):
        c = constants[r]
        m, g = c[_MASS], c[_GRAVITY]
        i, j, f = _segment(times[r], lengths[r], elapsed[r])
        for k in range(3):
            ref[k] = ref_position[r, i, k] + f * (ref_position[r, j, k] - ref_position[r, i, k])
            ref[3 + k] = ref_velocity[r, i, k] + f * (ref_velocity[r, j, k] - ref_velocity[r, i, k])
            ref[6 + k] = ref_acceleration[r, i, k] + f * (ref_acceleration[r, j, k] - ref_acceleration[r, i, k])
        yaw = ref_yaw[r, i] + f * (ref_yaw[r, j] - ref_yaw[r, i])
        # R (body -> world) of the normalised quaternion (w, x, y, z), as state.quat_to_rotation
        q0, q1, q2, q3 = quaternion[r, 0], quaternion[r, 1], quaternion[r, 2], quaternion[r, 3]
        qn = math.sqrt(q0 * q0 + q1 * q1 + q2 * q2 + q3 * q3)
        w, x, y, z = q0 / qn, q1 / qn, q2 / qn, q3 / qn
        R = ((1 - 2 * (y * y + z * z), 2 * (x * y - w * z), 2 * (x * z + w * y)),
             (2 * (x * y + w * z), 1 - 2 * (x * x + z * z), 2 * (y * z - w * x)),
             (2 * (x * z - w * y), 2 * (y * z + w * x), 1 - 2 * (x * x + y * y)))
        # desired force F = -k_x e_x - k_v e_v + m a_d + m g e3 (world)
        for k in range(3):
            e_x[k] = position[r, k] - ref[k]
            e_v[k] = velocity[r, k] - ref[3 + k]
            f_d[k] = -c[_KX + k] * e_x[k] - c[_KV + k] * e_v[k] + m * ref[6 + k]
        f_d[2] += m * g
        # the limit: vertical at least 0.2 m g (never thrust down), tilt at most max_tilt, |F| at most
        # the rotors' total thrust: saturation tilts less instead of flipping
        floor = 0.2 * m * g
        if floor > f_d[2]:  # (not max(): a NaN stays NaN, for the caller's fallback)
            f_d[2] = floor
        h = math.sqrt(f_d[0] * f_d[0] + f_d[1] * f_d[1])
        h_max = f_d[2] * c[_TAN_TILT]
        if h > h_max:
            f_d[0] *= h_max / h
            f_d[1] *= h_max / h
        norm = math.sqrt(f_d[0] * f_d[0] + f_d[1] * f_d[1] + f_d[2] * f_d[2])
        if norm > c[_THRUST_CAP]:
            for k in range(3):
                f_d[k] *= c[_THRUST_CAP] / norm
            norm = math.sqrt(f_d[0] * f_d[0] + f_d[1] * f_d[1] + f_d[2] * f_d[2])
        # R_d = [b1, b2, b3]: b3 along F, b2 = b3 x b1_c normalised, b1 = b2 x b3
        b3x, b3y, b3z = f_d[0] / norm, f_d[1] / norm, f_d[2] / norm
        cx, cy = math.cos(yaw), math.sin(yaw)
        b2x, b2y, b2z = -b3z * cy, b3z * cx, b3x * cy - b3y * cx
        n2 = math.sqrt(b2x * b2x + b2y * b2y + b2z * b2z)
        b2x, b2y, b2z = b2x / n2, b2y / n2, b2z / n2
        b1x, b1y, b1z = b2y * b3z - b2z * b3y, b2z * b3x - b2x * b3z, b2x * b3y - b2y * b3x
        # A = R_d^T R (A[a][b] = b_a . R[:, b]); e_R = 1/2 vee(A - A^T)
        for b in range(3):
            A[0, b] = b1x * R[0][b] + b1y * R[1][b] + b1z * R[2][b]
            A[1, b] = b2x * R[0][b] + b2y * R[1][b] + b2z * R[2][b]
            A[2, b] = b3x * R[0][b] + b3y * R[1][b] + b3z * R[2][b]
        e_r0, e_r1, e_r2 = 0.5 * (A[2, 1] - A[1, 2]), 0.5 * (A[0, 2] - A[2, 0]), 0.5 * (A[1, 0] - A[0, 1])
        # M = -k_R e_R - k_W W + W x J W (W_d = 0)
        w0, w1, w2 = rates[r, 0], rates[r, 1], rates[r, 2]
        j0, j1, j2 = c[_INERTIA] * w0, c[_INERTIA + 1] * w1, c[_INERTIA + 2] * w2  # J W (J diagonal)
        out[r, 0] = f_d[0] * R[0][2] + f_d[1] * R[1][2] + f_d[2] * R[2][2]  # f = F . R e3
        out[r, 1] = -c[_KR] * e_r0 - c[_KW] * w0 + (w1 * j2 - w2 * j1)
        out[r, 2] = -c[_KR + 1] * e_r1 - c[_KW + 1] * w1 + (w2 * j0 - w0 * j2)
        out[r, 3] = -c[_KR + 2] * e_r2 - c[_KW + 2] * w2 + (w0 * j1 - w1 * j0)


class _Batch:
    """The references, clocks and constants of n SE(3) controllers stacked on a robot axis.

    Built when the controllers given to `actuate_many` change or one of them is updated (the fleet:
    once per control period), reused at every physics step in between. A controller's serial
    changes when it is updated and when it joins a batch; a batch runs only while its members'
    serials are the ones it recorded, so a retired batch never runs again. While they are, a
    member's clock (time since its update) lives in the batch's `elapsed`, else in its own
    `_elapsed`: no clock is advanced twice or lost.
    """

    def __init__(self, controllers: Sequence["SE3Controller"], states: FleetState):
        n = len(controllers)
        refs, elapsed, windows = [], np.empty(n), np.empty(n)
        for r, c in enumerate(controllers):
            if c._reference is None:  # never reset: hold where it is, as reset would
                c.reset(states.robot(r))
            refs.append(c._reference)
            elapsed[r] = c._clock()
            windows[r] = c.config.acceleration_window
        previous = controllers[0]._batch
        if previous is not None and previous.controllers == controllers:  # the same robots, updated
            self.controllers, self.physics_dt = previous.controllers, previous.physics_dt
            self.constants, self.hover, self.groups = previous.constants, previous.hover, previous.groups
        else:
            self.controllers = list(controllers)
            self.physics_dt = np.array([c.physics_dt for c in controllers])
            self.constants = np.stack([c._constants for c in controllers])
            self.hover = [c.params.hover_thrust for c in controllers]
            groups: dict[tuple, list[int]] = {}  # rows sharing one mixer and lag lead
            for r, c in enumerate(controllers):
                groups.setdefault(c._lag.key, []).append(r)
            self.groups = [(slice(None) if len(rows) == n else rows, controllers[rows[0]]._lag)
                           for rows in groups.values()]
        self.lengths = np.array([len(ref.times) for ref in refs], dtype=np.int64)
        h = int(self.lengths[0])
        if (self.lengths == h).all():  # the fleet's case: one array each (concatenate: half np.stack's cost)
            self.times = np.concatenate([ref.times for ref in refs]).reshape(n, h)
            self.position = np.concatenate([ref.position for ref in refs]).reshape(n, h, 3)
            self.velocity = np.concatenate([ref.velocity for ref in refs]).reshape(n, h, 3)
        else:  # padded with zeros: never read, `_segment` stays within each row's length
            h = int(self.lengths.max())
            self.times, self.position, self.velocity = np.zeros((n, h)), np.zeros((n, h, 3)), np.zeros((n, h, 3))
            for r, ref in enumerate(refs):
                self.times[r, :len(ref.times)] = ref.times
                self.position[r, :len(ref.times)] = ref.position
                self.velocity[r, :len(ref.times)] = ref.velocity
        self.acceleration = np.zeros(self.velocity.shape)
        _velocity_change(self.times, self.lengths, self.velocity, windows, self.acceleration)
        self.yaw = np.zeros(self.times.shape)
        for r, ref in enumerate(refs):
            if ref.acceleration is not None:  # a reference's own acceleration is flown as it is
                self.acceleration[r, :len(ref.times)] = ref.acceleration
            if ref.yaw is not None:
                self.yaw[r, :len(ref.times)] = ref.yaw
        self.elapsed = elapsed
        serials = []
        for r, c in enumerate(controllers):
            c._batch, c._row, c._serial = self, r, next(_serials)
            serials.append(c._serial)
        self.serials = tuple(serials)

    def actuate(self, states: FleetState) -> np.ndarray:
        """Rotor thrust commands (n, 4) N at this physics step; the clocks advance one physics_dt."""
        as_float = np.asarray
        position, velocity = as_float(states.position, dtype=float), as_float(states.velocity, dtype=float)
        quaternion, rates = as_float(states.quaternion, dtype=float), as_float(states.body_rates, dtype=float)
        wrenches = np.empty((len(self.elapsed), 4))
        _wrenches(self.times, self.lengths, self.position, self.velocity, self.acceleration, self.yaw, self.elapsed,
                  position, velocity, quaternion, rates, self.constants, wrenches)
        self.elapsed += self.physics_dt
        if len(self.groups) == 1:
            lag = self.groups[0][1]
            thrusts = lag.compensate_many(lag.mixer.thrusts_many(wrenches), states.rotor_thrusts)
        else:
            thrusts = np.empty_like(wrenches)
            for rows, lag in self.groups:
                thrusts[rows] = lag.compensate_many(lag.mixer.thrusts_many(wrenches[rows]), states.rotor_thrusts[rows])
        if not np.isfinite(thrusts).all():  # a non-finite state (or wrench): hover thrust, never NaN, counted
            for r in np.flatnonzero(~np.isfinite(thrusts).all(axis=1)):
                self.controllers[r]._non_finite += 1
                thrusts[r] = self.hover[r]
        return thrusts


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
        constants = np.empty(_N_CONSTANTS)
        inertia = np.asarray(params.inertia, dtype=float)
        constants[_KX:_KX + 3] = params.mass * np.asarray(c.position_gain)  # k_x = m (k_x / m): per unit mass
        constants[_KV:_KV + 3] = params.mass * np.asarray(c.velocity_gain)
        constants[_KR:_KR + 3] = inertia * np.asarray(c.attitude_gain)  # k_R = J (k_R / J) per body axis
        constants[_KW:_KW + 3] = inertia * np.asarray(c.rate_gain)
        constants[_INERTIA:_INERTIA + 3] = inertia
        constants[[_MASS, _GRAVITY, _TAN_TILT, _THRUST_CAP]] = (params.mass, params.gravity, np.tan(c.max_tilt),
                                                               4 * params.thrust_max)
        constants.setflags(write=False)
        self._constants = constants
        times = np.arange(3 + int(np.ceil(c.acceleration_window / c.control_dt - 1e-9))) * c.control_dt
        times.setflags(write=False)
        self._reference_times = times  # (made once: the fleet asks for it every period)
        self._reference = None  # (the property's setter: TrackingReference | None)
        self._elapsed = 0.0  # the clock while no batch holds it (see _Batch)
        self._batch: _Batch | None = None  # the last batch it joined
        self._row = 0
        self._serial = 0  # matches no batch
        self._updates = 0
        self._non_finite = 0

    @property
    def reference_times(self) -> np.ndarray:
        """Now, one and two control periods ahead (enough to interpolate within a period), and on
        by acceleration_window more (the velocity W ahead of each of the first three)."""
        return self._reference_times

    @property
    def stats(self) -> ControllerStats:
        return ControllerStats(updates=self._updates, non_finite_commands=self._non_finite)

    @property
    def counts(self) -> ControllerCounts:
        return ControllerCounts(updates=self._updates, non_finite_commands=self._non_finite)

    def reset(self, state: RobotState) -> None:
        self._start(TrackingReference.hover(state.position, self.reference_times))
        self._updates = 0
        self._non_finite = 0

    def update(self, state: RobotState, reference: TrackingReference) -> None:
        self._start(reference)
        self._updates += 1

    @staticmethod
    def update_rows(controllers: Sequence["SE3Controller"], references: FleetReference) -> None:
        """`update` of each controller i with references[i], that TrackingReference built only when it is
        read (the NMPC updates its SE(3) fallback every period, and it seldom flies: `references[i]` costs
        more than the rest of an update). The FleetReference's arrays are not changed later (its contract)."""
        for i, controller in enumerate(controllers):
            controller._pending = (references, i)
            controller._elapsed = 0.0
            controller._serial = next(_serials)
            controller._updates += 1

    @property
    def _reference(self) -> TrackingReference | None:
        """The reference being flown (built here from an `update_rows` row on its first read)."""
        if self._pending is not None:
            references, i = self._pending
            self._pending, self._flown = None, references[i]
        return self._flown

    @_reference.setter
    def _reference(self, reference: TrackingReference | None) -> None:
        self._pending, self._flown = None, reference

    def _start(self, reference: TrackingReference) -> None:
        """Fly `reference` from now: the clock restarts and the batch holding the old one is retired."""
        self._reference = reference
        self._elapsed = 0.0
        self._serial = next(_serials)

    def _clock(self) -> float:
        """Seconds since the last update: in the batch that runs it, if one does (see _Batch)."""
        batch = self._batch
        if batch is not None and batch.serials[self._row] == self._serial:
            return float(batch.elapsed[self._row])
        return self._elapsed

    def reference_acceleration(self) -> np.ndarray:
        """(H+1, 3) the acceleration a_d the law flies at the current reference's sample times: the
        reference's own, or without one its velocity change over `acceleration_window` (worked out
        when a batch is built, not in update: the NMPC updates its SE(3) fallback every period)."""
        reference = self._reference
        if reference.acceleration is not None:
            return reference.acceleration
        out = np.zeros((1, len(reference.times), 3))
        _velocity_change(reference.times[None], np.array([len(reference.times)]), reference.velocity[None],
                         np.array([self.config.acceleration_window]), out)
        return out[0]

    def actuate(self, state: RobotState) -> np.ndarray:
        return self.actuate_many([self], FleetState.of_robot(state))[0]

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
        """`actuate` of n SE(3) controllers at once, robot i's state being states.robot(i): (n, 4) N.

        The law for all robots in one compiled pass (`_wrenches`), then the mixer and the lag lead on
        (n, 4), a batch per mixer / lag setting; a non-finite row becomes hover thrust, counted. The
        stacked references are kept between calls while the same controllers come unchanged (`_Batch`).
        """
        batch = controllers[0]._batch
        if batch is None or batch.serials != tuple([c._serial for c in controllers]):  # (the same robots, none updated)
            batch = _Batch(controllers, states)
        return batch.actuate(states)
