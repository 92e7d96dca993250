"""A minimal closed loop for tests and studies: one robot, physics at its rate, controller at its rate.

The lead's multi-rate loop (mjtestbed/loop.py) is the real one; this helper only drives one
controller in an `mjtestbed.flight.world.Arena` against a reference source, and logs what happened.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Callable

import numpy as np

from mjtestbed.controllers.base import (
    ControllerStats,
    FlightController,
    TrackingReference,
    check_rates,
)
from mjtestbed.flight.fleet import reference_from_path
from mjtestbed.flight.frames import WorldFrame

__all__ = ["FlightLog", "PathReference", "circle_reference", "figure8_reference", "fly"]

# A reference source: (t, times (H+1,) seconds ahead) -> TrackingReference. Called at the
# control rate with non-decreasing t.
ReferenceSource = Callable[[float, np.ndarray], TrackingReference]


@dataclass(frozen=True)
class FlightLog:
    """What one `fly` run did, sampled at every physics step.

    time (T,) s; position, reference (T, 3) m; thrusts (T, 4) N commanded; crashed: the arena
    reported a crash (the run then stopped); stats: the controller's stats at the end.
    """

    time: np.ndarray
    position: np.ndarray
    reference: np.ndarray
    thrusts: np.ndarray
    crashed: bool
    stats: ControllerStats

    def errors(self, *, after: float = 0.0) -> np.ndarray:
        """|position - reference| (T',) m for samples at time >= after."""
        keep = self.time >= after
        return np.linalg.norm(self.position[keep] - self.reference[keep], axis=1)

    def rms(self, *, after: float = 0.0) -> float:
        """RMS tracking error, m, over samples at time >= after."""
        e = self.errors(after=after)
        return float(np.sqrt(np.mean(e ** 2))) if len(e) else float("nan")


def circle_reference(*, center=(1.0, 1.0, 1.0), radius: float = 0.5, speed: float = 1.0) -> ReferenceSource:
    """A horizontal circle (counter-clockwise, starting at angle 0) flown at constant speed, with
    its exact velocity and centripetal acceleration."""
    center = np.asarray(center, dtype=float)
    rate = speed / radius

    def source(t: float, times: np.ndarray) -> TrackingReference:
        a = rate * (t + np.asarray(times))
        c, s = np.cos(a), np.sin(a)
        zero = np.zeros_like(a)
        return TrackingReference(times, center + radius * np.stack([c, s, zero], 1),
                                 speed * np.stack([-s, c, zero], 1),
                                 -speed * rate * np.stack([c, s, zero], 1))

    return source


def figure8_reference(*, center=(1.0, 1.0, 1.0), half_length: float = 0.8, mean_speed: float = 0.76) -> ReferenceSource:
    """A horizontal figure 8, x = c_x + A sin(w t), y = c_y + (A / 2) sin(2 w t), with its exact
    velocity and acceleration, w set so that the mean speed over a lap is `mean_speed`.

    The manoeuvre of Crazyswarm (Preiss et al., ICRA 2017, figure-8 at 0.76 m/s mean, 1.5 m/s peak);
    theirs is a polynomial from rest, this closed curve has the same mean speed and a peak of
    sqrt(2) A w = 1.46 x mean (1.1 m/s at 0.76 m/s mean).
    """
    center = np.asarray(center, dtype=float)
    theta = np.linspace(0.0, 2 * np.pi, 4001)[:-1]
    mean_factor = float(np.mean(np.sqrt(np.cos(theta) ** 2 + np.cos(2 * theta) ** 2)))  # speed / (A w)
    rate = mean_speed / (half_length * mean_factor)
    a, b = half_length, half_length / 2

    def source(t: float, times: np.ndarray) -> TrackingReference:
        s = rate * (t + np.asarray(times))
        zero = np.zeros_like(s)
        position = center + np.stack([a * np.sin(s), b * np.sin(2 * s), zero], 1)
        velocity = rate * np.stack([a * np.cos(s), 2 * b * np.cos(2 * s), zero], 1)
        acceleration = -rate**2 * np.stack([a * np.sin(s), 4 * b * np.sin(2 * s), zero], 1)
        return TrackingReference(times, position, velocity, acceleration)

    source.period = 2 * np.pi / rate
    return source


class PathReference:
    """A `mjtestbed.planning.paths.PathFollower` (environment units) as a reference source in metres.

    Advances the follower to each call's t (calls must come with non-decreasing t).
    """

    def __init__(self, follower, frame=None):
        self.follower = follower
        self.frame = WorldFrame() if frame is None else frame
        self._t = 0.0

    def __call__(self, t: float, times: np.ndarray) -> TrackingReference:
        if t > self._t:
            self.follower.advance(t - self._t)
            self._t = t
        return reference_from_path(self.follower, times, frame=self.frame)


def fly(arena, controller: FlightController, reference: ReferenceSource, duration: float, *,
        robot: int = 0) -> FlightLog:
    """Fly `controller` on robot `robot` of `arena` for `duration` s from the arena's current state.

    Every control period: update(state, reference(t, controller.reference_times)); every physics
    step: actuate(state) -> apply -> step. The log's reference is the reference at time t.
    """
    steps_per_update = check_rates(controller.control_dt, arena.physics_dt, owner="controller")
    if abs(controller.physics_dt - arena.physics_dt) > 1e-12:
        raise ValueError(f"controller.physics_dt ({controller.physics_dt}) differs from the arena's "
                         f"physics_dt ({arena.physics_dt})")
    n = int(round(duration / arena.physics_dt))
    t0 = arena.time
    times, positions, refs, thrusts = np.zeros(n), np.zeros((n, 3)), np.zeros((n, 3)), np.zeros((n, 4))
    commands = np.tile(np.array(arena.params.hover_thrust), (arena.n_robots, 4))
    controller.reset(arena.state(robot))
    crashed = False
    current: TrackingReference | None = None
    k = 0
    for k in range(n):
        t = arena.time - t0
        state = arena.state(robot)
        if k % steps_per_update == 0:
            current = reference(t, controller.reference_times)
            controller.update(state, current)
            since = 0.0
        else:
            since = (k % steps_per_update) * arena.physics_dt
        command = controller.actuate(state)
        times[k] = t
        positions[k] = state.position
        refs[k] = current.at(since)[0]
        thrusts[k] = command
        commands[robot] = command
        arena.apply_rotor_thrusts(commands)
        arena.step(1)
        if arena.crashed()[robot]:
            crashed = True
            break
    end = k + 1
    return FlightLog(times[:end], positions[:end], refs[:end], thrusts[:end], crashed, controller.stats)
