"""A scenario run assembled in one place: the fleet for its mode, the progress bar, the recording and
the live Fig. 12 snapshots around the loop (runtime/loop.py), and Figs. 4-11 at the end."""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

import numpy as np

from mjtestbed.rundir import METRIC_NAMES
from mjtestbed.runtime.hooks import ControlStep, IterationEnd, RunHooks, Snapshot
from mjtestbed.runtime.loop import Run, kinematic_fleet_factory
from mjtestbed.scenario import Scenario

log = logging.getLogger(__name__)


class ProgressBar(RunHooks):
    """A tqdm bar per phase showing iteration, sim time, real-time factor and the margin.

    Each bar counts its own phase's iterations from 0 to the phase's total. A phase can end before
    its planned total (shaping converges) or a little after (settling ends on sim time): when the
    phase ends, its bar's total becomes the count actually run, so every bar closes full, at the
    phase's real end. A run stopped mid-phase (interrupt, failure) leaves its bar where it stopped.

    Args:
      file: the stream the bars are written to (default stderr).
      disable: tqdm's flag; None (default) shows bars only when ``file`` is a terminal.
    """

    def __init__(self, file=None, *, disable: bool | None = None):
        self._file = file
        self._disable = disable
        self._bar = None
        self._phase = None
        self.closed: list[tuple[str, int, int]] = []  # (phase, count, total) of each bar when it closed

    def after_iteration(self, run: Run, end: IterationEnd) -> None:
        from tqdm import tqdm

        progress = end.progress
        if progress.phase != self._phase:
            self._finish(ended=True)
            self._phase = progress.phase
            self._bar = tqdm(total=progress.total_iterations or None, desc=progress.phase.value, unit="it",
                             file=self._file or sys.stderr, dynamic_ncols=True, leave=True, disable=self._disable,
                             mininterval=0.25, initial=0)
        self._bar.n = progress.iteration
        if self._bar.total is not None and self._bar.n > self._bar.total:
            self._bar.total = self._bar.n  # settling ran past its estimate: never show more than 100 %
        margin = progress.metrics.get("stability_margin", float("nan"))
        self._bar.set_postfix_str(f"t={progress.sim_time:7.1f}s rtf={progress.real_time_factor:5.1f}x S={margin:+.1f}",
                                  refresh=False)
        self._bar.refresh()

    def _finish(self, *, ended: bool) -> None:
        if self._bar is None:
            return
        if ended:  # the phase is over: it had exactly this many iterations
            self._bar.total = self._bar.n
            self._bar.refresh()
        self.closed.append((self._phase.value, int(self._bar.n), int(self._bar.total or 0)))
        self._bar.close()
        self._bar = None

    def close(self, run: Run | None = None) -> None:
        self._finish(ended=run is not None and getattr(run, "finished", False))


PHI_GRID = 41  # vertices a side of the true phi map in the recording (0.05 m cells on the 2 m arena)


def phi_on_grid(field, size: int = PHI_GRID) -> np.ndarray:
    """The true phi at the (size, size) grid vertices over Q, row j at y = j / (size - 1) (RunRecorder's
    ``phi_grid``)."""
    ys, xs = np.meshgrid(np.linspace(0.0, 1.0, size), np.linspace(0.0, 1.0, size), indexing="ij")
    return np.asarray(field(np.column_stack([xs.ravel(), ys.ravel()])), dtype=float).reshape(size, size)


class Recording(RunHooks):
    """The run's rerun recording (recording.rrd): robots every control period, the plan every iteration."""

    def __init__(self, path: Path):
        self.path = path
        self.recorder = None

    def before_run(self, run: Run) -> None:
        from mjtestbed.output.recording import RunRecorder

        scenario = run.scenario
        self.recorder = RunRecorder(self.path, n_robots=scenario.robots.count, frame=run.frame, poi=run.poi,
                                    footprint_radius=scenario.sensor.consume_radius, metric_names=METRIC_NAMES,
                                    phi_grid=phi_on_grid(run.field))

    def after_control_step(self, run: Run, step: ControlStep) -> None:
        self.recorder.log_robots(step.time, positions=step.positions, quaternions=step.quaternions,
                                 references=step.references)

    def after_iteration(self, run: Run, end: IterationEnd) -> None:
        self.recorder.log_plan(end.iteration, end.start_time, waypoints=list(end.waypoints),
                               accumulation=end.accumulation, metrics=end.metrics)

    def close(self, run: Run) -> None:
        if self.recorder is not None:
            self.recorder.close()


class LiveSnapshots(RunHooks):
    """Renders the Fig. 12 snapshots while the run goes, with one renderer kept open for the run."""

    def __init__(self, out: Path):
        self.out = out
        self.renderer = None
        self.error: str | None = None

    def at_snapshot(self, run: Run, snapshot: Snapshot) -> str | None:
        """Render and write one snapshot; returns a warning the first time rendering is impossible."""
        from mjtestbed.errors import RenderError
        from mjtestbed.output.render import SnapshotRenderer, SnapshotState, write_state_snapshots

        if self.error:
            return None
        try:
            if self.renderer is None:
                self.renderer = SnapshotRenderer.for_scenario(run.scenario)
            state = SnapshotState(waypoints=snapshot.waypoints, poi=snapshot.poi, accumulation=snapshot.accumulation,
                                  robot_positions=snapshot.robot_positions, robot_quaternions=snapshot.robot_quaternions)
            write_state_snapshots(self.renderer, self.out, snapshot.iteration, state)
        except RenderError as error:  # no GL here: say so once, keep flying
            self.error = f"snapshots not rendered: {error}"
            log.warning(self.error)
            return self.error
        return None

    def close(self, run: Run) -> None:
        if self.renderer is not None:
            self.renderer.close()
            self.renderer = None


