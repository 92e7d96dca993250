"""The `physics` fleet: N MJCF quadrotors in MuJoCo, each flown by its flight controller.

Each robot's reference is a `PathFollower` advancing along its current path at its LP speeds (the
same follower the kinematic fleet uses as the robot itself). Per control period: every controller's
`update` with the reference sampled over its horizon; per physics step: every controller's `actuate`
(the inner rate loop), the rotor commands applied, one MuJoCo step. The physics steps of a period run
for all robots in one compiled call (flight/stepping.py) whenever every robot flies its NMPC plan; the
Python loop here is its reference and flies the rest (an SE(3) fallback, other controllers or models).

With `[flight] profile` other than ideal (mjtestbed/realism.py) the controllers see only the on-board
estimate (position, velocity, attitude from the estimator; body rates from the noisy, biased gyro less
its estimated bias; rotor thrusts from their own motor model), are built from a perturbed model, and
their commands reach the rotors through the radio latency, the rotors' thrust scatter and the battery
sag. `positions()` stays the truth (Z and the metrics use it); `estimated_positions()` is the estimate.
"""

from __future__ import annotations

import dataclasses
import logging
import math
import time
from dataclasses import asdict
from typing import Callable

import numba
import numpy as np

from mjtestbed import controllers
from mjtestbed.controllers.base import FleetReference, TrackingReference
from mjtestbed.controllers.state import FleetState
from mjtestbed.errors import FlightFault
from mjtestbed.flight import estimation, realism, stepping
from mjtestbed.flight.fleet import FollowerFleet, reference_from_path, references_from_paths, separation_settings
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.flight.separation import SeparationFilter
from mjtestbed.flight.world import Arena, WindParams
from mjtestbed.flight.world.compose import robot_prefix
from mjtestbed.planning.paths import sample_followers_scaled
from mjtestbed.scenario import Scenario

log = logging.getLogger(__name__)


def controller_config(scenario: Scenario) -> dict:
    """The controller's options with the scenario's rates filled in."""
    options = dict(scenario.controller.options)
    options["control_dt"] = scenario.control_dt
    options["physics_dt"] = scenario.world.physics_dt
    return options


def batched_update(fleet: list) -> Callable[[FleetState, FleetReference], None]:
    """One control period's updates from the fleet's state and references: one `update_many` call
    when every controller is of one class (the NMPC batches its stage references), else each one's `update`."""
    kinds = {type(controller) for controller in fleet}
    if len(kinds) == 1:
        batched = kinds.pop().update_many
        return lambda states, references: batched(fleet, states, references)

    def each(states: FleetState, references: FleetReference) -> None:
        for r, controller in enumerate(fleet):
            controller.update(states.robot(r), references[r])

    return each


def batched_actuate(fleet: list) -> Callable[[FleetState], np.ndarray]:
    """One physics step's rotor commands (N, 4) from the fleet's state: one `actuate_many` call when
    every controller is of one class (the NMPC batches its rate loops), else each one's `actuate`."""
    kinds = {type(controller) for controller in fleet}
    if len(kinds) == 1:
        batched = kinds.pop().actuate_many
        return lambda states: batched(fleet, states)
    return lambda states: np.stack([c.actuate(states.robot(r)) for r, c in enumerate(fleet)])


