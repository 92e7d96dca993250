"""The flight-controller interface, the tracking reference, solver outcomes and controller statistics.

Every controller in this folder satisfies `FlightController`. The loop drives it at two rates:

* `update(state, reference)` at the control rate (every `control_dt` seconds): plan (the NMPC
  solves its optimal control problem here; the SE(3) controller stores the reference);
* `actuate(state)` at the physics rate (every `physics_dt` seconds, `control_dt` an integer
  multiple of it): turn the current plan into rotor thrust commands (4,) in newtons, e.g. through
  the NMPC's inner body-rate loop. Called after `update` within the same step.

`compute(state, reference)` is `update` followed by `actuate`, for a loop that runs everything at
one rate. Every controller class also has `actuate_many(controllers, states)`: the `actuate` of
several of its instances at once on a `FleetState` (the NMPC batches its rate loops so; the SE(3)
controller calls each one's `actuate`); the physics fleet calls it at the physics rate when all its
controllers are of that class. Likewise `update_many(controllers, states, references)` on a
`FleetReference` (every robot's reference at the same sample times): the NMPC computes every
robot's stage references in one batch; the fleet calls it at the control rate.

Units are SI and world metres throughout (DESIGN.md section 1: only `mjtestbed/world` and
`controllers/` see metres); quaternions are MuJoCo's (w, x, y, z), body -> world.
"""

from __future__ import annotations

import enum
from dataclasses import dataclass, field
from typing import Protocol, Sequence, runtime_checkable

import numpy as np
from mjtestbed.controllers.state import FleetState, RobotState

__all__ = [
    "ControllerCounts",
    "ControllerStats",
    "FleetReference",
    "FlightController",
    "SolverStatus",
    "TrackingReference",
    "as_triple",
    "check_rates",
    "cross3",
]


def _as_array(value, shape: tuple[int, ...], name: str) -> np.ndarray:
    a = np.array(value, dtype=float)
    if a.shape != shape:
        raise ValueError(f"TrackingReference.{name} must have shape {shape}, got {a.shape}")
    if not np.isfinite(a).all():  # (the method: np.all costs twice as much on arrays this small)
        raise ValueError(f"TrackingReference.{name} must be finite")
    a.setflags(write=False)
    return a


@dataclass(frozen=True)
class TrackingReference:
    """Where the robot should be over the next H + 1 sample times, in world metres.

    Attributes:
      times: (H+1,) seconds from now, non-decreasing, times[0] = 0 is the current instant.
      position: (H+1, 3) reference positions, m.
      velocity: (H+1, 3) reference velocities, m/s.
      acceleration: (H+1, 3) reference accelerations, m/s^2, or None (then taken as zero: a
        polyline's acceleration is zero on segments and a Dirac impulse at corners).
      yaw: (H+1,) reference yaw angles, rad, or None (then 0: body x along world x).
    """

    times: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray | None = None
    yaw: np.ndarray | None = None

    def __post_init__(self):
        times = np.array(self.times, dtype=float).reshape(-1)
        n = len(times)
        if n < 1:
            raise ValueError("TrackingReference.times must hold at least one sample time")
        if not (np.isfinite(times).all() and (times[1:] >= times[:-1]).all() and times[0] >= 0):
            raise ValueError("TrackingReference.times must be finite, >= 0 and non-decreasing")
        times.setflags(write=False)
        object.__setattr__(self, "times", times)
        object.__setattr__(self, "position", _as_array(self.position, (n, 3), "position"))
        object.__setattr__(self, "velocity", _as_array(self.velocity, (n, 3), "velocity"))
        if self.acceleration is not None:
            object.__setattr__(self, "acceleration", _as_array(self.acceleration, (n, 3), "acceleration"))
        if self.yaw is not None:
            object.__setattr__(self, "yaw", _as_array(np.reshape(self.yaw, -1), (n,), "yaw"))

    def __len__(self) -> int:
        return len(self.times)

    @classmethod
    def of_arrays(cls, times: np.ndarray, position: np.ndarray, velocity: np.ndarray,
                  acceleration: np.ndarray | None = None, yaw: np.ndarray | None = None) -> "TrackingReference":
        """A reference from float arrays of the right shapes, finite, that the caller owns and no
        longer changes, without the checks and copies of the constructor: for a reference source
        that makes one every control period from arrays it has already checked (the fleet's path
        follower; the checks cost about a third of sampling it)."""
        reference = object.__new__(cls)
        for name, value in (("times", times), ("position", position), ("velocity", velocity),
                            ("acceleration", acceleration), ("yaw", yaw)):
            object.__setattr__(reference, name, value)
        return reference

    @classmethod
    def hover(cls, position: np.ndarray, times: np.ndarray, *, yaw: float = 0.0) -> "TrackingReference":
        """Hold position (3,) at every sample time (H+1,)."""
        times = np.asarray(times, dtype=float)
        n = len(times)
        return cls(times, np.tile(np.asarray(position, dtype=float), (n, 1)), np.zeros((n, 3)),
                   np.zeros((n, 3)), np.full(n, float(yaw)))

    def resample(self, times: np.ndarray) -> "TrackingReference":
        """The reference at other sample times (M,), linearly interpolated, held beyond the ends."""
        times = np.asarray(times, dtype=float)

        def interp(a: np.ndarray | None) -> np.ndarray | None:
            if a is None:
                return None
            if len(self.times) == 1:
                return np.repeat(a[:1], len(times), axis=0)
            if a.ndim == 1:
                return np.interp(times, self.times, a)
            return np.stack([np.interp(times, self.times, a[:, i]) for i in range(a.shape[1])], axis=1)

        return TrackingReference(times, interp(self.position), interp(self.velocity),
                                 interp(self.acceleration), interp(self.yaw))

    def at(self, t: float) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
        """(position (3,), velocity (3,), acceleration (3,), yaw) at t seconds, interpolated linearly.

        A cheap, unvalidated `resample` of one instant, for use at the physics rate.
        """
        times = self.times
        if len(times) == 1 or t <= times[0]:
            i, f = 0, 0.0
        elif t >= times[-1]:
            i, f = len(times) - 2, 1.0
        else:
            i = int(np.searchsorted(times, t, side="right")) - 1
            span = times[i + 1] - times[i]
            f = (t - times[i]) / span if span > 0 else 0.0
        j = min(i + 1, len(times) - 1)

        def lerp(a):
            return a[i] + f * (a[j] - a[i])

        acc = np.zeros(3) if self.acceleration is None else lerp(self.acceleration)
        yaw = 0.0 if self.yaw is None else float(lerp(self.yaw))
        return lerp(self.position), lerp(self.velocity), acc, yaw


