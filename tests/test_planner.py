"""The planner's one LP build for all robots and the monitored truth."""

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
