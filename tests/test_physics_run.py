"""Physics-in-the-loop runs: the paper's claims with MuJoCo quadrotors, the recording, faults and Ctrl-C.

The default physics run of scenarios/paper.toml takes minutes; these tests use a short configuration
of it (faster learning lap, 150 shaping iterations, one settling period), which still exercises every
phase, and hold it to the kinematic run of the same configuration.
"""

import json
import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest

from mjtestbed import scenario as scenarios
from mjtestbed.metrics import METRIC_NAMES, path_distances
from mjtestbed.recording import read_recording
from mjtestbed.rundir import read_metrics
from mjtestbed.runner import run_scenario

SHORT = ["speeds.learning=0.5", "loop.shaping_iterations=150", "loop.settle_periods=1",
         "render.snapshot_iterations=[0, 20]"]
A_NORM = 180.0


def short_scenario(mode, *extra):
    return scenarios.load(scenarios.default_path(), overrides=[f"mode={mode}", *SHORT, *extra])


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    root = tmp_path_factory.mktemp("physics")
    physics = run_scenario(short_scenario("physics"), root / "physics", progress=False, render=False, record=True)
    kinematic = run_scenario(short_scenario("kinematic"), root / "kinematic", progress=False, render=False,
                             record=False)
    return root, physics, kinematic


@pytest.mark.slow
def test_physics_run_reproduces_the_paper_claims(runs):
    root, summary, _ = runs
    assert summary["status"] == "completed", summary["error"]
    metrics = read_metrics(root / "physics")
    learning = {k: v[metrics["phase"] == "learning"] for k, v in metrics.items()}
    shaping = {k: v[metrics["phase"] != "learning"] for k, v in metrics.items()}
    assert learning["coef_error"][-1] < 0.05 * A_NORM
    assert learning["consensus_error"][-1] < 0.01 * A_NORM
    assert learning["integral_param_error"][-1] < 1e-3 * learning["integral_param_error"].max()
    v = learning["lyapunov"]
    assert np.max(np.diff(v)) <= 0.005 * v[0]
    v = shaping["lyapunov"]
    assert np.max(np.diff(v)) <= 0.005 * v[0]
    assert shaping["mean_waypoint_error"][-1] < 0.02 * shaping["mean_waypoint_error"][0]
    margin = shaping["stability_margin"]
    assert margin[0] < 0 < margin[-1]
    # real robots: the tracking error is reported, non-zero, and small against the footprint (0.252 m)
    tracking = metrics["tracking_error"]
    assert np.all(tracking > 0) and np.median(tracking) < 0.05 and tracking.max() < 0.2
    paths = np.load(root / "physics" / "paths.npz")
    assert np.all(path_distances(paths["poi"], list(paths["waypoints"][-1])) <= 0.12)


@pytest.mark.slow
def test_physics_paths_are_close_to_the_kinematic_paths(runs):
    root, _, _ = runs
    physics = np.load(root / "physics" / "paths.npz")["waypoints"][-1]
    kinematic = np.load(root / "kinematic" / "paths.npz")["waypoints"][-1]
    distance = np.linalg.norm(physics - kinematic, axis=-1)
    print(f"mean waypoint distance physics vs kinematic: {distance.mean():.4f} units, max {distance.max():.4f}")
    assert distance.mean() < 0.02  # environment units: 4 cm on the 2 m arena


@pytest.mark.slow
def test_recording_holds_every_entity_and_metric(runs):
    root, _, _ = runs
    contents = read_recording(root / "physics" / "recording.rrd")
    assert {"sim_time", "iteration"} <= contents.timelines
    for r in range(2):
        for kind in ("robots", "paths", "waypoints", "footprints", "references"):
            assert f"world/{kind}/robot_{r}" in contents.entity_paths
    assert "world/poi" in contents.entity_paths
    metrics = read_metrics(root / "physics")
    for name in METRIC_NAMES:
        iterations, values = contents.scalars(name)
        assert np.array_equal(iterations, metrics["iteration"]), name
        assert np.allclose(values, metrics[name], equal_nan=True), name
    times, positions = contents.translations("world/robots/robot_0")
    trajectory = np.load(root / "physics" / "trajectory.npz")
    assert len(times) == len(trajectory["time"])
    assert np.allclose(positions, trajectory["position"][:, 0], atol=1e-5)  # rerun stores float32


@pytest.mark.slow
def test_same_seed_gives_identical_physics_metrics(tmp_path):
    scenario = short_scenario("physics", "loop.learning_laps=0.2", "loop.shaping_iterations=8", "loop.settle_periods=0",
                              "world.gust_intensity=0.2")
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
