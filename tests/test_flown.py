"""The flown margin, Z's peak growth, the waypoint step limit and the blended path updates.

Fast tests against independent formulations (direct counts, closed forms); the whole default runs
in both modes are checked at the end, from the session fixtures (tests/conftest.py).
"""

import numpy as np
import pytest
from flown_check import flown_margins_by_loops, horizontal_speeds

from mjtestbed.planning.informative import limit_waypoint_steps
from mjtestbed.planning.paths import PathFollower, zigzag_paths
from mjtestbed.rundir import read_metrics
from mjtestbed.runtime.flown import (
    INITIAL_CAPACITY,
    SETTLED_SPAN,
    FlownMargin,
    PeakGrowth,
    settled_windows,
    window_samples,
)


def direct_fractions(history, poi, radius, windows):
    """(N, m) fraction of each robot's last window samples of history (t, N, 2) inside radius of each point."""
    out = []
    for r, window in enumerate(windows):
        part = history[max(0, len(history) - window):, r]
        inside = np.linalg.norm(part[:, None, :] - poi[None], axis=-1) <= radius
        out.append(inside.mean(axis=0))
    return np.array(out)


def test_flown_fractions_equal_direct_counts_also_after_the_ring_wraps_and_grows():
    rng = np.random.default_rng(3)
    poi, phi = rng.uniform(0, 1, (7, 2)), rng.uniform(1, 50, 7)
    radii = (0.3, 0.2)
    tracker = FlownMargin(poi, phi, consumption_rate=100.0, radii=radii, n_robots=2, sample_dt=0.02)
    history = []
    for step in range(3 * INITIAL_CAPACITY):
        positions = rng.uniform(0, 1, (2, 2))
        tracker.sample(positions)
        history.append(positions)
        if step in (10, INITIAL_CAPACITY + 5, 3 * INITIAL_CAPACITY - 1):
            periods = np.array([0.02 * 37, 0.02 * 1500.4])  # the second window is longer than the run at first
            windows = [window_samples(t, 0.02) for t in periods]
            got = tracker.fractions(periods)
            for k, radius in enumerate(radii):
                assert got[k] == pytest.approx(direct_fractions(np.array(history), poi, radius, windows), abs=1e-12)
            expected = np.min(100.0 * direct_fractions(np.array(history), poi, radii[0], windows).sum(0) - phi)
            assert tracker.margins(periods)[0] == pytest.approx(expected, abs=1e-9)
    # a window longer than half the ring grows it; what was kept is still counted exactly
    long = np.array([0.02 * 2500, 0.02 * 5])
    windows = [window_samples(t, 0.02) for t in long]
    assert tracker.fractions(long)[0] == pytest.approx(direct_fractions(np.array(history), poi, radii[0], windows))
    assert tracker.capacity > 2 * 2500
    assert np.all(np.isnan(tracker.margins(np.array([np.nan, 3.0]))))


def test_a_window_longer_than_the_first_ring_is_whole_when_announced():
    """A replay feeds exactly a window's samples and asks once: told the window up front, the tracker
    counts all of it (a direct count); not told, the ring it starts with has already overwritten the
    first samples when the query grows it, and the window is cut to what was kept (the settled flown
    margin of the inflation study's slow flights, two 47 s laps: 4730 samples, replayed 62.7% where the
    run's column said under 5%)."""
    rng = np.random.default_rng(5)
    poi, phi = rng.uniform(0, 1, (5, 2)), rng.uniform(1, 50, 5)
    window = INITIAL_CAPACITY + 634
    history = rng.uniform(0, 1, (window, 3, 2))
    told = FlownMargin(poi, phi, consumption_rate=100.0, radii=(0.3,), n_robots=3, sample_dt=0.02, longest_window=window)
    untold = FlownMargin(poi, phi, consumption_rate=100.0, radii=(0.3,), n_robots=3, sample_dt=0.02)
    for positions in history:
        told.sample(positions)
        untold.sample(positions)
    periods = np.full(3, window * 0.02)
    expected = direct_fractions(history, poi, 0.3, [window] * 3)
    np.testing.assert_allclose(told.fractions(periods)[0], expected, rtol=0, atol=1e-12)
    assert told.capacity > 2 * window
    cut = direct_fractions(history[-(INITIAL_CAPACITY - 1):], poi, 0.3, [window] * 3)
    np.testing.assert_allclose(untold.fractions(periods)[0], cut, rtol=0, atol=1e-12)
    assert not np.allclose(cut, expected)


