"""The swarm scenarios (scenarios/swarm16.toml, swarm32.toml): 16 quadrotors complete the paper's claims in
both modes with the separation filter on, and never come closer than the set distance."""

from __future__ import annotations

import numpy as np
import pytest
from paper_claims import check_learning, check_shaping

from mjtestbed import scenario as scenarios
from mjtestbed.flight.separation import closest_pair
from mjtestbed.rundir import read_metrics
from mjtestbed.runtime.assembly import run_scenario


def run(tmp_path, name, overrides):
    scenario = scenarios.load_scenario(name, overrides=overrides)
    out = tmp_path / name
    return scenario, out, run_scenario(scenario, out, progress=False, render=False, record=False)


def closest_in_trajectory(out) -> float:
    """The closest two true positions over trajectory.npz, every control period."""
    positions = np.load(out / "trajectory.npz")["position"]
    return min(closest_pair(p)[2] for p in positions)


def assert_separated(scenario, out, summary):
    separation = summary["separation"]
    assert separation["enabled"] and separation["distance_m"] == scenario.separation.distance
    assert separation["closest_approach_m"] >= scenario.separation.distance
    assert separation["closest_approach_m"] == pytest.approx(closest_in_trajectory(out))


@pytest.mark.slow
def test_swarm16_kinematic_completes_the_paper_claims_and_keeps_apart(tmp_path):
    """The whole kinematic run (shaping to convergence, three periods of settling): every claim of
    tests/paper_claims.py, the points never closer than the filter distance, the filter at work."""
    scenario, out, summary = run(tmp_path, "swarm16", ["mode=kinematic", "render.snapshot_iterations=[0]"])
    assert summary["status"] == "completed", summary["error"]
    check_learning(out)
    check_shaping(out)
    assert_separated(scenario, out, summary)
    # kinematic robots are their references: the filter's own distance holds for them
    assert summary["separation"]["closest_approach_m"] >= scenario.separation.distance + \
        2 * scenario.separation.tracking_allowance - 1e-9
    assert summary["separation"]["activations"] > 0
    # what keeping them apart costs over whole laps: with the right-hand rule on every broken constraint the
    # references swerved around each other (offsets up to 0.51 m) and the settled flown margin fell to 39.0 of
    # S = 83.6; with the rule for head-on pairs only, 66.7 (0.21 m) on the machine of README's figures
    final = summary["final"]
    assert final["flown_margin_settled"] >= 0.6 * final["stability_margin"] > 0
    assert summary["separation"]["max_offset_m"] < 0.3


@pytest.mark.slow
def test_swarm16_physics_learns_shapes_and_never_collides(tmp_path):
    """16 lab-profile quadrotors (NMPC): learning and shaping claims to convergence (no settling: at N = 16
    physics costs ~10x the paper's run per second of flight), never closer than the set distance."""
    scenario, out, summary = run(tmp_path, "swarm16", ["render.snapshot_iterations=[0]", "loop.settle_periods=0"])
    assert summary["status"] == "completed", summary["error"]
    check_learning(out)
    check_shaping(out, settled=False)
    assert_separated(scenario, out, summary)


def test_the_swarm_scenarios_keep_the_papers_speeds_in_metres():
    """world.scale maps the speed bounds to the paper's 0.1 ... 1.0 m/s, the references' acceleration limit to
    the same 1 m/s^2, and the footprint to its 0.24 m."""
    paper = scenarios.load_scenario("paper")
    for name, count in (("swarm16", 16), ("swarm32", 32)):
        swarm = scenarios.load_scenario(name)
        assert swarm.robots.count == count and swarm.separation.enabled
        for key in ("v_min", "v_max", "accel_max"):
            assert getattr(swarm.speeds, key) * swarm.world.scale == pytest.approx(
                getattr(paper.speeds, key) * paper.world.scale)
        assert swarm.sensor.rho * swarm.world.scale == pytest.approx(paper.sensor.rho * paper.world.scale)


def straddles(out, basis, scale: float, band: float, until: float) -> tuple[int, int, int]:
    """Robot-samples of trajectory.npz up to ``until`` s whose true and believed positions lie on two
    sides of a truncation circle (K at the one and phi at the other disagree by a jump): how many; how
    many of them were believed within ``band`` of their position (so within ``band`` of the circle
    between them); how many of those the guard's test (Basis.near_truncation) holds near a circle."""
    trajectory = np.load(out / "trajectory.npz")
    rows = trajectory["time"] <= until + 1e-9
    true, believed = (trajectory[key][rows][..., :2] / scale for key in ("position", "estimate"))
    inside = [np.linalg.norm(q[..., None, :] - basis.centres, axis=-1) <= basis.rho_trunc for q in (true, believed)]
    straddling = np.any(inside[0] != inside[1], axis=-1)
    close = straddling & (np.linalg.norm(believed - true, axis=-1) < band)
    return (int(np.count_nonzero(straddling)), int(np.count_nonzero(close)),
            int(np.count_nonzero(close & basis.near_truncation(believed, band))))


@pytest.mark.slow
@pytest.mark.parametrize("seed", [0, 2])
def test_swarm16_physics_learning_lap_keeps_the_papers_claims_whatever_the_positioning_noise(tmp_path, seed):
    """The learning lap on the lab profile (0.5 mm motion-capture noise): positions believed within
    adaptation.truncation_guard fix stds of a truncation circle are not learnt from, so Figs. 4-7 hold
    for every draw of the noise. Seed 2 is the draw that failed Fig. 6 without the guard (the end of
    learning at 3.1e-3 of the peak of integral_param_error for the 1e-3 asked: 8 of its samples
    straddled a circle); in the guard run's own flight the noise straddles circles too, and every such
    sample believed within the band of its true position was left out (the rare one with a larger
    error is past what the guard promises)."""
    from mjtestbed.runtime.loop import true_field

    scenario, out, summary = run(tmp_path, "swarm16", [f"seed={seed}", "loop.shaping_iterations=1", "loop.settle_periods=0"])
    assert summary["status"] == "completed", summary["error"]
    check_learning(out)
    band = summary["learning"]["truncation_band"]
    assert band == pytest.approx(scenario.adaptation.truncation_guard * 0.0005 / scenario.world.scale)
    assert summary["learning"]["ambiguous_samples"] > 0
    metrics = read_metrics(out)
    learning_end = float(np.max(metrics["time"][metrics["phase"] == "learning"]))
    straddling, close, caught = straddles(out, true_field(scenario).basis, scenario.world.scale, band, learning_end)
    assert straddling > 0 and close > 0.8 * straddling and caught == close
