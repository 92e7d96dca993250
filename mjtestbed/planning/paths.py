"""Closed waypoint paths: zig-zag initial paths, arc length, and a reference that advances along a path.

A path is an array of waypoints, shape (n, 2); segment j runs from waypoint j to waypoint j + 1 and the
last segment wraps back to waypoint 0 (the paper's closed paths). Units are whatever the caller uses
(environment units in the planner); speeds are per segment, in those units per second.
"""

from __future__ import annotations

import functools
import itertools
import math
from dataclasses import dataclass
from typing import Sequence

import numba
import numpy as np


def segment_vectors(waypoints: np.ndarray) -> np.ndarray:
    """Segment j's vector p_{j+1} - p_j of a closed path; waypoints (n, 2) -> (n, 2)."""
    waypoints = np.asarray(waypoints, dtype=float)
    vectors = np.empty_like(waypoints)  # np.roll, in two slices: this runs at the control rate mid-blend
    np.subtract(waypoints[1:], waypoints[:-1], out=vectors[:-1])
    np.subtract(waypoints[:1], waypoints[-1:], out=vectors[-1:])
    return vectors


def segment_lengths(waypoints: np.ndarray) -> np.ndarray:
    """Lengths of the n segments of a closed path; waypoints (n, 2) -> (n,)."""
    return np.linalg.norm(segment_vectors(waypoints), axis=1)


def resample_closed(polyline: np.ndarray, n: int) -> np.ndarray:
    """n points equally spaced in arc length along the closed polyline (k, 2), starting at its first vertex."""
    vertices = np.asarray(polyline, dtype=float)
    lengths = segment_lengths(vertices)
    cumulative = np.concatenate([[0.0], np.cumsum(lengths)])
    targets = np.arange(n) * cumulative[-1] / n
    seg = np.clip(np.searchsorted(cumulative, targets, side="right") - 1, 0, len(vertices) - 1)
    frac = (targets - cumulative[seg]) / np.where(lengths[seg] > 0, lengths[seg], 1.0)
    return vertices[seg] + frac[:, None] * segment_vectors(vertices)[seg]


def zigzag_paths(n_robots: int, n_waypoints: int, *, crossings: int = 5, inset: float = 0.06,
                 rows: int = 1) -> list[np.ndarray]:
    """Initial closed zig-zag paths, as in the paper's Fig. 3.

    Q = [0, 1]^2 is cut into ``rows`` rows of ``n_robots / rows`` cells (rows = 1: the paper's vertical
    strips); robot r zig-zags up its cell (row r // columns, column r % columns) across ``crossings``
    levels and comes back down on the levels in between, so that between all robots most of Q is
    traversed (which the adaptation law needs: the union of the paths must excite every basis
    function). Neighbouring cells' paths keep ``inset`` apart. Each path is resampled to
    ``n_waypoints`` waypoints equally spaced in arc length. A swarm needs rows: 16 strips are 1/16
    wide, slivers whose paths run 0.0625 units apart side by side.

    Returns:
      A list of n_robots arrays, shape (n_waypoints, 2), in environment units.
    """
    if n_robots < 1:
        raise ValueError(f"robots.count must be >= 1, got {n_robots}")
    if n_waypoints < 3:
        raise ValueError(f"robots.waypoints must be >= 3, got {n_waypoints}")
    if rows < 1 or n_robots % rows:
        raise ValueError(f"robots.zigzag_rows must divide robots.count = {n_robots}, got {rows}")
    paths = []
    columns = n_robots // rows
    width, height = 1.0 / columns, 1.0 / rows
    for r in range(n_robots):
        row, column = divmod(r, columns)
        bottom, top = row * height + inset, (row + 1) * height - inset
        if rows > 1:  # cells meet cells above and below: half the inset each side, as between columns
            bottom, top = bottom - (inset / 2 if row > 0 else 0.0), top + (inset / 2 if row < rows - 1 else 0.0)
        levels = np.linspace(bottom, top, 2 * crossings + 1)
        left, right = column * width + inset / 2, (column + 1) * width - inset / 2
        up = levels[0::2]  # the zig going up, alternately at the left and right edge
        down = levels[1::2][::-1]  # the zag coming back down on the levels in between
        side_up = np.where(np.arange(len(up)) % 2 == 0, left, right)
        side_down = np.where(np.arange(len(down)) % 2 == 0, left + right - side_up[-1], side_up[-1])
        vertices = np.concatenate([np.stack([side_up, up], 1), np.stack([side_down, down], 1)])
        paths.append(resample_closed(vertices, n_waypoints))
    return paths


