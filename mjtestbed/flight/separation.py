"""Separation: a control-barrier filter on the references, so that no two quadrotors come closer than a set distance.

Where it acts. Each robot's nominal reference is its `PathFollower` (the point advancing along its path
at its LP speeds). The filter keeps, per robot, a planar offset o_i (metres) from that nominal point; the
reference a robot tracks (physics) or is (kinematic) is p_i = n_i + o_i. While no two robots are near,
o_i = 0 exactly and the references are the nominal ones, untouched (a scenario in which robots never
come near flies bit-identically with the filter on or off). The footprint still consumes Z at the true
planar position: the filter moves the references, never the sensing. It acts in both modes, between
sampling the followers and flying the control period (FollowerFleet._separate): the kinematic robots are
points, but they are the reference physics runs are held to, so they fly the same filtered references and
report the same closest approach. All robots keep one altitude (the paper's): no altitude lanes, whose
spacing would have to exceed the downwash clearance (Crazyswarm's ellipsoid: 0.3 m vertically) and
would change the camera's and the footprint's geometry per robot; the horizontal barrier alone suffices.

The barrier. Each control period of dt seconds the reference point moves with velocity v_i,
p_i(t + dt) = p_i + dt v_i (a single integrator). For each pair h_ij = |p_i - p_j|^2 - d_f^2 >= 0 is the
safe set (d_f the filter distance). Its discrete change is
    h_ij(t + dt) - h_ij = 2 dt (p_i - p_j).(v_i - v_j) + dt^2 |v_i - v_j|^2 >= 2 dt (p_i - p_j).(v_i - v_j),
so the control-barrier condition 2 (p_i - p_j).(v_i - v_j) >= -rate h_ij gives h_ij(t + dt) >= (1 - rate dt) h_ij:
with rate dt < 1 the references never come closer than d_f, exactly, in discrete time (the dt^2 term only
helps). Each robot takes half of each pair's condition (Wang, Ames, Egerstedt, "Safety barrier certificates
for collisions-free multirobot systems", IEEE T-RO 2017), a linear constraint on its own velocity only:
    (p_i - p_j).v_i >= -rate h_ij / 4,
and v_i is the velocity nearest its nominal one w_i within these half-planes (a QP in the plane, solved
exactly: its optimum has at most two active constraints). v = 0 satisfies every constraint while h >= 0,
so the QP is feasible; projecting onto a convex set holding 0 never lengthens a vector.

Active only when near. A pair's constraint enters the QP only within the activation distance D, chosen so
that the constraint is slack there for any velocity up to v_cap (the fastest reference: D |v| <= rate (D^2 - d_f^2) / 4,
solved for D): the filtered velocity is continuous as robots come near, and the reference stays continuous
in position (integrated) and velocity.

Nominal velocity. w_i = u_i - min(k |o_i|, recovery_speed) o_i / |o_i|: the path's own velocity u_i (the
follower's displacement over the coming period / dt, so that p moves by exactly dt v) plus a pull back to
the path at rate k, capped at recovery_speed. A head-on pair whose nominal velocities are opposite would
stop at d_f forever (a CBF deadlock); each robot whose nominal velocity breaks a constraint adds to it that
violation along the constraint's right-hand tangent before the projection, so both veer to their right
and pass (the addition is 0 where the constraint just becomes active: continuous). The result is capped
at v_cap = max_speed + recovery_speed, a scaling towards 0 that keeps every constraint (b <= 0).

Distances. `distance` d is the guaranteed distance between the true centres; each robot may be up to
`tracking_allowance` e off its reference (the lab profile tracks the paper's paths at 1-2 cm RMS, its
transients reach 8 cm; a robot the barrier holds, more: README "Swarms"), so the filter keeps the references d_f = d + 2 e apart:
|x_i - x_j| >= |p_i - p_j| - |x_i - p_i| - |x_j - p_j| >= d. That holds while every robot stays within e;
summary.json reports the largest tracking error beside the closest approach, so a run shows whether it did.
No MuJoCo here: the filter sees planar positions in metres and is tested alone (tests/test_separation.py).
"""

