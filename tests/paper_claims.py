"""The paper's Section IV claims as checks on a run directory, shared by the kinematic and physics tests."""

from __future__ import annotations

import json
from pathlib import Path
from typing import Sequence

import numpy as np

from mjtestbed.rundir import read_metrics


def path_distances(points: np.ndarray, paths: Sequence[np.ndarray]) -> np.ndarray:
    """Distance from each point (m, 2) to the nearest segment of any closed path: (m,)."""
    best = np.full(len(points), np.inf)
    for path in paths:
        start, end = path, np.roll(path, -1, axis=0)
        d = end - start
        t = np.einsum("msk,sk->ms", points[:, None, :] - start[None], d) / np.maximum(np.sum(d * d, axis=1), 1e-300)
        nearest = start[None] + np.clip(t, 0.0, 1.0)[..., None] * d[None]
        best = np.minimum(best, np.min(np.linalg.norm(points[:, None, :] - nearest, axis=-1), axis=1))
    return best

def _scenario(run_dir: Path) -> dict:
    """The run's scenario.toml (every default filled in): the field and footprint the claims scale with."""
    import tomllib

    return tomllib.loads((Path(run_dir) / "scenario.toml").read_text())


def field_norm(run_dir: Path) -> float:
    """|a| of the run's true field: len(active) parameters of `value` (the paper's: nine of 60, 180)."""
    field = _scenario(run_dir)["field"]
    return float(field["value"]) * len(field["active"]) ** 0.5


def footprint(run_dir: Path) -> float:
    """The run's planning footprint radius rho (the paper's 0.12)."""
    return float(_scenario(run_dir)["sensor"]["rho"])


def _phase(metrics, *names):
    rows = np.isin(metrics["phase"], names)
    return {key: value[rows] for key, value in metrics.items()}


def _max_rise(values):
    return float(np.max(np.diff(values), initial=0.0))


def check_learning(run_dir: Path) -> None:
    learning = _phase(read_metrics(run_dir), "learning")
    a_norm = field_norm(run_dir)
    assert learning["coef_error"][-1] < 0.05 * a_norm  # Fig. 4
    assert learning["consensus_error"][-1] < 0.01 * a_norm  # Fig. 5
    integral = learning["integral_param_error"]  # Fig. 6: tends to zero
    assert integral[-1] < 1e-3 * integral.max()
    v = learning["lyapunov"]  # Fig. 7: non-increasing
    assert _max_rise(v) <= 0.005 * v[0]
    assert v[-1] < v[0]


def check_shaping(run_dir: Path, *, settled: bool = True) -> None:
    metrics = read_metrics(run_dir)
    shaping = _phase(metrics, "shaping", "settling")
    v = shaping["lyapunov"]  # Fig. 9: non-increasing and levelling off
    assert _max_rise(v) <= 0.005 * v[0]
    tail = v[len(v) * 3 // 4 :]
    assert tail.max() - tail.min() < 0.01 * (v[0] - v[-1])
    error = shaping["mean_waypoint_error"]  # Fig. 8
    assert error[-1] < 0.02 * error[0]
    margin = shaping["stability_margin"]  # Fig. 10
    assert margin[0] < 0 < margin[-1]
    paths = np.load(Path(run_dir) / "paths.npz")
    distances = path_distances(paths["poi"], list(paths["waypoints"][-1]))
    assert np.all(distances <= footprint(run_dir))  # every point of interest within rho of some path
    if not settled:
        return
    # Fig. 11: Z is periodic in steady state, so compare whole periods of the slowest path: the last
    # period's mean must not exceed the one before (no upward trend), and Z must stay bounded.
    summary = json.loads((Path(run_dir) / "summary.json").read_text())
    z, t = shaping["mean_accumulation"], shaping["time"]
    period = max(summary["periods"])
    last = t >= t[-1] - period
    before = (t >= t[-1] - 2 * period) & ~last
    assert t[-1] - t[0] > 3 * period
    assert z[last].mean() <= 1.05 * z[before].mean()
    assert z[last].max() <= 1.1 * z[~last].max()  # bounded: the last period reaches no new height
    assert shaping["max_accumulation"][last].max() <= 1.1 * shaping["max_accumulation"][before].max()
