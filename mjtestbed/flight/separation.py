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
and pass (the addition is 0 where the constraint just becomes active: continuous). Only head-on needs
it: where w_i meets the constraint at an angle the projection keeps w_i's tangential part and the robot
slides past, or slows behind a robot it follows, without leaving its path further than it must. So the
addition is weighted by how head-on w_i is, 1 straight at the other robot, falling linearly in the cosine
to 0 at 45 degrees from it (HEAD_ON_COS; continuous again). In swarm16 the rule on every broken
constraint swerved robots round each other wherever they met (offsets up to 0.51 m kinematic, 0.73 m in
physics) and its settled flown margin fell to 39.0 (kinematic) / +24.9 .. +59.9 (physics, six seeds) of
S = 83.6; weighted, 66.7 / +51.9 .. +73.6, offsets 0.21 / 0.22-0.28 m. The result is capped
at v_cap = max_speed + recovery_speed, a scaling towards 0 that keeps every constraint (b <= 0).

Distances. `distance` d is the guaranteed distance between the true centres; each robot may be up to
`tracking_allowance` e off its reference (the lab profile tracks the paper's paths at 1-2 cm RMS, its
transients reach 8 cm; a robot the barrier holds, more: README "Swarms"), so the filter keeps the references d_f = d + 2 e apart:
|x_i - x_j| >= |p_i - p_j| - |x_i - p_i| - |x_j - p_j| >= d. That holds while every robot stays within e;
summary.json reports the largest tracking error beside the closest approach, so a run shows whether it did.
The horizon. A tracking controller sees its reference over a horizon (the NMPC's 0.8 s), and where the
barrier will put the reference there depends on every robot's future: `SeparationFilter.predict` runs
the same law over the horizon's nominal samples for all robots together (flight/physics.py moves each
horizon by it), so a robot heading for a neighbour is shown the slow-down it will get.

The law is one compiled kernel (`_law`, numba) for the step and the prediction; tests/test_separation.py
holds it to a plain numpy formulation. No MuJoCo here: the filter sees planar positions in metres and is
tested alone.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numba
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