@dataclass(frozen=True)
class FleetReference:
    """Every robot's TrackingReference at the same sample times, stacked on a leading robot axis.

    What a fleet samples once per control period for all its robots: one array operation over the
    fleet instead of N small ones, and one batched `update_many` (the NMPC computes every robot's
    stage references at once). Robot r's reference is ``self[r]`` (views of row r). The arrays are
    the caller's, finite and no longer changed (as for `TrackingReference.of_arrays`): not copied,
    not checked.

    Attributes:
      times: (H+1,) seconds from now (TrackingReference.times).
      position, velocity: (N, H+1, 3) m, m/s.
      acceleration: (N, H+1, 3) m/s^2, or None (zero).
      yaw: (N, H+1) rad, or None (0).
    """

    times: np.ndarray
    position: np.ndarray
    velocity: np.ndarray
    acceleration: np.ndarray | None = None
    yaw: np.ndarray | None = None

    def __len__(self) -> int:
        return len(self.position)

    def __getitem__(self, r: int) -> TrackingReference:
        return TrackingReference.of_arrays(
            self.times, self.position[r], self.velocity[r],
            None if self.acceleration is None else self.acceleration[r], None if self.yaw is None else self.yaw[r])

    @classmethod
    def stack(cls, references: Sequence[TrackingReference]) -> "FleetReference | None":
        """The references as one FleetReference, or None when their sample times differ (then they
        cannot share one horizon). An acceleration or yaw that only some have is taken as zero for the rest."""
        times = references[0].times
        if any(len(r.times) != len(times) or not np.array_equal(r.times, times) for r in references[1:]):
            return None

        def stacked(name: str, shape: tuple) -> np.ndarray | None:
            values = [getattr(r, name) for r in references]
            if all(v is None for v in values):
                return None
            return np.array([np.zeros(shape) if v is None else v for v in values], dtype=float)

        n = len(times)
        return cls(times, np.array([r.position for r in references], dtype=float),
                   np.array([r.velocity for r in references], dtype=float), stacked("acceleration", (n, 3)),
                   stacked("yaw", (n,)))


def as_triple(value, field: str, *, allow_zero: bool = False) -> tuple[float, float, float]:
    """A config field given as one number or three, as a tuple of 3 floats (> 0, or >= 0).

    Raises ValueError naming `field` (e.g. "nmpc.rate_max") and what it allows.
    """
    try:
        triple = tuple(float(v) for v in np.broadcast_to(np.asarray(value, dtype=float), (3,)))
    except (TypeError, ValueError):
        raise ValueError(f"{field} must be a number or 3 numbers, got {value!r}") from None
    if not all(np.isfinite(v) and (v >= 0 if allow_zero else v > 0) for v in triple):
        raise ValueError(f"{field} must be {'>= 0' if allow_zero else '> 0'} (finite), got {value!r}")
    return triple


def cross3(a, b) -> np.ndarray:
    """a x b for two 3-vectors (np.cross costs ~10x more on vectors this small; this runs at 500 Hz)."""
    return np.array([a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]])


