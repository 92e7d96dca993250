"""Life-long (issue "life-long"): the field changes in flight; the robots notice, re-learn and re-shape."""

import math
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
from paper_claims import check_learning, check_shaping, path_distances

from mjtestbed import scenario as scenarios
from mjtestbed.errors import ScenarioError
from mjtestbed.planning.adaptation import (
    AdaptationGains,
    ParameterEstimator,
    Relearning,
    RelearningSettings,
    detection_threshold,
)
from mjtestbed.planning.events import FieldSchedule, bilinear_weights
from mjtestbed.planning.field import grid_centres, paper_basis, parameters_from_active
from mjtestbed.rundir import read_metrics

HERE = Path(__file__).resolve().parents[1]
CHANGING = HERE / "scenarios" / "changing_field.toml"
DRIFTING = HERE / "scenarios" / "drifting_field.toml"
PAPER = HERE / "scenarios" / "paper.toml"


def event(**fields):
    base = dict(time=0.0, kind="set", indices=(), values=(), ramp=0.0, source=0, target=0, speed=0.0)
    base.update(fields)
    return scenarios.FieldEvent(**base)


# -- the schedule ------------------------------------------------------------------------------------

def test_set_events_at_once_and_ramped():
    base = np.zeros(25)
    base[2] = 60.0
    schedule = FieldSchedule(base, 5, [event(time=10.0, indices=(3, 7), values=(0.0, 40.0)),
                                       event(time=20.0, indices=(7,), values=(80.0,), ramp=4.0)])
    assert np.array_equal(schedule.parameters(9.99), base)
    after = schedule.parameters(10.0)
    assert after[2] == 0.0 and after[6] == 40.0
    assert schedule.parameters(22.0)[6] == pytest.approx(60.0)  # halfway along the ramp: the mean of its ends
    assert schedule.parameters(30.0)[6] == 80.0
    assert [schedule.last_started(t) for t in (0.0, 10.0, 15.0, 21.0)] == [-1, 0, 0, 1]
    assert schedule.in_transition(21.0) and not schedule.in_transition(25.0)
    assert set(np.flatnonzero(schedule.ever_active())) == {2, 6}


def test_drift_moves_the_spot_at_its_speed_and_keeps_its_strength():
    centres = grid_centres(5)
    rng = np.random.default_rng(1)
    for point in rng.uniform(0.1, 0.9, size=(50, 2)):
        w = bilinear_weights(point, 5)
        assert np.all(w >= 0) and w.sum() == pytest.approx(1.0)
        assert w @ centres == pytest.approx(point)  # the weights' centre of mass is the point itself
    base = parameters_from_active(25, [15], 60.0)
    drift = event(time=5.0, kind="drift", source=15, target=13, speed=0.01)
    schedule = FieldSchedule(base, 5, [drift])
    assert schedule.ends[0] == pytest.approx(5.0 + 0.4 / 0.01)
    assert drift.duration(5) == pytest.approx(schedule.durations[0])  # the scenario's check agrees
    for t in (5.0, 15.0, 25.0, 45.0):
        a = schedule.parameters(t)
        assert a.sum() == pytest.approx(60.0) and np.all(a >= 0)
        expected = centres[14] + min(1.0, (t - 5.0) * 0.01 / 0.4) * (centres[12] - centres[14])
        assert a @ centres / a.sum() == pytest.approx(expected)
    assert schedule.parameters(100.0)[12] == pytest.approx(60.0)


# -- the detector ------------------------------------------------------------------------------------

def hot_spot_loop(points=400):
    """A closed path at 0.5 units/s through the paper's nine hot-spot centres (the L of Fig. 2)."""
    corners = np.array([[0.5, 0.1], [0.9, 0.1], [0.9, 0.9], [0.5, 0.9], [0.5, 0.1]])
    lengths = np.linalg.norm(np.diff(corners, axis=0), axis=1)
    s = np.linspace(0, lengths.sum(), points, endpoint=False)
    idx = np.minimum(np.searchsorted(np.cumsum(lengths), s, side="right"), 3)
    start = np.concatenate([[0], np.cumsum(lengths)])[idx]
    f = (s - start) / lengths[idx]
    return corners[idx] + f[:, None] * (corners[idx + 1] - corners[idx]), lengths.sum() / 0.5


