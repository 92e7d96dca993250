"""The multi-rate run: learning phase, path shaping, settling (DESIGN.md section 4).

The loop is the one place where planning, flight and bookkeeping meet. Per outer-loop iteration the
planner takes one step, the fleet flies 1 / outer_hz seconds in control-rate substeps (measuring phi
at its positions and consuming the accumulation field with the inflated footprint), and the iteration's
metrics are written. ``KinematicFleet`` is the paper's simulation: points moving exactly at the LP speed.
"""

from __future__ import annotations

import contextlib
import enum
import logging
import math
import platform
import signal
import threading
import time as wallclock
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Protocol

import numpy as np

from mjtestbed import __version__
from mjtestbed.accumulation import AccumulationField
from mjtestbed.adaptation import AdaptationGains
from mjtestbed.field import SensoryField, grid_centres, paper_basis, parameters_from_active, points_of_interest
from mjtestbed.frames import WorldFrame
from mjtestbed.metrics import METRIC_NAMES, MetricsTracker
from mjtestbed.paths import PathFollower, zigzag_paths
from mjtestbed.planner import Planner, PlannerSettings
from mjtestbed.rundir import RunDirectory
from mjtestbed.scenario import Scenario, to_toml

log = logging.getLogger(__name__)


class Phase(str, enum.Enum):
    LEARNING = "learning"
    SHAPING = "shaping"
    SETTLING = "settling"


class Status(str, enum.Enum):
    """How a run ended, with a human message."""

    COMPLETED = "completed"
    INTERRUPTED = "interrupted"
    FAILED = "failed"

    @property
    def message(self) -> str:
        return {
            Status.COMPLETED: "the run finished its learning, shaping and settling phases",
            Status.INTERRUPTED: "the run was interrupted; the files hold everything up to the interruption",
            Status.FAILED: "the run stopped on an error; see summary.json 'error'",
        }[self]


class Stopwatch:
    """Wall time per named part of the run, for summary.json's `timing` and `mjtestbed bench run`."""

    def __init__(self):
        self.totals: dict[str, float] = {}

    @contextlib.contextmanager
    def __call__(self, part: str):
        start = wallclock.perf_counter()
        try:
            yield
        finally:
            self.totals[part] = self.totals.get(part, 0.0) + wallclock.perf_counter() - start


class DeferredInterrupt:
    """Ctrl-C (SIGINT) taken at the next iteration boundary instead of wherever it lands.

    A KeyboardInterrupt raised inside compiled code that calls back into Python (numba, casadi,
    HiGHS) can surface as another error (a SystemError from numba's unpickler was seen), and a run
    stopped mid-iteration leaves its parts out of step. So the first SIGINT only sets a flag, which
    the loop checks between iterations (`check`); a second one interrupts at once. Only the main
    thread can own signal handlers: elsewhere (e.g. a Ray worker thread) this does nothing.
    """

    def __init__(self):
        self.requested = False
        self._previous = None

    def __enter__(self) -> "DeferredInterrupt":
        if threading.current_thread() is threading.main_thread():
            self._previous = signal.signal(signal.SIGINT, self._handle)
        return self

    def __exit__(self, *exc_info) -> None:
        if self._previous is not None:
            signal.signal(signal.SIGINT, self._previous)
            self._previous = None

    def _handle(self, signum, frame) -> None:
        if self.requested:
            raise KeyboardInterrupt  # asked twice: stop now
        self.requested = True

    def check(self) -> None:
        """Raise KeyboardInterrupt here if an interrupt was asked for."""
        if self.requested:
            raise KeyboardInterrupt


class Fleet(Protocol):
    """What the loop needs of the robots, kinematic or physical."""

    frame: WorldFrame

    def set_paths(self, paths: list[np.ndarray], speeds: list[np.ndarray | float]) -> None: ...

    def advance(self, dt: float) -> None: ...

    def positions(self) -> np.ndarray: ...  # (N, 3) metres, true positions

    def estimated_positions(self) -> np.ndarray: ...  # (N, 3) metres, where the robots believe they are

    def references(self) -> np.ndarray: ...  # (N, 3) metres, what each robot is asked to be at

    def quaternions(self) -> np.ndarray: ...  # (N, 4) w, x, y, z body orientations


class FollowerFleet:
    """What every fleet shares: one PathFollower per robot, the reference it is asked to be at."""

    def __init__(self, paths: list[np.ndarray], speed: float, frame: WorldFrame):
        self.frame = frame
        self.followers = [PathFollower(p, speed) for p in paths]

    def set_paths(self, paths, speeds) -> None:
        for follower, path, speed in zip(self.followers, paths, speeds):
            follower.set_path(path)
            follower.set_speeds(speed)

    def references(self) -> np.ndarray:
        return self.frame.to_world(np.stack([f.position for f in self.followers]))


