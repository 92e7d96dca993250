"""The planner's one LP build for all robots and the monitored truth."""

import math

import numpy as np
import pytest

from mjtestbed import scenario as scenarios
from mjtestbed.planning.field import grid_centres, points_of_interest
from mjtestbed.runtime.loop import build_planner, true_field


def test_monitored_truth_equals_a_separate_lp_on_the_true_points_of_interest():
    scenario = scenarios.load(scenarios.default_path(), overrides=["mode=kinematic"])
    field = true_field(scenario)
    planner = build_planner(scenario, field.basis)
    planner.estimator.estimates[:] = field.a * np.linspace(0.8, 1.2, field.basis.size)  # not the truth
    slot = planner.add_monitored_field(field.a)
    candidates = grid_centres(scenario.planner.poi_grid)
    poi, phi = points_of_interest(candidates, field(candidates))
    reference_lp = planner.new_speed_lp()
    for _ in range(5):
        paths = [p.copy() for p in planner.paths]
        positions = np.stack([p[0] for p in paths])
        step = planner.step(positions, shaping=True)
        truth = step.monitored[slot]
        reference = reference_lp.solve(paths, poi, phi)  # only the true points of interest, its own build
        assert truth.margin == pytest.approx(reference.margin, abs=1e-9)
        # (the speeds need not agree: where a robot's segments are not critical the optimum is not unique)
        assert all(np.isnan(g).all() for g in truth.margin_gradients)  # not asked for
        for r, profile in enumerate(step.profiles):  # the robots' fields do carry their gradients
            assert np.all(np.isfinite(profile.margin_gradients[r]))
            separate = planner.new_speed_lp().solve(paths, planner.poi_candidates, planner.phi_of_interest(step.estimates[r]))
            assert profile.margin == pytest.approx(separate.margin, abs=1e-9)
    assert not planner.step(positions, shaping=False).monitored  # no LP while learning


def test_robots_whose_estimates_nearly_agree_share_one_simplex_solve_and_get_their_own_optimum():
    # After consensus the estimates agree to a small share: one simplex run serves every robot's
    # LP (its basis stays optimal for each estimate), and each robot's answer is still the optimum
    # of its own whole-fleet LP, held against a cold solve of that LP alone.
    from mjtestbed.planning.speed_lp import solve_speed_lp

    scenario = scenarios.load(scenarios.default_path(), overrides=["mode=kinematic", "robots.count=4"])
    field = true_field(scenario)
    planner = build_planner(scenario, field.basis)
    rng = np.random.default_rng(0)
    planner.estimator.estimates[:] = field.a * (1.0 + 1e-6 * rng.standard_normal(planner.estimator.estimates.shape))
    planner.add_monitored_field(field.a)
    s = planner.settings
    kw = dict(rho=s.rho, consumption_rate=s.consumption_rate, v_min=s.v_min, v_max=s.v_max)
    shared = 0
    for _ in range(3):
        paths = [p.copy() for p in planner.paths]
        step = planner.step(np.stack([p[0] for p in paths]), shaping=True)
        for r, profile in enumerate(step.profiles):
            cold = solve_speed_lp(paths, planner.poi_candidates, planner.phi_of_interest(step.estimates[r]), **kw)
            # profile.margin is the margin of the speeds it returns (not s* read back), so this also
            # says those speeds are optimal; they need not be the cold solve's: these zig-zag LPs are
            # degenerate (tests/test_speed_lp.py compares speeds and dS/dp where the optimum is unique)
            assert profile.margin == pytest.approx(cold.margin, rel=1e-10)
            assert np.all(np.isfinite(profile.margin_gradients[r]))
            shared += profile.basis_of != r
    assert shared >= 6  # robots 1-3 at each of the 3 steps, at least most of the time


def test_planner_step_bench_runs_beyond_the_scenario_bound_on_robots():
    # `mjtestbed bench planner` times N = 32 although robots.count is validated to 1..16
    from mjtestbed.bench.planning import _bench_scenario, planner_step_ms

    assert _bench_scenario(17, 10, 20).robots.count == 17
    ms = planner_step_ms(17, n_waypoints=10, iterations=1)
    assert np.isfinite(ms) and ms > 0