def test_settled_windows_are_whole_laps_of_the_settling_flown_capped_at_two_slowest_periods():
    periods = np.array([7.9, 17.5, 12.0])
    assert SETTLED_SPAN == 2
    assert np.array_equal(settled_windows(periods, 0.1), periods)  # at least one lap, from the first settling row
    assert np.array_equal(settled_windows(periods, 24.0), np.array([3, 1, 2]) * periods)
    assert np.array_equal(settled_windows(periods, 52.5), np.array([4, 2, 2]) * periods)  # 35 s: two of 17.5 s
    assert np.array_equal(settled_windows(periods, 2 * 17.5), np.array([4, 2, 2]) * periods)  # an exact fit counts


def test_one_late_lap_sinks_the_one_lap_margin_and_half_as_much_the_settled_one():
    """A robot covers its point 2 s of every 10 s lap (c 0.2 - phi = +5), until its fourth visit comes 3 s
    late (held by a neighbour): at t = 34 s the last lap's window (24 .. 34 s) holds no visit, two whole
    laps (14 .. 34 s) hold one."""
    dt, c, phi = 0.02, 100.0, np.array([15.0])
    tracker = FlownMargin(np.array([[0.0, 0.0]]), phi, consumption_rate=c, radii=(0.1,), n_robots=1, sample_dt=dt)
    lap, visits = 10.0, [(1.0, 3.0), (11.0, 13.0), (21.0, 23.0), (34.0, 36.0)]  # the fourth due at 31 s
    for k in range(int(round(34.0 / dt))):
        t = (k + 0.5) * dt
        tracker.sample(np.array([[0.0 if any(a <= t < b for a, b in visits) else 1.0, 0.0]]))
    assert tracker.margins(np.array([lap]))[0] == pytest.approx(-15.0, abs=1e-9)
    settled = settled_windows(np.array([lap]), 34.0)
    assert np.array_equal(settled, [2 * lap])
    assert tracker.margins(settled)[0] == pytest.approx(c * 2.0 / 20.0 - 15.0, abs=1e-9)  # -5
    # on time, both are the lap's own +5
    on_time = FlownMargin(np.array([[0.0, 0.0]]), phi, consumption_rate=c, radii=(0.1,), n_robots=1, sample_dt=dt)
    for k in range(int(round(34.0 / dt))):
        t = (k + 0.5) * dt
        on_time.sample(np.array([[0.0 if (t % lap) >= 1.0 and (t % lap) < 3.0 else 1.0, 0.0]]))
    assert on_time.margins(np.array([lap]))[0] == pytest.approx(5.0, abs=1e-9)
    assert on_time.margins(settled)[0] == pytest.approx(5.0, abs=1e-9)


def test_counts_that_wrap_around_the_integer_range_give_the_same_fractions():
    """The running counts are int32 and only their differences are read: counts shifted to just below
    2^31, so that the next samples wrap around to negative values, give the same fractions, exactly."""
    rng = np.random.default_rng(8)
    poi, phi = rng.uniform(0, 1, (9, 2)), rng.uniform(1, 50, 9)
    plain, wrapped = (FlownMargin(poi, phi, consumption_rate=100.0, radii=(0.3, 0.2), n_robots=3, sample_dt=0.02)
                      for _ in range(2))
    for step in range(400):
        positions = rng.uniform(0, 1, (3, 2))
        plain.sample(positions)
        wrapped.sample(positions)
        if step == 50:  # every count so far moved by the same constant: the differences are unchanged
            wrapped._sums += np.int32(2**31 - 100)
    assert wrapped._sums.min() < 0 < plain._sums.min() + 1  # the shifted counts did wrap
    periods = np.array([0.02 * 37, 0.02 * 300])
    assert wrapped.fractions(periods).tobytes() == plain.fractions(periods).tobytes()


def test_peak_growth_is_zero_for_a_periodic_sawtooth_and_the_rise_per_period_for_a_growing_one():
    dt, period = 0.02, 4.0
    t = np.arange(0, 40, dt)
    periodic, growing = PeakGrowth(dt), PeakGrowth(dt)
    assert np.isnan(periodic.growth(period))
    for time in t:
        periodic.sample(100 * ((time % period) / period))
        growing.sample(100 * ((time % period) / period) + 5 * time)
    assert periodic.growth(period) == pytest.approx(0.0, abs=1e-9)
    assert growing.growth(period) == pytest.approx(5 * period, rel=1e-6)
    assert np.isnan(periodic.growth(float("nan")))


def test_the_step_limit_scales_a_robots_whole_flow_and_only_when_needed():
    rng = np.random.default_rng(0)
    velocity = rng.normal(size=(44, 2)) * 10
    limited = limit_waypoint_steps(velocity, 0.01, 0.0125)
    steps = 0.01 * np.linalg.norm(limited, axis=1)
    assert steps.max() == pytest.approx(0.0125)
    scale = limited / velocity  # one positive gain for the whole path: the flow keeps its direction
    assert np.allclose(scale, scale[0, 0]) and 0 < scale[0, 0] < 1
    slow = velocity * 1e-3
    assert np.array_equal(limit_waypoint_steps(slow, 0.01, 0.0125), slow)