class SeparationFilter:
    """The offsets of N references from their paths, advanced one control period at a time.

    ``offset`` (N, 2) m is in effect for the followers' current positions; ``step`` takes the nominal
    positions now and after the coming period and returns the offset and its rate for the period;
    ``predict`` runs the same law over a horizon without advancing. Counts: ``activations`` (periods in
    which some reference was changed), ``robot_activations`` (N,), ``pair_activations`` {(i, j): periods
    with that pair's constraint active}.
    """

    def __init__(self, settings: SeparationSettings, n_robots: int):
        self.settings = settings
        self.offset = np.zeros((n_robots, 2))
        self.activations = 0
        self.robot_activations = np.zeros(n_robots, dtype=int)
        self.pair_activations: dict[tuple[int, int], int] = {}
        self.max_offset = 0.0  # m, the largest |offset| over the run
        s = settings
        # the kernels' constants, in _law's order (rate, d_f^2, D^2, k, recovery speed, v_cap)
        self._constants = (float(s.rate), float(s.filter_distance**2), float(s.activation_distance**2),
                           float(s.recovery_gain), float(s.recovery_speed), float(s.speed_cap))
        n = n_robots  # the law's outputs and scratch, reused every period
        self._v, self._w, self._u = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
        self._active, self._changed = np.empty((n, n), dtype=np.bool_), np.empty(n, dtype=np.bool_)
        self._scratch = (np.empty((n, 2)), np.empty(n), np.empty(n, dtype=np.int64))

    def check_start(self, positions: np.ndarray) -> tuple[int, int, float] | None:
        """The closest pair (i, j, distance) of the starting references (N, 2) m if it is closer than d_f, else None."""
        i, j, d = closest_pair(positions)
        return (i, j, d) if d < self.settings.filter_distance else None

    def step(self, now: np.ndarray, after: np.ndarray, dt: float) -> tuple[np.ndarray, np.ndarray]:
        """One control period: the nominal positions (N, 2) m now and after dt s; returns (offset, rate),
        each (N, 2): the reference is now + offset, moving at (after - now) / dt + rate over the period."""
        v, w, u, active, changed = self._v, self._w, self._u, self._active, self._changed
        current, rate, advanced = np.empty_like(self.offset), np.empty_like(self.offset), np.empty_like(self.offset)
        # planar views of a horizon's samples as they come (the kernels read strided arrays: no copies)
        largest, any_changed = _step(self.offset, np.asarray(now, dtype=float), np.asarray(after, dtype=float),
                                     float(dt), *self._constants, v, w, u, active, changed, *self._scratch, current,
                                     rate, advanced)
        self.offset = advanced
        self.max_offset = max(self.max_offset, largest)
        if any_changed:
            self.activations += 1
            self.robot_activations += changed
            rows, cols = np.nonzero(active)
            for key in set(zip(np.minimum(rows, cols).tolist(), np.maximum(rows, cols).tolist())):
                self.pair_activations[key] = self.pair_activations.get(key, 0) + 1
        return current, rate

    def predict(self, nominal: np.ndarray, times: np.ndarray, offset: np.ndarray, *,
                moved: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray]:
        """What the filter will do over a horizon if every nominal reference goes as sampled: the offsets
        and their rates (N, H, 2) at ``times`` (H,) s ahead, from ``offset`` (N, 2) at times[0], for the
        nominal positions (N, H, 2) m there (a strided view will do). Nothing is counted or advanced.
        ``moved`` (N,) bool, if given, is set where a robot's offsets or rates are not all zero (the
        robots whose horizons the prediction moves; the others' references stay untouched).

        Why: a controller tracking a horizon needs to be shown where its reference will be. The
        barrier's future holds depend on every robot's future, so the law itself is run forward over
        the horizon, all robots together: between two samples the nominal points move in straight lines,
        in steps short enough for the discrete barrier (rate dt < 1, and k dt < 1 for the pull back). A
        robot heading for a neighbour is shown the slow-down it will get, not its path running on (which
        ran a lab quadrotor on swarm16 0.17 m past a reference the barrier then held: README "Swarms")."""
        nominal = np.asarray(nominal, dtype=float)
        times = np.ascontiguousarray(times, dtype=float)
        offsets, rates = np.empty(nominal.shape), np.empty(nominal.shape)
        if moved is None:
            moved = np.empty(nominal.shape[0], dtype=np.bool_)
        _predict(nominal, times, np.asarray(offset, dtype=float), *self._constants, offsets, rates, moved)
        return offsets, rates

    def report(self) -> dict:
        """summary.json `separation` counters."""
        pairs = sorted(self.pair_activations.items(), key=lambda item: -item[1])
        return {"activations": int(self.activations), "robot_activations": self.robot_activations.tolist(),
                "pair_activations": {f"{i}-{j}": c for (i, j), c in pairs[:20]},
                "max_offset_m": self.max_offset}


SNAP = 1e-6  # m: an offset this small, with the barrier idle, is the path's reference again
TOLERANCE = 1e-12  # the projection's feasibility tolerance (m/s)
# The right-hand rule acts in full on a head-on pair and not at all beyond 45 degrees of head-on (module docstring)
HEAD_ON_COS = math.cos(math.radians(45.0))