def detector(noise):
    basis = paper_basis()
    truth = parameters_from_active(25, (3, 4, 5, 10, 15, 20, 23, 24, 25), 60.0)
    estimator = ParameterEstimator(1, 25, AdaptationGains())
    estimator.estimates[:] = truth  # a learned, exact estimate
    relearning = Relearning(RelearningSettings(noise=noise, relearn_time=30.0), 1, 3.0)
    return basis, truth, estimator, relearning


def test_the_threshold_follows_from_the_noise_bound():
    assert detection_threshold(5.0, 0.0, 50, 1e-12) == 5.0
    # the concentration bound: mean |e| + sigma sqrt(2 ln(1/p) / n)
    assert detection_threshold(0.0, 2.0, 50, 1e-12) == pytest.approx(2 * (math.sqrt(2 / math.pi)
                                                                           + math.sqrt(2 * 12 * math.log(10) / 50)))


@pytest.mark.parametrize("noise", [1.0, 5.0])
def test_sensor_noise_alone_never_trips_the_detector(noise):
    basis, truth, estimator, relearning = detector(noise)
    path, period = hot_spot_loop()
    rng = np.random.default_rng(7)
    dt = 0.02
    steps = 60_000  # 1200 s of flight at 50 Hz, ~480 laps of the hot spots
    k = basis(path)
    for i in range(steps):
        kk = k[i % len(path)][None]
        relearning.observe(estimator, kk, kk @ truth + noise * rng.standard_normal(1), dt, i * dt)
    assert relearning.detections == []
    assert np.array_equal(estimator.estimates[0], truth)  # and nothing touched the estimate


@pytest.mark.parametrize("spot", [3, 4, 5, 10, 15, 20, 23, 24, 25])
def test_one_hot_spot_vanishing_is_detected_within_one_path_period(spot):
    basis, truth, estimator, relearning = detector(noise=2.0)
    path, period = hot_spot_loop()
    changed = truth.copy()
    changed[spot - 1] = 0.0
    rng = np.random.default_rng(spot)
    dt = period / len(path)
    k = basis(path)
    for i in range(len(path)):  # one lap of the old field: the window is full and quiet
        relearning.observe(estimator, k[i][None], k[i][None] @ truth + 2.0 * rng.standard_normal(1), dt, i * dt)
    assert relearning.detections == []
    start = int(rng.integers(len(path)))  # the change happens anywhere along the lap
    for i in range(len(path)):
        j = (start + i) % len(path)
        relearning.observe(estimator, k[j][None], k[j][None] @ changed + 2.0 * rng.standard_normal(1), dt,
                           (len(path) + i) * dt)
    assert relearning.detections, f"a_{spot}: 60 -> 0 not detected within one period ({period:.1f} s)"
    assert relearning.relearning()[0]  # w_r is back on


# -- bad input -----------------------------------------------------------------------------------------

def with_events(*events, **extra):
    table = {"mode": "kinematic", "field": {"events": list(events)}}
    table.update(extra)
    return table


@pytest.mark.parametrize("events, names", [
    ([{"time": 50.0, "indices": [3], "values": [0.0]}, {"time": 40.0, "indices": [4], "values": [0.0]}],
     "field.events[1].time"),
    ([{"time": 10.0, "indices": [3], "values": [0.0], "ramp": 20.0}, {"time": 20.0, "indices": [4], "values": [0.0]}],
     "field.events[1].time"),
    ([{"time": -1.0, "indices": [3], "values": [0.0]}], "field.events[0].time"),
    ([{"time": 1.0, "indices": [26], "values": [0.0]}], "field.events[0].indices"),
    ([{"time": 1.0, "indices": [0], "values": [0.0]}], "field.events[0].indices"),
    ([{"time": 1.0, "indices": [3], "values": [-5.0]}], "field.events[0].values"),
    ([{"time": 1.0, "indices": [3, 4], "values": [0.0]}], "field.events[0].values"),
    ([{"time": 1.0, "indices": [3], "values": [0.0], "ramp": 1e5}], "field.events[0]"),
    ([{"time": 1.0, "kind": "drift", "source": 15, "target": 15, "speed": 0.1}], "field.events[0].target"),
    ([{"time": 1.0, "kind": "drift", "source": 15, "target": 13, "speed": 0.0}], "field.events[0].speed"),
    ([{"time": 1.0, "kind": "drift", "source": 15, "target": 13, "speed": 1e-6}], "field.events[0]"),
    ([{"time": 1.0, "kind": "teleport"}], "field.events[0].kind"),
    ([{"indices": [3], "values": [0.0]}], "field.events[0].time"),
    ([{"time": 1.0, "indices": [3], "values": [0.0], "colour": 1}], "field.events[0].colour"),
])
def test_bad_events_are_refused_with_one_line(events, names):
    with pytest.raises(ScenarioError) as error:
        scenarios.from_dict(with_events(*events))
    message = str(error.value)
    assert "\n" not in message and message.startswith(names), message


