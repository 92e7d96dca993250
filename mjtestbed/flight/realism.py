"""Real flight: what the controller sees and flies with when it is not handed the simulator's truth.

Profiles (DESIGN.md section 4, `[flight] profile`; every constant's source is in
assets/quadrotor/README.md, "Flight profiles"):

* `ideal`: the controller reads the true MuJoCo state (rotor thrusts included) and is built from the
  simulated QuadrotorParams; nothing here runs.
* `lab`: motion capture (position + attitude) at its own rate, with noise and latency; a noisy, biased
  IMU (the MJCF's `body_gyro` / `body_linacc` sensors); an on-board estimator fusing both
  (`StateEstimator`); rotor commands reach the motors late (`LatencyBuffer`); the controller's model is
  off from the simulated one (`perturbed_params`) and the real rotors scatter around it per rotor;
  no rotor-thrust measurement (`MotorModel` is the controller's own guess); battery sag (`BatterySag`).
* `outdoor`: lab with a GNSS-class (RTK) position fix at a lower rate and larger latency instead of
  motion capture, its error mostly a slow drift (`MotionCapture`), an AHRS-class attitude measurement,
  and a default wind.

All randomness comes from numpy Generators spawned from the scenario seed, one stream per effect
and robot (`realism_streams`). The profiles' constants are data in mjtestbed/profiles.py; this module
holds the models that fly them and imports numpy and the controllers' state type only (the estimator's
compiled arithmetic, flight/estimation.py, on first use).
"""

from __future__ import annotations

import dataclasses
import math

import numpy as np

from mjtestbed.controllers.state import FleetState
from mjtestbed.profiles import FlightRealism

# appended, never inserted: SeedSequence children are numbered, so the earlier effects keep their streams
EFFECTS = ("mismatch", "scatter", "mocap", "imu", "imu_bias", "gnss_drift")


def realism_streams(seed: int, n_robots: int) -> dict[str, list[np.random.Generator]]:
    """One Generator per effect and robot, spawned from the scenario seed (the arena's gusts use
    `default_rng(seed)`, the root of the same SeedSequence; spawned children are independent of it)."""
    root = np.random.SeedSequence(seed)
    return {effect: [np.random.default_rng(s) for s in child.spawn(n_robots)]
            for effect, child in zip(EFFECTS, root.spawn(len(EFFECTS)))}


def perturbed_params(params, realism: FlightRealism, rng: np.random.Generator):
    """The controller's QuadrotorParams: the simulated one with mass, inertia and motor lag off.

    Each is off by exactly its configured fraction with a random sign (inertia: a sign per axis), so
    that the size of the error is what the profile says and only its direction is drawn. One model
    for the whole fleet: a lab identifies one vehicle and flies every vehicle with it; the vehicles
    then differ from it through their rotors (`rotor_gains`).
    """
    signs = rng.choice([-1.0, 1.0], size=5)
    inertia = np.asarray(params.inertia) * (1.0 + realism.inertia_error * signs[1:4])
    inertia.setflags(write=False)
    return dataclasses.replace(params, mass=params.mass * (1.0 + realism.mass_error * signs[0]), inertia=inertia,
                               motor_time_constant=params.motor_time_constant
                               * (1.0 + realism.motor_time_constant_error * signs[4]))


def rotor_gains(realism: FlightRealism, rngs: list[np.random.Generator]) -> np.ndarray:
    """(N, 4) thrust each real rotor produces per newton commanded: 1 + scatter * N(0, 1), the draw
    truncated at 3 sigma (a rotor does not push backwards)."""
    draws = np.stack([np.clip(rng.standard_normal(4), -3.0, 3.0) for rng in rngs])
    return 1.0 + realism.thrust_coef_scatter * draws


class NormalDraws:
    """Standard normal draws of N robots, robot r's from its own Generator, handed out in order: each
    ``take(k)`` gives every robot the next k values of its stream, those its own ``standard_normal``
    calls would have returned (a Generator's normals are drawn one after another, so one call for
    2k values yields the values of two calls for k, to the bit). They are drawn ahead ``block`` values
    a robot at a time: the noise of a period is a few dozen values a robot, and one Generator call
    per robot per period (16 robots: ~2 us each) cost more than the values.
    """

    def __init__(self, rngs: list[np.random.Generator], block: int = 4096):
        self._rngs, self._block = rngs, int(block)
        self._values = np.empty((len(rngs), 0))
        self._at = 0  # the next value's column in _values

    def take(self, count: int) -> np.ndarray:
        """(N, count): each robot's next ``count`` values (a view: read it, do not write it)."""
        if self._at + count > self._values.shape[1]:
            left = self._values[:, self._at:]
            values = np.empty((len(self._rngs), left.shape[1] + max(self._block, count)))
            values[:, : left.shape[1]] = left  # the values not yet taken come first
            for row, rng in zip(values, self._rngs):
                rng.standard_normal(out=row[left.shape[1]:])
            self._values, self._at = values, 0  # a new array: views handed out before stay valid
        out = self._values[:, self._at : self._at + count]
        self._at += count
        return out