@numba.njit(cache=True)
def _law(offset, now, after, dt, rate, d_f2, D2, gain, recovery_speed, speed_cap, v, w, u, active, changed,
         normals, bounds, others):
    """The filter's law for one step of dt s: u = (after - now) / dt the paths' velocities, w the nominal
    velocities (u and the pull back of the offsets), v the filtered ones; active[i, j] when robot i's
    half-constraint against j is active at v_i, changed[i] when v_i != w_i. (N, 2) / (N, N) / (N,)
    outputs written in place; normals, bounds, others are scratch of N rows.

    Per robot (the module docstring has the why): its near pairs' half-planes n.v >= b; if w_i keeps
    them all it stands, untouched; else the right-hand rule adds each violation along its constraint's
    tangent, and v_i is that velocity's projection onto the half-planes, capped at v_cap."""
    n = now.shape[0]
    for i in range(n):
        u[i, 0] = (after[i, 0] - now[i, 0]) / dt
        u[i, 1] = (after[i, 1] - now[i, 1]) / dt
        w[i, 0], w[i, 1] = u[i, 0], u[i, 1]
        lag = np.hypot(offset[i, 0], offset[i, 1])
        if lag > 0:
            pull = min(gain * lag, recovery_speed) / lag
            w[i, 0] -= pull * offset[i, 0]
            w[i, 1] -= pull * offset[i, 1]
    for i in range(n):
        v[i, 0], v[i, 1] = w[i, 0], w[i, 1]
        changed[i] = False
        for j in range(n):
            active[i, j] = False
        near = 0
        for j in range(n):
            if j == i:
                continue
            d0 = (now[i, 0] + offset[i, 0]) - (now[j, 0] + offset[j, 0])
            d1 = (now[i, 1] + offset[i, 1]) - (now[j, 1] + offset[j, 1])
            dist2 = d0 * d0 + d1 * d1
            if dist2 < D2:
                norm = np.sqrt(dist2)
                normals[near, 0], normals[near, 1] = d0 / norm, d1 / norm
                bounds[near] = -rate * (dist2 - d_f2) / (4.0 * norm)
                others[near] = j
                near += 1
        if near == 0:
            continue
        t0, t1 = w[i, 0], w[i, 1]
        violated = False
        nominal_speed = np.hypot(w[i, 0], w[i, 1])
        for c in range(near):
            along = normals[c, 0] * w[i, 0] + normals[c, 1] * w[i, 1]
            violation = bounds[c] - along
            if violation > 0:  # the right-hand rule against a head-on deadlock, weighted by how head-on
                violated = True
                weight = 0.0
                if nominal_speed > 0:
                    weight = max(0.0, (-along / nominal_speed - HEAD_ON_COS) / (1.0 - HEAD_ON_COS))
                t0 += weight * violation * normals[c, 1]
                t1 -= weight * violation * normals[c, 0]
        if not violated:
            continue  # every constraint slack: the nominal velocity stands, untouched
        x0, x1 = _project(t0, t1, normals, bounds, near)
        for c in range(near):  # at the projection (the cap below only scales towards 0, keeping them)
            active[i, others[c]] = normals[c, 0] * x0 + normals[c, 1] * x1 <= bounds[c] + 1e-9
        speed = np.hypot(x0, x1)
        if speed > speed_cap:
            x0, x1 = x0 * (speed_cap / speed), x1 * (speed_cap / speed)
        v[i, 0], v[i, 1] = x0, x1
        changed[i] = True


