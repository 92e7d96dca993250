"""The separation filter (mjtestbed/flight/separation.py): references never closer than the filter distance,
untouched while robots are apart, continuous; the fleets and the scenario around it."""

from __future__ import annotations

import json
import math
import subprocess
import sys

import numpy as np
import pytest

from mjtestbed import scenario as scenarios
from mjtestbed.errors import ScenarioError
from mjtestbed.flight.fleet import KinematicFleet, separation_settings
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.flight.separation import SeparationFilter, closest_pair
from mjtestbed.planning.paths import PathFollower, zigzag_paths

DT = 0.02  # the default control period
# the scenario's defaults (scenario.SeparationSection), at the paper's 1 m/s
SETTINGS = separation_settings(scenarios.load(scenarios.default_path(), overrides=["separation.enabled=true"]))


def plain_min_distance(points: np.ndarray) -> float:
    """The closest pair's distance by the definition: every pair, one at a time."""
    return min(math.dist(points[i], points[j]) for i in range(len(points)) for j in range(i + 1, len(points)))


def fly_straight(starts, velocities, settings, seconds):
    """Nominal references moving in straight lines at constant velocities through the filter: the filtered
    positions (steps, N, 2) and the filter."""
    nominal, velocities = np.array(starts, dtype=float), np.array(velocities, dtype=float)
    filt = SeparationFilter(settings, len(nominal))
    out = []
    for _ in range(int(round(seconds / DT))):
        offset, *_ = filt.step(nominal, nominal + DT * velocities, DT)
        out.append(nominal + offset)
        nominal = nominal + DT * velocities
    out.append(nominal + filt.offset)
    return np.array(out), filt


def test_activation_distance_is_where_the_barrier_is_slack_at_full_speed():
    s = SETTINGS
    D, d_f, v = s.activation_distance, s.filter_distance, s.speed_cap
    assert d_f == pytest.approx(s.distance + 2 * s.tracking_allowance)
    # the half-constraint p.v >= -rate h / 4 holds at D for the worst v (straight at the other robot)
    assert -D * v == pytest.approx(-s.rate * (D**2 - d_f**2) / 4)
    assert D > d_f


@pytest.mark.parametrize("speed", [0.3, 1.0])
def test_head_on_references_never_come_closer_than_the_filter_distance_and_pass(speed):
    s = SETTINGS
    positions, filt = fly_straight([[-1.5, 0.0], [1.5, 0.0]], [[speed, 0], [-speed, 0]], s, 6.0 / speed)
    distances = np.linalg.norm(positions[:, 0] - positions[:, 1], axis=1)
    assert distances.min() >= s.filter_distance - 1e-9
    assert filt.activations > 0
    # no deadlock: they passed each other (the right-hand rule) and are back on their lines
    assert positions[-1, 0, 0] > 1.0 and positions[-1, 1, 0] < -1.0
    assert np.abs(positions[-1, :, 1]).max() < 0.05


def test_crossing_references_keep_apart_and_stay_continuous():
    """Four robots crossing at one point at 1 m/s from four sides: a squeeze no pair alone would see."""
    s = SETTINGS
    starts = [[-2, 0], [2, 0], [0, -2], [0, 2]]
    velocities = [[1, 0], [-1, 0], [0, 1], [0, -1]]
    positions, filt = fly_straight(starts, velocities, s, 5.0)
    closest = min(plain_min_distance(p) for p in positions)
    assert closest >= s.filter_distance - 1e-9
    # continuous: no reference moves faster than the cap in any period
    steps = np.linalg.norm(np.diff(positions, axis=0), axis=-1) / DT
    assert steps.max() <= s.speed_cap + 1e-9
    assert filt.activations > 0


def test_apart_robots_are_untouched_exactly():
    """Beyond the activation distance the references are the nominal ones, bit for bit."""
    s = SETTINGS
    starts = [[0.0, 0.0], [0.0, 2 * s.activation_distance]]
    positions, filt = fly_straight(starts, [[1.0, 0.3], [1.0, 0.3]], s, 2.0)
    assert filt.activations == 0
    assert not filt.offset.any()
    nominal = np.array(starts) + DT * np.arange(len(positions))[:, None, None] * np.array([[1.0, 0.3], [1.0, 0.3]])
    np.testing.assert_allclose(positions, nominal, rtol=0, atol=1e-12)


