"""The multi-rate run: learning phase, path shaping, settling (DESIGN.md section 4).

The loop is the one place where planning, flight and bookkeeping meet. Per outer-loop iteration the
planner takes one step, the fleet flies 1 / outer_hz seconds in control-rate substeps (measuring phi
at its positions and consuming the accumulation field with the inflated footprint), and the iteration's
metrics are written. ``KinematicFleet`` is the paper's simulation: points moving exactly at the LP speed.
"""

from __future__ import annotations

import contextlib
import dataclasses
import enum
import logging
import math
import time as wallclock
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from mjtestbed import provenance
from mjtestbed.flight.fleet import Fleet, KinematicFleet
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.planning.accumulation import AccumulationField
from mjtestbed.planning.adaptation import AdaptationGains
from mjtestbed.planning.field import (
    SensoryField,
    grid_centres,
    paper_basis,
    parameters_from_active,
    points_of_interest,
)
from mjtestbed.planning.paths import segment_lengths, zigzag_paths
from mjtestbed.planning.planner import Planner, PlannerSettings
from mjtestbed.rundir import METRIC_NAMES, RunDirectory
from mjtestbed.runtime.clock import DeferredInterrupt, Stopwatch
from mjtestbed.runtime.flown import FlownMargin, PeakGrowth
from mjtestbed.runtime.hooks import ControlStep, IterationEnd, Phase, Progress, RunHooks, Snapshot
from mjtestbed.runtime.metrics import MetricsTracker
from mjtestbed.scenario import Scenario, to_toml

log = logging.getLogger(__name__)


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


def initial_paths(scenario: Scenario) -> list[np.ndarray]:
    robots = scenario.robots
    if robots.initial_paths:
        return [np.asarray(p, dtype=float) for p in robots.initial_paths]
    return zigzag_paths(robots.count, robots.waypoints, crossings=robots.zigzag_crossings)


def true_field(scenario: Scenario) -> SensoryField:
    f = scenario.field
    basis = paper_basis(sigma=f.sigma, rho_trunc=f.rho_trunc, grid=f.basis_grid)
    return SensoryField(basis, parameters_from_active(basis.size, f.active, f.value))


def waypoint_step_limit(scenario: Scenario) -> float:
    """The most a waypoint may move per iteration: eta v_max times one iteration's flight time
    (derivation in informative.limit_waypoint_steps)."""
    return scenario.speeds.deformation_share * scenario.speeds.v_max * scenario.outer_dt


def measurement_rng(scenario: Scenario) -> np.random.Generator:
    """The generator of the phi measurement noise: from the scenario seed, apart from every other stream."""
    return np.random.default_rng([scenario.seed, 0x5E5503])  # the second word keeps it off the arena's stream


def lap_period(path: np.ndarray, speed: float) -> float:
    """One lap of a closed path at a constant speed (s): the learning phase's period."""
    return float(np.sum(segment_lengths(path))) / speed


def planner_settings(scenario: Scenario) -> PlannerSettings:
    """The planner's gains, footprint and speed bounds, all from the scenario."""
    p, s, v = scenario.planner, scenario.sensor, scenario.speeds
    return PlannerSettings(
        gain=p.gain, neighbour_weight=p.neighbour_weight, sensing_weight=p.sensing_weight, dt=p.dt, dwell=p.dwell,
        quadrature=p.quadrature, rho=s.rho, consumption_rate=s.consumption_rate, v_min=v.v_min, v_max=v.v_max,
        poi_threshold=p.poi_threshold, max_step=waypoint_step_limit(scenario),
    )


def build_planner(scenario: Scenario, basis) -> Planner:
    a = scenario.adaptation
    settings = planner_settings(scenario)
    gains = AdaptationGains(
        gamma=a.gamma, adaptation_gain=a.adaptation_gain, consensus=a.consensus, learning_weight=a.learning_weight,
        max_distance=a.max_distance or None,
    )
    return Planner(settings, basis, initial_paths(scenario), grid_centres(scenario.planner.poi_grid), adaptation=gains)