class KinematicFleet(FollowerFleet):
    """The paper's simulation: each robot is a point moving along its path exactly at the LP speed."""

    def advance(self, dt: float) -> None:
        for follower in self.followers:
            follower.advance(dt)

    def positions(self) -> np.ndarray:
        return self.references()  # a kinematic robot is exactly where its reference is

    def estimated_positions(self) -> np.ndarray:
        return self.positions()  # and knows it

    def quaternions(self) -> np.ndarray:
        return np.tile([1.0, 0.0, 0.0, 0.0], (len(self.followers), 1))


@dataclass
class Progress:
    """What the progress bar shows after each iteration."""

    phase: Phase
    iteration: int  # iteration within the phase
    total_iterations: int
    sim_time: float
    wall_time: float
    metrics: dict = field(default_factory=dict)

    @property
    def real_time_factor(self) -> float:
        return self.sim_time / self.wall_time if self.wall_time > 0 else math.inf


def initial_paths(scenario: Scenario) -> list[np.ndarray]:
    robots = scenario.robots
    if robots.initial_paths:
        return [np.asarray(p, dtype=float) for p in robots.initial_paths]
    return zigzag_paths(robots.count, robots.waypoints, crossings=robots.zigzag_crossings)


def true_field(scenario: Scenario) -> SensoryField:
    f = scenario.field
    basis = paper_basis(sigma=f.sigma, rho_trunc=f.rho_trunc, grid=f.basis_grid)
    return SensoryField(basis, parameters_from_active(basis.size, f.active, f.value))


def build_planner(scenario: Scenario, basis) -> Planner:
    p, s, v, a = scenario.planner, scenario.sensor, scenario.speeds, scenario.adaptation
    settings = PlannerSettings(
        gain=p.gain, neighbour_weight=p.neighbour_weight, sensing_weight=p.sensing_weight, dt=p.dt, dwell=p.dwell,
        quadrature=p.quadrature, rho=s.rho, consumption_rate=s.consumption_rate, v_min=v.v_min, v_max=v.v_max,
        poi_threshold=p.poi_threshold,
    )
    gains = AdaptationGains(
        gamma=a.gamma, adaptation_gain=a.adaptation_gain, consensus=a.consensus, learning_weight=a.learning_weight,
        max_distance=a.max_distance or None,
    )
    return Planner(settings, basis, initial_paths(scenario), grid_centres(p.poi_grid), adaptation=gains)


def versions() -> dict[str, str]:
    import importlib.metadata as metadata

    found = {"mjtestbed": __version__, "python": platform.python_version()}
    for package in ("mujoco", "casadi", "rerun-sdk", "numpy", "highspy"):
        try:
            version = metadata.version(package)
        except metadata.PackageNotFoundError:
            version = "absent"
        found[package.removesuffix("-sdk")] = version
    return found