def test_a_blended_path_update_never_jumps_and_never_exceeds_the_speed_limit():
    path = zigzag_paths(1, 20)[0]
    follower = PathFollower(path, 0.5, speed_limit=0.5)
    follower.advance(1.3)
    rng = np.random.default_rng(1)
    dt, blend = 0.02, 0.1
    for _ in range(40):  # an update every 0.1 s, each waypoint moving up to 0.25 v_max * 0.1 s
        step = rng.normal(size=path.shape)
        step *= 0.0125 / np.linalg.norm(step, axis=1).max()
        target = follower.waypoints + step
        follower.set_path(target, blend=blend)
        for _ in range(5):
            before = follower.position.copy()
            follower.advance(dt)
            assert np.linalg.norm(follower.position - before) <= 0.5 * dt * (1 + 1e-12)
        assert np.allclose(follower.waypoints, target)  # the blend arrived
    # a step too large for the speed limit is blended out more slowly, never jumped
    before = follower.position.copy()
    follower.set_path(follower.waypoints + 0.2, blend=blend)
    assert np.array_equal(follower.position, before)
    travelled = 0.0
    for _ in range(100):
        start = follower.position.copy()
        follower.advance(dt)
        travelled = max(travelled, np.linalg.norm(follower.position - start))
    assert travelled <= 0.5 * dt * (1 + 1e-12)


def test_a_blend_is_sampled_ahead_where_the_point_will_be():
    path = zigzag_paths(1, 20)[0]
    follower = PathFollower(path, 0.3, speed_limit=0.5)
    follower.advance(0.7)
    follower.set_path(path + np.array([0.01, -0.005]), blend=0.1)
    predicted = follower.sample(np.array([0.04])).position[0]
    follower.advance(0.02)
    follower.advance(0.02)
    assert follower.position == pytest.approx(predicted, abs=1e-9)  # on one segment: exact


# -- the whole default runs -------------------------------------------------------------------------

def check_reference_speeds(run_dir, v_max):
    """The horizontal reference speed never exceeds v_max by more than 2% (finite differences at 50 Hz)."""
    speeds, _ = horizontal_speeds(run_dir, "reference")
    print(f"max reference speed {speeds.max():.4f} m/s (v_max {v_max} m/s)")
    assert speeds.max() <= 1.02 * v_max
    return speeds.max()