class BatterySag:
    """Thrust per command falling linearly with flight time: gain(t) = 1 - sag * min(t / duration, 1).

    Why linear: a LiPo's voltage under constant load falls roughly linearly over the middle of its
    discharge, where a flight spends its time; the thrust at a fixed motor PWM falls with it.
    """

    def __init__(self, sag: float, duration: float):
        self.sag, self.duration = float(sag), float(duration)

    def gain(self, t: float) -> float:
        return 1.0 - self.sag * min(t / self.duration, 1.0)


class LatencyBuffer:
    """A FIFO of `delay` physics steps: `push(x)` returns what was pushed `delay` calls ago (the
    initial value before that). delay = 0 returns x itself. One preallocated ring, no allocation."""

    def __init__(self, delay: int, initial: np.ndarray):
        self.delay = int(delay)
        self._ring = np.repeat(np.asarray(initial, dtype=float)[None], self.delay + 1, axis=0)
        self._i = 0

    def push(self, x: np.ndarray) -> np.ndarray:
        if self.delay == 0:
            return x
        ring = self._ring
        ring[self._i] = x
        self._i = (self._i + 1) % len(ring)
        return ring[self._i]  # the oldest: written `delay` pushes ago

    def ring_state(self) -> tuple[np.ndarray, int]:
        """(the ring (delay + 1, ...), the index of the oldest entry), for a compiled loop that pushes
        itself as `push` does (write at the index, advance it, read there); `set_ring_index` after."""
        return self._ring, self._i

    def set_ring_index(self, i: int) -> None:
        self._i = int(i)