class Run:
    """One scenario run into one run directory."""

    def __init__(self, scenario: Scenario, out: Path, *, fleet_factory: Callable | None = None,
                 on_progress: Callable[[Progress], None] | None = None, recorder_factory: Callable | None = None,
                 on_snapshot: Callable[..., None] | None = None):
        self.scenario = scenario
        # on_snapshot(iteration, *, waypoints, poi, accumulation, robot_positions, robot_quaternions) at each
        # of render.snapshot_iterations, with what paths.npz and trajectory.npz keep of that iteration;
        # it returns a warning for summary.json, or None
        self.on_snapshot = on_snapshot
        # recorder_factory(run) -> a context-managed mjtestbed.recording.RunRecorder, opened inside the run dir
        self._recorder_factory = recorder_factory
        self.recorder = None
        self.out = Path(out)
        self.on_progress = on_progress or (lambda progress: None)
        self.field = true_field(scenario)
        self.planner = build_planner(scenario, self.field.basis)
        candidates = grid_centres(scenario.planner.poi_grid)
        self.poi, self.phi = points_of_interest(candidates, self.field(candidates))
        self.accumulation = AccumulationField(self.poi, self.phi, consumption_rate=scenario.sensor.consumption_rate,
                                              radius=scenario.sensor.consume_radius)
        self.metrics = MetricsTracker(self.planner, self.field.a, self.poi, self.phi)
        self.frame = WorldFrame(scenario.world.scale, scenario.world.altitude)
        paths = [p.copy() for p in self.planner.paths]
        # fleet_factory(paths, learning_speed, frame) -> Fleet; the kinematic fleet by default
        self.fleet: Fleet = (fleet_factory or KinematicFleet)(paths, scenario.speeds.learning, self.frame)
        self.sim_time = 0.0
        self.iterations = {"learning": 0, "shaping": 0}
        self.warnings: list[str] = []
        self.last_metrics: dict[str, float] = {}
        self.stopwatch = Stopwatch()
        self.interrupt = DeferredInterrupt()

    # -- one iteration -------------------------------------------------------------------------------
    def _fly(self, duration: float, *, learning: bool) -> float:
        """Fly ``duration`` seconds in control substeps; returns the RMS tracking error in metres."""
        loop = self.scenario.loop
        substeps = int(round(loop.control_hz / loop.outer_hz))
        dt = duration / substeps
        squared = []
        watch = self.stopwatch
        for _ in range(substeps):
            with watch("flight"):
                self.fleet.advance(dt)
            self.sim_time += dt
            with watch("sensing"):
                positions = self.fleet.positions()
                references = self.fleet.references()
                planar = self.frame.to_env(positions)
                self.planner.observe(planar, self.field(planar), dt, learning=learning)
                self.accumulation.step(planar, dt)
                squared.append(np.sum((positions - references) ** 2, axis=1))
            with watch("logging"):
                quaternions = self.fleet.quaternions()
                self.rundir.add_trajectory(self.sim_time, positions, references, quaternions,
                                           estimates=self.fleet.estimated_positions())
                if self.recorder is not None:
                    self.recorder.log_robots(self.sim_time, positions=positions, quaternions=quaternions,
                                             references=references)
        return float(np.sqrt(np.mean(squared)))

    def _iterate(self, phase: Phase, iteration: int) -> dict[str, float]:
        shaping = phase is not Phase.LEARNING
        robot_positions = self.frame.to_env(self.fleet.positions())
        with self.stopwatch("planner"):
            step = self.planner.step(robot_positions, shaping=shaping)
        if step.lp_failures:
            self.warnings.append(f"{phase.value} iteration {iteration}: {step.lp_failures} speed LP(s) failed")
        if shaping:
            speeds = [self.planner.current_speeds(r) for r in range(self.planner.n_robots)]
            speeds = [self.scenario.speeds.learning if s is None else s for s in speeds]
            self.fleet.set_paths(self.planner.paths, speeds)
        start_time = self.sim_time
        tracking = self._fly(1.0 / self.scenario.loop.outer_hz, learning=not shaping)
        with self.stopwatch("metrics"):
            metrics = self.metrics.row(step, accumulation=self.accumulation.values, tracking_error=tracking)
        with self.stopwatch("logging"):
            self.rundir.append_metrics(iteration, start_time, phase.value, metrics)
            if self.recorder is not None:
                waypoints = [step.moments.waypoints[cells] for cells in self.planner.robot_slices()]
                self.recorder.log_plan(iteration, start_time, waypoints=waypoints,
                                       accumulation=self.accumulation.values, metrics=metrics)
            if iteration % 50 == 0:
                self.rundir.flush_trajectory()
        return metrics

    # -- the whole run -------------------------------------------------------------------------------
    def execute(self) -> dict:
        scenario = self.scenario
        self.wall_start = wallclock.perf_counter()
        status, error = Status.COMPLETED, None
        with contextlib.ExitStack() as stack:
            stack.enter_context(self.interrupt)
            self.rundir = stack.enter_context(RunDirectory(self.out, scenario_toml=to_toml(scenario)))
            self.rundir.set_points_of_interest(self.poi, self.phi)
            self._write_summary(Status.COMPLETED, None, running=True)
            try:
                if self._recorder_factory is not None:
                    self.recorder = stack.enter_context(self._recorder_factory(self))
                self._learning()
                self._shaping()
            except KeyboardInterrupt:
                status = Status.INTERRUPTED
            except Exception as exc:  # a fault in the run is reported, never swallowed silently
                log.exception("run failed")
                status, error = Status.FAILED, f"{type(exc).__name__}: {exc}"
            finally:
                self.rundir.flush_paths()
                self.rundir.flush_trajectory()
                summary = self._write_summary(status, error)
        return summary

    def _progress(self, phase: Phase, iteration: int, total: int, metrics: dict) -> None:
        """After each iteration: the progress callback, then a requested interrupt is taken."""
        self.last_metrics = metrics
        self.on_progress(Progress(phase, iteration, total, self.sim_time, wallclock.perf_counter() - self.wall_start, metrics))
        self.interrupt.check()

    def _learning(self) -> None:
        """Fly the initial paths ``learning_laps`` times at the learning speed, waypoints fixed.

        Learning iterations are numbered -L .. -1 so that path-shaping iteration k is the paper's
        iteration k (Fig. 12) and the iteration timeline still increases through the whole run.
        """
        laps = self.scenario.loop.learning_laps
        longest = max(float(np.sum(np.linalg.norm(np.roll(p, -1, 0) - p, axis=1))) for p in self.planner.paths)
        total = int(math.ceil(laps * longest / self.scenario.speeds.learning * self.scenario.loop.outer_hz - 1e-9))
        for k in range(total):
            metrics = self._iterate(Phase.LEARNING, k - total)
            self.iterations["learning"] = k + 1
            self._progress(Phase.LEARNING, k + 1, total, metrics)

    def _shaping(self) -> None:
        loop, snapshots = self.scenario.loop, self.scenario.render.snapshot_iterations
        last_snapshot = max(snapshots, default=0)
        first_error, settle_until, settle_total, iteration = None, None, 0, 0
        budget = loop.shaping_iterations
        while True:
            phase = Phase.SHAPING if settle_until is None else Phase.SETTLING
            paths_before = [p.copy() for p in self.planner.paths]
            time_before = self.sim_time
            poses_before = (self.fleet.positions(), self.fleet.quaternions())
            metrics = self._iterate(phase, iteration)
            self.rundir.add_paths(iteration, time_before, paths_before, self.accumulation.values,
                                  write=iteration in snapshots or iteration % 200 == 0)
            if iteration in snapshots and self.on_snapshot is not None:
                with self.stopwatch("rendering"):
                    problem = self.on_snapshot(iteration, waypoints=np.stack(paths_before), poi=self.poi,
                                               accumulation=self.accumulation.values.copy(),
                                               robot_positions=poses_before[0], robot_quaternions=poses_before[1])
                if problem:  # e.g. no GL context: the run's numbers stand, its pictures are missing
                    self.warnings.append(problem)
            first_error = metrics["mean_waypoint_error"] if first_error is None else first_error
            iteration += 1
            self.iterations["shaping"] = iteration
            self._progress(phase, iteration, budget if settle_until is None else settle_total, metrics)
            if settle_until is None:
                converged = metrics["mean_waypoint_error"] <= loop.convergence_tol * max(first_error, 1e-12)
                if (converged and iteration > last_snapshot) or iteration >= budget:
                    slowest = float(self.metrics.true_profile.periods.max())  # set by this iteration's metrics
                    settle = min(loop.settle_periods * slowest, loop.max_settle_iterations / loop.outer_hz)
                    settle_until = self.sim_time + settle
                    settle_total = iteration + int(round(settle * loop.outer_hz))  # for the progress bar
                    log.info("shaping %s after %d iterations; settling for %.1f s",
                             "converged" if converged else "reached its budget", iteration, settle)
            if settle_until is not None and self.sim_time >= settle_until - 1e-9:
                break

    def _write_summary(self, status: Status, error: str | None, *, running: bool = False) -> dict:
        summary = {
            "status": "running" if running else status.value,
            "message": "the run is in progress" if running else status.message,
            "error": error,
            "mode": self.scenario.mode,
            "scenario": self.scenario.name,
            "seed": self.scenario.seed,
            "sim_time": self.sim_time,
            "wall_time": wallclock.perf_counter() - self.wall_start,
            "iterations": dict(self.iterations),
            "final": {name: self.last_metrics.get(name) for name in METRIC_NAMES},
            # the path periods T_r (s) of the true speed LP at the last iteration
            "periods": None if self.metrics.true_profile is None else self.metrics.true_profile.periods.tolist(),
            "fleet": self.fleet.report() if hasattr(self.fleet, "report") else {},
            # the [flight] profile and its resolved constants (physics); kinematic runs fly no profile
            "flight": (self.fleet.flight_report() if hasattr(self.fleet, "flight_report")
                       else {"profile": None, "note": "kinematic mode ignores [flight]"}),
            # wall seconds per part; the fleet splits "flight" into its own parts where it can
            "timing": {**self.stopwatch.totals, **(self.fleet.timing() if hasattr(self.fleet, "timing") else {})},
            "warnings": self.warnings[-50:],
            "warning_count": len(self.warnings),
            "versions": versions(),
            "machine": {"platform": platform.platform(), "processor": platform.machine()},
        }
        self.rundir.write_summary(summary)
        return summary
