"""The named points of a run where observers act (dm_control composer's pattern: hooks around the step).

A `RunHooks` subclass overrides the points it needs; each does nothing by default. The loop
(runtime/loop.py) calls, in this order:

    before_run(run)                              the run directory exists, nothing has flown yet
    after_control_step(run, ControlStep)         after every control period of flight
    at_snapshot(run, Snapshot) -> warning|None   at each of render.snapshot_iterations (path shaping)
    after_iteration(run, IterationEnd)           after every outer-loop iteration's metrics are written
    close(run)                                   once, whatever stopped the run, before the last summary

What a hook is given is a frozen record of arrays the loop no longer changes. The run directory
itself (runtime's contract, rundir.py) is not a hook: it is written whatever hooks are installed.
"""

from __future__ import annotations

import enum
import math
from dataclasses import dataclass, field
from typing import TYPE_CHECKING

import numpy as np

if TYPE_CHECKING:
    from mjtestbed.runtime.loop import Run


class Phase(str, enum.Enum):
    LEARNING = "learning"
    SHAPING = "shaping"
    SETTLING = "settling"


@dataclass(frozen=True)
class Progress:
    """Where the run stands after an iteration (what a progress bar shows)."""

    phase: Phase
    iteration: int  # iterations of this phase done so far, 1 after its first
    total_iterations: int  # this phase's planned iterations: shaping's budget (it may converge before),
    # settling's estimate from its sim-time length (it ends on sim time, within an iteration of it)
    sim_time: float
    wall_time: float
    metrics: dict = field(default_factory=dict)

    @property
    def real_time_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else math.inf


@dataclass(frozen=True)
class ControlStep:
    """One control period of flight: time (s, at its end) and the robots' true poses, world metres."""

    time: float
    positions: np.ndarray  # (N, 3) true positions
    references: np.ndarray  # (N, 3) where each robot was asked to be
    quaternions: np.ndarray  # (N, 4) w, x, y, z


@dataclass(frozen=True)
class IterationEnd:
    """One outer-loop iteration, after its metrics: what the planner had and what it measured."""

    iteration: int  # the run's iteration index (learning -L..-1, shaping 0, 1, ...)
    start_time: float  # flight time at the iteration's start, s
    waypoints: tuple  # N arrays (n_r, 2), environment units, as the planner stepped from them
    accumulation: np.ndarray  # (m,) Z at the iteration's end
    metrics: dict  # the metrics.csv row, keyed by METRIC_NAMES
    progress: Progress


@dataclass(frozen=True)
class Snapshot:
    """The state of a Fig. 12 snapshot: what paths.npz and trajectory.npz keep of that iteration."""

    iteration: int
    waypoints: np.ndarray  # (N, n, 2) environment units
    poi: np.ndarray  # (m, 2)
    accumulation: np.ndarray  # (m,)
    robot_positions: np.ndarray  # (N, 3) world metres
    robot_quaternions: np.ndarray  # (N, 4) w, x, y, z


class RunHooks:
    """Observers of a run; override the points you need (see the module docstring)."""

    def before_run(self, run: "Run") -> None:
        pass

    def after_control_step(self, run: "Run", step: ControlStep) -> None:
        pass

    def at_snapshot(self, run: "Run", snapshot: Snapshot) -> str | None:
        """Draw the snapshot; return a warning for summary.json (e.g. no GL here), or None."""
        return None

    def after_iteration(self, run: "Run", end: IterationEnd) -> None:
        pass

    def close(self, run: "Run") -> None:
        pass
