"""The multi-rate run: learning phase, path shaping, settling (DESIGN.md section 4).

The loop is the one place where planning, flight and bookkeeping meet. Per outer-loop iteration the
planner takes one step, the fleet flies 1 / outer_hz seconds in control-rate substeps (measuring phi
at its positions and consuming the accumulation field with the inflated footprint), and the iteration's
metrics are written. ``KinematicFleet`` is the paper's simulation: points moving exactly at the LP speed.
"""

from __future__ import annotations

import dataclasses
import json
import logging
import math
import sys
import time as wallclock
from pathlib import Path
from typing import Callable, Sequence

import numpy as np

from mjtestbed import provenance
from mjtestbed.errors import HealthFault, MjtestbedError
from mjtestbed.flight.fleet import Fleet, KinematicFleet, separation_settings
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.flight.separation import ClosestApproach
from mjtestbed.planning.accumulation import AccumulationField
from mjtestbed.planning.adaptation import AdaptationGains, RelearningSettings
from mjtestbed.planning.events import FieldSchedule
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
from mjtestbed.runtime import stops
from mjtestbed.runtime.clock import DeferredInterrupt, Stopwatch
from mjtestbed.runtime.flown import FlownMargin, PeakGrowth, settled_windows
from mjtestbed.runtime.hooks import ControlStep, IterationEnd, Phase, Progress, RunHooks, Snapshot
from mjtestbed.runtime.metrics import MetricsTracker
from mjtestbed.runtime.stops import Status
from mjtestbed.scenario import Scenario, to_toml

log = logging.getLogger(__name__)


def initial_paths(scenario: Scenario) -> list[np.ndarray]:
    robots = scenario.robots
    if robots.initial_paths:
        return [np.asarray(p, dtype=float) for p in robots.initial_paths]
    return zigzag_paths(robots.count, robots.waypoints, crossings=robots.zigzag_crossings, rows=robots.zigzag_rows)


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
    relearning = RelearningSettings(
        forgetting=a.forgetting, forgetting_time=a.forgetting_time, relearn_time=a.relearn_time,
        window=a.detection_window, floor=a.detection_floor, noise=scenario.sensor.measurement_noise,
    )
    return Planner(settings, basis, initial_paths(scenario), grid_centres(scenario.planner.poi_grid), adaptation=gains,
                   relearning=relearning, truncation_band=truncation_band(scenario))


def truncation_band(scenario: Scenario) -> float:
    """How near a truncation circle (environment units) a believed position may not be learnt from:
    adaptation.truncation_guard position-fix stds in a physics flight on estimates, else 0 (kinematic
    robots and the ideal profile know where they are)."""
    if scenario.mode != "physics":
        return 0.0
    realism = scenario.flight.resolved()
    if not realism.estimated:
        return 0.0
    return scenario.adaptation.truncation_guard * realism.fix_error_std() / scenario.world.scale


def field_schedule(scenario: Scenario, field: SensoryField) -> FieldSchedule | None:
    """The true field's schedule of ``[[field.events]]``, or None when the field never changes."""
    events = scenario.field.events
    return FieldSchedule(field.a, scenario.field.basis_grid, events) if events else None


def kinematic_fleet_factory(scenario: Scenario) -> Callable[..., Fleet]:
    """(paths, learning_speed, frame) -> the kinematic fleet, its points kept apart by [separation] when on."""
    settings = separation_settings(scenario)
    return lambda paths, speed, frame: KinematicFleet(paths, speed, frame, separation=settings)


# warnings also go to stderr, the first this many of them (every one is counted in summary.json)
STDERR_WARNINGS = 10