from __future__ import annotations

import functools
import math
from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class SeparationSettings:
    """The filter's constants (scenario [separation]), metres and seconds.

    No defaults here: mjtestbed/scenario.py `SeparationSection` holds the one default of each, with
    its source (`flight.fleet.separation_settings` makes these from a scenario).

    Attributes:
      distance: d, guaranteed between the true centres (m).
      tracking_allowance: e, how far a robot may be off its reference (m).
      rate: the barrier's rate (1/s): how fast a pair may close on d_f; rate * dt < 1.
      recovery_gain: k (1/s), the offset's pull back to the path.
      recovery_speed: the most the pull back adds to a reference's speed (m/s).
      max_speed: the fastest nominal reference (m/s): speeds.v_max * world.scale.
    """

    distance: float
    tracking_allowance: float
    rate: float
    recovery_gain: float
    recovery_speed: float
    max_speed: float

    @property
    def filter_distance(self) -> float:
        """d_f = d + 2 e: the references' distance that keeps the true centres d apart."""
        return self.distance + 2.0 * self.tracking_allowance

    @property
    def speed_cap(self) -> float:
        """v_cap: no filtered reference moves faster (m/s)."""
        return self.max_speed + self.recovery_speed

    @property
    def activation_distance(self) -> float:
        """D: beyond it a pair's half-constraint (p_ij.v >= -rate h / 4) is slack for any |v| <= v_cap,
        the root of D^2 - (4 v_cap / rate) D - d_f^2 = 0."""
        b = 4.0 * self.speed_cap / self.rate
        return 0.5 * (b + math.sqrt(b * b + 4.0 * self.filter_distance**2))


