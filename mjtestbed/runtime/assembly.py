"""A scenario run assembled in one place: the fleet for its mode, the progress bar, the recording and
the live Fig. 12 snapshots around the loop (runtime/loop.py), and Figs. 4-11 at the end."""

from __future__ import annotations

import logging
import os
import sys
from pathlib import Path

from mjtestbed.flight.fleet import KinematicFleet
from mjtestbed.rundir import METRIC_NAMES
from mjtestbed.runtime.loop import Progress, Run
from mjtestbed.scenario import Scenario

log = logging.getLogger(__name__)


class _ProgressBar:
    """A tqdm bar per phase showing iteration, sim time and real-time factor."""

    def __init__(self, enabled: bool):
        self.enabled = enabled
        self._bar = None
        self._phase = None

    def __call__(self, progress: Progress) -> None:
        if not self.enabled:
            return
        from tqdm import tqdm

        if progress.phase != self._phase:
            self.close()
            self._phase = progress.phase
            # disable=None: no bar when stderr is not a terminal (CI logs, pipes)
            self._bar = tqdm(total=progress.total_iterations or None, desc=progress.phase.value, unit="it",
                             file=sys.stderr, dynamic_ncols=True, leave=True, disable=None, mininterval=0.25)
        self._bar.n = progress.iteration
        margin = progress.metrics.get("stability_margin", float("nan"))
        self._bar.set_postfix_str(f"t={progress.sim_time:7.1f}s rtf={progress.real_time_factor:5.1f}x S={margin:+.1f}",
                                  refresh=False)
        self._bar.refresh()

    def close(self) -> None:
        if self._bar is not None:
            self._bar.close()
            self._bar = None


def fleet_factory(scenario: Scenario):
    """The fleet for the scenario's mode: a callable (paths, learning_speed, frame) -> Fleet."""
    if scenario.mode == "kinematic":
        return KinematicFleet
    from mjtestbed.flight.physics import PhysicsFleet

    return lambda paths, speed, frame: PhysicsFleet(scenario, paths, speed, frame)


def run_scenario(scenario: Scenario, out: os.PathLike, *, progress: bool = True, render: bool = True,
                 record: bool = True) -> dict:
    """Run ``scenario`` into the new run directory ``out``; returns summary.json's content."""
    from mjtestbed.output.recording import RunRecorder

    out = Path(out)
    bar = _ProgressBar(progress)

    def recorder(run: Run) -> RunRecorder:
        return RunRecorder(out / "recording.rrd", n_robots=scenario.robots.count, frame=run.frame, poi=run.poi,
                           footprint_radius=scenario.sensor.consume_radius, metric_names=METRIC_NAMES)

    snapshots = _LiveSnapshots(scenario, out) if render else None
    run = Run(scenario, out, fleet_factory=fleet_factory(scenario), on_progress=bar,
              recorder_factory=recorder if record else None, on_snapshot=snapshots)
    try:
        summary = run.execute()
    finally:
        bar.close()
        if snapshots is not None:
            snapshots.close()
    if render and summary["status"] != "failed":
        from mjtestbed.output.figures import plot_figures

        plot_figures(out)  # the snapshots were rendered live, as the run reached them
    return summary


class _LiveSnapshots:
    """Renders the Fig. 12 snapshots while the run goes, with one renderer kept open for the run."""

    def __init__(self, scenario: Scenario, out: Path):
        self.scenario, self.out = scenario, out
        self.renderer = None
        self.error: str | None = None

    def __call__(self, iteration: int, **state) -> str | None:
        """Render and write one snapshot; returns a warning the first time rendering is impossible."""
        from mjtestbed.output.render import (
            RenderError,
            SnapshotRenderer,
            SnapshotState,
            write_state_snapshots,
        )

        if self.error:
            return None
        try:
            if self.renderer is None:
                self.renderer = SnapshotRenderer.for_scenario(self.scenario)
            write_state_snapshots(self.renderer, self.out, iteration, SnapshotState(**state))
        except RenderError as error:  # no GL here: say so once, keep flying
            self.error = f"snapshots not rendered: {error}"
            log.warning(self.error)
            return self.error
        return None

    def close(self) -> None:
        if self.renderer is not None:
            self.renderer.close()
