"""Physics-in-the-loop runs: the paper's claims with MuJoCo quadrotors, the recording, faults and Ctrl-C.

The session fixture `physics_paper_run` (tests/conftest.py) is the README's main job: the default
scenario (scenarios/paper.toml, physics mode) run whole, ~2 minutes here; it is held to the same
claims as the kinematic run, and its final paths to the kinematic run's.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
from paper_claims import check_learning, check_shaping

from mjtestbed import scenario as scenarios
from mjtestbed.output.recording_read import read_recording
from mjtestbed.rundir import METRIC_NAMES, read_metrics
from mjtestbed.runtime.assembly import run_scenario

SHORT = ["loop.learning_laps=0.2", "loop.shaping_iterations=8", "loop.settle_periods=0",
         "render.snapshot_iterations=[0]"]


@pytest.mark.slow
def test_default_physics_run_reproduces_the_paper_claims(physics_paper_run):
    out, summary = physics_paper_run
    assert summary["status"] == "completed", summary["error"]
    assert summary["mode"] == "physics" and summary["warning_count"] == 0
    check_learning(out)
    check_shaping(out)
    # real robots: the tracking error is reported, non-zero, and small against the footprint (0.252 m)
    tracking = read_metrics(out)["tracking_error"]
    print(f"tracking error: median {np.median(tracking):.4f} m, RMS {np.sqrt(np.mean(tracking**2)):.4f} m, "
          f"max {tracking.max():.4f} m")
    assert np.all(tracking > 0) and np.median(tracking) < 0.02 and np.sqrt(np.mean(tracking**2)) < 0.03
    for robot, stats in summary["fleet"].items():
        assert stats["failures"] == 0 and stats["solves"] > 0, robot


@pytest.mark.slow
def test_physics_paths_are_close_to_the_kinematic_paths(physics_paper_run, kinematic_paper_run):
    physics = np.load(physics_paper_run[0] / "paths.npz")["waypoints"][-1]
    kinematic = np.load(kinematic_paper_run[0] / "paths.npz")["waypoints"][-1]
    distance = np.linalg.norm(physics - kinematic, axis=-1)
    print(f"mean waypoint distance physics vs kinematic: {distance.mean():.4f} units, max {distance.max():.4f}")
    assert distance.mean() < 0.03  # environment units: 6 cm on the 2 m arena, a quarter of rho


@pytest.mark.slow
def test_recording_holds_every_entity_and_metric(physics_paper_run):
    out, _ = physics_paper_run
    contents = read_recording(out / "recording.rrd")
    assert {"sim_time", "iteration"} <= contents.timelines
    for r in range(2):
        for kind in ("robots", "paths", "waypoints", "footprints", "references"):
            assert f"world/{kind}/robot_{r}" in contents.entity_paths
    assert "world/poi" in contents.entity_paths
    metrics = read_metrics(out)
    for name in METRIC_NAMES:
        iterations, values = contents.scalars(name)
        assert np.array_equal(iterations, metrics["iteration"]), name
        assert np.allclose(values, metrics[name], equal_nan=True), name
    times, positions = contents.translations("world/robots/robot_0")
    trajectory = np.load(out / "trajectory.npz")
    assert len(times) == len(trajectory["time"])
    assert np.allclose(positions, trajectory["position"][:, 0], atol=1e-5)  # rerun stores float32


@pytest.mark.slow
def test_same_seed_gives_identical_physics_metrics(tmp_path):
    scenario = scenarios.load(scenarios.default_path(), overrides=[*SHORT, "world.gust_intensity=0.2"])
    texts = []
    for name in ("a", "b"):
        summary = run_scenario(scenario, tmp_path / name, progress=False, render=False, record=False)
        assert summary["status"] == "completed"
        texts.append((tmp_path / name / "metrics.csv").read_text())
    assert texts[0] == texts[1]


@pytest.mark.slow
def test_sigint_leaves_readable_files_and_exits_130(tmp_path):
    out = tmp_path / "run"
    command = [sys.executable, "-m", "mjtestbed.cli", "run", "--out", str(out), "--quiet", "--no-render"]
    process = subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                               env={**os.environ, "PYTHONUNBUFFERED": "1"})
    deadline = time.monotonic() + 240
    while time.monotonic() < deadline:  # wait until the run is well under way
        metrics = out / "metrics.csv"
        if metrics.exists() and len(metrics.read_text().splitlines()) > 15:
            break
        time.sleep(0.2)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 130, err
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "interrupted"
    assert len(read_metrics(out)["iteration"]) >= 15
    assert np.load(out / "trajectory.npz")["position"].shape[1:] == (2, 3)
    np.load(out / "paths.npz")
    assert read_recording(out / "recording.rrd").complete
    assert "Traceback" not in err


def test_a_crashed_robot_fails_the_run_with_a_clear_error(tmp_path, capsys):
    from mjtestbed.cli import main

    out = tmp_path / "run"
    # flying at 1 cm puts the rotors on the floor: the arena reports the contact as a crash
    status = main(["run", "--out", str(out), "--quiet", "--no-render", "--set", "world.altitude=0.01",
                   "--set", "loop.learning_laps=0.2", "--set", "loop.shaping_iterations=5"])
    assert status == 1
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "failed"
    assert "FlightFault" in summary["error"] and "crashed" in summary["error"]
    assert "failed" in capsys.readouterr().err
    read_metrics(out)  # what was written before the fault is still readable
    np.load(out / "trajectory.npz")