def test_sixteen_robot_start_of_the_swarm_never_closer_than_the_set_distance():
    """The swarm scenario's 16 zig-zags flown as kinematic points through the filter, each robot at its
    own speed between v_min and v_max (so that neighbours meet at their shared edges): every pair of
    references keeps the filter distance, checked pair by pair."""
    scenario = scenarios.load_scenario("swarm16", overrides=["mode=kinematic"])
    settings = separation_settings(scenario)
    robots = scenario.robots
    paths = zigzag_paths(robots.count, robots.waypoints, crossings=robots.zigzag_crossings, rows=robots.zigzag_rows)
    frame = WorldFrame(scenario.world.scale, scenario.world.altitude)
    fleet = KinematicFleet(paths, scenario.speeds.v_max, frame, separation=settings)
    v = scenario.speeds
    fleet.set_paths(paths, list(np.linspace(v.v_min, v.v_max, robots.count)))
    closest = math.inf
    for _ in range(int(20.0 / DT)):
        fleet.advance(DT)
        closest = min(closest, plain_min_distance(fleet.positions()[:, :2]))
    assert closest >= settings.filter_distance - 1e-9
    assert fleet.separation.activations > 0  # the neighbours' paths do come near: the filter worked


@pytest.mark.parametrize("n", [2, 3, 12])  # two robots take their own path (no N x N table)
def test_closest_pair_is_the_plain_definition(n):
    rng = np.random.default_rng(4)
    points = rng.uniform(0, 3, (n, 3))
    i, j, d = closest_pair(points)
    assert d == pytest.approx(plain_min_distance(points))
    assert d == pytest.approx(math.dist(points[i], points[j])) and i < j


def test_a_start_closer_than_the_filter_distance_is_refused():
    frame = WorldFrame(2.0, 1.0)
    paths = zigzag_paths(16, 20)  # the paper's strips at N = 16: neighbours start 0.125 m apart
    with pytest.raises(ScenarioError, match="robots 0 and 1 start 0.125 m apart, closer than the filter distance"):
        KinematicFleet(paths, 0.25, frame, separation=SETTINGS)


def test_follower_reference_stays_on_the_path_when_nothing_is_near():
    """One robot alone: the filter never moves it (the fleet's references are the follower's)."""
    frame = WorldFrame(2.0, 1.0)
    path = zigzag_paths(1, 20)[0]
    fleet = KinematicFleet([path], 0.25, frame, separation=SETTINGS)
    follower = PathFollower(path, 0.25)
    for _ in range(100):
        fleet.advance(DT)
        follower.advance(DT)
    np.testing.assert_array_equal(fleet.positions(), frame.to_world(follower.position[None]))


def run_cli(*args, cwd):
    return subprocess.run([sys.executable, "-m", "mjtestbed.cli", *args], capture_output=True, text=True, cwd=cwd,
                          timeout=120)


def test_over_the_robot_limit_is_refused_with_one_line_naming_it(tmp_path):
    out = tmp_path / "run"
    done = run_cli("run", "--mode", "kinematic", "--set", f"robots.count={scenarios.ROBOTS_MAX + 1}", "--out",
                   str(out), cwd=tmp_path)
    assert done.returncode == 2
    lines = done.stderr.strip().splitlines()
    assert len(lines) == 1
    assert f"robots.count must be an integer in 1..{scenarios.ROBOTS_MAX}" in lines[0] and "planner step" in lines[0]
    assert not out.exists()