class MotionCapture:
    """Pose fixes (motion capture, or GNSS + AHRS outdoors) of N robots: every `every` physics steps the
    true pose is sampled; it is delivered `delay` steps later with white noise added (position std
    `position_std` m per axis, attitude a small body-frame rotation of std `attitude_std` rad per axis),
    each robot's noise from its own stream. Noise is drawn at delivery, all arrived fixes at once.

    A GNSS position error is mostly not white: multipath and the atmosphere's residuals keep an RTK
    fix's error correlated over minutes (assets/quadrotor/README.md), and a filter cannot average such
    an error away as it does white noise. With `drift_std` > 0 each robot's sampled position carries a
    first-order Gauss-Markov error d per axis, advanced exactly at every fix (T = every physics steps):
        d_(k+1) = a d_k + drift_std sqrt(1 - a^2) w_k,   a = exp(-T / drift_time),   w_k ~ N(0, 1),
    started from its stationary law N(0, drift_std^2), so its std is drift_std at every fix and its
    autocorrelation a^k at a lag of k fixes. Its draws are a stream of their own (`drift_rngs`), so the
    white noise is the same draw for draw with or without it.

    The fixes not yet delivered are rows [0, count) of preallocated arrays, oldest first (`pending`):
    a compiled estimator pass (StateEstimator.update) reads them there and drops the delivered ones
    itself, with no per-fix Python objects; `arrived` is the same delivery in plain numpy.
    """

    def __init__(self, every: int, delay: int, position_std: float, attitude_std: float,
                 rngs: list[np.random.Generator], *, drift_std: float = 0.0, drift_time: float = math.inf,
                 drift_rngs: list[np.random.Generator] | None = None, physics_dt: float = 0.0):
        self.every, self.delay = int(every), int(delay)
        self.position_std, self.attitude_std = float(position_std), float(attitude_std)
        self._noise = NormalDraws(rngs)
        self.drift_std = float(drift_std)
        self.drift = np.zeros((len(rngs), 3))  # each robot's slowly varying position error (m), per axis
        if self.drift_std > 0:
            if drift_rngs is None or not physics_dt > 0 or not drift_time > 0:
                raise ValueError("MotionCapture: a drift needs drift_rngs, physics_dt > 0 and drift_time > 0")
            self._drift_draws = NormalDraws(drift_rngs)
            self._drift_decay = math.exp(-self.every * physics_dt / drift_time)
            self._drift_gain = self.drift_std * math.sqrt(1.0 - self._drift_decay**2)
            self.drift = self.drift_std * self._drift_draws.take(3).reshape(len(rngs), 3)
        rows = self.delay // self.every + 2  # the most a steady delivery once per control period holds; grows
        self.taken = np.zeros(rows, dtype=np.int64)  # the pending fixes' steps, positions (N, 3), quaternions (N, 4)
        self.positions = np.zeros((rows, len(rngs), 3))
        self.quaternions = np.zeros((rows, len(rngs), 4))
        self.count = 0

    def sample(self, step: int, positions: np.ndarray, quaternions: np.ndarray) -> None:
        """Called after physics step `step` (1, 2, ...) with the true poses: samples on its period."""
        if step % self.every:
            return
        if self.count == len(self.taken):
            grow = lambda a: np.concatenate([a, np.zeros_like(a)])  # noqa: E731
            self.taken, self.positions, self.quaternions = map(grow, (self.taken, self.positions, self.quaternions))
        self.taken[self.count] = step
        if self.drift_std > 0:
            self.drift *= self._drift_decay
            self.drift += self._drift_gain * self._drift_draws.take(3).reshape(self.drift.shape)
            np.add(positions, self.drift, out=self.positions[self.count])
        else:
            self.positions[self.count] = positions
        self.quaternions[self.count] = quaternions
        self.count += 1

    def pending(self) -> list:
        """The fixes not yet delivered, oldest first: (step taken, true positions, true quaternions)."""
        return [(int(self.taken[j]), self.positions[j], self.quaternions[j]) for j in range(self.count)]

    def due(self, step: int) -> int:
        """How many of the pending fixes are delivered by step `step`."""
        count, taken, last = 0, self.taken, step - self.delay
        while count < self.count and taken[count] <= last:
            count += 1
        return count

    def noise(self, count: int) -> np.ndarray:
        """(N, 6 count) standard normal draws for `count` deliveries: each robot's in (fix, axis) order."""
        return self._noise.take(count * 6)

    def drop(self, count: int) -> None:
        """Forget the `count` oldest pending fixes (delivered)."""
        rest = self.count - count
        for rows in (self.taken, self.positions, self.quaternions):
            rows[:rest] = rows[count : self.count]
        self.count = rest

    def arrived(self, step: int) -> list:
        """The fixes delivered by step `step`, oldest first: (age in steps, measured positions (N, 3),
        true quaternions (N, 4), attitude noise (N, 3) rad)."""
        count = self.due(step)
        if not count:
            return []
        noise = self.noise(count).reshape(-1, count, 6)
        fixes = [(step - int(self.taken[j]), self.positions[j] + self.position_std * noise[:, j, :3],
                  self.quaternions[j].copy(), self.attitude_std * noise[:, j, 3:]) for j in range(count)]
        self.drop(count)
        return fixes


class MotorModel:
    """The controller's guess of the rotor thrusts (no thrust is measured): its own commands through
    its nominal first-order motor lag, exact for a command held over one physics step."""

    def __init__(self, time_constant: float, physics_dt: float, initial: np.ndarray):
        self.alpha = 1.0 - math.exp(-physics_dt / time_constant)
        self.thrusts = np.array(initial, dtype=float)
        self._scratch = np.empty_like(self.thrusts)

    def step(self, commands: np.ndarray) -> None:
        """thrusts += alpha (commands - thrusts), in place (it runs every physics step)."""
        np.subtract(commands, self.thrusts, out=self._scratch)
        self._scratch *= self.alpha
        self.thrusts += self._scratch


def steady_state_gain(F: np.ndarray, Q: np.ndarray, H: np.ndarray, R: float) -> np.ndarray:
    """The steady-state Kalman gain K (n,) of x' = F x + w (cov Q), z = H x + v (var R), by iterating
    the Riccati recursion to convergence. Computed once: all robots and axes share it."""
    P = np.eye(len(F)) * 1e-2
    K = np.zeros(len(F))
    for _ in range(20000):
        P_pred = F @ P @ F.T + Q
        S = float(H @ P_pred @ H) + R
        K_new = P_pred @ H / S
        P = P_pred - np.outer(K_new, H @ P_pred)
        if np.max(np.abs(K_new - K)) < 1e-12:
            return K_new
        K = K_new
    return K


def _hamilton_tensor() -> np.ndarray:
    """E (4, 4, 4) with (a (x) b)_c = sum_ab a_a b_b E[a, b, c]: the Hamilton product as one einsum."""
    E = np.zeros((4, 4, 4))
    basis = np.eye(4)
    for i in range(4):
        for j in range(4):
            a, b = basis[i], basis[j]
            E[i, j] = [a[0] * b[0] - a[1:] @ b[1:], *(a[0] * b[1:] + b[0] * a[1:] + np.cross(a[1:], b[1:]))]
    return E