def check_flown_margin_column(run_dir):
    """The columns equal a recount by plain loops, on a spread of rows: learning, shaping, settling, last."""
    metrics = read_metrics(run_dir)
    n = len(metrics["iteration"])
    phases = metrics["phase"]
    rows = sorted({*range(0, n, n // 12), int(np.argmax(phases == "shaping")), int(np.argmax(phases == "settling")), n - 1})
    recount = flown_margins_by_loops(run_dir, rows)
    for name, values in recount.items():
        assert values == pytest.approx(metrics[name][rows], abs=1e-9, nan_ok=True), name
    return metrics


def check_bounded_z(metrics):
    """z_peak_growth: NaN outside settling, ~0 in its last period (Z's peak no longer rises)."""
    growth, phases = metrics["z_peak_growth"], metrics["phase"]
    assert np.all(np.isnan(growth[phases != "settling"]))
    settled = growth[phases == "settling"]
    peak = metrics["max_accumulation"].max()
    print(f"z_peak_growth over settling: max {np.nanmax(settled):.3f}, final {settled[-1]:.3f} (max Z {peak:.0f})")
    assert abs(settled[-1]) <= 0.01 * peak and np.nanmax(settled) <= 0.05 * peak


@pytest.mark.slow
def test_kinematic_run_flies_within_v_max_and_its_flown_margin_is_recounted(kinematic_paper_run):
    out, summary = kinematic_paper_run
    v_max = 0.5 * 2.0  # speeds.v_max * world.scale of scenarios/paper.toml, m/s
    check_reference_speeds(out, v_max)
    speeds, steps = horizontal_speeds(out, "position")
    assert np.all(speeds * steps[:, None] <= v_max * steps[:, None] * (1 + 1e-9))  # a kinematic robot never jumps
    metrics = check_flown_margin_column(out)
    final = summary["final"]
    print(f"kinematic: S {final['stability_margin']:.2f}, flown {final['flown_margin']:.2f}, "
          f"flown at rho {final['flown_margin_planning_radius']:.2f}")
    # points flying the LP speeds: at rho, the flown margin is the LP's up to the sampling of the window
    assert final["flown_margin_planning_radius"] == pytest.approx(final["stability_margin"], rel=0.1)
    assert final["flown_margin"] >= final["flown_margin_planning_radius"] > 0
    # a periodic flight: its whole laps average to one lap's margin, up to the sampling of the windows
    assert final["flown_margin_settled"] == pytest.approx(final["flown_margin"], rel=0.02)
    assert np.all(np.isnan(metrics["flown_margin_settled"][metrics["phase"] != "settling"]))
    assert np.all(np.isnan(metrics["estimation_error"]))  # no state estimator
    check_bounded_z(metrics)


@pytest.mark.slow
def test_physics_run_flies_within_v_max_and_keeps_a_positive_flown_margin(physics_paper_run, kinematic_paper_run):
    out, summary = physics_paper_run
    check_reference_speeds(out, 0.5 * 2.0)
    metrics = check_flown_margin_column(out)
    final, kinematic = summary["final"], kinematic_paper_run[1]["final"]
    print(f"physics: S {final['stability_margin']:.2f}, flown {final['flown_margin']:.2f} "
          f"(kinematic {kinematic['flown_margin']:.2f}), flown at rho {final['flown_margin_planning_radius']:.2f} "
          f"(kinematic {kinematic['flown_margin_planning_radius']:.2f})")
    assert final["flown_margin"] > 0
    check_bounded_z(metrics)


# -- measurements: noise and the estimated position ------------------------------------------------

SHORT = ["mode=kinematic", "loop.learning_laps=0.2", "loop.shaping_iterations=3", "loop.settle_periods=0",
         "render.snapshot_iterations=[0]"]


def short_run(tmp_path, name, overrides=(), fleet_factory=None):
    from mjtestbed import scenario as scenarios
    from mjtestbed.runtime.loop import Run

    scenario = scenarios.load(scenarios.default_path(), overrides=[*SHORT, *overrides])
    summary = Run(scenario, tmp_path / name, fleet_factory=fleet_factory).execute()
    assert summary["status"] == "completed", summary["error"]
    return read_metrics(tmp_path / name)


def test_measurement_noise_is_seeded_and_zero_noise_changes_nothing(tmp_path):
    exact = short_run(tmp_path, "exact")
    zero = short_run(tmp_path, "zero", ["sensor.measurement_noise=0"])
    noisy = [short_run(tmp_path, f"noisy{k}", ["sensor.measurement_noise=5", f"seed={seed}"])
             for k, seed in enumerate((0, 0, 1))]
    assert np.array_equal(exact["coef_error"], zero["coef_error"])
    assert np.array_equal(noisy[0]["coef_error"], noisy[1]["coef_error"])  # same seed, same noise
    assert not np.array_equal(noisy[0]["coef_error"], noisy[2]["coef_error"])
    assert not np.array_equal(noisy[0]["coef_error"], exact["coef_error"])
    assert np.array_equal(noisy[0]["max_accumulation"], exact["max_accumulation"])  # Z never sees the sensor


def test_robots_learn_at_their_estimated_position_and_consume_z_at_the_true_one(tmp_path):
    from mjtestbed.flight.fleet import KinematicFleet

    offset = np.array([0.02, 0.0, 0.0])  # metres: a robot that believes it is 2 cm east of where it is

    class OffsetEstimate(KinematicFleet):
        has_estimator = True

        def estimated_positions(self):
            return self.positions() + offset

    truth = short_run(tmp_path, "truth")
    believed = short_run(tmp_path, "believed", fleet_factory=OffsetEstimate)
    assert np.all(np.isnan(truth["estimation_error"]))
    assert believed["estimation_error"] == pytest.approx(0.02, rel=1e-9)
    learning = truth["phase"] == "learning"
    assert not np.allclose(truth["coef_error"][learning], believed["coef_error"][learning])
    assert np.array_equal(truth["max_accumulation"][learning], believed["max_accumulation"][learning])


def test_compiled_sample_counts_are_the_numpy_formulation():
    """FlownMargin.sample's compiled counts against the numpy formulation of one sample (robot - point
    squared distances against each squared radius, added to the previous counts), across the ring."""
    rng = np.random.default_rng(12)
    poi = rng.uniform(0.0, 1.0, (30, 2))
    flown = FlownMargin(poi, np.ones(30), consumption_rate=1.0, radii=(0.1, 0.2, 0.05), n_robots=4, sample_dt=0.02)
    plain = np.zeros((3, 4, 30), dtype=np.int64)
    for k in range(INITIAL_CAPACITY + 300):
        positions = rng.uniform(0.0, 1.0, (4, 2))
        if k % 40 == 0:
            positions[1] = poi[3] + [0.0, 0.2]  # on a boundary
        flown.sample(positions)
        dx, dy = positions[:, 0:1] - poi[:, 0], positions[:, 1:2] - poi[:, 1]
        plain = plain + ((dx * dx + dy * dy)[None] <= (np.array([0.1, 0.2, 0.05]) ** 2)[:, None, None])
        assert np.array_equal(flown._sums[flown.samples % flown.capacity], plain)
