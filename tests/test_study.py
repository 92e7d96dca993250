"""`mjtestbed study tracking`: the spec, the cache, the local and Ray backends, and what the runs show.

The physics tests share one tiny local study (NMPC at two speed scales, ~1-2 s of flight each) and
extend, resume, damage or repeat it; every case is a real MuJoCo run. Faults (a killed driver, a
second study, a dead Ray address, a code change) are in tests/test_study_faults.py.
"""

from __future__ import annotations

import json
import shutil
import sys
from pathlib import Path

import pytest
import tomllib

from mjtestbed import scenario as scenarios
from mjtestbed.cli import main
from mjtestbed.rundir import read_metrics
from mjtestbed.scenario import ScenarioError
from mjtestbed.study import (
    DEFAULT_SPEC,
    QUICK_SPEC,
    StudyError,
    StudySpec,
    Sweep,
    Wind,
    cached_state,
    case_dir,
    expand_cases,
    is_finished,
    load_spec,
    override_spec,
    run_study,
    spec_from_table,
    spec_to_toml,
)
from mjtestbed.study.spec import case_key

REPO = Path(__file__).resolve().parent.parent
# 0.1 of the learning lap at x1 is 1.8 s of flight, at x2 0.9 s; then one shaping iteration
# warmup 1 s: the x2 case's references take 1 s to reach its learning speed from rest (1 m/s at 1 m/s^2)
TINY = StudySpec(name="tiny", overrides=("loop.learning_laps=0.2", "loop.shaping_iterations=1", "loop.settle_periods=0"),
                 warmup=1.0,
                 sweep=Sweep(speed_scale=(1.0, 2.0), wind=(Wind(),), controller=("nmpc",), horizon=(10,), inflation=(0.0,)))


# -- the spec (no flight) --------------------------------------------------------------------------------

@pytest.mark.parametrize("table, field", [
    ({"sweep": {"inflation": [0.0, 1.5]}}, "sweep.inflation"),
    ({"sweep": {"inflation": [0.05, 0.05]}}, "sweep.inflation"),
    ({"sweep": {"controller": ["pid"]}}, "sweep.controller"),
    ({"sweep": {"speed_scale": []}}, "sweep.speed_scale"),
    ({"sweep": {"horizon": [0]}}, "sweep.horizon"),
    ({"sweep": {"wind": [[1.0]]}}, "sweep.wind[0]"),
    ({"sweep": {"speed": [1.0]}}, "sweep.speed"),
    ({"warmup": -1}, "warmup"),
    ({"phases": ["cruise"]}, "phases"),
    ({"name": "a b"}, "name"),
    ({"overrides": ["controller.kind=se3"]}, "overrides[0]"),
    ({"flight_profile": "a b"}, "flight_profile"),
    ({"budget": 3}, "budget"),
])
def test_bad_spec_is_one_error_naming_the_field(table, field):
    with pytest.raises(StudyError) as error:
        spec_from_table(table)
    assert str(error.value).startswith(field + " "), str(error.value)
    assert "\n" not in str(error.value)


def test_bad_spec_file_exits_2_with_the_field(tmp_path, capsys):
    spec = tmp_path / "bad.toml"
    spec.write_text('[sweep]\ncontroller = ["nmpc", "lqr"]\n')
    assert main(["study", "tracking", str(spec), "--out", str(tmp_path / "out")]) == 2
    message = capsys.readouterr().err.strip()
    assert message.startswith("mjtestbed: error: sweep.controller") and "'lqr'" in message and "\n" not in message
    assert not (tmp_path / "out").exists()  # nothing written for a bad spec
    # a bad scenario setting in the spec is caught before anything runs, named by the scenario's field
    with pytest.raises(ScenarioError, match=r"^loop\.learning_laps"):
        expand_cases(override_spec(QUICK_SPEC, overrides=["loop.learning_laps=-1"]))
    with pytest.raises(StudyError, match=r"^scenario: .*'no-such-scenario'"):
        expand_cases(override_spec(QUICK_SPEC, scenario="no-such-scenario"))


def test_ray_missing_is_a_clear_error(tmp_path, monkeypatch):
    monkeypatch.setitem(sys.modules, "ray", None)  # `import ray` now raises ImportError
    with pytest.raises(StudyError, match=r"backend 'ray' needs Ray.*mjtestbed\[ray\]"):
        run_study(TINY, tmp_path / "study", backend="ray", progress=False)
    assert not (tmp_path / "study").exists()  # nothing was written