def test_bad_forgetting_is_refused():
    with pytest.raises(ScenarioError, match="adaptation.forgetting"):
        scenarios.from_dict({"adaptation": {"forgetting": "sometimes"}})


def test_events_round_trip_through_scenario_toml():
    import tomllib

    for path in (CHANGING, DRIFTING):
        scenario = scenarios.load(path)
        assert scenario.field.events and all(isinstance(e, scenarios.FieldEvent) for e in scenario.field.events)
        assert scenarios.from_dict(tomllib.loads(scenarios.to_toml(scenario))) == scenario


def test_cli_refuses_a_bad_event_with_exit_2_and_writes_nothing(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text('mode = "kinematic"\n[[field.events]]\ntime = 5.0\nindices = [30]\nvalues = [1.0]\n')
    out = tmp_path / "run"
    done = subprocess.run([sys.executable, "-m", "mjtestbed.cli", "run", str(bad), "--out", str(out), "--quiet"],
                          capture_output=True, text=True, cwd=HERE, env={"PYTHONPATH": str(HERE), "PATH": "/usr/bin:/bin"})
    assert done.returncode == 2, done.stderr
    lines = [line for line in done.stderr.splitlines() if line.strip()]
    assert len(lines) == 1 and "field.events[0].indices" in lines[0], done.stderr
    assert not out.exists()


# -- end to end (kinematic) ------------------------------------------------------------------------------

def run(path, tmp, name, overrides=()):
    from mjtestbed.runtime.assembly import run_scenario

    out = tmp / name
    summary = run_scenario(scenarios.load(path, overrides=list(overrides)), out, progress=False, render=False,
                           record=False)
    assert summary["status"] == "completed", summary["error"]
    return out, summary


@pytest.fixture(scope="module")
def changing(tmp_path_factory):
    return run(CHANGING, tmp_path_factory.mktemp("life"), "reset")


@pytest.fixture(scope="module")
def changing_paper_law(tmp_path_factory):
    """The same change with the paper's law: the alarm is only reported, w_r stays 0."""
    return run(CHANGING, tmp_path_factory.mktemp("life"), "paper-law",
               ["adaptation.forgetting=\"none\"", "adaptation.relearn_time=0"])


def new_points(scenario):
    """The points of interest of the new field that were not of interest before the event."""
    basis = paper_basis()
    candidates = grid_centres(scenario.planner.poi_grid)
    before = parameters_from_active(25, scenario.field.active, scenario.field.value)
    schedule = FieldSchedule(before, 5, scenario.field.events)
    old, new = basis(candidates) @ before, basis(candidates) @ schedule.final
    return candidates[(new > 0) & (old <= 0)], schedule.final


@pytest.mark.slow
def test_after_the_change_the_robots_relearn_and_reshape(changing):
    out, summary = changing
    scenario = scenarios.load(out / "scenario.toml")
    metrics = read_metrics(out)
    event_time = scenario.field.events[0].time
    (record,) = summary["events"]
    # detected within one path period of the slower robot, and the estimates converge to the new a
    assert record["detected_after"] is not None and record["detected_after"] < max(summary["periods"])
    # summary.json `learning` lists the same alarms, the first at the detection
    learning = summary["learning"]
    assert learning["alarms"] == record["detections"] >= 1 and learning["detection_threshold"] == pytest.approx(5.0)
    assert learning["alarm_times"][0] == pytest.approx(event_time + record["detected_after"], abs=0.03)
    points, final_a = new_points(scenario)
    assert metrics["coef_error"][-1] < 0.01 * np.linalg.norm(final_a)
    assert record["coef_error_recovered_after"] is not None
    # the true margin is positive again, and Z's per-period peaks stop growing
    assert record["margin_recovered_after"] is not None and metrics["stability_margin"][-1] > 0
    assert abs(metrics["z_peak_growth"][-1]) < 0.05 * metrics["max_accumulation"].max()
    # the paths moved toward the new hot spots
    paths = np.load(out / "paths.npz")
    before = int(np.flatnonzero(paths["time"] < event_time)[-1])
    far_before = path_distances(points, list(paths["waypoints"][before])).mean()
    far_after = path_distances(points, list(paths["waypoints"][-1])).mean()
    assert far_after < 0.7 * far_before, (far_before, far_after)
    assert np.all(path_distances(points, list(paths["waypoints"][-1])) <= 0.12)
    # the event column: -1 before the change, 0 from it on; the robots re-learned after it only
    assert np.all(metrics["event"][metrics["time"] < event_time] == -1)
    assert np.all(metrics["event"][metrics["time"] >= event_time] == 0)
    # (a row's relearning is the state at the end of its flight, one outer period after its time)
    assert np.all(metrics["relearning"][metrics["time"] < event_time - 0.1 - 1e-9] == 0)
    assert metrics["relearning"].max() == 2
    # the Lyapunov-like function is non-increasing again once re-learning has ended
    quiet = (metrics["time"] > event_time) & (metrics["relearning"] == 0)
    v = metrics["lyapunov"][quiet]
    assert np.max(np.diff(v), initial=0.0) <= 0.005 * v[0]
    print(f"reset: detected after {record['detected_after']:.2f} s, coef_error back under "
          f"{record['coef_error_threshold']:.1f} after {record['coef_error_recovered_after']:.1f} s, "
          f"S > 0 after {record['margin_recovered_after']:.1f} s; mean distance of the new points of interest "
          f"to the paths {far_before:.3f} -> {far_after:.3f}")


@pytest.mark.slow
def test_the_paper_law_does_not_recover(changing, changing_paper_law):
    out, summary = changing_paper_law
    metrics = read_metrics(out)
    (record,) = summary["events"]
    assert record["detected_after"] is not None  # it notices, but w_r = 0 cannot learn
    assert record["coef_error_recovered_after"] is None and record["margin_recovered_after"] is None
    assert metrics["stability_margin"][-1] < 0 and metrics["z_peak_growth"][-1] > 0  # Z grows without bound
    assert record["peak_max_z"] > 3 * changing[1]["events"][0]["peak_max_z"]


@pytest.mark.slow
def test_the_transition_figure(changing, tmp_path):
    from mjtestbed.output.figures import plot_transition

    path = plot_transition(changing[0])
    assert path is not None and path.name == "fig13_transition.png" and path.stat().st_size > 10_000


@pytest.mark.slow
def test_a_drifting_hot_spot_is_followed(tmp_path):
    out, summary = run(DRIFTING, tmp_path, "drift")
    metrics = read_metrics(out)
    (record,) = summary["events"]
    assert record["detected_after"] is not None
    assert record["margin_recovered_after"] is not None and metrics["stability_margin"][-1] > 0
    assert metrics["coef_error"][-1] < 0.05 * 180.0
    assert abs(metrics["z_peak_growth"][-1]) < 0.05 * metrics["max_accumulation"].max()


@pytest.mark.slow
def test_without_events_forgetting_on_gives_the_paper_claims(tmp_path):
    out, summary = run(PAPER, tmp_path, "paper-reset", ["mode=kinematic", "adaptation.forgetting=\"reset\"",
                                                         "render.snapshot_iterations=[0, 20]"])
    check_learning(out)
    check_shaping(out)
    metrics = read_metrics(out)
    assert np.all(metrics["relearning"] == 0) and np.all(metrics["event"] == -1) and summary["events"] == []
    assert summary["learning"]["alarms"] == 0 and summary["learning"]["alarm_times"] == []


@pytest.mark.slow
def test_in_physics_the_lab_quadrotors_relearn_and_reshape_too(tmp_path):
    """The same change flown by MuJoCo quadrotors on the lab profile (estimates, latency, mismatch):
    detected within a period, the estimate, the margin (LP and flown) and the paths recover."""
    out, summary = run(CHANGING, tmp_path, "physics", ["mode=physics"])
    assert summary["flight"]["profile"] == "lab"
    scenario = scenarios.load(out / "scenario.toml")
    metrics = read_metrics(out)
    (record,) = summary["events"]
    assert record["detected_after"] is not None and record["detected_after"] < max(summary["periods"])
    points, final_a = new_points(scenario)
    assert metrics["coef_error"][-1] < 0.02 * np.linalg.norm(final_a)
    assert record["coef_error_recovered_after"] is not None and record["margin_recovered_after"] is not None
    assert metrics["stability_margin"][-1] > 0 and metrics["flown_margin"][-1] > 0
    assert abs(metrics["z_peak_growth"][-1]) < 0.05 * metrics["max_accumulation"].max()
    paths = np.load(out / "paths.npz")
    before = int(np.flatnonzero(paths["time"] < scenario.field.events[0].time)[-1])
    far_before = path_distances(points, list(paths["waypoints"][before])).mean()
    far_after = path_distances(points, list(paths["waypoints"][-1])).mean()
    assert far_after < 0.7 * far_before, (far_before, far_after)
    print(f"physics (lab): detected after {record['detected_after']:.2f} s, coef_error back after "
          f"{record['coef_error_recovered_after']:.1f} s, S > 0 after {record['margin_recovered_after']:.1f} s, "
          f"final S {metrics['stability_margin'][-1]:+.1f}, flown {metrics['flown_margin'][-1]:+.1f}")


@pytest.mark.slow
def test_snapshots_before_during_and_after_the_change(changing):
    """Fig. 12-style snapshots of the change, drawn from the run directory (every shaping iteration is
    in paths.npz): `mjtestbed render RUN --iterations <before> <during> <after>`."""
    from PIL import Image

    from mjtestbed.output.redraw import render_run

    out, summary = changing
    metrics = read_metrics(out)
    event_time = summary["events"][0]["time"]
    shaping = metrics["phase"] != "learning"
    iteration, time = metrics["iteration"][shaping].astype(int), metrics["time"][shaping]
    before = int(iteration[time < event_time][-1])
    during = int(iteration[time >= event_time + 5.0][0])
    after = int(iteration[-1])
    written = render_run(out, iterations=[before, during, after])
    tops = [out / "snapshots" / f"shaping_iter_{k:04d}_top.png" for k in (before, during, after)]
    assert all(path in written for path in tops)
    first, last = (np.asarray(Image.open(path)).astype(int) for path in (tops[0], tops[-1]))
    assert np.any(np.abs(first - last) > 24, axis=-1).mean() > 0.005  # the paths moved to the new spots


def test_samples_left_out_at_truncation_circles_never_trip_the_detector_and_still_count_when_kept():
    """Positions believed a hair from a truncation circle: K at the believed side, phi at the other (the
    jump of K_j, 0.88 of its peak, x a_j = 60). One sample in eight such (a path along a circle, or the
    outdoor profile's 15 mm errors) trips the detector when the samples are kept; left out (``usable``
    False, Planner._basis_values) they never do, and the window mean is over the samples kept."""
    basis, truth, estimator, relearning = detector(noise=0.0)
    _, _, kept_estimator, kept = detector(noise=0.0)
    path, period = hot_spot_loop()
    dt = period / len(path)
    k = basis(path)
    jump = 60.0 * float(basis(basis.centres[2] + [basis.rho_trunc - 1e-9, 0.0])[2])  # a_3's share of phi at its circle
    assert jump > 50.0
    assert jump / 8 > relearning.settings.floor  # the premise: kept, one in eight trips the threshold (noise 0)
    for i in range(3 * len(path)):  # three laps
        straddle, kk = i % 8 == 3, k[i % len(path)][None]
        phi = kk @ truth + (jump if straddle else 0.0)
        relearning.observe(estimator, kk, phi, dt, i * dt, usable=np.array([not straddle]))
        kept.observe(kept_estimator, kk, phi, dt, i * dt, usable=np.array([True]))
    assert relearning.detections == [] and relearning.statistic[0] == 0.0  # an exact estimate: residual 0 when left out
    assert kept.detections