class Run:
    """One scenario run into one run directory."""

    """One scenario run into one run directory.

    Args:
      scenario: the validated scenario.
      out: the new run directory.
      fleet_factory: (paths, learning_speed, frame) -> Fleet; the kinematic fleet by default.
      hooks: observers called at the run's named points (runtime/hooks.py), in this order.
    """

    def __init__(self, scenario: Scenario, out: Path, *, fleet_factory: Callable[..., Fleet] | None = None,
                 hooks: Sequence[RunHooks] = ()):
        self.scenario = scenario
        self.hooks = tuple(hooks)
        self.out = Path(out)
        self.field = true_field(scenario)
        self.planner = build_planner(scenario, self.field.basis)
        candidates = grid_centres(scenario.planner.poi_grid)
        self.poi, self.phi = points_of_interest(candidates, self.field(candidates))
        self.accumulation = AccumulationField(self.poi, self.phi, consumption_rate=scenario.sensor.consumption_rate,
                                              radius=scenario.sensor.consume_radius)
        self.metrics = MetricsTracker(self.planner, self.field.a, self.poi, self.phi)
        sensor = scenario.sensor
        # the flown margins of the consuming footprint and of the planning one, from the true flight
        self.flown = FlownMargin(self.poi, self.phi, consumption_rate=sensor.consumption_rate,
                                 radii=(sensor.consume_radius, sensor.rho), n_robots=self.planner.n_robots,
                                 sample_dt=scenario.control_dt)
        self.peaks = PeakGrowth(scenario.control_dt)
        self.flown_periods = np.full(self.planner.n_robots, np.nan)  # the T_r of the last flown margin
        self._noise = measurement_rng(scenario)
        self.frame = WorldFrame(scenario.world.scale, scenario.world.altitude)
        paths = [p.copy() for p in self.planner.paths]
        self.fleet: Fleet = (fleet_factory or KinematicFleet)(paths, scenario.speeds.learning, self.frame)
        self.sim_time = 0.0
        self.iterations = {"learning": 0, "shaping": 0}
        self.warnings: list[str] = []
        self.last_metrics: dict[str, float] = {}
        self.stopwatch = Stopwatch()
        self.interrupt = DeferredInterrupt()

    # -- one iteration -------------------------------------------------------------------------------
    def _measure(self, planar: np.ndarray) -> np.ndarray:
        """phi at the true planar positions (N, 2), with the sensor's noise (sensor.measurement_noise)."""
        phi = self.field(planar)
        noise = self.scenario.sensor.measurement_noise
        return phi + noise * self._noise.standard_normal(phi.shape) if noise > 0 else phi

    def _fly(self, duration: float, *, learning: bool) -> tuple[float, float]:
        """Fly ``duration`` seconds in control substeps; returns the RMS tracking error and the RMS
        estimation error (NaN without a state estimator) in metres.

        The robots learn from the sensor value taken at their true position paired with the position
        they believe they are at (DESIGN.md section 4); Z is consumed at the true positions.
        """
        substeps = self.scenario.control_steps_per_iteration
        dt = duration / substeps
        squared, estimation = [], []
        estimating = self.fleet.has_estimator
        watch = self.stopwatch
        for _ in range(substeps):
            with watch("flight"):
                self.fleet.advance(dt)
            self.sim_time += dt
            with watch("sensing"):
                positions = self.fleet.positions()
                references = self.fleet.references()
                planar = self.frame.to_env(positions)
                believed = self.fleet.estimated_positions() if estimating else positions
                self.planner.observe(self.frame.to_env(believed), self._measure(planar), dt, learning=learning)
                self.accumulation.step(planar, dt)
                self.flown.sample(planar)
                self.peaks.sample(self.accumulation.max)
                squared.append(np.sum((positions - references) ** 2, axis=1))
                estimation.append(np.sum((believed - positions) ** 2, axis=1))
            with watch("logging"):
                quaternions = self.fleet.quaternions()
                self.rundir.add_trajectory(self.sim_time, positions, references, quaternions,
                                           estimates=believed)
                if self.hooks:
                    control_step = ControlStep(self.sim_time, positions, references, quaternions)
                    for hook in self.hooks:
                        hook.after_control_step(self, control_step)
        tracking = float(np.sqrt(np.mean(squared)))
        return tracking, float(np.sqrt(np.mean(estimation))) if estimating else float("nan")

    def _flight_periods(self, phase: Phase) -> np.ndarray:
        """The T_r (N,) over which the flown margin looks back: in the learning phase the lap period the
        robots fly (their constant learning speed; no LP sets it), afterwards the periods of the true
        speed LP (MetricsTracker.true_periods, of this iteration's row)."""
        if phase is Phase.LEARNING:
            return np.array([lap_period(p, self.scenario.speeds.learning) for p in self.planner.paths])
        return np.asarray(self.metrics.true_periods, dtype=float)

    def _flight_metrics(self, phase: Phase, estimation: float) -> dict[str, float]:
        """The metrics of the iteration's true flight (DESIGN.md section 5)."""
        self.flown_periods = self._flight_periods(phase)
        consuming, planning = self.flown.margins(self.flown_periods)
        slowest = float(np.max(self.flown_periods)) if phase is Phase.SETTLING else float("nan")
        return {"flown_margin": float(consuming), "flown_margin_planning_radius": float(planning),
                "z_peak_growth": self.peaks.growth(slowest), "estimation_error": estimation}

    def _iterate(self, phase: Phase, iteration: int) -> tuple[dict[str, float], IterationEnd]:
        """One outer-loop iteration; returns its metrics and, for the hooks, its record (without progress)."""
        shaping = phase is not Phase.LEARNING
        robot_positions = self.frame.to_env(self.fleet.positions())
        with self.stopwatch("planner"):
            step = self.planner.step(robot_positions, shaping=shaping)
        if step.lp_failures:
            self.warnings.append(f"{phase.value} iteration {iteration}: {step.lp_failures} speed LP(s) failed")
        if shaping:
            speeds = [self.planner.current_speeds(r) for r in range(self.planner.n_robots)]
            speeds = [self.scenario.speeds.learning if s is None else s for s in speeds]
            self.fleet.set_paths(self.planner.paths, speeds, blend=self.scenario.outer_dt,
                                 speed_limit=self.scenario.speeds.v_max)
        start_time = self.sim_time
        tracking, estimation = self._fly(self.scenario.outer_dt, learning=not shaping)
        with self.stopwatch("metrics"):
            metrics = self.metrics.row(step, accumulation=self.accumulation.values, tracking_error=tracking)
            metrics.update(self._flight_metrics(phase, estimation))
        with self.stopwatch("logging"):
            self.rundir.append_metrics(iteration, start_time, phase.value, metrics)
            if iteration % 50 == 0:
                self.rundir.flush_trajectory()
        waypoints = tuple(step.moments.waypoints[cells] for cells in self.planner.robot_slices())
        return metrics, IterationEnd(iteration, start_time, waypoints, self.accumulation.values.copy(), metrics, None)

    # -- the whole run -------------------------------------------------------------------------------
    def execute(self) -> dict:
        scenario = self.scenario
        self.wall_start = wallclock.perf_counter()
        self.finished = False
        status, error = Status.COMPLETED, None
        with contextlib.ExitStack() as stack:
            stack.enter_context(self.interrupt)
            self.rundir = stack.enter_context(RunDirectory(self.out, scenario_toml=to_toml(scenario)))
            self.rundir.set_points_of_interest(self.poi, self.phi)
            self._write_summary(Status.COMPLETED, None, running=True)
            try:
                for hook in self.hooks:
                    hook.before_run(self)
                self._learning()
                self._shaping()
                self.finished = True  # every phase ran to its end (what hooks' close may want to know)
            except KeyboardInterrupt:
                status = Status.INTERRUPTED
            except Exception as exc:  # a fault in the run is reported, never swallowed silently
                log.exception("run failed")
                status, error = Status.FAILED, f"{type(exc).__name__}: {exc}"
            finally:
                self.rundir.flush_paths()
                self.rundir.flush_trajectory()
                status, error = self._close_hooks(status, error)
                summary = self._write_summary(status, error)
        return summary

    def _close_hooks(self, status: Status, error: str | None) -> tuple[Status, str | None]:
        """Every hook's close, whatever happens to the others; a failing one fails a run that had not."""
        for hook in self.hooks:
            try:
                hook.close(self)
            except Exception as exc:  # e.g. the recording could not be finalized
                log.exception("closing %s failed", type(hook).__name__)
                if status is not Status.FAILED:
                    status, error = Status.FAILED, f"{type(exc).__name__}: {exc}"
        return status, error

    def _progress(self, phase: Phase, iteration: int, total: int, end: IterationEnd) -> None:
        """After each iteration: the hooks' after_iteration, then a requested interrupt is taken."""
        self.last_metrics = end.metrics
        progress = Progress(phase, iteration, total, self.sim_time, wallclock.perf_counter() - self.wall_start,
                            end.metrics)
        end = dataclasses.replace(end, progress=progress)
        with self.stopwatch("logging"):
            for hook in self.hooks:
                hook.after_iteration(self, end)
        self.interrupt.check()

    def _learning(self) -> None:
        """Fly the initial paths ``learning_laps`` times at the learning speed, waypoints fixed.

        Learning iterations are numbered -L .. -1 so that path-shaping iteration k is the paper's
        iteration k (Fig. 12) and the iteration timeline still increases through the whole run.
        """
        laps = self.scenario.loop.learning_laps
        longest = max(lap_period(p, self.scenario.speeds.learning) for p in self.planner.paths)
        total = int(math.ceil(laps * longest * self.scenario.loop.outer_hz - 1e-9))
        for k in range(total):
            _, end = self._iterate(Phase.LEARNING, k - total)
            self.iterations["learning"] = k + 1
            self._progress(Phase.LEARNING, k + 1, total, end)

    def _shaping(self) -> None:
        loop, snapshots = self.scenario.loop, self.scenario.render.snapshot_iterations
        last_snapshot = max(snapshots, default=0)
        # settle_start: the iteration settling begins at; the bar counts each phase's own iterations
        first_error, settle_until, settle_start, settle_total, iteration = None, None, 0, 0, 0
        budget = loop.shaping_iterations
        while True:
            phase = Phase.SHAPING if settle_until is None else Phase.SETTLING
            paths_before = [p.copy() for p in self.planner.paths]
            time_before = self.sim_time
            poses_before = (self.fleet.positions(), self.fleet.quaternions())
            metrics, end = self._iterate(phase, iteration)
            self.rundir.add_paths(iteration, time_before, paths_before, self.accumulation.values,
                                  periods=self.flown_periods, write=iteration in snapshots or iteration % 200 == 0)
            if iteration in snapshots and self.hooks:
                snapshot = Snapshot(iteration, np.stack(paths_before), self.poi, self.accumulation.values.copy(),
                                    poses_before[0], poses_before[1])
                with self.stopwatch("rendering"):
                    for hook in self.hooks:
                        problem = hook.at_snapshot(self, snapshot)
                        if problem:  # e.g. no GL context: the run's numbers stand, its pictures are missing
                            self.warnings.append(problem)
            first_error = metrics["mean_waypoint_error"] if first_error is None else first_error
            iteration += 1
            self.iterations["shaping"] = iteration
            if settle_until is None:
                self._progress(phase, iteration, budget, end)
            else:
                self._progress(phase, iteration - settle_start, settle_total, end)
            if settle_until is None:
                converged = metrics["mean_waypoint_error"] <= loop.convergence_tol * max(first_error, 1e-12)
                if (converged and iteration > last_snapshot) or iteration >= budget:
                    slowest = float(self.metrics.true_periods.max())  # of this iteration's row
                    settle = min(loop.settle_periods * slowest, loop.max_settle_iterations / loop.outer_hz)
                    settle_until = self.sim_time + settle
                    settle_start = iteration
                    settle_total = max(1, int(round(settle * loop.outer_hz)))  # for the progress bar (an estimate:
                    # settling ends on sim time, so the bar's hook closes it at the count actually run)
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
            "periods": None if self.metrics.true_periods is None else self.metrics.true_periods.tolist(),
            "fleet": self.fleet.report(),
            # the [flight] profile and its resolved constants (physics); kinematic runs fly no profile
            "flight": self.fleet.flight_report(),
            # wall seconds per part; the fleet splits "flight" into its own parts where it can
            "timing": {**self.stopwatch.totals, **self.fleet.timing()},
            "warnings": self.warnings[-50:],
            "warning_count": len(self.warnings),
            "versions": provenance.versions(),
            "machine": provenance.machine(),
        }
        self.rundir.write_summary(summary)
        return summary