def test_the_paper_strips_at_sixteen_robots_are_refused_with_separation_on(tmp_path):
    """The issue's crash (16 paper strips at 2 m: robots 14 and 15 touched at t = 1.5 s) is now bad input."""
    out = tmp_path / "run"
    done = run_cli("run", "--mode", "kinematic", "--set", "robots.count=16", "--set", "separation.enabled=true",
                   "--out", str(out), cwd=tmp_path)
    assert done.returncode == 2, done.stderr
    assert len(done.stderr.strip().splitlines()) == 1 and "separation: robots" in done.stderr
    assert not out.exists()


@pytest.mark.parametrize("setting, message", [
    ("separation.distance=0", "separation.distance"),
    ("separation.rate=60", "separation.rate must be below loop.control_hz"),
    ("robots.zigzag_rows=3", "robots.zigzag_rows must divide robots.count"),
])
def test_bad_separation_settings_name_the_setting(setting, message):
    with pytest.raises(ScenarioError, match=message):
        scenarios.load_scenario("paper", overrides=[setting])


def test_separation_is_off_in_the_paper_scenario_and_reported():
    """Off by default (the paper's numbers are the unfiltered paths'); summary.json still reports the
    closest approach (conftest's kinematic paper run)."""
    assert not scenarios.load_scenario("paper").separation.enabled


def test_paper_summary_reports_the_closest_approach(kinematic_paper_run):
    out, summary = kinematic_paper_run
    separation = json.loads((out / "summary.json").read_text())["separation"]
    assert separation["enabled"] is False
    trajectory = np.load(out / "trajectory.npz")
    positions = trajectory["position"]
    closest = min(np.linalg.norm(p[0] - p[1]) for p in positions)
    assert separation["closest_approach_m"] == pytest.approx(closest)


ENCOUNTERS = {  # two robots' closed paths (environment units, 2 m arena) that meet in their learning lap
    "head-on": ([[0.1, 0.5], [0.9, 0.5], [0.9, 0.55], [0.1, 0.55]], [[0.9, 0.5], [0.1, 0.5], [0.1, 0.45], [0.9, 0.45]]),
    "crossing": ([[0.1, 0.5], [0.9, 0.5], [0.9, 0.6], [0.1, 0.6]], [[0.5, 0.1], [0.5, 0.9], [0.6, 0.9], [0.6, 0.1]]),
}


def encounter(tmp_path, kind: str, mode: str, *, enabled: bool = True, summary_out: list | None = None):
    from mjtestbed.runtime.assembly import run_scenario

    paths = ENCOUNTERS[kind]
    text = (f'name = "{kind}"\nmode = "{mode}"\n[robots]\ncount = 2\nwaypoints = 4\ninitial_paths = {list(paths)!r}\n'
            '[loop]\nshaping_iterations = 1\nsettle_periods = 0\n[render]\nsnapshot_iterations = [0]\n'
            f'[separation]\nenabled = {str(enabled).lower()}\n')
    path = tmp_path / f"{kind}.toml"
    path.write_text(text)
    scenario = scenarios.load(path)
    out = tmp_path / f"{kind}-{mode}"
    summary = run_scenario(scenario, out, progress=False, render=False, record=False)
    assert summary["status"] == "completed", summary["error"]
    positions = np.load(out / "trajectory.npz")["position"]
    closest = min(math.dist(p[0], p[1]) for p in positions)
    if summary_out is not None:
        summary_out.append(summary)
    return scenario, summary["separation"], closest


@pytest.mark.parametrize("kind", sorted(ENCOUNTERS))
def test_kinematic_encounters_keep_the_filter_distance(tmp_path, kind):
    scenario, separation, closest = encounter(tmp_path, kind, "kinematic")
    assert separation["activations"] > 0
    assert closest == pytest.approx(separation["closest_approach_m"])
    assert closest >= separation["filter_distance_m"] - 1e-9


def test_an_encounter_without_the_filter_is_said_at_the_runs_end(tmp_path):
    """The head-on paths with the filter off: the points fly through each other, and the run's end warns
    with the closest approach the trajectory shows, against separation.distance."""
    summaries = []
    scenario, separation, closest = encounter(tmp_path, "head-on", "kinematic", enabled=False, summary_out=summaries)
    assert separation["enabled"] is False and closest < scenario.separation.distance
    warned = [w for w in summaries[0]["warnings"] if w.startswith("separation:")]
    assert len(warned) == 1
    assert f"came {closest:.3f} m apart" in warned[0] and "with the separation filter off" in warned[0]
    assert f"separation.distance = {scenario.separation.distance} m" in warned[0]


