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


def encounter(tmp_path, kind: str, mode: str):
    from mjtestbed.runtime.assembly import run_scenario

    paths = ENCOUNTERS[kind]
    text = (f'name = "{kind}"\nmode = "{mode}"\n[robots]\ncount = 2\nwaypoints = 4\ninitial_paths = {list(paths)!r}\n'
            '[loop]\nshaping_iterations = 1\nsettle_periods = 0\n[render]\nsnapshot_iterations = [0]\n'
            '[separation]\nenabled = true\n')
    path = tmp_path / f"{kind}.toml"
    path.write_text(text)
    scenario = scenarios.load(path)
    out = tmp_path / f"{kind}-{mode}"
    summary = run_scenario(scenario, out, progress=False, render=False, record=False)
    assert summary["status"] == "completed", summary["error"]
    positions = np.load(out / "trajectory.npz")["position"]
    closest = min(math.dist(p[0], p[1]) for p in positions)
    return scenario, summary["separation"], closest


@pytest.mark.parametrize("kind", sorted(ENCOUNTERS))
def test_kinematic_encounters_keep_the_filter_distance(tmp_path, kind):
    scenario, separation, closest = encounter(tmp_path, kind, "kinematic")
    assert separation["activations"] > 0
    assert closest == pytest.approx(separation["closest_approach_m"])
    assert closest >= separation["filter_distance_m"] - 1e-9


@pytest.mark.parametrize("kind", sorted(ENCOUNTERS))
def test_physics_encounters_never_closer_than_the_set_distance(tmp_path, kind):
    """Lab-profile quadrotors (NMPC) on the head-on and crossing paths: the true centres keep the set
    distance, and every robot stayed within its tracking allowance of the filtered reference."""
    scenario, separation, closest = encounter(tmp_path, kind, "physics")
    assert separation["activations"] > 0
    assert closest == pytest.approx(separation["closest_approach_m"])
    assert closest >= scenario.separation.distance
    assert separation["max_tracking_error_m"] <= scenario.separation.tracking_allowance


@pytest.mark.parametrize("offset", [[-0.3, 0.1], [0.02, -0.05]])
def test_predicted_offset_is_the_pull_back_law_integrated(offset):
    """The horizon's offset against a plain Euler integration of |o|' = -min(k |o|, v_rec) (both regimes:
    the capped speed above |o| = v_rec / k = 0.1 m, the exponential below)."""
    from mjtestbed.flight.separation import predicted_offsets

    k, v = 2.0, 0.2
    times = np.linspace(0.0, 1.6, 9)
    predicted = predicted_offsets(np.array([offset]), times, k, v)[0][0]
    dt, x, plain = 1e-5, np.array(offset, dtype=float), []
    for step in range(int(round(1.6 / dt)) + 1):
        if step % int(round(0.2 / dt)) == 0:
            plain.append(x.copy())
        n = math.hypot(*x)
        x = x - dt * min(k * n, v) * x / n
    np.testing.assert_allclose(predicted, plain, atol=1e-5)


def test_filter_on_but_never_near_flies_the_paper_bit_identically(tmp_path):
    """The paper's physics run (learning lap and 20 shaping iterations: its robots stay > D apart) with
    the filter on and off: metrics.csv and trajectory.npz byte for byte the same, no activation."""
    from mjtestbed.runtime.assembly import run_scenario

    short = ["loop.shaping_iterations=20", "loop.settle_periods=0", "render.snapshot_iterations=[0]"]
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


def test_predicted_hold_is_its_fading_rate_integrated():
    """The hold's displacement over the horizon against a fine trapezoidal integral of its rate
    held e^(-t / T); the rate at t = 0 is the hold itself (the reference stays continuous)."""
    from mjtestbed.flight.separation import HOLD_TIME, predicted_hold

    held = np.array([-0.6, 0.25])
    times = np.linspace(0.0, 0.8, 11)
    shift, rate = predicted_hold(held, times)
    np.testing.assert_array_equal(rate[0], held)
    fine = np.linspace(0.0, 0.8, 80001)
    fine_rate = np.exp(-fine / HOLD_TIME)[:, None] * held
    integral = np.concatenate([[np.zeros(2)], np.cumsum(0.5 * (fine_rate[1:] + fine_rate[:-1]) * np.diff(fine)[:, None],
                                                        axis=0)])
    np.testing.assert_allclose(shift, integral[::8000], atol=1e-9)
    np.testing.assert_allclose(rate, np.exp(-times / HOLD_TIME)[:, None] * held, rtol=1e-15)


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
    assert separation_warning(report) is None
    assert separation_warning({"enabled": False}) is None
    over = separation_warning({**report, "max_tracking_error_m": 0.24})
    assert "robot 8 flew 0.240 m off its reference at t = 33.70 s" in over and "tracking_allowance = 0.1" in over
    alone = separation_warning({**report, "max_tracking_error_m": 0.24, "closest_approach_m": None, "closest_pair": None})
    assert alone.endswith("did not hold then (one robot: no pair)")
    closer = separation_warning({**report, "max_tracking_error_m": 0.24, "closest_approach_m": 0.15})
    assert closer.startswith("separation: robots [8, 12] came 0.150 m apart at t = 48.70 s")