@numba.njit(cache=True)
def _project(w0, w1, normals, bounds, k):
    """The velocity nearest w with normals[c].v >= bounds[c] for c < k (unit normals). In the plane the
    optimum has at most two active constraints: the candidates are w, its projection onto each line and
    each pair of lines' crossing; the nearest feasible one is the optimum. If none is feasible (a pair
    already closer than d_f), the one that breaks the constraints least."""
    best0, best1, best_cost, best_violation = w0, w1, np.inf, np.inf
    for candidate in range(1 + k + k * (k - 1) // 2):
        if candidate == 0:
            x0, x1 = w0, w1
        elif candidate <= k:
            c = candidate - 1
            lift = max(0.0, bounds[c] - (normals[c, 0] * w0 + normals[c, 1] * w1))
            x0, x1 = w0 + lift * normals[c, 0], w1 + lift * normals[c, 1]
        else:  # the crossing of lines a < b, in the order (0, 1), (0, 2), ..., (1, 2), ...
            index, a = candidate - 1 - k, 0
            while index >= k - 1 - a:
                index -= k - 1 - a
                a += 1
            b = a + 1 + index
            det = normals[a, 0] * normals[b, 1] - normals[a, 1] * normals[b, 0]
            if abs(det) <= 1e-9:
                continue
            x0 = (bounds[a] * normals[b, 1] - normals[a, 1] * bounds[b]) / det
            x1 = (normals[a, 0] * bounds[b] - bounds[a] * normals[b, 0]) / det
        violation = 0.0
        for c in range(k):
            violation = max(violation, bounds[c] - (normals[c, 0] * x0 + normals[c, 1] * x1))
        cost = (x0 - w0) ** 2 + (x1 - w1) ** 2
        if (violation <= TOLERANCE and (best_violation > TOLERANCE or cost < best_cost)) or \
                (best_violation > TOLERANCE and violation < best_violation):
            best0, best1, best_cost, best_violation = x0, x1, cost, violation
    return best0, best1


@numba.njit(cache=True)
def _advance(offset, v, w, u, dt, rate, advanced):
    """One step's offsets after the law: rate = v - u and advanced = offset + dt rate, snapped to 0 within
    SNAP of the path while the barrier is idle (v = w: the reference is the path's again); advanced may be
    offset itself. Returns the largest |advanced|."""
    largest = 0.0
    for i in range(offset.shape[0]):
        for c in range(2):
            rate[i, c] = v[i, c] - u[i, c]
            advanced[i, c] = offset[i, c] + dt * rate[i, c]
        size = np.hypot(advanced[i, 0], advanced[i, 1])
        if size < SNAP and v[i, 0] == w[i, 0] and v[i, 1] == w[i, 1]:
            advanced[i, 0], advanced[i, 1], size = 0.0, 0.0, 0.0
        largest = max(largest, size)
    return largest


@numba.njit(cache=True)
def _predict(nominal, times, offset, rate, d_f2, D2, gain, recovery_speed, speed_cap, offsets,
             rates, moved):
    """SeparationFilter.predict's loop: _law stepped over the horizon (offsets, rates written in place),
    then moved[i]: robot i's offsets or rates not all zero."""
    n, h = nominal.shape[0], nominal.shape[1]
    v, w, u = np.empty((n, 2)), np.empty((n, 2)), np.empty((n, 2))
    active, changed = np.empty((n, n), dtype=np.bool_), np.empty(n, dtype=np.bool_)
    normals, bounds, others = np.empty((n, 2)), np.empty(n), np.empty(n, dtype=np.int64)
    now, after, o, step_rate = np.empty((n, 2)), np.empty((n, 2)), offset.copy(), np.empty((n, 2))
    for k in range(h):
        offsets[:, k, :] = o
        if k == h - 1:  # the last sample moves on as the one before it (a one-sample horizon, at the path's)
            if h > 1:
                rates[:, k, :] = rates[:, k - 1, :]
            else:
                rates[:, k, :] = 0.0
            break
        interval = times[k + 1] - times[k]
        substeps = int(max(rate, gain) * interval) + 1  # each with rate dt < 1 and k dt < 1
        dt = interval / substeps
        for s in range(substeps):
            for i in range(n):  # the samples themselves at the interval's ends, exactly
                for c in range(2):
                    step = nominal[i, k + 1, c] - nominal[i, k, c]
                    now[i, c] = nominal[i, k, c] if s == 0 else nominal[i, k, c] + step * (s / substeps)
                    after[i, c] = nominal[i, k + 1, c] if s == substeps - 1 else \
                        nominal[i, k, c] + step * ((s + 1) / substeps)
            _law(o, now, after, dt, rate, d_f2, D2, gain, recovery_speed, speed_cap, v, w, u, active, changed,
                 normals, bounds, others)
            _advance(o, v, w, u, dt, step_rate, o)
            if s == 0:
                rates[:, k, :] = step_rate
    for i in range(n):
        moved[i] = False
        for k in range(h):
            for c in range(2):
                if offsets[i, k, c] != 0.0 or rates[i, k, c] != 0.0:
                    moved[i] = True


@numba.njit(cache=True)
def _step(offset, now, after, dt, rate_gain, d_f2, D2, gain, recovery_speed, speed_cap, v, w, u, active, changed,
          normals, bounds, others, current, rate, advanced):
    """SeparationFilter.step's arithmetic: _law, then current = offset, rate = v - u and the offset
    advanced by dt rate (snapped to 0 within SNAP of the path while the barrier is idle), written in
    place; returns the largest |advanced offset| and whether any robot's velocity was changed."""
    _law(offset, now, after, dt, rate_gain, d_f2, D2, gain, recovery_speed, speed_cap, v, w, u, active, changed,
         normals, bounds, others)
    current[:, :] = offset
    largest = _advance(offset, v, w, u, dt, rate, advanced)
    any_changed = False
    for i in range(offset.shape[0]):
        any_changed = any_changed or changed[i]
    return largest, any_changed


def closest_pair(points: np.ndarray) -> tuple[int, int, float]:
    """The closest two of points (N, k): (i, j, distance), i < j, the first such pair in (i, j) order
    on a tie; (-1, -1, inf) for fewer than two. Called twice every control period (ClosestApproach):
    one compiled pass over the pairs, and the pair of two robots without it."""
    points = np.ascontiguousarray(points, dtype=float)
    if len(points) < 2:
        return -1, -1, math.inf
    if len(points) == 2:
        return 0, 1, math.dist(points[0], points[1])
    i, j, dist2 = _closest(points)
    return int(i), int(j), math.sqrt(dist2)


@numba.njit(cache=True)
def _closest(points):
    """(i, j, squared distance) of the closest pair, i < j, by every pair in turn."""
    best, best_i, best_j = np.inf, -1, -1
    for i in range(points.shape[0]):
        for j in range(i + 1, points.shape[0]):
            dist2 = 0.0
            for c in range(points.shape[1]):
                d = points[i, c] - points[j, c]
                dist2 += d * d
            if dist2 < best:
                best, best_i, best_j = dist2, i, j
    return best_i, best_j, best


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
