"""What the run loop flies: the Fleet protocol, the reference every fleet follows, the kinematic fleet.

Every fleet keeps one `PathFollower` per robot (planning/paths.py): the point that advances along the
robot's current path at its LP speeds. The kinematic fleet *is* that point (the paper's simulation);
the physics fleet (flight/physics.py) samples it over the controller's horizon as the reference a
MuJoCo quadrotor tracks.
"""

from __future__ import annotations

import math
from typing import Protocol

import numpy as np

from mjtestbed.controllers.base import FleetReference, TrackingReference
from mjtestbed.errors import ScenarioError
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.flight.separation import SeparationFilter, SeparationSettings
from mjtestbed.planning.paths import FollowerStack, PathFollower, follower_positions, sample_followers_scaled


class Fleet(Protocol):
    """What the loop needs of the robots, kinematic or physical."""

    frame: WorldFrame

    # whether estimated_positions is a state estimator's (else it is the true positions: no estimator)
    has_estimator: bool

    def set_paths(self, paths: list[np.ndarray], speeds: list[np.ndarray | float], *, blend: float = 0.0,
                  speed_limit: float = math.inf) -> None: ...

    def advance(self, dt: float) -> None: ...

    def positions(self) -> np.ndarray: ...  # (N, 3) metres, true positions

    def references(self) -> np.ndarray: ...  # (N, 3) metres, what each robot is asked to be at

    def estimated_positions(self) -> np.ndarray: ...  # (N, 3) metres, where the robots believe they are

    def quaternions(self) -> np.ndarray: ...  # (N, 4) w, x, y, z body orientations

    def report(self) -> dict: ...  # counters for summary.json `fleet` (e.g. each controller's solves)

    def counts(self) -> dict: ...  # each controller's counters alone (cheap: read every iteration)

    def flight_report(self) -> dict: ...  # summary.json `flight`: the [flight] profile as flown

    def timing(self) -> dict[str, float]: ...  # wall seconds of the fleet's own parts of `flight`

    def separation_report(self) -> dict: ...  # summary.json `separation`: the filter's settings and counters


class FollowerFleet:
    """What every fleet shares: one PathFollower per robot, the reference it is asked to be at, and
    (with ``separation``) the filter that keeps those references apart (flight/separation.py)."""

    has_estimator = False

    def __init__(self, paths: list[np.ndarray], speed: float, frame: WorldFrame, *,
                 separation: SeparationSettings | None = None, accel_limit: float = math.inf):
        """accel_limit: how fast the references take up a change of speed under them (environment units
        / s^2, PathFollower); inf, the kinematic robots', steps them as the paper's simulation does."""
        self.frame = frame
        self.followers = [PathFollower(p, speed, accel_limit=accel_limit) for p in paths]
        if math.isfinite(accel_limit):  # the robots start at rest: so do their references, taking up their speed
            for follower in self.followers:  # at accel_limit (a step from 0 was the take-off's tracking transient)
                follower.speed_excess = -follower.speed_now
        self._stack = FollowerStack(self.followers, adopt=True)  # their timetables stacked for the batched sample and advance
        self.separation = None if separation is None else SeparationFilter(separation, len(paths))
        if self.separation is not None:
            close = self.separation.check_start(self._nominal_planar())
            if close:
                i, j, d = close
                raise ScenarioError(
                    f"separation: robots {i} and {j} start {d:.3f} m apart, closer than the filter distance "
                    f"{separation.filter_distance:.3f} m (separation.distance + 2 separation.tracking_allowance); "
                    "space the initial paths (world.scale, robots.zigzag_rows, robots.initial_paths)")

    def _nominal_planar(self) -> np.ndarray:
        """(N, 2) m: the followers' positions, the nominal references in the plane."""
        return self.frame.scale * follower_positions(self.followers)

    def _separate(self, dt: float) -> tuple[np.ndarray, np.ndarray] | None:
        """The separation filter's (offset, rate) (N, 2) m, m/s for the coming control period of dt s,
        or None without a filter. The nominal displacement over the period is sampled from the followers."""
        if self.separation is None:
            return None
        # every follower at once (one compiled call; each row equals its own sample, scaled, exactly)
        position, _ = sample_followers_scaled(self._stack, np.array([0.0, dt]), scale=self.frame.scale, height=0.0)
        return self.separation.step(position[:, 0, :2], position[:, 1, :2], dt)

    def separation_report(self) -> dict:
        """summary.json `separation`: the filter's settings and counters ({"enabled": False} without one)."""
        if self.separation is None:
            return {"enabled": False}
        s = self.separation.settings
        return {"enabled": True, "distance_m": s.distance, "tracking_allowance_m": s.tracking_allowance,
                "filter_distance_m": s.filter_distance, "activation_distance_m": s.activation_distance,
                **self.separation.report()}

    def set_paths(self, paths, speeds, *, blend: float = 0.0, speed_limit: float = math.inf) -> None:
        """New paths and speeds; the paths are blended in over ``blend`` seconds of flight with no
        reference faster than ``speed_limit`` (PathFollower.set_path), so the reference never jumps."""
        for follower, path, speed in zip(self.followers, paths, speeds):
            follower.speed_limit = speed_limit
            follower.set_speeds(speed)
            follower.set_path(path, blend=blend)

    def estimated_positions(self) -> np.ndarray:
        """Where the robots believe they are (N, 3) metres: here their true positions (no estimator)."""
        return self.positions()

    def references(self) -> np.ndarray:
        """(N, 3) m: the followers' points, moved by the separation filter's offsets."""
        world = self.frame.to_world(follower_positions(self.followers))
        if self.separation is not None:
            world[:, :2] += self.separation.offset
        return world

    def report(self) -> dict:
        return {}

    def counts(self) -> dict:
        return {}

    def flight_report(self) -> dict:
        return {"profile": None, "note": "kinematic mode ignores [flight]"}

    def timing(self) -> dict[str, float]:
        return {}


