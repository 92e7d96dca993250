"""The end of a run: the summary the CLI prints, and progress bars that run 0 -> total in every phase."""

from __future__ import annotations

import io
import re

import numpy as np
import pytest

from mjtestbed import cli
from mjtestbed import scenario as scenarios
from mjtestbed.output.recording_read import read_recording
from mjtestbed.rundir import read_metrics
from mjtestbed.runtime.assembly import ProgressBar, run_scenario

# short: learning, a shaping budget it reaches (it does not converge in 30), then settling
SHORT = ["loop.learning_laps=0.2", "loop.shaping_iterations=30", "loop.settle_periods=1",
         "render.snapshot_iterations=[0]"]


def test_cli_prints_the_runs_result(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["run", "--mode", "kinematic", "--out", str(out)]
    for override in SHORT:
        argv += ["--set", override]
    assert cli.main(argv) == 0
    printed = capsys.readouterr()
    text = printed.out
    metrics = read_metrics(out)
    first_s = metrics["stability_margin"][np.flatnonzero(metrics["phase"] != "learning")[0]]
    last_s = metrics["stability_margin"][-1]
    assert text.splitlines()[0].startswith("completed:")
    assert f"S (LP): {first_s:+.1f} -> {last_s:+.1f}" in text
    assert f"flown margin: {metrics['flown_margin'][-1]:+.1f}" in text
    assert "tracking error: 0.000 m mean" in text  # kinematic robots fly their reference exactly
    steady = metrics["mean_accumulation"][metrics["phase"] == "settling"]
    assert f"mean Z in the steady state: {steady.mean():.1f} (settling)" in text
    assert f"run directory: {out}" in text
    assert f"figures: {out / 'figures'}/ (8 PNG + PDF" in text
    assert f"rerun {out / 'recording.rrd'}" in text
    assert f"completed: {out}" in printed.err  # the one status line stays on stderr
    # the run's recording holds the ground the viewer opens on (the hook passes the true phi)
    assert {"world/floor", "world/arena", "world/phi"} <= read_recording(out / "recording.rrd").entity_paths

    quiet = tmp_path / "quiet"
    assert cli.main(argv[:4] + [str(quiet), "--quiet"] + argv[5:]) == 0
    assert capsys.readouterr().out == ""


def _bars(text: str) -> dict[str, list[tuple[int, int]]]:
    """(n, total) of every rendering of each phase's bar in tqdm's output."""
    bars: dict[str, list[tuple[int, int]]] = {}
    for phase, n, total in re.findall(r"(learning|shaping|settling):[^|]*\|[^|]*\|\s*(\d+)/(\d+)", text):
        bars.setdefault(phase, []).append((int(n), int(total)))
    return bars


@pytest.mark.parametrize("budget, converges", [(30, False), (400, True)])
def test_each_phase_bar_runs_from_zero_to_its_total(tmp_path, budget, converges):
    """Shaping that reaches its budget, and shaping that converges before it (then its bar closes at
    the count it ran, not at ~half); settling counts its own iterations from 0, not from shaping's."""
    overrides = ["mode=kinematic", "loop.learning_laps=0.2", f"loop.shaping_iterations={budget}",
                 "loop.settle_periods=1", "render.snapshot_iterations=[0]"]
    if converges:
        overrides.append("loop.convergence_tol=0.5")
    scenario = scenarios.load(scenarios.default_path(), overrides=overrides)
    stream = io.StringIO()
    bar = ProgressBar(file=stream, disable=False)
    summary = run_scenario(scenario, tmp_path / "run", progress=bar, render=False, record=False)
    assert summary["status"] == "completed"

    metrics = read_metrics(tmp_path / "run")
    counts = {phase: int(np.sum(metrics["phase"] == phase)) for phase in ("learning", "shaping", "settling")}
    assert (counts["shaping"] < budget) == converges
    assert [phase for phase, _, _ in bar.closed] == ["learning", "shaping", "settling"]
    for phase, n, total in bar.closed:
        assert n == total == counts[phase], (phase, n, total, counts)

    seen = _bars(stream.getvalue())
    for phase in ("learning", "shaping", "settling"):
        renderings = seen[phase]
        assert renderings[0][0] == 0, (phase, renderings[:3])  # starts at 0
        assert renderings[-1] == (counts[phase], counts[phase]), (phase, renderings[-3:])  # ends full
        assert all(n <= total for n, total in renderings)  # never past its total


def test_trajectory_npz_holds_every_sample_as_the_stacked_rows(tmp_path):
    """RunDirectory's trajectory rows (kept in arrays that grow by doubling) flush as the plain stack
    of every sample so far, to the bit: empty at first, across growth, flushed mid-run and at the end."""
    from mjtestbed.rundir import RunDirectory

    rng = np.random.default_rng(9)
    run = RunDirectory(tmp_path / "run", scenario_toml="", n_robots=3, n_waypoints=4)
    samples = []

    def check():
        run.flush_trajectory()
        with np.load(tmp_path / "run" / "trajectory.npz") as z:
            for key, width in (("time", None), ("position", 3), ("reference", 3), ("quaternion", 4), ("estimate", 3)):
                plain = np.asarray([s[key] for s in samples], dtype=float) if samples else \
                    np.zeros((0,) if width is None else (0, 3, width))
                assert z[key].dtype == plain.dtype and z[key].tobytes() == plain.tobytes() and z[key].shape == plain.shape

    check()
    for k in range(2500):
        sample = {"time": 0.02 * k, "position": rng.normal(size=(3, 3)), "reference": rng.normal(size=(3, 3)),
                  "quaternion": rng.normal(size=(3, 4)), "estimate": rng.normal(size=(3, 3))}
        run.add_trajectory(sample["time"], sample["position"], sample["reference"], sample["quaternion"],
                           estimates=sample["estimate"])
        sample = {key: np.copy(value) for key, value in sample.items()}
        samples.append(sample)
        if k in (0, 1023, 1024, 2047):
            check()
    check()
    with pytest.raises(ValueError, match="shape"):
        run.add_trajectory(1.0, np.zeros((2, 3)), np.zeros((3, 3)), np.zeros((3, 4)))
    run.close()