def _rotation_tensor() -> np.ndarray:
    """T (4, 4, 3, 3) with R(q)_ij = sum_ab q_a q_b T[a, b, i, j] for a unit quaternion q (w, x, y, z)."""
    T = np.zeros((4, 4, 3, 3))
    for i in range(3):
        v = np.zeros((4,))
        v[1 + i] = 1.0
        # R e_i = q (x) (0, e_i) (x) q^*, bilinear in q
        for a in range(4):
            for b in range(4):
                qa, qb = np.eye(4)[a], np.eye(4)[b] * np.array([1.0, -1.0, -1.0, -1.0])
                T[a, b, :, i] = np.einsum("a,b,abc->c", np.einsum("a,b,abc->c", qa, v, _HAMILTON), qb, _HAMILTON)[1:]
    return T


_HAMILTON = _hamilton_tensor()
_ROTATION = _rotation_tensor()
_CONJUGATE = np.array([1.0, -1.0, -1.0, -1.0])


_HAMILTON_16 = _HAMILTON.reshape(16, 4)
_ROTATION_16 = _ROTATION.reshape(16, 9)


class StateEstimator:
    """On-board estimate of position, velocity and attitude of N robots: IMU prediction, delayed fix correction.

    Prediction (batched once per control period over its S physics-step IMU samples, all robots at
    once): the gyro, less its estimated bias, is integrated to per-step rotation vectors theta_k
    (small over 20 ms, so the rotation is first order: coning is negligible); the accelerometer's
    specific force is rotated into the world frame, gravity and the estimated accelerometer bias
    (held in the world frame, which near hover is the body frame up to the yaw) are removed, and
    v, p are integrated step by step with cumulative sums. This keeps a per-physics-step history of
    estimates long enough to reach back over the fix latency. The arithmetic, one loop over steps and
    robots, is compiled in mjtestbed/flight/estimation.py.

    Correction with a delayed fix (why not rewinding): a fix taken at step s arrives `latency` later.
    Rewinding would restore the estimate at s, correct it and re-integrate the IMU since; because the
    prediction is linear in the state (given the IMU), the same result is obtained by correcting the
    history entry at s and adding Phi(t - s) K y to every later entry, Phi the transition matrix over
    the elapsed time (Larsen, Andersen, Ravn, Poulsen, "Incorporation of time delayed measurements
    in a discrete-time Kalman filter", CDC 1998). K is the steady-state Kalman gain of the per-axis
    model [p, v, b_a] at the fix period (white accelerometer noise, slow bias random walk, fix noise),
    identical for every axis and robot, so no covariance is carried per robot. Attitude: the same for
    the per-axis model [theta, b_g] (gyro noise drives theta; the fix's attitude error in the body
    frame is the innovation), which is a complementary filter with an integral (gyro-bias) term whose
    gains are the Kalman ones.
    """

    def __init__(self, state: FleetState, *, physics_dt: float, steps_per_control: int, fix_steps: int,
                 max_age: int, accel_std: float, gyro_std: float, position_std: float, attitude_std: float,
                 gravity: float):
        n = len(state)
        self.dt, self.S, self.g = physics_dt, steps_per_control, gravity
        # the history: the last L per-step estimates are rows [end - L, end) of arrays with room for 64
        # periods more, moved back to the front when full (one copy per 64 periods, not one per period)
        self.L = max_age + steps_per_control + 1
        rows = self.L + 64 * steps_per_control
        self.p = np.repeat(np.array(state.position, dtype=float)[None], rows, axis=0)
        self.v = np.repeat(np.array(state.velocity, dtype=float)[None], rows, axis=0)
        self.q = np.repeat(np.array(state.quaternion, dtype=float)[None], rows, axis=0)
        self.end = self.L
        self.accel_bias = np.zeros((n, 3))
        self.gyro_bias = np.zeros((n, 3))
        self._gravity = np.array([0.0, 0.0, gravity])
        T = fix_steps * physics_dt
        # noise floors keep the gains finite when a profile sets a std to 0 (an exact sensor)
        sa, sg = max(accel_std, 1e-3), max(gyro_std, 1e-4)
        sp, sq = max(position_std, 1e-5), max(attitude_std, 1e-5)
        qa = sa**2 * physics_dt  # continuous accel-noise PSD of per-sample white noise
        Fp = np.array([[1, T, -T * T / 2], [0, 1, -T], [0, 0, 1]])
        Qp = qa * np.array([[T**3 / 3, T**2 / 2, 0], [T**2 / 2, T, 0], [0, 0, 0]]) + np.diag([0, 0, 1e-4 * T])
        self.Kp = steady_state_gain(Fp, Qp, np.array([1.0, 0, 0]), sp**2)
        Fq = np.array([[1, -T], [0, 1]])
        Qq = np.diag([sg**2 * physics_dt * T, 1e-6 * T])
        self.Kq = steady_state_gain(Fq, Qq, np.array([1.0, 0]), sq**2)
        e = np.arange(self.L) * physics_dt  # elapsed time since the fix, per history entry
        k = self.Kp
        self._cp = k[0] + e * k[1] - 0.5 * e * e * k[2]  # (L,): the fix's share of each later history entry
        self._cv = k[1] - e * k[2]
        self._cq = self.Kq[0] - e * self.Kq[1]

    def _room(self) -> int:
        """Where the next period's S estimates go: the history's end, after moving its last L entries
        (what a fix may still reach back to) to the front when S more would not fit."""
        end = self.end
        if end + self.S > len(self.p):
            for history in (self.p, self.v, self.q):
                history[: self.L] = history[end - self.L : end]
            end = self.L
        return end

    def predict(self, rates: np.ndarray, accel: np.ndarray) -> None:
        """Integrate one control period's IMU samples (S, N, 3) and append the S per-step estimates to
        the history. Step k: `rates` the gyro at its start less the estimated gyro bias (what the inner
        loop flew on), `accel` the measured specific force over it."""
        from mjtestbed.flight import estimation

        S, end = self.S, self._room()
        estimation.predict(self.p, self.v, self.q, end, np.ascontiguousarray(rates, dtype=float),
                           np.ascontiguousarray(accel, dtype=float), self.dt, self.accel_bias, self._gravity,
                           _HAMILTON_16, _ROTATION_16)
        self.end = end + S

    def update(self, rates: np.ndarray, imu: np.ndarray, sensor_bias: np.ndarray, accel_noise: np.ndarray,
               accel_std: float, mocap: MotionCapture, step: int, out: FleetState) -> None:
        """One control period in one compiled call (estimation.update): `predict` on the rates (S, N, 3)
        and the specific forces imu[:, :, 3:] + sensor_bias + accel_std * accel_noise (N, 3 S, each
        robot's draws in (step, axis) order), then `correct` with each fix `mocap` delivers by `step`
        (its `arrived`), the current estimate into out's position, velocity and quaternion."""
        from mjtestbed.flight import estimation

        S, end = self.S, self._room()
        count = mocap.due(step)
        estimation.update(self.p, self.v, self.q, end, rates, imu, sensor_bias, accel_noise, accel_std, self.dt,
                          self.accel_bias, self._gravity, _HAMILTON_16, _ROTATION_16, step, count, mocap.taken,
                          mocap.positions, mocap.quaternions, mocap.noise(count), mocap.position_std,
                          mocap.attitude_std, self._cp, self._cv, self._cq, float(self.Kp[2]), float(self.Kq[1]),
                          self.gyro_bias, _CONJUGATE, out.position, out.velocity, out.quaternion)
        self.end = end + S
        if count:
            mocap.drop(count)

    def correct(self, age: int, position: np.ndarray, attitude: np.ndarray, attitude_noise: np.ndarray) -> None:
        """Apply a fix taken `age` physics steps ago to that history entry and, through the transition
        over the elapsed time, to every later one (the current estimate included).

        position (N, 3) m is the measured position; attitude (N, 4) the true attitude and
        attitude_noise (N, 3) rad the measurement's small rotation error in the body frame, added to
        the innovation (to first order the same as measuring attitude (x) exp(noise), at a fraction of
        the cost)."""
        from mjtestbed.flight import estimation

        estimation.correct(self.p, self.v, self.q, self.end, int(age), np.ascontiguousarray(position, dtype=float),
                           np.ascontiguousarray(attitude, dtype=float), np.ascontiguousarray(attitude_noise, dtype=float),
                           self._cp, self._cv, self._cq, float(self.Kp[2]), float(self.Kq[1]), self.accel_bias,
                           self.gyro_bias, _HAMILTON_16, _CONJUGATE)

    @property
    def position(self) -> np.ndarray:
        return self.p[self.end - 1]

    @property
    def velocity(self) -> np.ndarray:
        return self.v[self.end - 1]

    @property
    def quaternion(self) -> np.ndarray:
        return self.q[self.end - 1]