class Run:
    """One scenario run into one run directory.

    Args:
      scenario: the validated scenario.
      out: the new run directory.
      fleet_factory: (paths, learning_speed, frame) -> Fleet; the kinematic fleet (with the scenario's
        [separation]) by default.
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
        self.schedule = field_schedule(scenario, self.field)
        if self.schedule is None:
            self.poi, self.phi = points_of_interest(candidates, self.field(candidates))
        else:  # Z, the flown margin and the truth live on every point that is of interest at some time
            ever = SensoryField(self.field.basis, self.schedule.ever_active().astype(float))
            self.poi = candidates[ever(candidates) > 0]
            self.phi = self.field(self.poi)  # 0 where a point is not of interest yet
        self.interest = self.phi > 0  # the points of interest now
        self.event_log: list[tuple] = []  # (time, event, coef_error, margin, mean Z, max Z) per row, with events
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
        self.settling_since = math.nan  # flight time the current settling began at (NaN: not settling)
        self.lp_speeds = None  # each robot's segment speeds (n,) of the last shaping step's LP
        self._noise = measurement_rng(scenario)
        self.frame = WorldFrame(scenario.world.scale, scenario.world.altitude)
        paths = [p.copy() for p in self.planner.paths]
        if fleet_factory is None:
            fleet_factory = kinematic_fleet_factory(scenario)
        self.fleet: Fleet = fleet_factory(paths, scenario.speeds.learning, self.frame)
        self.approach = ClosestApproach()  # of the true positions and the references, every control period
        self.sim_time = 0.0
        self.iterations = {"learning": 0, "shaping": 0}
        self.warnings: list[str] = []
        self.status, self.error, self.signal = Status.COMPLETED, None, None
        self.reference_bound = stops.reference_bound(scenario.world.scale, scenario.world.altitude,
                                                     scenario.health.max_reference_distance)
        self.last_metrics: dict[str, float] = {}
        self.stopwatch = Stopwatch()
        self.interrupt = DeferredInterrupt()

    # -- the true field in time ---------------------------------------------------------------------
    def _set_truth(self, time: float) -> None:
        """Make the true field the schedule's at flight time ``time``: the measurements, Z's growth, the
        flown margin and the metrics' truth (with its LP) all follow it."""
        if self.schedule is None:
            return
        a = self.schedule.parameters(time)
        if np.array_equal(a, self.field.a):
            return
        self.field = SensoryField(self.field.basis, a)
        self.phi = self.field(self.poi)
        self.interest = self.phi > 0
        self.accumulation.growth = self.phi
        self.flown.phi = self.phi
        self.metrics.set_truth(a, self.phi)

    def _event_columns(self, time: float) -> dict[str, float]:
        relearning = self.planner.relearning
        return {"event": float(-1 if self.schedule is None else self.schedule.last_started(time)),
                "relearning": float(0 if relearning is None else np.count_nonzero(relearning.relearning()))}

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
        clock, fleet, to_env = wallclock.perf_counter, self.fleet, self.frame.to_env
        flight = sensing = logging = 0.0  # the stopwatch's parts, read directly (it is per control period)
        try:
            for _ in range(substeps):
                t0 = clock()
                fleet.advance(dt)
                t1 = clock()
                self.sim_time += dt
                self._set_truth(self.sim_time)
                positions = fleet.positions()
                references = fleet.references()
                planar = to_env(positions)
                believed = fleet.estimated_positions() if estimating else positions
                self.planner.observe(to_env(believed), self._measure(planar), dt, learning=learning, time=self.sim_time)
                self.accumulation.step(planar, dt)
                self.flown.sample(planar)
                self.peaks.sample(self.accumulation.max)
                self.approach.sample(self.sim_time, positions, references)
                squared.append(np.sum((positions - references) ** 2, axis=1))
                estimation.append(np.sum((believed - positions) ** 2, axis=1))
                t2 = clock()
                quaternions = fleet.quaternions()
                self.rundir.add_trajectory(self.sim_time, positions, references, quaternions, estimates=believed)
                if self.hooks:
                    control_step = ControlStep(self.sim_time, positions, references, quaternions)
                    for hook in self.hooks:
                        hook.after_control_step(self, control_step)
                t3 = clock()
                flight += t1 - t0
                sensing += t2 - t1
                logging += t3 - t2
        finally:  # a fault mid-iteration still counts the time flown
            for part, seconds in (("flight", flight), ("sensing", sensing), ("logging", logging)):
                self.stopwatch.add(part, seconds)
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
        slowest = settled = float("nan")
        if phase is Phase.SETTLING:
            slowest = float(np.max(self.flown_periods))
            windows = settled_windows(self.flown_periods, self.sim_time - self.settling_since)
            settled = float(self.flown.margins(windows)[0])
        return {"flown_margin": float(consuming), "flown_margin_planning_radius": float(planning),
                "flown_margin_settled": settled, "z_peak_growth": self.peaks.growth(slowest),
                "estimation_error": estimation}

    def _iterate(self, phase: Phase, iteration: int) -> tuple[dict[str, float], IterationEnd]:
        """One outer-loop iteration; returns its metrics and, for the hooks, its record (without progress)."""
        shaping = phase is not Phase.LEARNING
        self._set_truth(self.sim_time)
        robot_positions = self.frame.to_env(self.fleet.positions())
        with self.stopwatch("planner"):
            step = self.planner.step(robot_positions, shaping=shaping)
        if step.lp_failures:
            self.warn(f"{phase.value} iteration {iteration}: {step.lp_failures} speed LP(s) failed")
        if shaping:
            speeds = [self.planner.current_speeds(r) for r in range(self.planner.n_robots)]
            speeds = [self.scenario.speeds.learning if s is None else s for s in speeds]
            self.fleet.set_paths(self.planner.paths, speeds, blend=self.scenario.outer_dt,
                                 speed_limit=self.scenario.speeds.v_max)
            # solved on the waypoints before this step's update: paths.npz keeps them with those waypoints
            self.lp_speeds = [np.broadcast_to(np.asarray(s, dtype=float), (len(p),))
                              for s, p in zip(speeds, self.planner.paths)]
        start_time = self.sim_time
        tracking, estimation = self._fly(self.scenario.outer_dt, learning=not shaping)
        with self.stopwatch("metrics"):
            values = self.accumulation.values if self.schedule is None else self.accumulation.values[self.interest]
            metrics = self.metrics.row(step, accumulation=values, tracking_error=tracking)
            metrics.update(self._flight_metrics(phase, estimation))
            metrics.update(self._event_columns(start_time))
            if self.schedule is not None:
                self.event_log.append((start_time, metrics["event"], metrics["coef_error"], metrics["stability_margin"],
                                       metrics["mean_accumulation"], metrics["max_accumulation"]))
        with self.stopwatch("logging"):
            self.rundir.append_metrics(iteration, start_time, phase.value, metrics)
            if iteration % 50 == 0:
                self.rundir.flush_trajectory()
        waypoints = tuple(step.moments.waypoints[cells] for cells in self.planner.robot_slices())
        return metrics, IterationEnd(iteration, start_time, waypoints, self.accumulation.values.copy(), metrics, None)

    # -- the whole run -------------------------------------------------------------------------------
    def warn(self, message: str) -> None:
        """A fault the run survives: kept for summary.json (`warnings`, `warning_count`) and said on
        stderr (the first STDERR_WARNINGS; the count is always in the summary)."""
        self.warnings.append(message)
        if len(self.warnings) <= STDERR_WARNINGS:  # printed, not logged: MJTESTBED_LOG cannot hide it
            print(f"mjtestbed: warning: {message}", file=sys.stderr)
        elif len(self.warnings) == STDERR_WARNINGS + 1:
            print("mjtestbed: warning: further warnings are only in summary.json", file=sys.stderr)

    def execute(self) -> dict:
        """Fly the run; returns summary.json's content.

        Every run ends through `_finish`, whatever stopped it: completion, a signal (SIGINT, SIGTERM,
        SIGHUP: `interrupted`), a health check or any exception (`failed`), a full disk. Its last act is
        the summary with the true status. Only a run directory that cannot be set up raises (one-line
        RunDirectoryError or StorageError), and then nothing of it is left.
        """
        self.wall_start = wallclock.perf_counter()
        self.finished = False
        with self.interrupt:
            robots = self.scenario.robots
            self.rundir = RunDirectory(self.out, scenario_toml=to_toml(self.scenario), n_robots=robots.count,
                                       n_waypoints=robots.waypoints)
            try:
                self.rundir.set_points_of_interest(self.poi, self.phi)
                self._write_summary(running=True)
                # empty but readable from the start: a disk that fills later leaves their last flush
                self.rundir.flush_paths()
                self.rundir.flush_trajectory()
                for hook in self.hooks:
                    hook.before_run(self)
                self._learning()
                self._shaping()
                self.finished = True  # every phase ran to its end (what hooks' close may want to know)
            except KeyboardInterrupt as exc:
                self._stopped(exc)
            except Exception as exc:  # a fault in the run is reported, never swallowed silently
                self._failed(exc)
            return self._finish()

    def _stopped(self, exc: KeyboardInterrupt) -> None:
        """A stop signal: the run is interrupted (unless it had already failed)."""
        if self.status is Status.FAILED:
            return
        self.status, self.error = Status.INTERRUPTED, None
        self.signal = getattr(exc, "name", "SIGINT")

    def _failed(self, exc: BaseException) -> None:
        """The first error fails the run; later ones (e.g. the same full disk while finishing) are only
        logged. A fault mjtestbed knows (a health check, a crash, a refusing disk) is one line; anything
        else also logs its traceback, the one clue to a bug."""
        known = isinstance(exc, (MjtestbedError, OSError))
        first = self.status is not Status.FAILED
        if first:
            self.status, self.error = Status.FAILED, f"{type(exc).__name__}: {exc}"
        log.error("run failed: %s: %s" if first else "while finishing: %s: %s", type(exc).__name__, exc,
                  exc_info=None if known else exc)

    def _finish(self) -> dict:
        """The one way a run ends: each part is finished whatever the others do, then the summary.

        The npz files are flushed, metrics.csv closed, the hooks closed (the recording's footer, the
        figures), the end-of-run warnings made; a part that fails fails the run (a completed run must
        not miss a part), a signal meanwhile interrupts it. A stop signal that came while finishing
        (the first one is only recorded) also ends the run `interrupted`.
        """
        steps = [self.rundir.flush_paths, self.rundir.flush_trajectory, self.rundir.close,
                 *[lambda hook=hook: hook.close(self) for hook in self.hooks], self._end_warnings]
        for step in steps:
            try:
                step()
            except KeyboardInterrupt as exc:
                self._stopped(exc)
            except Exception as exc:
                self._failed(exc)
        if self.interrupt.requested and self.status is Status.COMPLETED:
            self._stopped(self.interrupt.exception(self.interrupt.signal_number))
        summary = self._summary()
        try:
            with self.interrupt.shield():
                self.rundir.write_summary(summary, final=True)
        except (OSError, TypeError, ValueError) as problem:  # even the reserve did not make room
            line = json.dumps({"status": summary["status"], "error": summary["error"]}, default=str)
            print(f"mjtestbed: error: summary.json of {self.out} could not be written ({problem}); "
                  f"the run ended {line}", file=sys.stderr)
        return summary

    def separation_summary(self) -> dict:
        """summary.json `separation`: the filter's settings and counters, and the closest approach of the
        true positions (and of the references) over the run with the largest tracking error."""
        return {**self.fleet.separation_report(), **self.approach.report()}

    def _end_warnings(self) -> None:
        """What the fleet's counters say about the whole run: failed solves, a fallback that flew much, robots
        that came closer than the separation distance (filter off) or a guarantee whose condition failed."""
        report = self.fleet.report()
        for problem in (stops.failed_solves(report),
                        stops.fallback_warning(report, self.scenario.health.fallback_warn_share),
                        stops.separation_warning(self.separation_summary(), self.scenario.separation.distance)):
            if problem:
                self.warn(problem)

    def _health(self, end: IterationEnd) -> str | None:
        """The first health check (runtime/stops.py) this iteration's end fails, or None."""
        health = self.scenario.health
        return (stops.non_finite_metric(end.metrics)
                or stops.far_from_reference(self.fleet.positions(), self.fleet.references(), self.reference_bound)
                or stops.fallback_flew(self.fleet.counts(), health.fallback_fail_share,
                                       min_updates=health.fallback_min_updates))

    def _progress(self, phase: Phase, iteration: int, total: int, end: IterationEnd) -> None:
        """After each iteration: the hooks' after_iteration, the health checks (a failing one ends the
        run `failed`), then a requested stop is taken."""
        self.last_metrics = end.metrics
        progress = Progress(phase, iteration, total, self.sim_time, wallclock.perf_counter() - self.wall_start,
                            end.metrics)
        end = dataclasses.replace(end, progress=progress)
        with self.stopwatch("logging"):
            for hook in self.hooks:
                hook.after_iteration(self, end)
        problem = self._health(end)
        if problem:
            raise HealthFault(problem)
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
        """Path shaping until the paths converge, then settling for ``loop.settle_periods`` periods.

        With field events (life-long) the phases follow the disturbances: an event starting, or a
        detection that turns re-learning on, sends a settling run back to shaping; shaping counts as
        converged again only once no event is running, no robot is re-learning and the waypoint error
        is back under the convergence level; the run ends ``settle_periods`` after the last recovery
        with no event still to come, or at its budget (loop.shaping_iterations per shaping stint, and
        overall Scenario.time_budget of flight after learning). Without events this is the paper's run.
        """
        loop, snapshots = self.scenario.loop, self.scenario.render.snapshot_iterations
        last_snapshot = max(snapshots, default=0)
        # the bar counts each phase's own iterations
        first_error, settle_until, settle_total, iteration = None, None, 0, 0
        budget = loop.shaping_iterations
        # iteration the shaping stint began; iteration settling began (its flight time: self.settling_since)
        stint_start, settle_first = 0, 0
        shaping_start_time = self.sim_time
        while True:
            phase = Phase.SHAPING if settle_until is None else Phase.SETTLING
            paths_before = [p.copy() for p in self.planner.paths]
            time_before = self.sim_time
            poses_before = (self.fleet.positions(), self.fleet.quaternions())
            metrics, end = self._iterate(phase, iteration)
            self.rundir.add_paths(iteration, time_before, paths_before, self.accumulation.values,
                                  periods=self.flown_periods, speeds=self.lp_speeds, write=iteration in snapshots or iteration % 200 == 0)
            if iteration in snapshots and self.hooks:
                snapshot = Snapshot(iteration, np.stack(paths_before), self.poi, self.accumulation.values.copy(),
                                    poses_before[0], poses_before[1])
                with self.stopwatch("rendering"):
                    for hook in self.hooks:
                        problem = hook.at_snapshot(self, snapshot)
                        if problem:  # e.g. no GL context: the run's numbers stand, its pictures are missing
                            self.warn(problem)
            first_error = metrics["mean_waypoint_error"] if first_error is None else first_error
            iteration += 1
            self.iterations["shaping"] = iteration
            if settle_until is None:  # each phase's bar counts its own iterations from 0
                self._progress(phase, iteration - stint_start, budget, end)
            else:
                self._progress(phase, iteration - settle_first, settle_total, end)
            if settle_until is not None and self.schedule is not None and self._disturbed_since(self.settling_since):
                log.info("a field change at t = %.1f s: back to shaping", self.sim_time)
                settle_until, stint_start, self.settling_since = None, iteration, math.nan
            if settle_until is None:
                converged = metrics["mean_waypoint_error"] <= loop.convergence_tol * max(first_error, 1e-12)
                if self.schedule is not None:
                    converged = converged and self._quiet()
                if (converged and iteration > last_snapshot) or iteration - stint_start >= budget:
                    slowest = float(self.metrics.true_periods.max())  # of this iteration's row
                    # a period in whole outer iterations, as the flown margin's window counts it
                    # (study.analysis: ceil(T outer_hz) rows), so that settle_periods periods hold as many windows
                    period = math.ceil(slowest * loop.outer_hz - 1e-9) / loop.outer_hz
                    settle = min(loop.settle_periods * period, loop.max_settle_iterations / loop.outer_hz)
                    settle_until, self.settling_since, settle_first = self.sim_time + settle, self.sim_time, iteration
                    # for the progress bar (an estimate: settling ends on sim time, so the bar's hook
                    # closes it at the count actually run)
                    settle_total = max(1, int(round(settle * loop.outer_hz)))
                    log.info("shaping %s after %d iterations; settling for %.1f s",
                             "converged" if converged else "reached its budget", iteration, settle)
            if settle_until is not None and self.sim_time >= settle_until - 1e-9 and not self._event_ahead():
                break
            if self.schedule is not None and self.sim_time - shaping_start_time >= self.scenario.time_budget:
                self.warn(f"the run reached its budget of {self.scenario.time_budget:g} s of flight after "
                          "learning before it settled")
                break

    # -- life-long phase logic (field events) -----------------------------------------------------------
    def _last_disturbance(self) -> float:
        """The latest flight time at which an event started or a detection turned re-learning on."""
        latest = -math.inf
        k = self.schedule.last_started(self.sim_time)
        if k >= 0:
            latest = float(self.schedule.starts[k])
        relearning = self.planner.relearning
        if relearning is not None and relearning.settings.relearn_time > 0 and relearning.detections:
            latest = max(latest, relearning.detections[-1][0])
        return latest

    def _disturbed_since(self, time: float) -> bool:
        return self._last_disturbance() > time

    def _event_ahead(self) -> bool:
        """An event still to start or still running: the run must fly on through it."""
        if self.schedule is None:
            return False
        return self.schedule.last_started(self.sim_time) < len(self.schedule.events) - 1 or \
            self.schedule.in_transition(self.sim_time)

    def _quiet(self) -> bool:
        """No event running, no robot re-learning, and one slowest path period since the last
        disturbance (time for a change to pass under a footprint and be detected)."""
        relearning = self.planner.relearning
        if self.schedule.in_transition(self.sim_time) or (relearning is not None and relearning.relearning().any()):
            return False
        periods = self.metrics.true_periods
        wait = 0.0 if periods is None else float(np.max(periods))
        return self.sim_time - self._last_disturbance() >= wait

    def alarm_summary(self) -> dict:
        """The change detector's threshold (phi units; None before it ran) and its alarms' flight times (s)."""
        relearning = self.planner.relearning
        if relearning is None or math.isnan(relearning.threshold):
            return {"detection_threshold": None, "alarms": 0, "alarm_times": []}
        return {"detection_threshold": relearning.threshold, "alarms": len(relearning.detections),
                "alarm_times": [t for t, _, _ in relearning.detections[:50]]}

    def event_summary(self) -> list[dict]:
        """summary.json ``events``: per field event, from the metrics rows and the robots' detections.

        ``detected_after``: s from the event's start to the first alarm after it (None: none before the
        next event or the end). ``coef_error_recovered_after``: s from the start until coef_error is
        under ``coef_error_threshold`` (5% of |a| after the event, the learning claim of the paper's
        Fig. 4) and stays there until the next event; ``margin_recovered_after`` likewise for the true
        stability margin S > 0 (0 if it never fell to <= 0). ``peak_mean_z`` / ``peak_max_z``: the highest
        mean and max Z from the event's start to the later of the two recoveries (or the next event).
        """
        if self.schedule is None:
            return []
        log_rows = np.array(self.event_log, dtype=float).reshape(-1, 6)
        time, event, coef, margin, mean_z, max_z = log_rows.T
        detections = [] if self.planner.relearning is None else self.planner.relearning.detections
        out = []
        for k, (start, stop) in enumerate(zip(self.schedule.starts, self.schedule.ends)):
            start, stop = float(start), float(stop)
            following = float(self.schedule.starts[k + 1]) if k + 1 < len(self.schedule.starts) else math.inf
            rows = (time >= start - 1e-9) & (time < following)
            threshold = 0.05 * float(np.linalg.norm(self.schedule.parameters(stop)))
            detected = [t for t, _, _ in detections if start <= t < following]

            def recovered(good: np.ndarray) -> float | None:
                t, ok = time[rows], good[rows]
                if not len(t) or not ok[-1]:
                    return None
                bad = np.flatnonzero(~ok)
                return 0.0 if not len(bad) else float(t[bad[-1] + 1] - start)

            coef_after = recovered(coef < threshold)
            margin_after = recovered(margin > 0)
            ends = [x for x in (coef_after, margin_after) if x is not None]
            until = start + max(ends) if len(ends) == 2 else following
            window = rows & (time <= until)
            out.append({
                "index": k, "time": start, "end": stop, "kind": self.schedule.events[k].kind,
                "detected_after": float(detected[0] - start) if detected else None,
                "detections": len(detected),
                "coef_error_threshold": threshold,
                "coef_error_recovered_after": coef_after,
                "margin_recovered_after": margin_after,
                "peak_mean_z": float(mean_z[window].max()) if window.any() else None,
                "peak_max_z": float(max_z[window].max()) if window.any() else None,
            })
        return out

    def _summary(self, *, running: bool = False) -> dict:
        """summary.json's content, from memory (the run's state, nothing read back from disk)."""
        status = self.status
        return {
            "status": "running" if running else status.value,
            "message": "the run is in progress" if running else status.message,
            "error": None if running else self.error,
            "signal": None if running else self.signal,  # the stop signal of an interrupted run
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
            # life-long: per field event its detect / recover times and the peaks of Z (event_summary)
            "events": self.event_summary(),
            # swarm: the separation filter's settings and activations, the closest approach of the true
            # positions (and of the references) over the run
            "separation": self.separation_summary(),
            # robot-samples left out of learning and change detection: believed within the band of a truncation circle;
            # the change detector's threshold and its alarms (with or without a field event: a false alarm shows here)
            "learning": {"truncation_band": self.planner.truncation_band,
                         "ambiguous_samples": self.planner.ambiguous_samples, **self.alarm_summary()},
            "warnings": self.warnings[-50:],
            "warning_count": len(self.warnings),
            "versions": provenance.versions(),
            "machine": provenance.machine(),
        }

    def _write_summary(self, *, running: bool = False) -> dict:
        summary = self._summary(running=running)
        self.rundir.write_summary(summary)
        return summary