def test_unreachable_ray_address_is_a_clear_error(tmp_path):
    with pytest.raises(StudyError, match=r"^address '127\.0\.0\.1:1': no Ray cluster answers there"):
        run_study(TINY, tmp_path / "study", backend="ray", address="127.0.0.1:1", progress=False)
    assert not (tmp_path / "study").exists()  # checked before anything is written
    with pytest.raises(StudyError, match=r"^address applies to the ray backend only"):
        run_study(TINY, tmp_path / "other", address="127.0.0.1:1", progress=False)
    assert not (tmp_path / "other").exists()


@pytest.mark.parametrize("name, profile, flights", [("inflation_study", "lab", 20), ("inflation_study_outdoor", "outdoor", 6)])
def test_the_shipped_inflation_specs_fly_their_profile(name, profile, flights):
    """tools/ specs of docs/inflation_study.md: each loads, its cases are the flights the page counts, and each
    case's resolved scenario flies the spec's profile with the profile's wind when the sweep sets none."""
    spec = load_spec(REPO / "tools" / f"{name}.toml")
    cases = expand_cases(spec)
    assert len(cases) == flights == len({c.key for c in cases})
    for case in cases:
        resolved = scenarios.from_dict(tomllib.loads(case.toml))
        assert resolved.flight.profile == profile == case.flight_profile
    if profile == "outdoor":  # its one wind is the profile's own (a sweep wind of 0 would keep the profile's)
        from mjtestbed.profiles import PROFILE_CONSTANTS

        outdoor = PROFILE_CONSTANTS["outdoor"]
        assert {(c.wind.speed, c.wind.gust) for c in cases} == {(outdoor["wind_speed"], outdoor["gust_intensity"])}


def test_default_spec_file_and_cases():
    spec = load_spec(REPO / "tools" / "tracking_study.toml")
    assert spec == DEFAULT_SPEC
    assert spec_from_table(tomllib.loads(spec_to_toml(spec))) == spec
    cases = expand_cases(spec)
    # 2 speeds x 2 winds x (nmpc at 2 horizons + se3, which has no horizon); the inflations are replayed, not flown
    assert len(cases) == 12 == len({c.key for c in cases})
    assert {c.horizon for c in cases if c.controller == "se3"} == {None}
    assert {c.inflation for c in cases} == {0.05}  # each flies at the scenario's own inflation
    fast = next(c for c in cases if c.controller == "nmpc" and c.horizon == 20 and c.speed_scale == 2.0
                and c.wind == Wind(1.0, 0.3))
    resolved = scenarios.from_dict(tomllib.loads(fast.toml))
    base = scenarios.load(scenarios.default_path())
    assert resolved.mode == "physics" and resolved.controller.options["horizon"] == 20
    assert resolved.speeds.v_max == pytest.approx(2 * base.speeds.v_max)
    assert resolved.speeds.learning == pytest.approx(2 * base.speeds.learning)
    assert (resolved.world.wind_speed, resolved.world.gust_intensity, resolved.sensor.consume_inflation) == (1.0, 0.3, 0.05)
    assert fast.key == case_key(scenarios.to_toml(resolved))  # the key is the hash of the resolved scenario
    # the lab flight profile only where the scenario has one; before that the ideal flight, said so
    if "flight" in scenarios.SECTIONS:
        assert resolved.flight.profile == "lab" and fast.flight_profile == "lab"
    else:
        assert fast.flight_profile == "ideal" and "flight" not in fast.toml


# -- physics: one tiny local study, then extended, resumed and repeated on Ray ---------------------------

@pytest.fixture(scope="module")
def tiny(tmp_path_factory):
    out = tmp_path_factory.mktemp("study") / "tiny"
    result = run_study(TINY, out, workers=2, progress=False)
    tables = {name: (out / name).read_text() for name in ("results.csv", "recommendations.csv")}
    return result, out, tables


def _by_speed(result):
    return {r.case.speed_scale: r for r in result.results}


@pytest.mark.slow
def test_tiny_study_runs_and_tracking_error_grows_with_speed(tiny):
    result, out, tables = tiny
    assert result.completed and len(result.ran) == 2
    for name in ("results.csv", "results.md", "recommendations.csv", "study.json", "study.toml",
                 "tracking_vs_speed.png", "margin_vs_inflation.png"):
        assert (out / name).stat().st_size > 0, name
    slow, fast = _by_speed(result)[1.0].measurement, _by_speed(result)[2.0].measurement
    assert slow.samples > 20 and fast.samples > 10
    assert fast.mean_ref_speed == pytest.approx(2 * slow.mean_ref_speed, rel=0.05)  # the learning speed doubled
    assert fast.rms_xy > 1.5 * slow.rms_xy and fast.max_xy > slow.max_xy
    assert 0 < slow.coverage_inflation <= slow.required_inflation  # the exact figure never exceeds the bound
    rec = {r.speed_scale: r for r in result.recommendations}
    assert rec[2.0].required_inflation > rec[1.0].required_inflation
    assert rec[2.0].required_inflation == pytest.approx(fast.max_xy / (0.12 * 2.0))


