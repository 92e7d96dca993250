"""The footprint replay (runtime/replay.py): the flown margin of a saved flight at any inflation.

At the run's own inflation it must be metrics.csv's flown_margin column (the replay feeds the run's
own FlownMargin the saved samples); at another inflation it must equal a plain recount (tests/
flown_check.py) on a copy of the run whose scenario says that inflation; it never falls when the
inflation grows; the bisection's answer is the step where the margin crosses its target. The same for the
settled flown margin (flown_margin_settled, whole laps of settling).
"""

from __future__ import annotations

import math
import re
import shutil

import numpy as np
import pytest
from flown_check import flown_margins_by_loops

from mjtestbed.rundir import read_metrics
from mjtestbed.runtime.replay import FlightRecord, replay_flown_margin

GRID = (0.0, 0.01, 0.025, 0.05, 0.1, 0.2, 0.5)


@pytest.fixture(params=["kinematic", "physics"])
def paper_run(request):
    """The default runs of the suite (session fixtures, flown once for every test that reads them)."""
    return request.getfixturevalue(f"{request.param}_paper_run")[0]


@pytest.mark.slow
def test_replay_at_the_runs_inflation_is_the_metrics_column(paper_run):
    metrics = read_metrics(paper_run)
    record = FlightRecord.load(paper_run)
    assert record.rows == len(metrics["iteration"])  # every row of the run is replayed
    own = record.scenario.sensor.consume_inflation
    consuming, planning = record.flown_margins([own])
    assert np.array_equal(consuming, metrics["flown_margin"], equal_nan=True)
    assert np.array_equal(planning, metrics["flown_margin_planning_radius"], equal_nan=True)
    # the last rows alone (what a study replays): the same numbers as the whole replay
    assert np.array_equal(record.flown_margins([own], rows=[-3, -2, -1])[0], consuming[-3:])
    assert np.array_equal(replay_flown_margin(paper_run, own, rows=[-1]), consuming[-1:])
    # and the settled flown margin (whole laps of the settling so far): the column to the last bit
    settled = record.flown_margins([own], settled=True)[0]
    assert np.isfinite(settled).sum() > 10  # the settling rows (NaN before, as in the column)
    assert np.array_equal(settled, metrics["flown_margin_settled"], equal_nan=True)
    assert np.array_equal(record.flown_margins([own], rows=[-2, -1], settled=True)[0], settled[-2:])


@pytest.mark.slow
def test_larger_inflation_never_lowers_the_flown_margin(paper_run):
    record = FlightRecord.load(paper_run)
    margins = record.flown_margins(GRID)[:-1]  # (inflations, rows)
    finite = np.isfinite(margins).all(axis=0)
    assert finite.sum() > 0.9 * record.rows
    assert np.all(np.diff(margins[:, finite], axis=0) >= 0)
    assert margins[-1, -1] > margins[0, -1]  # and it does rise: the axis is not empty
    # no inflation is the planning radius
    assert np.array_equal(margins[0], record.flown_margins([0.0])[-1], equal_nan=True)


@pytest.mark.slow
def test_replay_at_another_inflation_equals_a_plain_recount(paper_run, tmp_path):
    copy = tmp_path / "run"
    shutil.copytree(paper_run, copy)
    path = copy / "scenario.toml"
    text, count = re.subn(r"(?m)^consume_inflation = .*$", "consume_inflation = 0.2", path.read_text())
    assert count == 1
    path.write_text(text)
    rows = np.linspace(0, len(read_metrics(copy)["iteration"]) - 1, 5).astype(int)
    recount = flown_margins_by_loops(copy, rows)
    record = FlightRecord.load(paper_run)
    np.testing.assert_allclose(record.flown_margins([0.2], rows=rows)[0], recount["flown_margin"], rtol=0, atol=1e-9)
    assert np.isfinite(recount["flown_margin_settled"][-1])  # the last row settles
    np.testing.assert_allclose(record.flown_margins([0.2], rows=rows, settled=True)[0], recount["flown_margin_settled"],
                               rtol=0, atol=1e-9)


def assert_minimal_inflations(record, targets, *, settled: bool, tol: float = 1e-4):
    """minimal_inflation's answer for each (target, strict) reaches the target at the last row, and
    ``tol`` below it does not (the bisection's step); returns the margin at an inflation (a function)."""
    def margin(x):
        return float(record.flown_margins([x], rows=[-1], settled=settled)[0, 0])

    for target, strict in targets(margin):
        x = record.minimal_inflation(target, strict=strict, tol=tol, settled=settled)
        reaches = (lambda m: m > target) if strict else (lambda m: m >= target)
        assert math.isfinite(x) and 0 <= x <= 1
        assert reaches(margin(x))
        if x > 0:
            assert not reaches(margin(max(0.0, x - tol)))
    return margin


@pytest.mark.slow
def test_minimal_inflation_is_where_the_margin_crosses(paper_run):
    record = FlightRecord.load(paper_run)
    lp = float(record.metrics["stability_margin"][-1])
    margin = assert_minimal_inflations(record, lambda m: ((lp, False), (0.0, True), (m(0.3), False)), settled=False)
    assert record.minimal_inflation(margin(1.0) + 1.0) == math.inf  # out of reach within 100%


@pytest.mark.slow
def test_minimal_inflation_over_whole_laps_is_where_the_settled_margin_crosses(paper_run):
    record = FlightRecord.load(paper_run)
    lp = float(record.metrics["stability_margin"][-1])
    assert_minimal_inflations(record, lambda m: ((lp, False), (0.0, True)), settled=True)
    # a row before settling has no settled margin, so no inflation reaches anything there
    learning_row = int(np.flatnonzero(record.phase == "learning")[-1])
    assert math.isnan(record.minimal_inflation(0.0, rows=[learning_row], settled=True))
