"""The paper's claims (Section IV) on scenarios/paper.toml in kinematic mode: the paper's own simulation."""

import json

import numpy as np
import pytest

from mjtestbed import scenario as scenarios
from mjtestbed.metrics import path_distances
from mjtestbed.rundir import read_metrics
from mjtestbed.runner import run_scenario

A_NORM = 60.0 * 3  # |a| of the paper's field: nine parameters of 60


@pytest.fixture(scope="module")
def paper_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("kinematic") / "run"
    scenario = scenarios.load(scenarios.default_path(), overrides=["mode=kinematic"])
    summary = run_scenario(scenario, out, progress=False, render=True, record=False)
    return out, summary, read_metrics(out)


def phase(metrics, *names):
    rows = np.isin(metrics["phase"], names)
    return {key: value[rows] for key, value in metrics.items()}


def max_rise(values):
    return float(np.max(np.diff(values), initial=0.0))


@pytest.mark.slow
def test_run_completes_and_writes_the_run_directory(paper_run):
    out, summary, metrics = paper_run
    assert summary["status"] == "completed", summary["error"]
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["status"] == "completed" and on_disk["mode"] == "kinematic"
    assert on_disk["iterations"]["learning"] > 0 and on_disk["iterations"]["shaping"] > 1130
    paths = np.load(out / "paths.npz")
    assert paths["waypoints"].shape[1:] == (2, 44, 2) and {0, 20, 1130} <= set(paths["iteration"].tolist())
    assert paths["poi"].shape == (52, 2)
    trajectory = np.load(out / "trajectory.npz")
    assert trajectory["position"].shape[1:] == (2, 3) and len(trajectory["time"]) > 1000
    assert len(list((out / "figures").glob("fig*.png"))) == 8
    assert np.all(metrics["tracking_error"] == 0.0)  # kinematic robots are exactly on their reference


@pytest.mark.slow
def test_learning_phase_claims(paper_run):
    _, _, metrics = paper_run
    learning = phase(metrics, "learning")
    assert learning["coef_error"][-1] < 0.05 * A_NORM  # Fig. 4
    assert learning["consensus_error"][-1] < 0.01 * A_NORM  # Fig. 5
    integral = learning["integral_param_error"]  # Fig. 6: tends to zero
    assert integral[-1] < 1e-3 * integral.max()
    v = learning["lyapunov"]  # Fig. 7: non-increasing
    assert max_rise(v) <= 0.005 * v[0]
    assert v[-1] < v[0]


@pytest.mark.slow
def test_path_shaping_claims(paper_run):
    out, summary, metrics = paper_run
    shaping = phase(metrics, "shaping", "settling")
    v = shaping["lyapunov"]  # Fig. 9: non-increasing and levelling off
    assert max_rise(v) <= 0.005 * v[0]
    tail = v[len(v) * 3 // 4 :]
    assert tail.max() - tail.min() < 0.01 * (v[0] - v[-1])
    error = shaping["mean_waypoint_error"]  # Fig. 8
    assert error[-1] < 0.02 * error[0]
    margin = shaping["stability_margin"]  # Fig. 10
    assert margin[0] < 0 < margin[-1]
    # Fig. 11: Z is periodic in steady state, so compare whole periods of the slowest path: the last
    # period's mean must not exceed the one before (no upward trend), and Z must stay bounded.
    z, t = shaping["mean_accumulation"], shaping["time"]
    period = max(summary["periods"])
    last = t >= t[-1] - period
    before = (t >= t[-1] - 2 * period) & ~last
    assert t[-1] - t[0] > 3 * period
    assert z[last].mean() <= 1.05 * z[before].mean()
    assert z[last].max() <= 1.1 * z[~last].max()  # bounded: the last period reaches no new height
    assert shaping["max_accumulation"][last].max() <= 1.1 * shaping["max_accumulation"][before].max()
    paths = np.load(out / "paths.npz")
    distances = path_distances(paths["poi"], list(paths["waypoints"][-1]))
    assert np.all(distances <= 0.12)  # every point of interest within rho of some path


@pytest.mark.slow
def test_same_seed_gives_identical_metrics(tmp_path):
    overrides = ["mode=kinematic", "loop.learning_laps=0.3", "loop.shaping_iterations=25", "loop.settle_periods=0",
                 "render.snapshot_iterations=[0, 20]"]
    scenario = scenarios.load(scenarios.default_path(), overrides=overrides)
    texts = []
    for name in ("a", "b"):
        run_scenario(scenario, tmp_path / name, progress=False, render=False, record=False)
        texts.append((tmp_path / name / "metrics.csv").read_text())
    assert texts[0] == texts[1] and len(texts[0].splitlines()) > 40