def separated_references(references, offset: np.ndarray, rate: np.ndarray, separation: SeparationFilter, nominal_at,
                         *, owned: bool = False):
    """The references (a FleetReference, or a list of TrackingReferences) moved by the separation
    filter: its step's offsets (N, 2) m and rates (N, 2) m/s for the coming period, the filter, and
    ``nominal_at(times)`` -> (N, H, 2) m, every robot's nominal planar point at those times (needed
    only for a list whose horizons differ; a FleetReference carries them).

    The horizon is where the filter will put the reference: SeparationFilter.predict runs its law over
    the horizon's samples for all robots together (the barrier's future depends on the neighbours'
    futures). Its first sample is the filtered point moving at the filtered velocity of this period's
    step (the path's plus ``rate``): continuous from period to period. A robot the prediction leaves
    alone keeps its reference, untouched (bit for bit: the filter's law adds exact zeros there).
    Measured on swarm16 in physics (seeds 0 / 1; largest tracking error, 99.9th percentile, closest
    approach of the true centres): an earlier heuristic prediction (the path shifted by the offset as the
    pull back shrinks it, plus the current hold fading over 0.8 s) 0.17 / 0.18 m, 0.134 / 0.137 m, 0.267 /
    0.284 m; this one 0.153 / 0.143 m, 0.080 / 0.075 m, 0.347 / 0.342 m, the largest errors then the
    same as with the filter off (LP speed changes stepping the references; taken up at speeds.accel_max
    since: 0.0998 / 0.091 m, 0.073 / 0.069 m, 0.346 / 0.340 m; with horizons that show the paths deforming
    (PathFollower.sample), 2026-12-25 on another machine: 0.074 / 0.070 m, 0.064 / 0.065 m, 0.346 / 0.342 m); the head-on and
    crossing encounters of tests/test_separation.py 0.082 / 0.092 -> 0.066 / 0.066 m, closest 0.247 /
    0.279 -> 0.342 / 0.361 m.

    ``owned``: a FleetReference's arrays are the caller's to move in place (else they are copied first)."""
    if isinstance(references, FleetReference):  # every robot at once, in one compiled pass
        moved = np.empty(len(offset), dtype=np.bool_)
        offsets, rates = separation.predict(references.position[:, :, :2], references.times, offset, moved=moved)
        if not _moved_rows(moved, np.asarray(rate, dtype=float)):
            return references
        position, velocity = references.position, references.velocity
        if not owned:  # the followers' arrays are the caller's: copy once
            position, velocity = position.copy(), velocity.copy()
        _move_rows(position, velocity, offsets, rates, rate, moved)
        return dataclasses.replace(references, position=position, velocity=velocity)
    # the robots grouped by their horizons' times
    keys: dict[bytes, list[int]] = {}
    for r, ref in enumerate(references):
        keys.setdefault(np.asarray(ref.times, dtype=float).tobytes(), []).append(r)
    out, moved_any, rate = list(references), False, np.asarray(rate, dtype=float)
    one = np.ones(1, dtype=np.bool_)
    for rows in keys.values():
        times = references[rows[0]].times
        moved = np.empty(len(offset), dtype=np.bool_)
        offsets, rates = separation.predict(nominal_at(times), times, offset, moved=moved)
        _moved_rows(moved, rate)
        for r in (r for r in rows if moved[r]):
            ref = references[r]
            position, velocity = ref.position.copy(), ref.velocity.copy()
            _move_rows(position[None], velocity[None], offsets[r:r + 1], rates[r:r + 1], rate[r:r + 1], one)
            out[r] = TrackingReference.of_arrays(ref.times, position, velocity)
            moved_any = True
    return out if moved_any else references


@numba.njit(cache=True)
def _moved_rows(moved, rate):  # pragma: no cover (compiled)
    """moved (N,) from the prediction, or'd in place with a non-zero step rate (N, 2); returns how many moved."""
    count = 0
    for i in range(len(moved)):
        moved[i] = moved[i] or rate[i, 0] != 0.0 or rate[i, 1] != 0.0
        count += moved[i]
    return count


@numba.njit(cache=True)
def _move_rows(position, velocity, offsets, rates, rate, moved):  # pragma: no cover (compiled)
    """Horizons (N, H, 3), in place, at the rows where moved: shifted by the predicted offsets and rates
    (N, H, 2), the first sample's velocity the step's own (the path's plus rate (N, 2)); one call, no
    gathered copies (tests/test_physics_batched.py holds it to the plain numpy formulation, to the bit)."""
    for i in range(len(moved)):
        if not moved[i]:
            continue
        for c in range(2):
            first = velocity[i, 0, c] + rate[i, c]
            for h in range(position.shape[1]):
                position[i, h, c] += offsets[i, h, c]
                velocity[i, h, c] += rates[i, h, c]
            velocity[i, 0, c] = first


