"""A scenario run assembled in one place: the fleet for its mode, the progress bar, the recording and
the live Fig. 12 snapshots around the loop (runtime/loop.py), and Figs. 4-11 at the end."""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

import numpy as np

from mjtestbed.flight.fleet import KinematicFleet
from mjtestbed.rundir import METRIC_NAMES
from mjtestbed.runtime.hooks import ControlStep, IterationEnd, RunHooks, Snapshot
from mjtestbed.runtime.loop import Run
from mjtestbed.scenario import Scenario

log = logging.getLogger(__name__)


class ProgressBar(RunHooks):
    """A tqdm bar per phase showing iteration, sim time, real-time factor and the margin."""

    def __init__(self):
        self._bar = None
        self._phase = None

    def after_iteration(self, run: Run, end: IterationEnd) -> None:
        from tqdm import tqdm

        progress = end.progress
        if progress.phase != self._phase:
            self.close(run)
            self._phase = progress.phase
            # disable=None: no bar when stderr is not a terminal (CI logs, pipes)
            self._bar = tqdm(total=progress.total_iterations or None, desc=progress.phase.value, unit="it",
                             file=sys.stderr, dynamic_ncols=True, leave=True, disable=None, mininterval=0.25)
        self._bar.n = progress.iteration
        margin = progress.metrics.get("stability_margin", float("nan"))
        self._bar.set_postfix_str(f"t={progress.sim_time:7.1f}s rtf={progress.real_time_factor:5.1f}x S={margin:+.1f}",
                                  refresh=False)
        self._bar.refresh()

    def close(self, run: Run | None = None) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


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


def fleet_factory(scenario: Scenario):
    """The fleet for the scenario's mode: a callable (paths, learning_speed, frame) -> Fleet."""
    if scenario.mode == "kinematic":
        return KinematicFleet
    from mjtestbed.flight.physics import PhysicsFleet

    return lambda paths, speed, frame: PhysicsFleet(scenario, paths, speed, frame)


def run_scenario(scenario: Scenario, out: os.PathLike, *, progress: bool = True, render: bool = True,
                 record: bool = True) -> dict:
    """Run ``scenario`` into the new run directory ``out``; returns summary.json's content.

    The run is the loop (runtime/loop.py) with these hooks: the progress bar, the rerun recording and
    the live Fig. 12 snapshots, each switched off by its flag; Figs. 4-11 are drawn at the end.
    """
    out = Path(out)
    hooks: list[RunHooks] = []
    if progress:
        hooks.append(ProgressBar())
    if record:
        hooks.append(Recording(out / "recording.rrd"))
    if render:
        hooks.append(LiveSnapshots(out))
    summary = Run(scenario, out, fleet_factory=fleet_factory(scenario), hooks=hooks).execute()
    if render and summary["status"] != "failed":
        from mjtestbed.output.figures import plot_figures

        plot_figures(out)  # the snapshots were rendered live, as the run reached them
    return summary
