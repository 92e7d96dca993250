"""`mjtestbed export` (Crazyswarm2 trajectories) and `mjtestbed compare`, on short kinematic runs.

The export is checked against the planner's own follower (planning/paths.PathFollower): the
polynomials read back as Crazyswarm2's Trajectory.loadcsv reads them, evaluated at the timetable's
times and densely in between, must give the path the follower flies within 1 mm, never faster than v_max.
"""

from __future__ import annotations

import json
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from mjtestbed import scenario as scenarios
from mjtestbed.output.export import DEGREE, HEADER, PiecewiseTrajectory, export_crazyswarm2, piecewise_linear
from mjtestbed.planning.paths import PathFollower

ROOT = Path(__file__).resolve().parent.parent
SHORT = ["mode=kinematic", "loop.learning_laps=0.1", "loop.shaping_iterations=25", "loop.settle_periods=0",
         "sensor.measurement_noise=0.5"]


def _run(out: Path, seed: int) -> Path:
    from mjtestbed.runtime.assembly import run_scenario

    scenario = scenarios.load(scenarios.default_path(), overrides=SHORT + [f"seed={seed}"])
    summary = run_scenario(scenario, out, progress=False, render=False, record=False)
    assert summary["status"] == "completed"
    return out


@pytest.fixture(scope="module")
def runs(tmp_path_factory):
    base = tmp_path_factory.mktemp("short")
    return _run(base / "a", 0), _run(base / "b", 5)


def _cli(*args, cwd=None):
    return subprocess.run([sys.executable, "-m", "mjtestbed.cli", *map(str, args)], capture_output=True, text=True,
                          cwd=cwd, timeout=120)


def _loadcsv(path: Path) -> PiecewiseTrajectory:
    """As crazyflie_py.uav_trajectory.Trajectory.loadcsv: skip the header, 33 columns per piece."""
    data = np.loadtxt(path, delimiter=",", skiprows=1, usecols=range(33), ndmin=2)
    return PiecewiseTrajectory(durations=data[:, 0], coefficients=data[:, 1:].reshape(-1, 4, DEGREE + 1))


def test_export_round_trip_matches_the_follower_within_a_millimetre(runs, tmp_path):
    run, out = runs[0], tmp_path / "cs2"
    result = _cli("export", run, "--format", "crazyswarm2", "--out", out)
    assert result.returncode == 0, result.stderr
    scenario = scenarios.load(run / "scenario.toml")
    scale, v_max = scenario.world.scale, scenario.speeds.v_max * scenario.world.scale
    with np.load(run / "paths.npz") as npz:
        waypoints, speeds = npz["waypoints"][-1], npz["speeds"][-1]
    assert np.all(speeds > 0) and np.all(speeds <= scenario.speeds.v_max + 1e-9)
    for r in range(scenario.robots.count):
        assert (out / f"robot_{r}.csv").read_text().splitlines()[0].split(",") == HEADER
        trajectory = _loadcsv(out / f"robot_{r}.csv")
        follower = PathFollower(waypoints[r], speeds[r])
        # the timetable: the follower's own segment start times, the waypoints reached then
        timed = np.loadtxt(out / f"robot_{r}_waypoints.csv", delimiter=",", skiprows=1)
        assert np.allclose(timed[:-1, 0], follower._clock[:-1]) and np.isclose(timed[-1, 0], follower._clock[-1])
        at_waypoints = trajectory.evaluate(timed[:, 0])[:, :3]
        expected = np.vstack([waypoints[r], waypoints[r][:1]]) * scale
        assert np.max(np.linalg.norm(at_waypoints[:, :2] - expected, axis=1)) < 1e-3
        assert np.allclose(at_waypoints[:, 2], scenario.world.altitude)
        # densely in between: the follower's reference, time for time
        times = np.linspace(0.0, trajectory.period, 5000)
        reference = follower.sample(times).position * scale
        assert np.max(np.linalg.norm(trajectory.evaluate(times)[:, :2] - reference, axis=1)) < 1e-3
        speed = np.linalg.norm(trajectory.evaluate(times, derivative=1)[:, :3], axis=1)
        assert speed.max() <= v_max * (1 + 1e-6)
        # a loop: the last piece ends where the first begins
        last_end = trajectory.coefficients[-1, :, :] @ trajectory.durations[-1] ** np.arange(DEGREE + 1)
        assert np.linalg.norm(last_end[:3] - trajectory.coefficients[0, :3, 0]) < 1e-9
    readme = (out / "README.md").read_text()
    assert "uav_trajectories" in readme and "offset" in readme