@dataclass(frozen=True)
class ReferenceSample:
    """The reference over a horizon. position and velocity have shape (H, 2) (path units, per second)."""

    times: np.ndarray  # (H,) seconds from now
    position: np.ndarray
    velocity: np.ndarray


_STAMPS = itertools.count()  # PathFollower._timetable's stamps, unique over all followers


class PathFollower:
    """A point that advances along a closed path at a per-segment speed.

    The point is held as (segment index, fraction along the segment), so when the outer loop moves
    the waypoints the point moves with its segment. A new path can be blended in over a time
    (``set_path(..., blend=T)``): the waypoints then move linearly from the old to the new ones over
    the next T seconds of ``advance``, so the reference never jumps, and while they move the point's
    speed along the path is capped at ``speed_limit`` minus the fastest waypoint's speed, so the
    reference's total speed (along the path plus the path's deformation under it) never exceeds
    ``speed_limit`` (derivation in mjtestbed.planning.informative.limit_waypoint_steps).

    With a finite ``accel_limit`` a change of the speed under the point (new LP speeds, a blend's cap
    set or lifted) does not step the point's speed: the point keeps the speed it flew, and the
    difference (``speed_excess``) decays to zero at ``accel_limit`` while the point stays on its
    segment, and ends at its end: path updates reach the controller continuous in velocity (DESIGN.md
    section 4), and `sample` shows the decay exactly over a controller's horizon. The speed still steps
    at waypoints where the LP's speeds differ, as the paper's speed profile does: those steps are in
    every horizon that reaches them, a controller brakes or speeds up ahead of them. Carrying the speed
    over waypoints instead (tried) flies fast through the LP's slow, dwelling segments: in swarm16 the
    flown margin fell from -21 to -43 and Z's peaks grew 40 times faster. accel_limit inf (the
    kinematic robots, the paper's simulation): every speed change at once.
    """

    def __init__(self, waypoints: np.ndarray, speeds: np.ndarray | float, *, segment: int = 0, fraction: float = 0.0,
                 speed_limit: float = np.inf, accel_limit: float = np.inf):
        """waypoints (n, 2); speeds (n,) per segment (> 0) or one speed for all; speed_limit: the most
        the reference may move per second (path units), inf = no cap; accel_limit (> 0): how fast a
        change of speed under the point is taken up (path units / s^2), inf = at once."""
        if not accel_limit > 0.0:
            raise ValueError(f"accel_limit must be positive, got {accel_limit}")
        self._waypoints = np.array(waypoints, dtype=float)
        # the point's state, one row of (segment, fraction, distance, segments completed, speed excess)
        # arrays: its own until a fleet's FollowerStack adopts it (then that stack's rows, advanced in
        # one compiled call)
        self._points, self._row = (np.zeros(1, dtype=np.int64), np.zeros(1), np.zeros(1), np.zeros(1, dtype=np.int64),
                                   np.zeros(1)), 0
        self.segment = int(segment)
        self.fraction = float(fraction)
        self.speed_limit = float(speed_limit)
        self._accel_limit = float(accel_limit)
        self._blend = None  # (start waypoints, waypoint velocities (n, 2), seconds elapsed, duration) or None
        self._deformation_speed = 0.0  # the fastest waypoint's speed of the blend under way
        self.set_speeds(speeds)

    @property
    def segment(self) -> int:
        """The segment the point is on."""
        return int(self._points[0][self._row])

    @segment.setter
    def segment(self, value: int) -> None:
        self._points[0][self._row] = value

    @property
    def fraction(self) -> float:
        """How far along its segment the point is, in [0, 1]."""
        return float(self._points[1][self._row])

    @fraction.setter
    def fraction(self, value: float) -> None:
        self._points[1][self._row] = value

    @property
    def distance_travelled(self) -> float:
        """Path length walked so far (path units)."""
        return float(self._points[2][self._row])

    @distance_travelled.setter
    def distance_travelled(self, value: float) -> None:
        self._points[2][self._row] = value

    @property
    def segments_completed(self) -> int:
        """Segments walked to their end so far."""
        return int(self._points[3][self._row])

    @segments_completed.setter
    def segments_completed(self, value: int) -> None:
        self._points[3][self._row] = value

    @property
    def accel_limit(self) -> float:
        """How fast a change of speed under the point is taken up (path units / s^2; set at construction)."""
        return self._accel_limit

    @property
    def speed_excess(self) -> float:
        """The point's speed along its segment less the segment's flown speed (path units / s): nonzero
        only with a finite accel_limit, after the speed under the point changed; it decays at accel_limit."""
        return float(self._points[4][self._row])

    @speed_excess.setter
    def speed_excess(self, value: float) -> None:
        self._points[4][self._row] = value

    @property
    def speed_now(self) -> float:
        """The point's speed along its path now (path units / s): its segment's flown speed plus the excess."""
        return float(self._flown[self.segment]) + self.speed_excess

    @property
    def waypoints(self) -> np.ndarray:
        """The waypoints in effect now (mid-blend: between the previous and the new path)."""
        return self._waypoints

    @property
    def n_segments(self) -> int:
        return len(self._waypoints)

    def set_path(self, waypoints: np.ndarray, *, blend: float = 0.0) -> None:
        """Replace the waypoints (same count); the point keeps its segment and fraction.

        blend = 0: at once (the point moves with its segment: a jump of at most the largest waypoint
        step). blend > 0: linearly over the next ``blend`` seconds of advance, from the waypoints in
        effect now (a blend still under way is taken over from where it is). If that would move a
        waypoint faster than half the speed limit, the blend is stretched to that speed: a residual
        step is blended out, never jumped, and the point keeps at least half the limit along its path.
        """
        waypoints = np.asarray(waypoints, dtype=float)
        if waypoints.shape != self._waypoints.shape:
            raise ValueError(f"path shape changed from {self._waypoints.shape} to {waypoints.shape}")
        step = waypoints - self._waypoints
        # the largest waypoint step: sqrt of the largest squared norm, which is the largest norm exactly
        # (sqrt is correctly rounded, hence monotonic); the norms' own sums, without norm's and max's
        # Python wrappers (this runs for every robot every iteration)
        largest = math.sqrt(float((step * step).sum(axis=1).max(initial=0.0)))
        if blend > 0.0 and largest > 0.0:
            duration = max(float(blend), largest / (0.5 * self.speed_limit)) if math.isfinite(self.speed_limit) else float(blend)
            self._blend = (self._waypoints.copy(), step / duration, 0.0, duration)
            self._deformation_speed = largest / duration
            self._timetable()
            return
        self._end_blend()
        self._move_waypoints(waypoints)

    def _end_blend(self) -> None:
        self._blend, self._deformation_speed = None, 0.0

    def _move_waypoints(self, waypoints: np.ndarray) -> None:
        self._waypoints = np.array(waypoints, dtype=float)
        self._timetable()

    @property
    def deformation_speed(self) -> float:
        """The fastest waypoint's speed of the blend under way (path units / s); 0 when none is."""
        return self._deformation_speed

    def set_speeds(self, speeds: np.ndarray | float) -> None:
        given = speeds
        speeds = np.empty(self.n_segments)
        speeds[...] = given  # broadcast: one speed for all, or one per segment
        if not all(0.0 < speed < math.inf for speed in speeds.tolist()):  # NaN fails both
            raise ValueError("segment speeds must be finite and positive")
        self._speeds = speeds
        self._timetable()

    @property
    def speeds(self) -> np.ndarray:
        """The segment speeds asked for (the LP's); ``flown_speeds`` are what the point flies now."""
        return self._speeds

    @property
    def flown_speeds(self) -> np.ndarray:
        """The segment speeds in effect: the speeds asked for, capped at speed_limit - deformation_speed
        while a blend moves the waypoints (so the reference's total speed stays within the limit)."""
        return self._flown

    @property
    def laps(self) -> float:
        """Segments completed so far divided by the number of segments."""
        return (self.segments_completed + self.fraction) / self.n_segments

    def _timetable(self) -> None:
        """Each segment's vector (n, 2) and length (n,), the speed flown on it (n,), its duration (n,),
        the path time at which it begins (n + 1,) and its velocity (n, 2), from the waypoints and the
        speeds: sample() runs at the control rate, and so does this while a blend moves the waypoints
        (hence one compiled pass, `_timetable_kernel`). The speeds flown are capped at
        speed_limit - deformation_speed while a blend is under way."""
        n = len(self._waypoints)
        capped = self._blend is not None and np.isfinite(self.speed_limit)
        cap = self.speed_limit - self._deformation_speed if capped else math.inf
        # the speed the point flies now, before the flown speeds change (none yet at the first timetable)
        before = self.speed_now if self.accel_limit < math.inf and hasattr(self, "_flown") else None
        self._vectors, self._velocities = np.empty((n, 2)), np.empty((n, 2))
        self._lengths, self._flown, self._durations = np.empty(n), np.empty(n), np.empty(n)
        self._clock = np.empty(n + 1)
        self._stamp = next(_STAMPS)  # new arrays: a FollowerStack restacks this follower's rows
        _compiled("_timetable_kernel")(self._waypoints, self._speeds, cap, self._vectors, self._lengths, self._flown,
                                       self._durations, self._clock, self._velocities)
        if before is not None:
            # the point keeps its speed, but never above the cap: the cap bounds the reference's total
            # speed (speed_limit), a hard bound, so a cap that falls below the point's speed is taken at once
            flown = float(self._flown[self.segment])
            self.speed_excess = min(before, cap) - flown

    def advance(self, dt: float) -> None:
        """Move the point forward by dt seconds (dt >= 0).

        A walk segment by segment in plain floats, which also counts the segments completed: it
        runs at the controller rate and usually stays on its segment or crosses one waypoint.
        """
        dt = float(dt)
        if not dt >= 0.0:
            raise ValueError(f"advance: dt must be >= 0, got {dt}")
        if self._blend is not None:
            self._deform(dt)
        self._walk(dt)

    def _walk(self, dt: float) -> None:
        """advance's walk along the path (after the blend's share, `_deform`), segment by segment, counting
        the segments completed: `_advance_kernel` on this follower's one row (its points may be a stack's)."""
        if not self._clock[-1] > 0.0:
            return  # a path of zero length (no period): the point stays where it is
        row = slice(self._row, self._row + 1)
        _compiled("_advance_kernel")(self._lengths[None], self._flown[None], np.array([self._accel_limit]), dt,
                                     *(p[row] for p in self._points))

    def _deform(self, dt: float) -> None:
        """The blend's share of dt: the waypoints move first (the point keeps its fraction), then the
        point walks along the moved path at the capped speeds. Its displacement over dt is thus at most
        deformation_speed * dt + flown speed * dt <= speed_limit * dt. The cap is lifted at the first
        advance after the blend has reached its end, so the step that finishes it is still capped."""
        start, rate, elapsed, duration = self._blend
        if elapsed >= duration:
            self._end_blend()  # the blend is over: the speeds asked for are flown again
            self._timetable()
            return
        elapsed = min(elapsed + dt, duration)
        self._blend = (start, rate, elapsed, duration)
        self._move_waypoints(start + elapsed * rate)

    @property
    def position(self) -> np.ndarray:
        """(2,) where the point is: start + fraction (end - start) of its segment (`follower_positions`)."""
        return follower_positions([self])[0]

    def sample(self, times: np.ndarray) -> ReferenceSample:
        """The reference at ``times`` (H,) seconds ahead (>= 0), without moving the point: `_sample_kernel`
        on this follower's one row (tests/test_paths.py holds it to a plain formulation, to the bit).

        While a blend moves the waypoints, the samples show the path deforming at the blend's rate over all
        of ``times``, also past the blend's end: in shaping each iteration's blend takes over from the last
        (it lasts at least the iteration), so the path keeps moving, and a horizon that held it still at the
        blend's end showed a controller a line that then moved away under it (waypoints at up to
        speeds.deformation_share v_max). swarm16 in physics, seeds 0 / 5: largest tracking error 0.0998 /
        0.102 m -> 0.074 / 0.079 m, 99.9th percentile 0.073 / 0.074 -> 0.064 / 0.065 m; the paper run 0.069 ->
        0.067 m. Where the path then stops (the gate closes), the next iteration's update says so."""
        times = np.ascontiguousarray(times, dtype=float)
        blending, rates = _blend_arrays([self])
        row = slice(self._row, self._row + 1)
        segments, fractions, excesses = self._points[0][row], self._points[1][row], self._points[4][row]
        position, velocity = np.empty((1, len(times), 3)), np.empty((1, len(times), 3))
        _compiled("_sample_kernel")(self._clock[None], self._durations[None], self._waypoints[None], self._vectors[None],
                                    self._velocities[None], self._lengths[None], self._flown[None],
                                    np.array([self._accel_limit]), segments, fractions, excesses, blending, rates,
                                    times, 1.0, 0.0, position, velocity)
        return ReferenceSample(times=times, position=position[0, :, :2], velocity=velocity[0, :, :2])