class Figures(RunHooks):
    """Figs. 4-11, drawn from the run directory when the run is closed: part of the run, so its last
    summary is written after them (a run whose figures failed is not `completed`, and a stop signal
    while they are drawn ends the run `interrupted`). A failed run gets them too, drawn from what it
    recorded up to the fault (what led up to it is what a user wants to see); there, a plotting error
    is logged and the run's own error stands."""

    def __init__(self, out: Path):
        self.out = out

    def close(self, run: Run) -> None:
        from mjtestbed.output.figures import plot_figures
        from mjtestbed.runtime.stops import Status

        if run.status is not Status.FAILED:
            plot_figures(self.out)
            return
        try:
            plot_figures(self.out)
        except Exception:  # e.g. a run that failed before its first iteration has nothing to plot
            log.exception("figures of the failed run not drawn")


def fleet_factory(scenario: Scenario):
    """The fleet for the scenario's mode: a callable (paths, learning_speed, frame) -> Fleet."""
    if scenario.mode == "kinematic":
        return kinematic_fleet_factory(scenario)
    from mjtestbed.flight.physics import PhysicsFleet

    return lambda paths, speed, frame: PhysicsFleet(scenario, paths, speed, frame)


def run_scenario(scenario: Scenario, out: os.PathLike, *, progress: bool | ProgressBar = True, render: bool = True,
                 record: bool = True) -> dict:
    """Run ``scenario`` into the new run directory ``out``; returns summary.json's content.

    The run is the loop (runtime/loop.py) with these hooks: the progress bar, the rerun recording, the
    live Fig. 12 snapshots and Figs. 4-11 (drawn as the run closes), each switched off by its flag.
    ``progress`` may be a ProgressBar of one's own (e.g. writing to a StringIO).
    """
    out = Path(out)
    hooks: list[RunHooks] = []
    if isinstance(progress, ProgressBar):
        hooks.append(progress)
    elif progress:
        hooks.append(ProgressBar())
    if record:
        hooks.append(Recording(out / "recording.rrd"))
    if render:
        hooks += [LiveSnapshots(out), Figures(out)]  # the snapshots live, as the run reaches them
    return Run(scenario, out, fleet_factory=fleet_factory(scenario), hooks=hooks).execute()


def summary_text(out: os.PathLike, summary: dict, metrics: dict | None = None) -> str:
    """The few lines a run ends with: status, S initial -> final, the flown margin (where flown),
    tracking error, mean Z in the steady state, the run directory and its figures.

    Read from summary.json's content and the run directory's metrics.csv, so the lines say what the
    files say. "Initial S" is the LP margin of the first path-shaping iteration (the learnt initial
    paths); the steady state is the settling phase (the last quarter of the rows without one).
    ``metrics``: metrics.csv's columns when the caller has read them already (else read here).
    """
    import math

    from mjtestbed.rundir import read_metrics

    out = Path(out)
    lines = [f"{summary['status']}: {summary['message']}"]
    final = summary.get("final") or {}

    def number(value) -> float:
        return float("nan") if value is None else float(value)

    if metrics is None:
        try:
            metrics = read_metrics(out)
        except (OSError, ValueError, IndexError):
            metrics = {}
    rows = len(metrics.get("phase", ()))
    if rows:
        phase = metrics["phase"]
        shaped = np.flatnonzero(phase != "learning")
        initial = metrics["stability_margin"][shaped[0]] if len(shaped) else float("nan")
        lines.append(f"  stability margin S (LP): {initial:+.1f} -> {number(final.get('stability_margin')):+.1f}"
                     " (first path-shaping iteration -> end)")
        flown = number(final.get("flown_margin"))
        if math.isfinite(flown):
            lines.append(f"  flown margin: {flown:+.1f} (consuming radius), "
                         f"{number(final.get('flown_margin_planning_radius')):+.1f} (planning radius)")
            settled = number(final.get("flown_margin_settled"))
            if math.isfinite(settled):
                lines.append(f"  flown margin over the last whole laps of settling: {settled:+.1f} (consuming radius)")
        tracking = metrics["tracking_error"][np.isfinite(metrics["tracking_error"])]
        if len(tracking):
            lines.append(f"  tracking error: {tracking.mean():.3f} m mean, {tracking.max():.3f} m max, "
                         f"{tracking[-1]:.3f} m at the end")
        steady = phase == "settling"
        where = "settling"
        if not steady.any():
            steady = np.arange(rows) >= rows - max(1, rows // 4)
            where = "last quarter of the run"
        lines.append(f"  mean Z in the steady state: {np.mean(metrics['mean_accumulation'][steady]):.1f} ({where})")
    iterations = summary.get("iterations") or {}
    lines.append(f"  iterations: {iterations.get('learning', 0)} learning, {iterations.get('shaping', 0)} shaping "
                 f"and settling; {number(summary.get('sim_time')):.1f} s of flight in "
                 f"{number(summary.get('wall_time')):.1f} s")
    lines.append(f"  run directory: {out}")
    figures = sorted((out / "figures").glob("fig*.png")) if (out / "figures").is_dir() else []
    snapshots = sorted((out / "snapshots").glob("*.png")) if (out / "snapshots").is_dir() else []
    if figures:
        lines.append(f"  figures: {out / 'figures'}/ ({len(figures)} PNG + PDF: "
                     f"{figures[0].name} ... {figures[-1].name})")
    if snapshots:
        lines.append(f"  snapshots: {out / 'snapshots'}/ ({len(snapshots)} PNG)")
    if (out / "recording.rrd").is_file():
        lines.append(f"  recording: rerun {out / 'recording.rrd'}")
    return "\n".join(lines)