def check_rates(control_dt: float, physics_dt: float, *, owner: str) -> int:
    """Physics steps per control period; raises ValueError unless it is a positive integer."""
    for name, value in (("control_dt", control_dt), ("physics_dt", physics_dt)):
        if not (np.isfinite(value) and value > 0):
            raise ValueError(f"{owner}.{name} must be a positive number of seconds, got {value!r}")
    ratio = control_dt / physics_dt
    if abs(ratio - round(ratio)) > 1e-6 or round(ratio) < 1:
        raise ValueError(f"{owner}.control_dt ({control_dt}) must be an integer multiple of "
                         f"{owner}.physics_dt ({physics_dt})")
    return int(round(ratio))


_FLYABLE = frozenset({"solved", "rti_step"})  # the codes of SolverStatus.SOLVED and RTI_STEP


class SolverStatus(enum.Enum):
    """Outcome of one optimal-control solve. `.ok` says whether its plan may be flown."""

    SOLVED = ("solved", "converged to the requested tolerance")
    RTI_STEP = ("rti_step", "took its one real-time iteration (a QP step from the shifted plan)")
    MAX_ITER = ("max_iter", "stopped at the iteration limit before converging")
    INFEASIBLE = ("infeasible", "the problem was found (locally) infeasible")
    QP_FAILED = ("qp_failed", "the QP subproblem solver failed")
    NOT_FINITE = ("not_finite", "produced NaN or infinite values")
    ERROR = ("error", "raised an error")
    NOT_RUN = ("not_run", "has not been run yet")

    def __init__(self, code: str, message: str):
        self.code = code
        self.message = message

    @property
    def ok(self) -> bool:
        return self.code in _FLYABLE  # (the member's own attribute: no lookup of the class's members)

    def describe(self, solver: str = "the solver") -> str:
        return f"{solver} {self.message}"


@dataclass(frozen=True)
class ControllerCounts:
    """A controller's counters since its last `reset`, cheap to read at every iteration (the health
    checks read them); `ControllerStats` adds the solve-time statistics, which cost a sort."""

    updates: int = 0
    solves: int = 0
    failures: int = 0
    fallback_plan: int = 0
    fallback_se3: int = 0
    non_finite_commands: int = 0

    @property
    def fallbacks(self) -> int:
        return self.fallback_plan + self.fallback_se3


@dataclass(frozen=True)
class ControllerStats(ControllerCounts):
    """A snapshot of a controller's counters since its last `reset`, with its solve-time statistics.

    Attributes:
      updates: calls of `update`.
      solves: optimisation solves attempted (0 for controllers that do not solve any).
      failures: solves whose status was not ok.
      fallback_plan: updates flown on the shifted previous plan after a failure.
      fallback_se3: updates handed to the SE(3) fallback after a failure.
      non_finite_commands: actuate calls whose command was replaced because it was not finite.
      last_status: the status of the last solve.
      status_counts: how many solves ended with each status code.
      solve_time_median_ms, solve_time_p99_ms: wall time per solve, ms (nan before any solve).
      iterations_mean: mean solver iterations per solve (nan before any solve).
      last_message: a human-readable account of the last fallback, '' if none.
    """

    last_status: SolverStatus = SolverStatus.NOT_RUN
    status_counts: dict = field(default_factory=dict)
    solve_time_median_ms: float = float("nan")
    solve_time_p99_ms: float = float("nan")
    iterations_mean: float = float("nan")
    last_message: str = ""


@runtime_checkable
class FlightController(Protocol):
    """A flight controller: constructed as `Controller(params, config)`.

    Attributes:
      kind: registry name ("nmpc", "se3").
      control_dt: period of `update`, s.
      physics_dt: period of `actuate`, s (`control_dt` is an integer multiple of it).
      reference_times: (H+1,) seconds ahead at which `update` wants its reference sampled;
        a reference sampled at other times is interpolated onto these.
      stats: a `ControllerStats` snapshot.
      counts: a `ControllerCounts` snapshot (its counters alone, cheap).
    """

    kind: str
    control_dt: float
    physics_dt: float

    @property
    def reference_times(self) -> np.ndarray: ...

    @property
    def stats(self) -> ControllerStats: ...

    @property
    def counts(self) -> ControllerCounts: ...

    def reset(self, state: RobotState) -> None:
        """Forget plans and counters; the next `update` starts from `state`."""

    def update(self, state: RobotState, reference: TrackingReference) -> None:
        """Plan from `state` towards `reference`; call every `control_dt`."""

    def actuate(self, state: RobotState) -> np.ndarray:
        """Rotor thrust commands (4,) N, finite and within the rotor limits; call every `physics_dt`."""

    def compute(self, state: RobotState, reference: TrackingReference) -> np.ndarray:
        """`update` then `actuate`: rotor thrust commands (4,) N."""

    @staticmethod
    def actuate_many(controllers: Sequence["FlightController"], states: FleetState) -> np.ndarray:
        """`actuate` of several instances of this class, robot i's state being states.robot(i): (n, 4) N."""

    @staticmethod
    def update_many(controllers: Sequence["FlightController"], states: FleetState, references: FleetReference) -> None:
        """`update` of several instances of this class, robot i's being on states.robot(i), references[i]."""