def follower_positions(followers: Sequence[PathFollower]) -> np.ndarray:
    """(N, 2) every follower's point: start + fraction (end - start) of its segment.

    One compiled pass (`_position_kernel`) for followers of one segment count: a fleet reads its
    references every control period, and a follower's own read was ~10 Python and numpy steps
    (tests/test_paths.py holds the kernel to that plain formulation, to the bit)."""
    n = followers[0].n_segments
    if any(f.n_segments != n for f in followers):
        return np.concatenate([follower_positions([f]) for f in followers])
    out = np.empty((len(followers), 2))
    _compiled("_position_kernel")(np.array([f._waypoints for f in followers]),
                                  np.array([f.segment for f in followers], dtype=np.int64),
                                  np.array([f.fraction for f in followers], dtype=float), out)
    return out


def _position_kernel(waypoints, segments, fractions, out):  # pragma: no cover (compiled)
    """follower_positions for follower r: x0 + f (x1 - x0) per coordinate, its segment's ends x0, x1."""
    n = waypoints.shape[1]
    for r in range(len(out)):
        start, end, f = segments[r], (segments[r] + 1) % n, fractions[r]
        for k in range(2):
            out[r, k] = waypoints[r, start, k] + f * (waypoints[r, end, k] - waypoints[r, start, k])