@pytest.mark.parametrize("kind", sorted(ENCOUNTERS))
def test_physics_encounters_never_closer_than_the_set_distance(tmp_path, kind):
    """Lab-profile quadrotors (NMPC) on the head-on and crossing paths: the true centres keep the set
    distance, and every robot stayed within its tracking allowance of the filtered reference."""
    scenario, separation, closest = encounter(tmp_path, kind, "physics")
    assert separation["activations"] > 0
    assert closest == pytest.approx(separation["closest_approach_m"])
    assert closest >= scenario.separation.distance
    assert separation["max_tracking_error_m"] <= scenario.separation.tracking_allowance


def test_filter_on_but_never_near_flies_the_paper_bit_identically(tmp_path):
    """The paper's physics run (learning lap and 6 shaping iterations: its references stay > D apart;
    they come within 0.55 m after 1.2 s of shaping) with the filter on and off: metrics.csv and
    trajectory.npz byte for byte the same, no activation."""
    from mjtestbed.runtime.assembly import run_scenario

    short = ["loop.shaping_iterations=6", "loop.settle_periods=0", "render.snapshot_iterations=[0]"]
    outs = {}
    for enabled in (False, True):
        scenario = scenarios.load_scenario("paper", overrides=[*short, f"separation.enabled={str(enabled).lower()}"])
        outs[enabled] = tmp_path / f"on-{enabled}"
        summary = run_scenario(scenario, outs[enabled], progress=False, render=False, record=False)
        assert summary["status"] == "completed", summary["error"]
    assert summary["separation"]["activations"] == 0
    assert summary["separation"]["closest_reference_approach_m"] > summary["separation"]["activation_distance_m"]
    assert (outs[False] / "metrics.csv").read_bytes() == (outs[True] / "metrics.csv").read_bytes()
    off, on = np.load(outs[False] / "trajectory.npz"), np.load(outs[True] / "trajectory.npz")
    assert all(np.array_equal(off[k], on[k]) for k in off.files)


def test_max_offset_is_the_largest_over_the_run_not_the_last():
    """Two references meeting head-on: the reported max_offset_m is the largest |offset| any step left,
    which the pull back has shrunk again by the end."""
    sep = SeparationFilter(SETTINGS, 2)
    dt, speed = 0.02, 0.5
    now = np.array([[-1.0, 0.0], [1.0, 0.0]])
    largest = 0.0
    for _ in range(400):
        after = now + dt * speed * np.array([[1.0, 0.0], [-1.0, 0.0]]) if now[0, 0] < 1.0 else now
        sep.step(now, after, dt)
        largest = max(largest, float(np.max(np.hypot(sep.offset[:, 0], sep.offset[:, 1]))))
        now = after
    report = sep.report()
    assert largest > 0.05
    assert report["max_offset_m"] == largest
    assert float(np.max(np.hypot(sep.offset[:, 0], sep.offset[:, 1]))) < largest