@pytest.mark.slow
def test_the_inflation_axis_is_replayed_not_flown(tiny, tmp_path):
    result, out, _ = tiny
    study = tmp_path / "extended"
    shutil.copytree(out, study)
    grid = [0.0, 0.05, 0.2, 0.5]
    extended = run_study(override_spec(TINY, inflation=grid), study, progress=False)
    assert extended.ran == ()  # a new inflation axis flies nothing
    for r in extended.results:
        m = r.measurement
        assert [x for x, _ in m.flown_at] == grid
        margins = [v for _, v in m.flown_at]
        assert all(b >= a for a, b in zip(margins, margins[1:]))  # never lower with a larger footprint
        metrics = read_metrics(case_dir(study, r.case))
        assert m.flown_margin == metrics["flown_margin"][-1] and m.flown_margin == dict(m.flown_at)[0.05]
        assert m.flown_margin_rho == metrics["flown_margin_planning_radius"][-1] == dict(m.flown_at)[0.0]
        # one shaping iteration and no settling: no verdict, whatever the numbers
        assert m.insufficient.startswith("never reached settling")
    assert all(rec.verdict.startswith("insufficient: ") for rec in extended.recommendations)
    assert "reaches the LP margin" not in (study / "results.md").read_text()


@pytest.mark.slow
def test_damaged_cached_cases_are_flown_again(tiny, tmp_path):
    result, out, tables = tiny
    study = tmp_path / "damaged"
    shutil.copytree(out, study)
    slow, fast = _by_speed(result)[1.0].case, _by_speed(result)[2.0].case
    (case_dir(study, slow) / "metrics.csv").write_text("garbage\n1,2\n")
    trajectory = case_dir(study, fast) / "trajectory.npz"
    trajectory.write_bytes(trajectory.read_bytes()[: trajectory.stat().st_size // 2])  # truncated
    assert cached_state(case_dir(study, slow), slow) == cached_state(case_dir(study, fast), fast) == "missing"
    resumed = run_study(TINY, study, progress=False)
    assert set(resumed.ran) == {slow.key, fast.key} and resumed.completed
    (case_dir(study, slow) / "paths.npz").unlink()
    assert cached_state(case_dir(study, slow), slow) == "missing"
    again = run_study(TINY, study, progress=False)
    assert again.ran == (slow.key,)
    assert (study / "results.csv").read_text() == tables["results.csv"]


@pytest.mark.slow
def test_interrupted_study_reruns_only_the_unfinished_case(tiny, tmp_path, capsys):
    result, out, tables = tiny
    study = tmp_path / "resumed"
    shutil.copytree(out, study, copy_function=shutil.copy2)
    slow, fast = _by_speed(result)[1.0].case, _by_speed(result)[2.0].case
    kept = {p: p.stat().st_mtime_ns for p in case_dir(study, slow).rglob("*") if p.is_file()}
    # a case is finished only when its summary says completed, for exactly its scenario
    summary_path = case_dir(study, fast) / "summary.json"
    summary = json.loads(summary_path.read_text())
    summary_path.write_text(json.dumps({**summary, "status": "interrupted"}))
    assert not is_finished(case_dir(study, fast), fast) and is_finished(case_dir(study, slow), slow)
    summary_path.unlink()  # as a run killed before its first summary
    spec_file = tmp_path / "tiny.toml"
    spec_file.write_text(spec_to_toml(TINY))
    assert main(["study", "tracking", str(spec_file), "--out", str(study), "--dry-run"]) == 0
    listing = capsys.readouterr().out
    assert f"{slow.key}  cached" in listing and f"{fast.key}  to run" in listing
    assert main(["study", "tracking", str(spec_file), "--out", str(study), "--quiet"]) == 0
    ran = {c["key"] for c in json.loads((study / "study.json").read_text())["cases"] if c["ran"]}
    assert ran == {fast.key}
    assert {p: p.stat().st_mtime_ns for p in case_dir(study, slow).rglob("*") if p.is_file()} == kept
    assert (study / "results.csv").read_text() == tables["results.csv"]  # the re-flown case measured the same


@pytest.mark.slow
def test_ray_backend_gives_the_same_tables(tiny, tmp_path):
    _, _, tables = tiny
    study = tmp_path / "ray"
    result = run_study(TINY, study, backend="ray", progress=False)
    assert result.completed and len(result.ran) == 2 and result.backend == "ray"
    for name, text in tables.items():
        assert (study / name).read_text() == text, name


@pytest.mark.slow
def test_a_settled_case_reports_the_settled_flown_margin_beside_the_worst_window(physics_paper_run):
    """The paper's physics run, measured as a study case: its settled flown margin is the last settling row's
    metrics.csv flown_margin_settled, and the results table carries it."""
    import numpy as np

    from mjtestbed.study.analysis import measure_run

    out, _ = physics_paper_run
    measured = measure_run(out, warmup=0.0, phases=("settling",))
    metrics = read_metrics(out)
    settling = np.flatnonzero(metrics["phase"] == "settling")
    assert len(settling) and measured.insufficient is None, measured.insufficient
    assert measured.flown_margin_settled == metrics["flown_margin_settled"][settling[-1]]
    assert np.isfinite(measured.flown_margin_settled) and measured.flown_margin <= measured.flown_margin_settled + 1.0
    # the inflations over whole laps: where the replayed settled margin of the last row crosses S and 0
    from mjtestbed.runtime.replay import FlightRecord

    record, lp, last = FlightRecord.load(out), measured.final_margin, [int(settling[-1])]
    for inflation, target, strict in ((measured.inflation_to_lp_settled, lp, False),
                                      (measured.inflation_to_positive_settled, 0.0, True)):
        assert 0.0 <= inflation <= 1.0
        margin = record.worst_margin(inflation, last, settled=True)
        assert margin > target if strict else margin >= target
        if inflation > 0:
            below = record.worst_margin(max(0.0, inflation - 1e-4), last, settled=True)
            assert not (below > target if strict else below >= target)
    # at the flown inflation it is the column: it reaches S exactly when the column's value does
    assert (measured.inflation_to_lp_settled <= measured.flown_inflation) == (measured.flown_margin_settled >= lp)
    # whole laps settled too: the column's change over the last slowest period, within the bound
    period_rows = int(np.ceil(np.max(record.periods[-1]) * record.scenario.loop.outer_hz - 1e-9))
    settled = metrics["flown_margin_settled"]
    assert measured.settled_change == settled[settling[-1]] - settled[settling[-1] - period_rows]
    assert measured.insufficient_laps is None, measured.insufficient_laps


def _recommendation(insufficient, insufficient_laps):
    from mjtestbed.study.analysis import Recommendation

    return Recommendation(
        flight_label="nmpc h=10, speed x1", controller="nmpc", horizon=10, speed_scale=1.0, wind_speed=1.0,
        gust_intensity=0.3, v_max=1.0, profile="outdoor", rms_xy=0.035, max_xy=0.09, final_margin=43.9,
        flown_margin_rho=-13.7, flown_inflation=0.05, flown_margin=14.0, flown_at=(), inflation_to_lp=0.215,
        inflation_to_positive=0.03, inflation_to_lp_settled=0.072, inflation_to_positive_settled=0.0,
        required_inflation=0.39, coverage_inflation=0.28, insufficient=insufficient, insufficient_laps=insufficient_laps)


def test_a_flight_whose_laps_differ_gets_its_verdict_from_the_whole_laps():
    """Outdoors the worst one-lap window swings by tens between periods: no verdict from it, but the whole laps,
    once settled, give one; neither settled: no verdict; both: the worst window's, whole laps beside it."""
    from mjtestbed.study.analysis import _insufficient

    unsettled = "the flown margin has not settled (its worst value moved by +40.1 from one period to the next)"
    laps = _recommendation(unsettled, None).verdict
    assert laps.startswith("over whole laps 7.2% reaches the LP margin (5% is not enough), 0.0% keeps the flown "
                           "margin > 0; one lap gives no verdict: the flown margin has not settled")
    assert _recommendation(unsettled, "the flown margin over whole laps has not settled").verdict == (
        f"insufficient: {unsettled}")
    both = _recommendation(None, None).verdict
    assert both.startswith("21.5% reaches the LP margin (5% is not enough)") and both.endswith(
        "over whole laps 7.2% and 0.0%")
    assert _recommendation(None, "moved").verdict.endswith("over whole laps no verdict: moved")
    # the bound is the worst window's: 10% of |S| (at least 1)
    figures = {"settling_time": 30.0, "slowest_period": 10.0, "flown_change": 40.1, "settled_change": 4.3}
    assert _insufficient("completed", 100, figures, 43.9, whole_laps=True) is None
    assert _insufficient("completed", 100, figures, 43.9).startswith("the flown margin has not settled")
    figures["settled_change"] = -4.5
    assert _insufficient("completed", 100, figures, 43.9, whole_laps=True).startswith(
        "the flown margin over whole laps has not settled (it moved by -4.5")
    del figures["settled_change"]
    assert _insufficient("completed", 100, figures, 43.9, whole_laps=True).startswith("no flown margin over whole laps")
    assert _insufficient("failed", 100, figures, 43.9, whole_laps=True) == "the run is failed"