def _blend_arrays(followers: Sequence[PathFollower]) -> tuple[np.ndarray, np.ndarray]:
    """The followers' blends as `_sample_kernel` reads them: (blending (N,), the waypoints' rates (N, n, 2),
    zeros for a follower not blending, and (N, 1, 2) when none is)."""
    blends = [f._blend for f in followers]
    if not any(b is not None for b in blends):
        return np.zeros(len(followers), dtype=bool), np.zeros((len(followers), 1, 2))
    n = followers[0].n_segments
    return (np.array([b is not None for b in blends]),
            np.array([b[1] if b is not None else np.zeros((n, 2)) for b in blends]))


def sample_followers(followers: Sequence[PathFollower], times: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Every follower's `PathFollower.sample` at the same ``times`` (H,) (>= 0) at once, none moved:
    positions and velocities, each (N, H, 2), equal to the stacked per-follower samples exactly."""
    position, velocity = sample_followers_scaled(followers, times, scale=1.0, height=0.0)
    return position[..., :2], velocity[..., :2]


def sample_followers_scaled(followers: Sequence[PathFollower] | FollowerStack, times: np.ndarray, *, scale: float,
                            height: float) -> tuple[np.ndarray, np.ndarray]:
    """`sample_followers` with the positions and velocities scaled by ``scale`` and a third
    coordinate (``height`` for the positions, 0 for the velocities): (N, H, 3) each, e.g. metres
    at a flight altitude (planar x scale, as flight.frames.WorldFrame.to_world computes it).
    `FollowerStack.sample`; ``followers`` may be one (a fleet keeps a stack of its followers)."""
    stack = followers if isinstance(followers, FollowerStack) else FollowerStack(followers)
    return stack.sample(times, scale=scale, height=height)


class FollowerStack:
    """A fixed list of followers with their timetables stacked (N, ...) for the compiled kernels of
    `sample` and `advance`: a fleet samples and advances all its followers every control period, and
    per follower that was ~10 Python and numpy steps each.

    The stacked timetables are a cache: a follower's timetable arrays are new at each `_timetable` (a
    new stamp), and only the rows whose stamp changed are copied again (mid-blend, every period; else
    never). ``adopt``: the followers' points (segment, fraction, distance, segments completed) move
    into this stack's arrays (the followers read and write their row), so `advance` walks them all in
    one call with nothing gathered or written back; a follower belongs to the last stack that adopted it.
    """

    def __init__(self, followers: Sequence[PathFollower], *, adopt: bool = False):
        self.followers = list(followers)
        n = self.followers[0].n_segments
        # the kernels need one segment count; a path of zero length is checked per call (it can change)
        self.uniform = all(f.n_segments == n for f in self.followers)
        m = len(self.followers)
        self._stamps, self._periodic = [None] * m, [False] * m
        if self.uniform:
            self._clocks, self._durations = np.empty((m, n + 1)), np.empty((m, n))
            self._waypoints, self._vectors, self._velocities = np.empty((m, n, 2)), np.empty((m, n, 2)), np.empty((m, n, 2))
            self._lengths, self._flown = np.empty((m, n)), np.empty((m, n))
        self._accels = np.array([f.accel_limit for f in self.followers])  # fixed at each follower's construction
        self._points = None
        if adopt:
            points = (np.array([f.segment for f in self.followers], dtype=np.int64),
                      np.array([f.fraction for f in self.followers], dtype=float),
                      np.array([f.distance_travelled for f in self.followers], dtype=float),
                      np.array([f.segments_completed for f in self.followers], dtype=np.int64),
                      np.array([f.speed_excess for f in self.followers], dtype=float))
            for r, f in enumerate(self.followers):
                f._points, f._row = points, r
            self._points = points

    def _refresh(self) -> bool:
        """Restack the rows of followers whose timetable changed; False if a kernel cannot run (segment
        counts differ, or a path of zero length)."""
        if not self.uniform:
            return False
        stamps, periodic = self._stamps, self._periodic
        for r, f in enumerate(self.followers):
            if f._stamp != stamps[r]:
                self._clocks[r], self._durations[r], self._waypoints[r] = f._clock, f._durations, f._waypoints
                self._vectors[r], self._velocities[r] = f._vectors, f._velocities
                self._lengths[r], self._flown[r] = f._lengths, f._flown
                stamps[r], periodic[r] = f._stamp, bool(f._clock[-1] > 0.0)
        return all(periodic)

    def _own_points(self) -> tuple | None:
        """The adopted points (segments, fractions, distances, completed, speed excesses), if every follower
        still reads them."""
        points = self._points
        if points is None or any(f._points is not points for f in self.followers):
            return None
        return points

    def sample(self, times: np.ndarray, *, scale: float, height: float) -> tuple[np.ndarray, np.ndarray]:
        """`sample_followers_scaled` of the stacked followers.

        Why one compiled kernel: a fleet samples every robot's reference over the same horizon each
        control period, and one follower's `sample` is ~25 numpy calls on arrays of H elements (call
        overhead, more than the NMPC's QP solve). The kernel does `sample`'s arithmetic element by element
        in its order (the segment found by bisection on the start times as searchsorted(side="right")
        does; the path time by fmod, which is np.mod for the non-negative times here), so each robot's
        rows equal its own sample exactly (tests/test_paths.py). Followers of different segment counts,
        or a path of zero length, are sampled one by one.
        """
        times = np.ascontiguousarray(times, dtype=float)
        followers = self.followers
        if not self._refresh():
            samples = [f.sample(times) for f in followers]
            position = np.full((len(followers), len(times), 3), float(height))
            velocity = np.zeros((len(followers), len(times), 3))
            for r, sample in enumerate(samples):
                np.multiply(sample.position, scale, out=position[r, :, :2])
                np.multiply(sample.velocity, scale, out=velocity[r, :, :2])
            return position, velocity
        blending, rates = _blend_arrays(followers)
        points = self._own_points()
        if points is None:
            segments = np.array([f.segment for f in followers], dtype=np.int64)
            fractions = np.array([f.fraction for f in followers], dtype=float)
            excesses = np.array([f.speed_excess for f in followers], dtype=float)
        else:
            segments, fractions, excesses = points[0], points[1], points[4]
        position = np.empty((len(followers), len(times), 3))
        velocity = np.empty((len(followers), len(times), 3))
        _compiled("_sample_kernel")(self._clocks, self._durations, self._waypoints, self._vectors, self._velocities,
                                    self._lengths, self._flown, self._accels, segments, fractions, excesses, blending,
                                    rates, times, float(scale), float(height), position, velocity)
        return position, velocity

    def advance(self, dt: float) -> None:
        """Every follower's `PathFollower.advance(dt)`: the blends' waypoint moves first (in Python,
        `_deform`), then the walks along the paths in one compiled pass over the adopted points
        (`_advance_kernel`, which each follower's own walk runs on its one row). One by one where the
        stack's kernel cannot run."""
        dt = float(dt)
        if not dt >= 0.0:
            raise ValueError(f"advance: dt must be >= 0, got {dt}")
        followers = self.followers
        for f in followers:
            if f._blend is not None:
                f._deform(dt)
        points = self._own_points()
        if points is None or not self._refresh():
            for f in followers:  # their blends have moved: only the walks are left
                f._walk(dt)
            return
        _compiled("_advance_kernel")(self._lengths, self._flown, self._accels, dt, *points)


@numba.njit(cache=True)
def _excess_exit(speed, excess, accel, distance):
    """Seconds for a point to cover ``distance`` along its segment at speed + e(t), where e starts at
    ``excess`` and decays to 0 at ``accel`` (|de/dt| = accel; see PathFollower): the root of
    d(t) = (speed + excess) t - a t^2 / 2 (a = +-accel, the sign of the excess) while e decays, in the
    form 2 d / (u + sqrt(u^2 - 2 a d)) that does not cancel; after it, the rest at ``speed``."""
    settle = abs(excess) / accel
    decayed = settle * (speed + 0.5 * excess)  # the distance flown while the excess decays
    if distance <= decayed:
        u, a = speed + excess, accel if excess > 0.0 else -accel
        return 2.0 * distance / (u + np.sqrt(max(u * u - 2.0 * a * distance, 0.0)))
    return settle + (distance - decayed) / speed


@numba.njit(cache=True)
def _excess_flight(speed, excess, accel, t):
    """(distance flown in t s, the excess left at t) for a point at speed + e(t) (see `_excess_exit`)."""
    settle = abs(excess) / accel
    if t < settle:
        a = accel if excess > 0.0 else -accel
        return t * (speed + excess - 0.5 * a * t), excess - a * t
    return settle * (speed + 0.5 * excess) + (t - settle) * speed, 0.0


@numba.njit(cache=True)
def _walk(lengths, flown, accel, segment, fraction, excess, travelled, t):
    """A point's walk over t s from (segment, fraction) along a path of positive length: (segment,
    fraction, speed excess, distance travelled (from ``travelled``: the sums in the walk's order),
    segments completed on the way) after it. A segment ending exactly at t
    is passed. The point flies at flown[segment] + excess, the excess decaying at ``accel``, until it
    leaves its segment; from the next waypoint on at the flown speeds (PathFollower)."""
    n = len(lengths)
    completed = 0
    while True:
        length, speed = lengths[segment], flown[segment]
        left = (1.0 - fraction) * length
        leaving = left / speed if excess == 0.0 else _excess_exit(speed, excess, accel, left)
        if t < leaving:
            if excess == 0.0:
                covered = t * speed
            else:
                covered, excess = _excess_flight(speed, excess, accel, t)
            return segment, min(fraction + covered / length, 1.0), excess, travelled + covered, completed
        t -= leaving
        travelled += left
        segment, fraction, excess = (segment + 1) % n, 0.0, 0.0
        completed += 1


def _advance_kernel(lengths, flown, accels, dt, segments, fractions, distances, completed,
                    excesses):  # pragma: no cover (compiled)
    """The walk (`_walk`) of every follower r (its path of positive length) over dt s, in place: it runs
    at the controller rate and usually stays on its segment or crosses one waypoint. tests/test_paths.py
    holds it to a plain per-follower walk in Python floats, to the bit."""
    for r in range(len(segments)):
        segment, fraction, excess, distance, passed = _walk(lengths[r], flown[r], accels[r], segments[r], fractions[r],
                                                            excesses[r], distances[r], dt)
        segments[r], fractions[r], excesses[r], distances[r] = segment, fraction, excess, distance
        completed[r] += passed


def _sample_kernel(clocks, durations, waypoints, vectors, velocities, lengths, flown, accels, segments, fractions,
                   excesses, blending, rates, times, scale, height, position, velocity):  # pragma: no cover
    """PathFollower.sample for every follower r and time h (see sample_followers_scaled), compiled.

    Speeds that step at waypoints (accel_limit inf): the point's path time now plus each time, modulo the
    period, found in the segments' start times (a zero-length segment is never the answer: it lasts no
    time). A finite accel_limit: where the point's walk (`_walk`) takes it, at the speed it has there. A
    path of zero length keeps the point where it is."""
    n_robots, n = durations.shape
    for r in range(n_robots):
        period = clocks[r, n]
        now = clocks[r, segments[r]] + fractions[r] * durations[r, segments[r]]
        stepped = not accels[r] < np.inf
        for h in range(len(times)):
            gain = 1.0  # the speed along the segment over its flown speed
            if not period > 0.0:
                segment, fraction = segments[r], fractions[r]
            elif not stepped:
                segment, fraction, excess, _, _ = _walk(lengths[r], flown[r], accels[r], segments[r], fractions[r],
                                                        excesses[r], 0.0, times[h])
                gain = (flown[r, segment] + excess) / flown[r, segment]
            else:
                path_time = np.fmod(now + times[h], period)
                lo, hi = 0, n + 1  # the number of start times <= path_time
                while lo < hi:
                    mid = (lo + hi) // 2
                    if clocks[r, mid] <= path_time:
                        lo = mid + 1
                    else:
                        hi = mid
                segment = min(lo - 1, n - 1)
                duration = durations[r, segment]
                fraction = (path_time - clocks[r, segment]) / duration if duration > 0 else 0.0
                fraction = min(max(fraction, 0.0), 1.0)
            for k in range(2):
                p = waypoints[r, segment, k] + fraction * vectors[r, segment, k]
                v = velocities[r, segment, k] * gain
                if blending[r]:  # the path deforming at its blend's rate moves the point with its segment's ends
                    under = (1.0 - fraction) * rates[r, segment, k] + fraction * rates[r, (segment + 1) % n, k]
                    p = p + times[h] * under
                    v = v + under
                position[r, h, k] = scale * p
                velocity[r, h, k] = v * scale
            position[r, h, 2] = height
            velocity[r, h, 2] = 0.0


def _timetable_kernel(waypoints, speeds, cap, vectors, lengths, flown, durations, clock,
                      velocities):  # pragma: no cover (compiled)
    """PathFollower._timetable's arrays, element by element as the numpy expressions compute them:
    vector p_{j+1} - p_j (segment_vectors), length hypot(v), speed min(s_j, cap), duration l / s, the
    clock as the running sum (cumsum's order), velocity v / l * s (v / 1 * s for a zero-length segment)."""
    n = len(waypoints)
    clock[0] = 0.0
    for j in range(n):
        k = j + 1 if j + 1 < n else 0
        vx, vy = waypoints[k, 0] - waypoints[j, 0], waypoints[k, 1] - waypoints[j, 1]
        length = np.hypot(vx, vy)
        speed = min(speeds[j], cap)
        vectors[j, 0], vectors[j, 1], lengths[j], flown[j] = vx, vy, length, speed
        durations[j] = length / speed
        clock[j + 1] = durations[j] if j == 0 else clock[j] + durations[j]
        safe = length if length > 0 else 1.0
        velocities[j, 0], velocities[j, 1] = vx / safe * speed, vy / safe * speed


@functools.cache
def _compiled(name: str):
    """The kernel ``name`` of this module compiled by numba on first use (cached on disk), not at import."""
    return numba.njit(cache=True)(globals()[name])
