"""The Python front door's run: bad input raises before anything is written; a result reads back."""

import json

import pytest

import mjtestbed
from mjtestbed.errors import RunDirectoryError, ScenarioError

SHORT = ["mode=kinematic", "loop.learning_laps=0.2", "loop.shaping_iterations=3", "loop.settle_periods=0"]


def test_bad_input_raises_one_error_and_writes_nothing(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ScenarioError, match="no_such_scenario"):
        mjtestbed.run("no_such_scenario")
    with pytest.raises(ScenarioError, match="loop.outer_hz"):
        mjtestbed.run("paper", overrides=["loop.outer_hz=-1"])
    taken = tmp_path / "taken"
    taken.mkdir()
    (taken / "summary.json").write_text("{}")
    with pytest.raises(RunDirectoryError):
        mjtestbed.run("paper", taken, overrides=SHORT)
    assert sorted(p.name for p in tmp_path.iterdir()) == ["taken"]  # no runs/ folder claimed


def test_result_holds_the_run_directory_and_its_metrics(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    result = mjtestbed.run("paper", overrides=SHORT, render=False, record=False)
    assert result.status == "completed" and result.run_dir.parts[0] == "runs"  # claimed under ./runs
    on_disk = json.loads((result.run_dir / "summary.json").read_text())
    assert set(on_disk["final"]) == set(result.final)
    for name, value in on_disk["final"].items():  # NaN (a metric not defined yet) equals NaN here
        assert value == pytest.approx(result.final[name], nan_ok=True), name
    assert result.metrics["stability_margin"][-1] == pytest.approx(result.final["stability_margin"])
    iterations = result.summary["iterations"]
    assert len(result.metrics["iteration"]) == iterations["learning"] + iterations["shaping"]