class KinematicFleet(FollowerFleet):
    """The paper's simulation: each robot is a point moving along its path exactly at the LP speed."""

    def advance(self, dt: float) -> None:
        self._separate(dt)  # the offsets move on with the followers; positions() adds them
        self._stack.advance(dt)

    def positions(self) -> np.ndarray:
        return self.references()  # a kinematic robot is exactly where its reference is

    def quaternions(self) -> np.ndarray:
        quaternions = np.zeros((len(self.followers), 4))
        quaternions[:, 0] = 1.0  # a point has no attitude: the identity
        return quaternions


def separation_settings(scenario) -> SeparationSettings | None:
    """The separation filter's settings of a scenario ([separation]), or None when it is off."""
    sep = scenario.separation
    if not sep.enabled:
        return None
    return SeparationSettings(distance=sep.distance, tracking_allowance=sep.tracking_allowance, rate=sep.rate,
                              recovery_gain=sep.recovery_gain, recovery_speed=sep.recovery_speed,
                              max_speed=scenario.speeds.v_max * scenario.world.scale)


def reference_from_path(follower, times: np.ndarray, *, frame=None) -> TrackingReference:
    """Sample a `PathFollower` (environment units) as a TrackingReference in metres.

    Args:
      follower: the PathFollower; it is not moved.
      times: (H+1,) seconds ahead, e.g. a controller's `reference_times`.
      frame: a `WorldFrame` (default: scale 2 m/unit, altitude 1 m).
    """
    frame = WorldFrame() if frame is None else frame
    sample = follower.sample(np.asarray(times, dtype=float))
    velocity = np.zeros((len(sample.times), 3))
    np.multiply(sample.velocity, frame.scale, out=velocity[:, :2])
    # the follower's arrays are finite (a path of finite waypoints, Q-clipped, at bounded speeds) and
    # made anew by each sample: no copy, no check (tests/test_paths.py holds this equal to the checked one)
    return TrackingReference.of_arrays(sample.times, frame.to_world(sample.position), velocity)


def references_from_paths(followers, times: np.ndarray, *, frame: WorldFrame) -> FleetReference:
    """Every `PathFollower` sampled at the same ``times`` (H+1,) s ahead as one FleetReference in
    metres: robot r's reference is `reference_from_path(followers[r], times, frame=frame)` exactly
    (the same arithmetic, batched by planning.paths.sample_followers_scaled; tests/test_paths.py)."""
    times = np.asarray(times, dtype=float)
    position, velocity = sample_followers_scaled(followers, times, scale=frame.scale, height=frame.altitude)
    return FleetReference(times, position, velocity)