def plain_predicted_offset(offset, times, gain, speed):
    """One robot's pull back predicted over ``times`` (H,): (H, 2) offset and rate, in plain scalar steps
    (the one-robot formulation the batched separation.predicted_offsets is held to, bit for bit)."""
    times = np.asarray(times, dtype=float)
    lag = float(np.hypot(*offset))
    radius = np.zeros_like(times)
    shrink = np.zeros_like(times)  # d|o|/dt
    if lag > 0:
        knee = speed / gain  # below it the pull back is k |o|, above it the cap
        t1 = max(lag - knee, 0.0) / speed if speed > 0 else np.inf
        linear = times < t1
        radius[linear] = lag - speed * times[linear]
        shrink[linear] = -speed
        decay = min(lag, knee) * np.exp(-gain * (times[~linear] - (t1 if np.isfinite(t1) else 0.0)))
        radius[~linear] = decay
        shrink[~linear] = -gain * decay
    direction = offset / lag if lag > 0 else np.zeros(2)
    return radius[:, None] * direction, shrink[:, None] * direction


def test_predicted_offsets_are_each_rows_own_to_the_bit():
    """The batched prediction (the physics fleet's, one call for every moved robot) equals the plain
    one-robot formulation row by row exactly: both regimes, a row starting below the knee, a row without
    offset, and no cap."""
    from mjtestbed.flight.separation import predicted_offsets

    rng = np.random.default_rng(3)
    offsets = np.concatenate([rng.normal(0.0, 0.2, (12, 2)), [[0.0, 0.0], [1e-7, 0.0], [0.03, -0.01]]])
    times = np.arange(21) * 0.08
    for k, v in [(2.0, 0.2), (3.0, 0.05), (1.0, 0.0)]:
        now, rate = predicted_offsets(offsets, times, k, v)
        for r, offset in enumerate(offsets):
            one_now, one_rate = plain_predicted_offset(offset, times, k, v)
            assert now[r].tobytes() == one_now.tobytes() and rate[r].tobytes() == one_rate.tobytes(), (k, v, r)


class PlainFilter(SeparationFilter):
    """SeparationFilter.step in its plain numpy formulation, every robot with a near neighbour worked out
    on its own (no screen): the reference the compiled step (its kernels and slack screen) is held to."""

    def step(self, now, after, dt):
        from mjtestbed.flight.separation import _project

        s = self.settings
        n = len(now)
        u = (after - now) / dt
        offset = self.offset
        p = now + offset
        w = u.copy()
        lag = np.hypot(offset[:, 0], offset[:, 1])
        pulled = lag > 0
        if pulled.any():
            pull = np.minimum(s.recovery_gain * lag[pulled], s.recovery_speed) / lag[pulled]
            w[pulled] -= pull[:, None] * offset[pulled]
        v = w.copy()
        d_f2 = s.filter_distance**2
        if n > 1:
            diff = p[:, None, :] - p[None, :, :]
            dist2 = np.sum(diff**2, axis=-1)
            np.fill_diagonal(dist2, np.inf)
            near = dist2 < s.activation_distance**2
            changed, pairs = False, set()
            for i in np.flatnonzero(near.any(axis=1)):
                others = np.flatnonzero(near[i])
                rel = diff[i, others]
                norm = np.sqrt(dist2[i, others])
                normals = rel / norm[:, None]
                bounds = -s.rate * (dist2[i, others] - d_f2) / (4.0 * norm)
                violation = bounds - normals @ w[i]
                if not np.any(violation > 0):
                    continue
                nominal = w[i].copy()
                for k in np.flatnonzero(violation > 0):
                    a = normals[k]
                    nominal += violation[k] * np.array([a[1], -a[0]])
                v[i], active = _project(nominal, normals, bounds)
                speed = float(np.hypot(*v[i]))
                if speed > s.speed_cap:
                    v[i] *= s.speed_cap / speed
                changed = True
                self.robot_activations[i] += 1
                pairs.update((int(min(i, j)), int(max(i, j))) for j in others[active])
            for key in pairs:
                self.pair_activations[key] = self.pair_activations.get(key, 0) + 1
            self.activations += int(changed)
        rate = v - u
        held = v - w
        current = offset.copy()
        self.offset = current + dt * rate
        small = (np.hypot(self.offset[:, 0], self.offset[:, 1]) < 1e-6) & np.all(v == w, axis=1)
        self.offset[small] = 0.0
        self.max_offset = max(self.max_offset, float(np.max(np.hypot(self.offset[:, 0], self.offset[:, 1]), initial=0.0)))
        return current, rate, held