class PhysicsFleet(FollowerFleet):
    """Robots as rigid bodies in one MuJoCo arena, satisfying `mjtestbed.flight.fleet.Fleet`."""

    def __init__(self, scenario: Scenario, paths: list[np.ndarray], speed: float, frame: WorldFrame, *,
                 fused: bool = True):
        """fused: fly the physics steps in the compiled loop of flight/stepping.py where it applies (the
        same numbers as the Python loop, which `fused=False` keeps: tests compare the two)."""
        super().__init__(paths, speed, frame, separation=separation_settings(scenario),
                         accel_limit=scenario.speeds.accel_max)
        world = scenario.world
        self.realism = scenario.flight.resolved()
        wind_speed, gusts = world.wind_speed, world.gust_intensity
        if wind_speed == 0 and gusts == 0:  # outdoor's default wind applies when the world sets none
            wind_speed, gusts = self.realism.wind_speed, self.realism.gust_intensity
        wind = None
        if wind_speed > 0 or gusts > 0:
            wind = WindParams(mean=np.array([wind_speed, 0.0, 0.0]), gust_std=gusts)
        starts = frame.to_world(np.stack([f.position for f in self.followers]))
        self.arena = Arena(len(paths), physics_dt=world.physics_dt, initial_positions=starts, wind=wind,
                           rng=np.random.default_rng(scenario.seed), arena_size=2 * frame.scale,
                           **({"model_xml": world.model} if world.model else {}))
        n = len(paths)
        streams = realism.realism_streams(scenario.seed, n)
        model = self.arena.params
        if self.realism.estimated:
            model = realism.perturbed_params(self.arena.params, self.realism, streams["mismatch"][0])
        self.controller_params = model
        self.controllers = [controllers.make(scenario.controller.kind, model, controller_config(scenario))
                            for _ in paths]
        self.steps_per_control = scenario.physics_steps_per_control
        self.has_estimator = self.realism.estimated
        self._actuate = batched_actuate(self.controllers)
        # the fused per-physics-step loop (flight/stepping.py) when the controllers' class offers a batch
        self._rate_loop_batch = getattr(type(self.controllers[0]), "rate_loop_batch", None)
        if len({type(c) for c in self.controllers}) != 1 or self._rate_loop_batch is None:
            self._rate_loop_batch = lambda controllers: None
        self._fused = stepping.ArenaSteps(self.arena) if fused and stepping.ArenaSteps.applies(self.arena) else None
        self._timing = {"flight.controller_update": 0.0, "flight.steps": 0.0, "flight.estimator": 0.0}
        self._update = batched_update(self.controllers)
        # the one horizon every robot's reference is sampled over (None: the controllers' differ)
        times = self.controllers[0].reference_times
        same = all(np.array_equal(c.reference_times, times) for c in self.controllers)
        self._reference_times = times if same else None
        self._extended_times: dict[float, np.ndarray] = {}  # dt -> the horizon's times and dt (_sample_and_separate)
        self.arena.reset()
        states = self.arena.fleet_state()
        if self.realism.estimated:
            self._setup_estimation(streams, states)
            states = self._estimate
        for r, controller in enumerate(self.controllers):
            controller.reset(states.robot(r))

    def _setup_estimation(self, streams: dict, truth: FleetState) -> None:
        """The lab / outdoor pieces: IMU read-out, fix FIFO, estimator, motor model, radio FIFO, rotor gains."""
        r, dt, n = self.realism, self.arena.physics_dt, self.arena.n_robots
        m = self.arena.model
        adr = lambda name: np.array([m.sensor_adr[m.sensor(robot_prefix(i) + name).id] for i in range(n)])  # noqa: E731
        self._imu_idx = np.concatenate([adr("body_gyro")[:, None] + np.arange(3),
                                        adr("body_linacc")[:, None] + np.arange(3)], axis=1).astype(np.int64)  # (N, 6)
        self._streams = streams
        self._gyro_bias = self._noise("imu_bias", (3,), r.imu_gyro_bias)
        self._accel_bias = self._noise("imu_bias", (3,), r.imu_accel_bias)
        rate, latency, position_std = r.fix()
        drift_std, drift_time = r.fix_drift()
        self.mocap = realism.MotionCapture(int(round(1.0 / (rate * dt))), r.steps(latency, dt), position_std,
                                           r.attitude_std, streams["mocap"], drift_std=drift_std,
                                           drift_time=drift_time, drift_rngs=streams["gnss_drift"], physics_dt=dt)
        S = self.steps_per_control
        # the estimate starts where the fixes put the robot: on the ground it has had minutes of them, so
        # a slowly varying fix error (GNSS drift) is in it from the start, not a jump at the first fix
        believed = dataclasses.replace(truth, position=truth.position + self.mocap.drift)
        self.estimator = realism.StateEstimator(
            believed, physics_dt=dt, steps_per_control=S, fix_steps=self.mocap.every,
            max_age=self.mocap.delay + self.mocap.every, accel_std=r.imu_accel_std, gyro_std=r.imu_gyro_std,
            position_std=r.fix_error_std(), attitude_std=r.attitude_std, gravity=self.arena.params.gravity)
        hover = np.full((n, 4), self.arena.params.hover_thrust)
        self.motor_model = realism.MotorModel(self.controller_params.motor_time_constant, dt, hover)
        self.radio = realism.LatencyBuffer(r.steps(r.radio_latency, dt), hover)
        self.battery = realism.BatterySag(r.battery_sag, r.battery_sag_duration)
        self.rotor_gains = realism.rotor_gains(r, streams["scatter"])
        self._imu_batch = np.zeros((S, n, 6))  # this period's raw IMU samples: gyro, accel
        self._rates_batch = np.zeros((S, n, 3))  # the body rates the inner loop flew on
        self._step = 0
        # the state the controllers see: arrays owned here, updated in place
        self._estimate = FleetState(self.estimator.position.copy(), self.estimator.velocity.copy(),
                                    self.estimator.quaternion.copy(), np.zeros((n, 3)), self.motor_model.thrusts)

    def _draws(self, effect: str) -> realism.NormalDraws:
        """One effect's standard normal draws, each robot's from its own stream (made at the first use)."""
        draws = vars(self).setdefault("_normal_draws", {})
        if effect not in draws:
            draws[effect] = realism.NormalDraws(self._streams[effect])
        return draws[effect]

    def _noise(self, effect: str, shape: tuple, std: float) -> np.ndarray:
        """(N, *shape) white noise of one effect, each robot's row from its own stream: its next values,
        drawn ahead in blocks (realism.NormalDraws; the same numbers as one Generator call per robot and draw)."""
        return self._draws(effect).take(math.prod(shape)).reshape(self.arena.n_robots, *shape) * std

    def advance(self, dt: float) -> None:
        """Fly one control period of dt seconds (an integer number of physics steps)."""
        steps = int(round(dt / self.arena.physics_dt))
        if steps != self.steps_per_control:
            raise ValueError(f"advance({dt}) must be one control period ({self.steps_per_control} physics steps)")
        if self.separation is not None and self._reference_times is not None:
            references, separation = self._sample_and_separate(dt)
        else:
            references, separation = self.sample_references(), self._separate(dt)
        if separation is not None:  # _sample_and_separate's arrays are fresh: moved in place
            references = separated_references(references, *separation, self.separation, self._nominal_at,
                                              owned=self._reference_times is not None)
        self.fly_period(references)
        self._stack.advance(dt)

    def sample_references(self) -> FleetReference | list:
        """Every robot's reference over its controller's horizon, from its follower, not moved: one
        FleetReference for all (one batched sample) when the controllers share their horizon, else a list."""
        if self._reference_times is not None:
            return references_from_paths(self._stack, self._reference_times, frame=self.frame)
        return [reference_from_path(follower, controller.reference_times, frame=self.frame)
                for controller, follower in zip(self.controllers, self.followers)]

    def _nominal_at(self, times: np.ndarray) -> np.ndarray:
        """Every robot's nominal planar reference (N, H, 2) m at ``times`` s ahead (its follower's point)."""
        frame = self.frame
        return sample_followers_scaled(self._stack, np.asarray(times, dtype=float), scale=frame.scale,
                                       height=frame.altitude)[0][:, :, :2]

    def _sample_and_separate(self, dt: float) -> tuple[FleetReference, tuple]:
        """`sample_references` and `_separate(dt)` from one batched sample of the followers: the
        horizon's times and dt after them. Each time's sample is computed on its own, so the horizon's
        rows are `sample_references`'s and the first and last planar points `_separate`'s own sample
        (at 0 and dt; its height is not read), exactly: half the followers' gathering per period."""
        times = self._reference_times
        extended = self._extended_times.get(dt)
        if extended is None:
            extended = self._extended_times[dt] = np.append(times, dt)
        frame = self.frame
        position, velocity = sample_followers_scaled(self._stack, extended, scale=frame.scale, height=frame.altitude)
        separation = self.separation.step(position[:, 0, :2], position[:, -1, :2], dt)
        # contiguous copies of the horizon's rows: what references_from_paths hands the controllers
        references = FleetReference(times, np.ascontiguousarray(position[:, :-1]), np.ascontiguousarray(velocity[:, :-1]))
        return references, separation

    def fly_period(self, references) -> None:
        """One control period: each controller's update towards its reference (a FleetReference, or
        a list of TrackingReferences), then the physics steps."""
        clock = time.perf_counter
        t0 = clock()
        states = self._estimate if self.realism.estimated else self.arena.fleet_state()
        if not isinstance(references, FleetReference):
            stacked = FleetReference.stack(references)  # None: differing horizons, the list stays a list
            references = references if stacked is None else stacked
        if isinstance(references, FleetReference):
            self._update(states, references)
        else:
            for r, controller in enumerate(self.controllers):
                controller.update(states.robot(r), references[r])
        t1 = clock()
        self._steps()
        t2 = clock()
        if self.realism.estimated:
            self._estimate_period()
        t3 = clock()
        self._timing["flight.controller_update"] += t1 - t0
        self._timing["flight.steps"] += t2 - t1
        self._timing["flight.estimator"] += t3 - t2
        crashed = self.arena.crashed()
        if np.any(crashed):
            robots = ", ".join(f"robot_{r}" for r in np.flatnonzero(crashed))
            raise FlightFault(f"{robots} crashed at t = {self.arena.time:.2f} s (contact, upside down or NaN state)")

    def _fused_batch(self):
        """The controllers' rate loop, setpoints and hover thrusts for `stepping.fly_steps` this period, or
        None for the Python loop: fused stepping off or not applicable (see mjtestbed/flight/stepping.py),
        a robot on the SE(3) fallback, or the first period (its first step goes through `mujoco.mj_step`,
        which turns a MuJoCo error into an exception)."""
        if self._fused is None or self.arena.time == 0.0:
            return None
        return self._rate_loop_batch(self.controllers)

    def _steps(self) -> None:
        """The control period's physics steps: compiled where they can be (flight/stepping.py), else in Python."""
        batch = self._fused_batch()
        rate_offsets = self._rate_offsets() if self.realism.estimated else None
        if batch is not None:
            self._steps_fused(batch, rate_offsets)
        elif rate_offsets is not None:
            self._steps_python(rate_offsets)
        else:
            self._steps_true()

    def _steps_true(self) -> None:
        """The ideal profile: the controllers read the true state every step."""
        for _ in range(self.steps_per_control):
            commands = self._actuate(self.arena.fleet_state())
            self.arena.apply_checked_rotor_thrusts(commands)  # actuate never commands NaN
            self.arena.step(1)

    def _rate_offsets(self) -> np.ndarray:
        """(S, N, 3) gyro noise + bias - estimated bias for each step of the period (drawn once per period)."""
        r, S = self.realism, self.steps_per_control
        out = np.empty((S, self.arena.n_robots, 3))
        estimation.rate_offsets(self._draws("imu").take(S * 3), r.imu_gyro_std, self._gyro_bias,
                                self.estimator.gyro_bias, out)
        return out

    def _steps_python(self, rate_offsets: np.ndarray) -> None:
        """lab / outdoor: one control period of physics steps on estimates, in Python (the reference of
        `stepping.fly_steps`, which flies the same arithmetic compiled).

        Per step: the last gyro sample (noise, bias, less the estimated bias; MuJoCo's sensors after a
        step hold the rates at its start) is the body rate the inner loop sees; its command goes into
        the controller's motor model (its thrust estimate) and, late by the radio latency and scaled by
        the rotors' gains and the battery, to MuJoCo. A fix of the true pose is taken every fix period
        and delivered after its latency. Nothing is allocated per step but the command arrays.
        """
        S, arena = self.steps_per_control, self.arena
        sensordata, imu_idx, imu_batch = arena.data.sensordata, self._imu_idx, self._imu_batch
        mocap = self.mocap
        gains = self.rotor_gains * self.battery.gain(arena.time)
        estimate, rates, rates_batch = self._estimate, self._estimate.body_rates, self._rates_batch
        actuate, motor_model, radio_push = self._actuate, self.motor_model.step, self.radio.push
        apply, physics_step, take, add = arena.apply_checked_rotor_thrusts, arena.step, np.take, np.add
        step, every = self._step, mocap.every
        for k in range(S):
            commands = actuate(estimate)  # on the rates of the last gyro sample
            motor_model(commands)
            apply(radio_push(commands) * gains)
            physics_step(1)
            sample = imu_batch[k]
            take(sensordata, imu_idx, out=sample)  # the step's gyro (at its start) and specific force
            add(sample[:, :3], rate_offsets[k], out=rates)
            rates_batch[k] = rates
            step += 1
            if step % every == 0:
                mocap.sample(step, arena.positions(), arena.quaternions())
        self._step = step

    def _steps_fused(self, batch: tuple, rate_offsets: np.ndarray | None) -> None:
        """One control period of physics steps in one compiled call (`stepping.fly_steps`): the arithmetic
        of `_steps_python` (lab / outdoor, rate_offsets given) or `_steps_true` (ideal, None)."""
        loop, setpoints, hover = batch
        S, fused, n = self.steps_per_control, self._fused, self.arena.n_robots
        non_finite = np.zeros(n, dtype=np.int64)
        windy, gust, gust_a, gust_b, draws, mean = fused.wind(S)
        rotor_min, rotor_max = fused.rotor_limits
        if rate_offsets is not None:
            est, mocap, radio = self._estimate, self.mocap, self.radio
            gains = self.rotor_gains * self.battery.gain(self.arena.time)
            ring, ring_at = radio.ring_state()
            fixes = S // mocap.every + 1
            fix_steps, fix_positions, fix_quaternions = np.zeros(fixes, dtype=np.int64), np.zeros((fixes, n, 3)), np.zeros((fixes, n, 4))
            step, ring_at, taken = stepping.fly_steps(
                fused.model, fused.data, S, True, *fused.arrays, *fused.rotors, fused.pos_idx,
                fused.quat_idx, fused.rate_idx, fused.dof_idx, self._imu_idx, setpoints, hover, *loop.kernel_constants,
                rotor_min, rotor_max, est.body_rates, est.rotor_thrusts, self.motor_model.alpha, ring, ring_at, gains,
                np.ascontiguousarray(rate_offsets), self._imu_batch, self._rates_batch, self._step, mocap.every,
                fix_steps, fix_positions, fix_quaternions, windy, gust, gust_a, gust_b, draws, mean, non_finite)
            radio.set_ring_index(ring_at)
            self._step = step
            for j in range(taken):
                mocap.sample(int(fix_steps[j]), fix_positions[j], fix_quaternions[j])
        else:
            none3, none4 = np.zeros((n, 3)), np.zeros((n, 4))
            stepping.fly_steps(
                fused.model, fused.data, S, False, *fused.arrays, *fused.rotors, fused.pos_idx,
                fused.quat_idx, fused.rate_idx, fused.dof_idx, np.zeros((n, 6), dtype=np.int64), setpoints, hover,
                *loop.kernel_constants, rotor_min, rotor_max, none3, none4, 0.0, np.zeros((1, n, 4)), 0, none4,
                np.zeros((S, n, 3)), np.zeros((S, n, 6)), np.zeros((S, n, 3)), 0, 1, np.zeros(1, dtype=np.int64),
                np.zeros((1, n, 3)), np.zeros((1, n, 4)), windy, gust, gust_a, gust_b, draws, mean, non_finite)
        for r in np.flatnonzero(non_finite):
            self.controllers[r].count_non_finite(non_finite[r])

    def _estimate_period(self) -> None:
        """After a period's physics steps: the estimator integrates its IMU samples (accelerometer noise
        and bias added here) and applies the fixes that arrived; the controllers' state follows it
        (StateEstimator.update, one compiled call for all robots)."""
        S = self.steps_per_control
        self.estimator.update(self._rates_batch, self._imu_batch, self._accel_bias,
                              self._draws("imu").take(S * 3), self.realism.imu_accel_std, self.mocap,
                              self._step, self._estimate)

    def estimated_positions(self) -> np.ndarray:
        """(N, 3) where the robots believe they are, m (the truth under the ideal profile)."""
        return self._estimate.position.copy() if self.realism.estimated else self.positions()

    def flight_report(self) -> dict:
        """summary.json `flight`: the profile's resolved constants, and the controller's model against the truth."""
        true, model = self.arena.params, self.controller_params
        report = self.realism.as_dict()
        report["controller_model"] = {"mass": model.mass, "true_mass": true.mass,
                                      "inertia": np.asarray(model.inertia).tolist(),
                                      "true_inertia": np.asarray(true.inertia).tolist(),
                                      "motor_time_constant": model.motor_time_constant,
                                      "true_motor_time_constant": true.motor_time_constant}
        if self.realism.estimated:
            report["rotor_gains"] = self.rotor_gains.tolist()
        return report

    def positions(self) -> np.ndarray:
        return self.arena.positions()

    def quaternions(self) -> np.ndarray:
        return self.arena.quaternions()

    def timing(self) -> dict[str, float]:
        """Wall seconds in the controllers' update (NMPC solves), the physics steps (inner rate loops,
        motors, radio, MuJoCo, IMU), and the estimator's per-period update."""
        return dict(self._timing)

    def counts(self) -> dict:
        """Each controller's counters (`ControllerCounts` as a dict): cheap, for the per-iteration checks
        (its fields are ints: a shallow copy is asdict's result, without asdict's recursive copy, ~15 us a robot)."""
        return {f"robot_{r}": dict(vars(controller.counts)) for r, controller in enumerate(self.controllers)}

    def report(self) -> dict:
        """Controller counters for summary.json (solves, failures, fallbacks, ...)."""
        report = {}
        for r, controller in enumerate(self.controllers):
            stats = controller.stats
            report[f"robot_{r}"] = {**asdict(stats), "last_status": stats.last_status.code}
        return report