def _project(w: np.ndarray, normals: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The velocity nearest w (2,) with normals[k].v >= bounds[k] (normals unit (K, 2)), and which
    constraints are active. In the plane the optimum has at most two active constraints: the
    candidates are w, its projection onto each line, and each pair of lines' crossing; the nearest
    feasible one is the optimum. If none is feasible (a pair already closer than d_f), the one that
    breaks the constraints least."""
    tolerance = 1e-12
    candidates = [w]
    for a, b in zip(normals, bounds):
        candidates.append(w + max(0.0, b - a @ w) * a)
    K = len(normals)
    for k in range(K):
        for m in range(k + 1, K):
            A = np.stack([normals[k], normals[m]])
            if abs(np.linalg.det(A)) > 1e-9:
                candidates.append(np.linalg.solve(A, np.array([bounds[k], bounds[m]])))
    best, best_cost, best_violation = w, math.inf, math.inf
    for v in candidates:
        violation = float(np.max(bounds - normals @ v, initial=0.0))
        cost = float(np.sum((v - w) ** 2))
        if (violation <= tolerance and (best_violation > tolerance or cost < best_cost)) or \
                (best_violation > tolerance and violation < best_violation):
            best, best_cost, best_violation = v, cost, violation
    return best, normals @ best <= bounds + 1e-9


class SeparationFilter:
    """The offsets of N references from their paths, advanced one control period at a time.

    ``offset`` (N, 2) m is in effect for the followers' current positions; ``step`` takes the nominal
    positions now and after the coming period and returns the offset and its rate for the period.
    Counts: ``activations`` (periods in which some reference was changed), ``robot_activations`` (N,),
    ``pair_activations`` {(i, j): periods with that pair's constraint active}.
    """

    def __init__(self, settings: SeparationSettings, n_robots: int):
        self.settings = settings
        self.offset = np.zeros((n_robots, 2))
        self.activations = 0
        self.robot_activations = np.zeros(n_robots, dtype=int)
        self.pair_activations: dict[tuple[int, int], int] = {}
        self.max_offset = 0.0  # m, the largest |offset| over the run

    def check_start(self, positions: np.ndarray) -> tuple[int, int, float] | None:
        """The closest pair (i, j, distance) of the starting references (N, 2) m if it is closer than d_f, else None."""
        i, j, d = closest_pair(positions)
        return (i, j, d) if d < self.settings.filter_distance else None

    def step(self, now: np.ndarray, after: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """One control period: the nominal positions (N, 2) m now and after dt s; returns (offset, rate,
        held), each (N, 2): the reference is now + offset, moving at (after - now) / dt + rate over the
        period; ``held`` = v - w is the part of the rate the barrier took (0 for a robot it left alone).

        The per-robot nominal velocities, the pair table and the slack screen (`_nominal_kernel`), and
        the offsets' advance (`_advance_kernel`), are compiled passes: in a swarm most periods have no
        constraint that binds, and these ~30 numpy calls on (N, 2) and (N, N) arrays were the filter's
        cost (tests/test_separation.py holds them to the plain numpy formulation, to the bit). The
        robots the screen flags are worked out here one by one, exactly."""
        s = self.settings
        n = len(now)
        now, after = np.ascontiguousarray(now, dtype=float), np.ascontiguousarray(after, dtype=float)
        offset = self.offset
        u, w = np.empty((n, 2)), np.empty((n, 2))
        diff, dist2 = np.empty((n, n, 2)), np.empty((n, n))
        near, flagged = np.empty((n, n), dtype=np.bool_), np.empty(n, dtype=np.bool_)
        _compiled("_nominal_kernel")(now, after, float(dt), offset, float(s.recovery_gain), float(s.recovery_speed),
                                     float(s.activation_distance**2), float(s.rate), float(s.filter_distance**2),
                                     u, w, diff, dist2, near, flagged)
        v = w.copy()
        changed, pairs = False, set()
        d_f2 = s.filter_distance**2
        for i in np.flatnonzero(flagged):
            others = np.flatnonzero(near[i])
            rel = diff[i, others]
            norm = np.sqrt(dist2[i, others])
            normals = rel / norm[:, None]
            bounds = -s.rate * (dist2[i, others] - d_f2) / (4.0 * norm)
            violation = bounds - normals @ w[i]
            if not np.any(violation > 0):
                continue  # every constraint slack: the nominal velocity stands, untouched
            nominal = w[i].copy()
            for k in np.flatnonzero(violation > 0):  # the right-hand rule against head-on deadlock
                a = normals[k]
                nominal += violation[k] * np.array([a[1], -a[0]])
            v[i], active = _project(nominal, normals, bounds)
            speed = float(np.hypot(*v[i]))
            if speed > s.speed_cap:
                v[i] *= s.speed_cap / speed
            changed = True
            self.robot_activations[i] += 1
            pairs.update((int(min(i, j)), int(max(i, j))) for j in others[active])
        for key in pairs:
            self.pair_activations[key] = self.pair_activations.get(key, 0) + 1
        self.activations += int(changed)
        rate, held, moved = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
        largest = _compiled("_advance_kernel")(v, u, w, offset, float(dt), rate, held, moved)
        current, self.offset = offset.copy(), moved
        self.max_offset = max(self.max_offset, float(largest))
        return current, rate, held

    def report(self) -> dict:
        """summary.json `separation` counters."""
        pairs = sorted(self.pair_activations.items(), key=lambda item: -item[1])
        return {"activations": int(self.activations), "robot_activations": self.robot_activations.tolist(),
                "pair_activations": {f"{i}-{j}": c for (i, j), c in pairs[:20]},
                "max_offset_m": self.max_offset}


# s: how long the barrier's hold on a reference is expected to last, for the horizon's prediction. Measured
# on swarm16 (physics, 400 shaping iterations): hold episodes last 0.19 s median, 0.29 s mean, 0.79 s at
# the 90th percentile; the held rate's autocorrelation is 0.44 at 0.2 s, 0.28 at 0.4 s, 0.03 at 0.8 s.
# Largest tracking error (whole swarm16 run / head-on / crossing encounters of tests/test_separation.py):
# a hold lasting the whole horizon (held t) 0.241 / 0.096 / 0.085 m, T = 0.4 s 0.168 / 0.103 / 0.109 m,
# T = 0.8 s 0.185 / 0.082 / 0.092 m; the two robots of an encounter are held for longer than a swarm's.
# 0.8 s (the NMPC's horizon) keeps both encounters within the 0.10 m allowance.
HOLD_TIME = 0.8


def predicted_hold(held: np.ndarray, times: np.ndarray, hold_time: float = HOLD_TIME) -> tuple[np.ndarray, np.ndarray]:
    """The displacement (H, 2) m the barrier's hold adds to a reference over ``times`` (H,) s ahead, and
    its rate (H, 2) m/s, for a hold ``held`` (2,) m/s now (SeparationFilter.step); for holds (M, 2) of
    M robots, (M, H, 2) each, every row the same elementwise arithmetic as its own.

    The hold is expected to fade at the rate 1 / hold_time (the pair it answers moves on): rate
    held e^(-t / T), displacement held T (1 - e^(-t / T)). Extrapolating it unchanged over the whole
    horizon (held t) showed a robot held while its path turned back a reference running on 0.5 m past
    the turn, and the robot followed it: 0.24 m off its real reference on swarm16."""
    fade = np.exp(-np.asarray(times, dtype=float) / hold_time)
    held = np.asarray(held, dtype=float)[..., None, :]
    return (hold_time * (1.0 - fade))[:, None] * held, fade[:, None] * held


SCREEN_MARGIN = 1e-12  # relative: a violation above -margin (1 + |bound| + |w|) goes to the exact test


def _nominal_kernel(now, after, dt, offset, gain, recovery_speed, activation2, rate, d_f2, u, w, diff, dist2, near,
                    flagged):  # pragma: no cover (compiled)
    """SeparationFilter.step's first part, element by element in the order its numpy formulation computes
    it: the path velocities u = (after - now) / dt; the nominal ones w = u - min(k |o|, recovery speed)
    o / |o| (|o| = hypot); the references p = now + o, their differences diff[i, j] = p_i - p_j, squared
    distances dist2 (inf on the diagonal) and `near` (dist2 < D^2); and `flagged`, the slack screen.

    The screen: the robots whose w_i may break a near pair's half-constraint. Most robots of a swarm
    have a neighbour within D and keep every constraint slack; a robot counts as slack here only with a
    margin far above the last-bit rounding by which this written-out dot product may differ from step's
    matmul, so the borderline ones go to step's exact test and its result is the same to the bit."""
    n = len(now)
    for i in range(n):
        lag = np.hypot(offset[i, 0], offset[i, 1])
        pull = min(gain * lag, recovery_speed) / lag if lag > 0 else 0.0
        for k in range(2):
            u[i, k] = (after[i, k] - now[i, k]) / dt
            w[i, k] = u[i, k] - pull * offset[i, k] if lag > 0 else u[i, k]
    for i in range(n):
        for j in range(n):
            for k in range(2):
                diff[i, j, k] = (now[i, k] + offset[i, k]) - (now[j, k] + offset[j, k])
            dist2[i, j] = np.inf if i == j else diff[i, j, 0] * diff[i, j, 0] + diff[i, j, 1] * diff[i, j, 1]
            near[i, j] = dist2[i, j] < activation2
    for i in range(n):
        flagged[i] = False
        speed = np.hypot(w[i, 0], w[i, 1])
        for j in range(n):
            if not near[i, j]:
                continue
            norm = np.sqrt(dist2[i, j])
            bound = -rate * (dist2[i, j] - d_f2) / (4.0 * norm)
            violation = bound - (diff[i, j, 0] / norm * w[i, 0] + diff[i, j, 1] / norm * w[i, 1])
            if violation > -SCREEN_MARGIN * (1.0 + abs(bound) + speed):
                flagged[i] = True
                break


def _advance_kernel(v, u, w, offset, dt, rate, held, moved):  # pragma: no cover (compiled)
    """SeparationFilter.step's last part, element by element as its numpy formulation: rate = v - u,
    held = v - w, the offset moved by dt rate, snapped to 0 where it is within a micrometre of 0 and the
    barrier left the robot alone (v == w: the reference is the path's again); returns the largest |offset|
    (NaN if one is, as np.max)."""
    largest = 0.0
    for i in range(len(v)):
        alone = True
        for k in range(2):
            rate[i, k] = v[i, k] - u[i, k]
            held[i, k] = v[i, k] - w[i, k]
            moved[i, k] = offset[i, k] + dt * rate[i, k]
            alone = alone and v[i, k] == w[i, k]
        if np.hypot(moved[i, 0], moved[i, 1]) < 1e-6 and alone:
            moved[i, 0], moved[i, 1] = 0.0, 0.0
        size = np.hypot(moved[i, 0], moved[i, 1])
        if size > largest or size != size:
            largest = size
    return largest


@functools.cache
def _compiled(name: str):
    """The kernel ``name`` of this module compiled by numba on first use (cached on disk), not at import."""
    import numba

    return numba.njit(cache=True)(globals()[name])


def predicted_offsets(offsets: np.ndarray, times: np.ndarray, gain: float, speed: float) -> tuple[np.ndarray, np.ndarray]:
    """The offsets (M, 2) m of M robots the barrier leaves alone, predicted over ``times`` (H,) s ahead,
    and their rates: (M, H, 2) each.

    The pull back shrinks |o| at min(k |o|, recovery speed): linearly at the capped speed down to
    |o| = speed / k, exponentially at rate k after. This is the filter's own law, so a controller
    tracking the horizon is shown where its reference will be (an uncapped exponential would show a
    reference catching up at up to k |o|, and ran a quadrotor 0.25 m ahead of it). All robots at once,
    the linear and the exponential phase chosen per element: the physics fleet moves the horizon of
    every robot the filter has touched each control period, so the arithmetic is two compiled passes
    round numpy's own exp of every element's exponent (`_pull_back_exponents`, `_pull_back`; the
    exponential is numpy's: a compiled exp may differ from it in the last bit). tests/test_separation.py
    holds each row to a plain one-robot formulation, to the bit."""
    times = np.ascontiguousarray(times, dtype=float)
    offsets = np.ascontiguousarray(offsets, dtype=float)
    m, h = len(offsets), len(times)
    lag, linear_until, exponent = np.empty(m), np.empty(m), np.empty((m, h))
    _compiled("_pull_back_exponents")(offsets, times, float(gain), float(speed), lag, linear_until, exponent)
    with np.errstate(over="ignore"):  # exp of the linear phase's elements, not used
        decay = np.exp(exponent)
    now, rate = np.empty((m, h, 2)), np.empty((m, h, 2))
    _compiled("_pull_back")(offsets, times, float(gain), float(speed), lag, linear_until, decay, now, rate)
    return now, rate


def _pull_back_exponents(offsets, times, gain, speed, lag, linear_until, exponent):  # pragma: no cover (compiled)
    """predicted_offsets' first pass, per robot r and time h as the numpy formulation computes it:
    |o_r| (hypot), the end of its linear phase t1 = max(|o| - knee, 0) / speed (inf without a cap), and
    the exponent -k (t - t1) of its exponential phase (t1 taken as 0 where it is inf)."""
    knee = speed / gain
    for r in range(len(offsets)):
        lag[r] = np.hypot(offsets[r, 0], offsets[r, 1])
        linear_until[r] = max(lag[r] - knee, 0.0) / speed if speed > 0 else np.inf
        start = linear_until[r] if np.isfinite(linear_until[r]) else 0.0
        for h in range(len(times)):
            exponent[r, h] = -gain * (times[h] - start)


def _pull_back(offsets, times, gain, speed, lag, linear_until, decay, now, rate):  # pragma: no cover (compiled)
    """predicted_offsets' second pass: the radius |o|(t) (lag - speed t while linear, else
    min(lag, knee) e^(-k (t - t1))) and its rate (-speed, or -k times the exponential radius) along
    the offset's direction o / |o|; a robot without offset stays at 0 (exactly: +0, not -k * 0)."""
    knee = speed / gain
    for r in range(len(offsets)):
        pulled = lag[r] > 0
        dx = offsets[r, 0] / lag[r] if pulled else 0.0
        dy = offsets[r, 1] / lag[r] if pulled else 0.0
        for h in range(len(times)):
            radius, shrink = 0.0, 0.0
            if pulled:
                if times[h] < linear_until[r]:
                    radius, shrink = lag[r] - speed * times[h], -speed
                else:
                    exponential = min(lag[r], knee) * decay[r, h]
                    radius, shrink = exponential, -gain * exponential
            now[r, h, 0], now[r, h, 1] = radius * dx, radius * dy
            rate[r, h, 0], rate[r, h, 1] = shrink * dx, shrink * dy


@functools.lru_cache(maxsize=8)
def _lower_triangle(n: int) -> tuple[np.ndarray, np.ndarray]:
    return np.tril_indices(n)


def closest_pair(points: np.ndarray) -> tuple[int, int, float]:
    """The closest two of points (N, k): (i, j, distance), i < j; (-1, -1, inf) for fewer than two.

    Called twice every control period (ClosestApproach), so the pair of two robots skips the N x N table.
    """
    points = np.asarray(points, dtype=float)
    if len(points) < 2:
        return -1, -1, math.inf
    if len(points) == 2:
        return 0, 1, math.dist(points[0], points[1])
    difference = points[:, None, :] - points[None, :, :]
    dist2 = np.einsum("ijk,ijk->ij", difference, difference)
    dist2[_lower_triangle(len(points))] = np.inf
    k = int(np.argmin(dist2))
    i, j = divmod(k, len(points))
    return i, j, float(math.sqrt(dist2[i, j]))


class ClosestApproach:
    """The closest approach of the true positions and of the references over a run, and the largest
    distance of a robot from its reference (summary.json `separation`): the filter keeps the references
    d_f = d + 2 e apart, so the true centres keep d wherever every robot stayed within e of its reference."""

    def __init__(self):
        self.distance, self.time, self.pair = math.inf, None, None
        self.reference_distance = math.inf
        self.tracking, self.tracking_time, self.tracking_robot = 0.0, None, None

    def sample(self, time: float, positions: np.ndarray, references: np.ndarray) -> None:
        i, j, d = closest_pair(positions)
        if d < self.distance:
            self.distance, self.time, self.pair = d, float(time), [i, j]
        self.reference_distance = min(self.reference_distance, closest_pair(references)[2])
        errors = np.linalg.norm(positions - references, axis=-1)
        if len(errors):
            r = int(np.argmax(errors))
            if errors[r] > self.tracking:
                self.tracking, self.tracking_time, self.tracking_robot = float(errors[r]), float(time), r

    def report(self) -> dict:
        finite = math.isfinite(self.distance)
        return {"closest_approach_m": self.distance if finite else None, "closest_approach_time": self.time,
                "closest_pair": self.pair,
                "closest_reference_approach_m": self.reference_distance if finite else None,
                "max_tracking_error_m": self.tracking, "max_tracking_error_time": self.tracking_time,
                "max_tracking_error_robot": self.tracking_robot}