@pytest.mark.parametrize("n", [1, 3, 16])
def test_the_compiled_step_is_the_plain_formulation_to_the_bit(n):
    """SeparationFilter.step (its compiled nominal velocities, pair table, slack screen and offset advance)
    against PlainFilter over crowded random flights that activate the barrier: every period's offset,
    rate and hold, the offsets carried, the counters and the largest offset, to the bit."""
    def fly(kind):
        rng = np.random.default_rng(11 + n)
        side = 2.5 * math.sqrt(n / 16) if n > 3 else 0.5
        nominal = rng.uniform(0.0, side, (n, 2))
        while n > 1 and closest_pair(nominal)[2] < SETTINGS.filter_distance:  # a legal start
            nominal = rng.uniform(0.0, side, (n, 2))
        filt, out = kind(SETTINGS, n), []
        velocity = rng.normal(0.0, 0.6, (n, 2))
        for _ in range(300):
            velocity += rng.normal(0.0, 0.1, (n, 2))
            after = nominal + DT * velocity
            out.append(np.concatenate([*filt.step(nominal, after, DT), filt.offset]))
            nominal = after
        return np.array(out), filt

    compiled, filt = fly(SeparationFilter)
    plain, plain_filt = fly(PlainFilter)
    assert compiled.tobytes() == plain.tobytes()
    assert filt.report() == plain_filt.report()
    if n > 1:
        assert filt.activations > 20
        assert np.count_nonzero(compiled[:, 3 * n:]) > 0 and np.count_nonzero(compiled[:, 3 * n:] == 0) > 0


def test_the_slack_screen_flags_every_breaking_robot_and_passes_the_clearly_slack_ones():
    """The slack screen of separation._nominal_kernel against the half-constraints worked out one pair at
    a time: a robot with a near pair its nominal velocity breaks is flagged, one keeping every constraint
    with room is not."""
    from mjtestbed.flight.separation import _compiled

    rng = np.random.default_rng(4)
    d_f2, rate, D2 = SETTINGS.filter_distance**2, SETTINGS.rate, SETTINGS.activation_distance**2
    skipped = 0
    for _ in range(200):
        p, w = rng.uniform(0.0, 1.5, (8, 2)), rng.normal(0.0, 0.8, (8, 2))
        # no offset: w is the path's velocity (after - now) / dt, and the references are `now`
        u, nominal = np.empty((8, 2)), np.empty((8, 2))
        diff, dist2, near, flags = np.empty((8, 8, 2)), np.empty((8, 8)), np.empty((8, 8), bool), np.empty(8, bool)
        _compiled("_nominal_kernel")(p, p + w, 1.0, np.zeros((8, 2)), SETTINGS.recovery_gain, SETTINGS.recovery_speed,
                                     D2, rate, d_f2, u, nominal, diff, dist2, near, flags)
        w = nominal
        flagged = set(np.flatnonzero(flags).tolist())
        for i in range(8):
            worst = max(((-rate * (dist2[i, j] - d_f2) / 4 - diff[i, j] @ w[i]) / math.sqrt(dist2[i, j])
                         for j in np.flatnonzero(near[i])), default=-math.inf)
            if worst > 0:
                assert i in flagged
            elif worst < -1e-9:
                assert i not in flagged
                skipped += near[i].any()
    assert skipped > 100  # near robots the exact test is spared