def test_separation_warning_says_when_the_guarantee_did_not_hold():
    from mjtestbed.runtime.stops import separation_warning

    report = {"enabled": True, "distance_m": 0.16, "tracking_allowance_m": 0.10, "closest_approach_m": 0.28,
              "closest_approach_time": 48.7, "closest_pair": [8, 12], "max_tracking_error_m": 0.08,
              "max_tracking_error_time": 33.7, "max_tracking_error_robot": 8}
    assert separation_warning(report, 0.16) is None
    assert separation_warning({"enabled": False}, 0.16) is None  # one robot: no pair
    off = {"enabled": False, "closest_approach_m": 0.148, "closest_approach_time": 32.18, "closest_pair": [0, 1]}
    assert separation_warning(off, 0.16).startswith("separation: robots [0, 1] came 0.148 m apart at t = 32.18 s "
                                                    "with the separation filter off, closer than separation.distance = 0.16 m")
    assert separation_warning(off, 0.148) is None  # at the distance: not closer
    over = separation_warning({**report, "max_tracking_error_m": 0.24}, 0.16)
    assert "robot 8 flew 0.240 m off its reference at t = 33.70 s" in over and "tracking_allowance = 0.1" in over
    alone = separation_warning({**report, "max_tracking_error_m": 0.24, "closest_approach_m": None, "closest_pair": None},
                               0.16)
    assert alone.endswith("did not hold then (one robot: no pair; an allowance of 0.24 m would cover this flight)")
    assert separation_warning({**report, "max_tracking_error_m": 0.138}, 0.16).endswith(
        "(closest approach 0.280 m; an allowance of 0.14 m would cover this flight)")
    closer = separation_warning({**report, "max_tracking_error_m": 0.24, "closest_approach_m": 0.15}, 0.16)
    assert closer.startswith("separation: robots [8, 12] came 0.150 m apart at t = 48.70 s")