def test_a_robot_without_a_speed_lp_holds_its_path_while_robots_of_other_waypoint_counts_move():
    # the fleet's stacked law with paths of different lengths (the per-robot branches of
    # fleet_centroids, neighbour_cost and the b-terms), and a robot without a point of interest:
    # its gate stays down and its gate state untouched, its waypoints do not move
    from mjtestbed.planning.planner import Planner

    scenario = scenarios.load(scenarios.default_path(), overrides=["mode=kinematic"])
    field = true_field(scenario)
    built = build_planner(scenario, field.basis)
    paths = [built.paths[0], built.paths[1][::2].copy()]
    planner = Planner(built.settings, field.basis, paths, built.poi_candidates, adaptation=built.estimator.gains)
    planner.estimator.estimates[0] = field.a
    planner.estimator.estimates[1] = 0.0  # knows no point of interest: no LP, no margin gradient
    planner.gate.open[len(paths[0]) :: 3] = False  # some of robot 1's gates down since t = 0
    state = planner.gate.open.copy(), planner.gate.switched_up.copy()
    before = [p.copy() for p in planner.paths]
    step = planner.step(np.stack([p[0] for p in before]), shaping=True)  # (consensus then shares the estimate)
    assert step.lp_failures == 1 and step.profiles[1] is None
    assert np.array_equal(planner.paths[1], before[1]) and not step.gates[1].any()
    assert not np.array_equal(planner.paths[0], before[0]) and step.gates[0].any()
    tail = slice(len(paths[0]), None)
    assert np.array_equal(planner.gate.open[tail], state[0][tail])
    assert np.array_equal(planner.gate.switched_up[tail], state[1][tail])
    assert [len(g) for g in step.gates] == [len(p) for p in paths] == [len(n) for n in step.gradient_norms]


def test_paths_held_still_keep_their_voronoi_moments():
    # the learning phase (and gated paths) hold the waypoints: the step reuses the last moments,
    # which are those a fresh computation gives
    from mjtestbed.planning.coverage import basis_moments

    scenario = scenarios.load(scenarios.default_path(), overrides=["mode=kinematic"])
    field = true_field(scenario)
    planner = build_planner(scenario, field.basis)
    positions = np.stack([p[0] for p in planner.paths])
    first = planner.step(positions, shaping=False).moments
    second = planner.step(positions, shaping=False).moments
    assert second is first
    fresh = basis_moments(planner.grid, np.concatenate(planner.paths), sensing_weight=planner.settings.sensing_weight)
    for name in ("labels", "mass", "first", "second_about"):
        assert np.array_equal(getattr(second, name), getattr(fresh, name))
    planner.estimator.estimates[:] = field.a
    moved = planner.step(positions, shaping=True).moments  # the first shaping step starts from the same waypoints
    assert moved is first
    assert planner.step(positions, shaping=True).moments is not first  # which it moved


def test_measurements_near_a_truncation_circle_are_not_learnt_from_in_learning_or_relearning():
    """With a truncation band, a robot whose believed position is within it of a truncation circle
    adds nothing to Lambda_r, lambda_r; the others add exactly what they add without a band (learning
    and re-learning alike); the left-out samples are counted."""
    scenario = scenarios.load(scenarios.default_path(), overrides=["mode=kinematic"])
    field = true_field(scenario)
    basis = field.basis
    centre = basis.centres[12]
    positions = np.array([centre + [basis.rho_trunc + 2e-4, 0.0],  # 0.2 mm of env units outside the circle
                          centre + [0.05, 0.05]])  # well inside, far from every circle
    assert basis.near_truncation(positions, 1e-3).tolist() == [True, False]
    phi = field(positions)
    for relearn in (False, True):
        planners = []
        for band in (0.0, 1e-3):
            planner = build_planner(scenario, basis)
            planner.truncation_band = band
            if relearn:  # a detected change has turned both robots' weights back on
                planner.relearning.until[:] = 1e9
            planner.observe(positions, phi, 0.02, learning=not relearn, time=1.0)
            planners.append(planner)
        plain, banded = (p.estimator for p in planners)
        assert np.any(plain.information[0]) and np.any(plain.measurements[0])
        assert not np.any(banded.information[0]) and not np.any(banded.measurements[0])
        np.testing.assert_array_equal(banded.information[1], plain.information[1])
        np.testing.assert_array_equal(banded.measurements[1], plain.measurements[1])
        assert (planners[0].ambiguous_samples, planners[1].ambiguous_samples) == (0, 1)


def test_the_truncation_band_is_the_guard_in_position_fix_stds_of_a_physics_flight_on_estimates():
    from mjtestbed.runtime.loop import truncation_band

    def band(*overrides):
        return truncation_band(scenarios.load_scenario("swarm16", overrides=list(overrides)))

    # lab: 0.5 mm mocap fix; outdoor: GNSS, 14 mm of drift and 5 mm of white noise, 14.9 mm in all
    # (mjtestbed/profiles.py); swarm16 is 4 m per unit
    assert band() == pytest.approx(2.0 * 0.0005 / 4.0, rel=1e-12)
    assert band("flight.profile=outdoor", "adaptation.truncation_guard=1.5") == pytest.approx(
        1.5 * math.hypot(0.014, 0.005) / 4.0)
    assert band("flight.profile=outdoor", "flight.gnss_drift_std=0") == pytest.approx(2.0 * 0.005 / 4.0)
    assert band("flight.profile=ideal") == 0.0  # flies on the true state
    assert band("mode=kinematic") == 0.0
    assert band("adaptation.truncation_guard=0") == 0.0
