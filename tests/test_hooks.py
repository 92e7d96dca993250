"""The run's named hooks (runtime/hooks.py): called at their points, in order, with what the files keep."""

import numpy as np

from mjtestbed import scenario as scenarios
from mjtestbed.rundir import read_metrics
from mjtestbed.runtime.hooks import RunHooks
from mjtestbed.runtime.loop import Run

SHORT = ["mode=kinematic", "loop.shaping_iterations=3", "loop.settle_periods=0", "render.snapshot_iterations=[1]"]


class Journal(RunHooks):
    """Writes down every call."""

    def __init__(self):
        self.calls, self.steps, self.ends, self.snapshots = [], [], [], []

    def before_run(self, run):
        self.calls.append("before_run")

    def after_control_step(self, run, step):
        self.steps.append(step)

    def at_snapshot(self, run, snapshot):
        self.snapshots.append(snapshot)
        return "journal saw a snapshot"

    def after_iteration(self, run, end):
        self.ends.append(end)

    def close(self, run):
        self.calls.append("close")


class Broken(RunHooks):
    def close(self, run):
        raise OSError("disk said no")


def test_hooks_are_called_at_their_points_with_the_runs_data(tmp_path):
    scenario = scenarios.load(scenarios.default_path(), overrides=SHORT)
    journal = Journal()
    summary = Run(scenario, tmp_path / "run", hooks=[journal]).execute()
    assert summary["status"] == "completed"
    assert journal.calls == ["before_run", "close"]
    metrics = read_metrics(tmp_path / "run")
    iterations = summary["iterations"]["learning"] + summary["iterations"]["shaping"]
    assert len(journal.ends) == iterations == len(metrics["iteration"])
    assert [e.iteration for e in journal.ends] == metrics["iteration"].astype(int).tolist()
    np.testing.assert_array_equal([e.metrics["stability_margin"] for e in journal.ends], metrics["stability_margin"])
    assert len(journal.steps) == iterations * scenario.control_steps_per_iteration
    trajectory = np.load(tmp_path / "run" / "trajectory.npz")
    np.testing.assert_array_equal(np.stack([s.positions for s in journal.steps]), trajectory["position"])
    assert [s.iteration for s in journal.snapshots] == [1]
    assert "journal saw a snapshot" in summary["warnings"]
    # progress counts up within each phase and ends at the phase's length
    learning = [e.progress for e in journal.ends if e.progress.phase.value == "learning"]
    assert [p.iteration for p in learning] == list(range(1, len(learning) + 1))
    assert learning[-1].iteration == learning[-1].total_iterations


def test_a_hook_that_fails_to_close_fails_the_run_and_the_others_still_close(tmp_path):
    scenario = scenarios.load(scenarios.default_path(), overrides=SHORT)
    journal = Journal()
    summary = Run(scenario, tmp_path / "run", hooks=[Broken(), journal]).execute()
    assert summary["status"] == "failed" and "disk said no" in summary["error"]
    assert journal.calls == ["before_run", "close"]
