"""The paper's claims (Section IV) on scenarios/paper.toml in kinematic mode: the paper's own simulation."""

import json

import numpy as np
import pytest
from paper_claims import check_learning, check_shaping

from mjtestbed import scenario as scenarios
from mjtestbed.rundir import read_metrics
from mjtestbed.runtime.assembly import run_scenario


@pytest.mark.slow
def test_run_completes_and_writes_the_run_directory(kinematic_paper_run):
    out, summary = kinematic_paper_run
    assert summary["status"] == "completed", summary["error"]
    on_disk = json.loads((out / "summary.json").read_text())
    assert on_disk["status"] == "completed" and on_disk["mode"] == "kinematic"
    assert on_disk["iterations"]["learning"] > 0 and on_disk["iterations"]["shaping"] > 1130
    paths = np.load(out / "paths.npz")
    assert paths["waypoints"].shape[1:] == (2, 44, 2) and {0, 20, 1130} <= set(paths["iteration"].tolist())
    assert paths["poi"].shape == (52, 2) and paths["accumulation"].shape == (len(paths["iteration"]), 52)
    trajectory = np.load(out / "trajectory.npz")
    assert trajectory["position"].shape[1:] == (2, 3) and len(trajectory["time"]) > 1000
    assert len(list((out / "figures").glob("fig*.png"))) == len(list((out / "figures").glob("fig*.pdf"))) == 8
    snapshots = sorted(p.name for p in (out / "snapshots").glob("*.png"))
    assert snapshots == sorted(f"shaping_iter_{k:04d}_{c}.png" for k in (0, 20, 1130) for c in ("top", "perspective"))
    assert np.all(read_metrics(out)["tracking_error"] == 0.0)  # kinematic robots are exactly on their reference


@pytest.mark.slow
def test_fig12_snapshots_show_the_paths_moving(kinematic_paper_run):
    from PIL import Image

    out, _ = kinematic_paper_run
    first, last = (np.asarray(Image.open(out / "snapshots" / f"shaping_iter_{k:04d}_top.png")).astype(int)
                   for k in (0, 1130))
    assert first.shape == last.shape
    changed = np.any(np.abs(first - last) > 24, axis=-1).mean()
    # the paths moved (iteration 1130 is not iteration 0), but the floor and the arena did not
    assert 0.01 < changed < 0.5, changed


@pytest.mark.slow
def test_learning_phase_claims(kinematic_paper_run):
    check_learning(kinematic_paper_run[0])


@pytest.mark.slow
def test_path_shaping_claims(kinematic_paper_run):
    check_shaping(kinematic_paper_run[0])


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