def test_export_offset_shifts_every_point(runs, tmp_path):
    plain, shifted = tmp_path / "plain", tmp_path / "shifted"
    export_crazyswarm2(runs[0], plain)
    export_crazyswarm2(runs[0], shifted, offset=(-1.0, -1.0, 0.5))
    a, b = _loadcsv(plain / "robot_0.csv"), _loadcsv(shifted / "robot_0.csv")
    assert np.allclose(b.coefficients[:, :3, 0] - a.coefficients[:, :3, 0], [-1.0, -1.0, 0.5])
    assert np.allclose(b.coefficients[:, :, 1:], a.coefficients[:, :, 1:])


def test_piecewise_linear_skips_zero_length_segments():
    points = np.array([[0.0, 0, 1], [1, 0, 1], [1, 0, 1], [1, 1, 1]])
    trajectory = piecewise_linear(points, np.array([0.5, 0.5, 0.25, 1.0]))
    assert np.allclose(trajectory.durations, [2.0, 4.0, np.sqrt(2)])


@pytest.mark.parametrize("case", ["missing", "format", "not_empty"])
def test_export_bad_input_is_one_line_exit_2_nothing_written(runs, tmp_path, case):
    out = tmp_path / "out"
    if case == "missing":
        args = ["export", tmp_path / "no_such_run", "--out", out]
    elif case == "format":
        args = ["export", runs[0], "--format", "px4", "--out", out]
    else:
        out.mkdir()
        (out / "keep.txt").write_text("mine")
        args = ["export", runs[0], "--out", out]
    result = _cli(*args)
    assert result.returncode == 2
    assert len(result.stderr.strip().splitlines()) == 1 and result.stderr.startswith("mjtestbed: error:")
    assert (sorted(p.name for p in out.iterdir()) == ["keep.txt"]) if case == "not_empty" else not out.exists()


def test_compare_table_json_and_figure(runs, tmp_path):
    a, b = runs
    figure = tmp_path / "compare.png"
    result = _cli("compare", a, b, "--json", "--out", figure)
    assert result.returncode == 0, result.stderr
    comparison = json.loads(result.stdout)
    metrics_a = np.genfromtxt(a / "metrics.csv", delimiter=",", names=True, dtype=None, encoding=None)
    metrics_b = np.genfromtxt(b / "metrics.csv", delimiter=",", names=True, dtype=None, encoding=None)
    for name in ("stability_margin", "flown_margin", "mean_accumulation", "coef_error"):
        row = comparison["final"][name]
        assert row["a"] == pytest.approx(float(metrics_a[name][-1]))
        assert row["b"] == pytest.approx(float(metrics_b[name][-1]))
        assert row["difference"] == pytest.approx(row["b"] - row["a"])
    assert comparison["final"]["coef_error"]["difference"] != 0  # the seeds differ: so do the runs
    assert figure.stat().st_size > 10_000
    # the default figure goes into RUN_B, and is never overwritten
    table = _cli("compare", a, b)
    assert table.returncode == 0, table.stderr
    assert "stability_margin" in table.stdout and (b / "compare_with_a.png").is_file()
    again = _cli("compare", a, b)
    assert again.returncode == 2 and len(again.stderr.strip().splitlines()) == 1


def test_compare_missing_run_is_one_line_exit_2(runs, tmp_path):
    result = _cli("compare", runs[0], tmp_path / "nope", "--out", tmp_path / "c.png")
    assert result.returncode == 2 and len(result.stderr.strip().splitlines()) == 1
    assert not (tmp_path / "c.png").exists()