def plain_project(w: np.ndarray, normals: np.ndarray, bounds: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """The nearest velocity to w (2,) within normals[k].v >= bounds[k], by enumerating its candidates
    in numpy (w, each line's projection, each pair of lines' crossing): the plain formulation the
    compiled separation._project is held to."""
    candidates = [w]
    for a, b in zip(normals, bounds):
        candidates.append(w + max(0.0, b - a @ w) * a)
    for k in range(len(normals)):
        for m in range(k + 1, len(normals)):
            A = np.stack([normals[k], normals[m]])
            if abs(np.linalg.det(A)) > 1e-9:
                candidates.append(np.linalg.solve(A, np.array([bounds[k], bounds[m]])))
    best, best_cost, best_violation = w, math.inf, math.inf
    for v in candidates:
        violation = float(np.max(bounds - normals @ v, initial=0.0))
        cost = float(np.sum((v - w) ** 2))
        if (violation <= 1e-12 and (best_violation > 1e-12 or cost < best_cost)) or \
                (best_violation > 1e-12 and violation < best_violation):
            best, best_cost, best_violation = v, cost, violation
    return best, normals @ best <= bounds + 1e-9


def plain_law(s, offset, now, after, dt):
    """The filter's law for one step in numpy, robot by robot: (v, w, u, active pairs {(i, j)}, changed
    robots) as the module docstring states it."""
    u = (after - now) / dt
    w = u.copy()
    for i, o in enumerate(offset):
        lag = math.hypot(*o)
        if lag > 0:
            w[i] -= min(s.recovery_gain * lag, s.recovery_speed) / lag * o
    v, p, d_f2 = w.copy(), now + offset, s.filter_distance**2
    pairs, changed = set(), set()
    for i in range(len(p)):
        others = [j for j in range(len(p)) if j != i and np.sum((p[i] - p[j]) ** 2) < s.activation_distance**2]
        if not others:
            continue
        rel = p[i] - p[others]
        dist2 = np.sum(rel**2, axis=1)
        norm = np.sqrt(dist2)
        normals, bounds = rel / norm[:, None], -s.rate * (dist2 - d_f2) / (4.0 * norm)
        violation = bounds - normals @ w[i]
        if not np.any(violation > 0):
            continue
        # the right-hand rule, in full head-on and fading out at 45 degrees from it
        heading = -(normals @ w[i]) / np.linalg.norm(w[i]) if np.any(w[i]) else np.zeros(len(normals))
        weight = np.clip((heading - math.cos(math.radians(45))) / (1 - math.cos(math.radians(45))), 0, None)
        nominal = w[i] + sum(weight[k] * violation[k] * np.array([normals[k, 1], -normals[k, 0]])
                             for k in np.flatnonzero(violation > 0))
        v[i], active = plain_project(nominal, normals, bounds)
        speed = math.hypot(*v[i])
        if speed > s.speed_cap:
            v[i] *= s.speed_cap / speed
        changed.add(i)
        pairs.update((min(i, j), max(i, j)) for j in np.array(others)[active])
    return v, w, u, pairs, changed


def crowded_flight(seed: int, n: int = 16, steps: int = 300):
    """Nominal references wandering at up to ~1 m/s in a 2.5 m square: (steps + 1, n, 2) m, every DT."""
    rng = np.random.default_rng(seed)
    nominal = rng.uniform(0.0, 2.5, (n, 2))
    while closest_pair(nominal)[2] < SETTINGS.filter_distance:  # a legal start
        nominal = rng.uniform(0.0, 2.5, (n, 2))
    velocity, out = rng.normal(0.0, 0.6, (n, 2)), [nominal]
    for _ in range(steps):
        velocity += rng.normal(0.0, 0.1, (n, 2))
        out.append(out[-1] + DT * velocity)
    return np.array(out)


def test_the_compiled_law_is_the_plain_one():
    """SeparationFilter.step (the compiled law) against the plain numpy formulation from the same state at
    every step of crowded flights: the same robots changed and pairs counted, velocities to rounding."""
    checked = 0
    for seed in (11, 12):
        flight = crowded_flight(seed)
        filt = SeparationFilter(SETTINGS, flight.shape[1])
        for k in range(len(flight) - 1):
            offset = filt.offset.copy()
            pairs_before, robots_before = dict(filt.pair_activations), filt.robot_activations.copy()
            current, rate = filt.step(flight[k], flight[k + 1], DT)
            v, w, u, pairs, changed = plain_law(SETTINGS, offset, flight[k], flight[k + 1], DT)
            np.testing.assert_array_equal(current, offset)
            np.testing.assert_allclose(rate, v - u, rtol=0, atol=1e-12)
            assert set(np.flatnonzero(filt.robot_activations - robots_before)) == changed
            assert {key for key, c in filt.pair_activations.items() if c != pairs_before.get(key, 0)} == pairs
            checked += len(changed)
    assert checked > 100  # the barrier acted on many robot-steps


def test_the_prediction_is_what_the_filter_then_does():
    """SeparationFilter.predict over a horizon sampled every control period equals the filter stepped
    over the same nominal points, to the bit: offsets at each sample and the rate leaving it."""
    flight = crowded_flight(13, steps=120)
    filt = SeparationFilter(SETTINGS, flight.shape[1])
    for k in range(40):  # into the crowd: some offsets, some holds
        filt.step(flight[k], flight[k + 1], DT)
    horizon = flight[40:81]  # 41 samples, 0.8 s
    times = np.arange(len(horizon)) * DT
    offsets, rates = filt.predict(horizon.transpose(1, 0, 2), times, filt.offset)
    moved = 0
    for k in range(len(horizon) - 1):
        offset, rate = filt.step(horizon[k], horizon[k + 1], times[k + 1] - times[k])
        assert offsets[:, k].tobytes() == offset.tobytes() and rates[:, k].tobytes() == rate.tobytes(), k
        moved += int(np.any(rate != 0))
    assert offsets[:, -1].tobytes() == filt.offset.tobytes()
    assert moved > 10


def test_a_coarse_prediction_keeps_the_barrier():
    """A head-on pair predicted over samples 0.25 s apart (rate dt = 2.5: one step per sample would let
    the barrier overshoot): the predicted references keep the filter distance, and they pass."""
    s = SETTINGS
    times = np.arange(25) * 0.25
    nominal = np.stack([np.stack([-2.0 + times, 0.0 * times], axis=1), np.stack([2.0 - times, 0.0 * times], axis=1)])
    offsets, rates = SeparationFilter(s, 2).predict(nominal, times, np.zeros((2, 2)))
    predicted = nominal + offsets
    distances = np.linalg.norm(predicted[0] - predicted[1], axis=1)
    assert distances.min() >= s.filter_distance - 1e-9
    assert predicted[0, -1, 0] > 1.0 and predicted[1, -1, 0] < -1.0  # no deadlock
    assert np.abs(rates).max() > 0.1