def one_robot_fleet(scenario: Scenario, start: np.ndarray, *, fused: bool = True) -> PhysicsFleet:
    """A PhysicsFleet of one robot of `scenario` at rest at `start` (3,) m, to be flown with `fly_period`
    (`fused`: as PhysicsFleet's).

    The fleet starts its robot at its path's first waypoint; the path is never followed (the
    references are passed to `fly_period`), so a minimal closed path at the start does.
    """
    frame = WorldFrame(scenario.world.scale, float(start[2]))
    unused_path = frame.to_env(np.asarray(start, dtype=float)) + np.array([[0.0, 0.0], [1e-3, 0.0], [0.0, 1e-3]])
    one_robot = scenario.replace(robots=dataclasses.replace(scenario.robots, count=1, initial_paths=()))
    return PhysicsFleet(one_robot, [unused_path], scenario.speeds.learning, frame, fused=fused)


def fly_manoeuvre(scenario: Scenario, reference, duration: float, *, after: float = 0.0) -> dict:
    """Fly one robot of `scenario` (its [flight] profile and controller) along a reference source
    (`mjtestbed.flight.sim`-style: (t, times ahead) -> TrackingReference, in world metres) with the physics
    fleet, starting at rest at the reference's start; returns the tracking error of the true position
    against the reference at every control tick from `after` seconds on: mean_m, rms_m, max_m, and
    the estimation error rms_estimate_m (estimate against truth), plus time, position, reference arrays.
    """
    fleet = one_robot_fleet(scenario, reference(0.0, np.zeros(1)).position[0])
    ticks = int(round(duration / scenario.control_dt))
    times, positions, references, estimates = np.zeros(ticks), np.zeros((ticks, 3)), np.zeros((ticks, 3)), np.zeros((ticks, 3))
    for k in range(ticks):
        fleet.fly_period([reference(fleet.arena.time, fleet.controllers[0].reference_times)])
        times[k] = fleet.arena.time  # MuJoCo's clock, as mjtestbed.flight.sim.fly keeps it
        positions[k] = fleet.positions()[0]
        estimates[k] = fleet.estimated_positions()[0]
        references[k] = reference(times[k], np.zeros(1)).position[0]
    keep = times >= after
    error = np.linalg.norm(positions[keep] - references[keep], axis=1)
    estimate_error = np.linalg.norm(estimates[keep] - positions[keep], axis=1)
    return {"mean_m": float(error.mean()), "rms_m": float(np.sqrt(np.mean(error**2))), "max_m": float(error.max()),
            "rms_estimate_m": float(np.sqrt(np.mean(estimate_error**2))), "time": times, "position": positions,
            "reference": references, "estimate": estimates}


def crazyswarm_figure8(profile: str, *, overrides=()) -> dict:
    """The Crazyswarm figure 8 (`mjtestbed.flight.sim.figure8_reference`: 0.76 m/s mean speed, the manoeuvre
    of Preiss et al., ICRA 2017, flown there under Vicon with < 2 cm mean position error) flown for three
    laps by one robot of the default scenario with the NMPC on `profile` (plus `--set`-style
    `overrides`); the errors of `fly_manoeuvre` over laps 2 and 3."""
    from mjtestbed import scenario as scenarios
    from mjtestbed.flight.sim import figure8_reference

    reference = figure8_reference()
    scenario = scenarios.load(scenarios.default_path(), overrides=[f"flight.profile={profile}", *overrides])
    return fly_manoeuvre(scenario, reference, 3 * reference.period, after=reference.period)
