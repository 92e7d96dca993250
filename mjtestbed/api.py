"""The Python front door's run: a scenario by name, path or object, flown into a run directory, and
the result as arrays (what `mjtestbed run` does, for a script or a notebook)."""

from __future__ import annotations

import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np

from mjtestbed.rundir import read_metrics
from mjtestbed.scenario import Scenario, load_scenario


@dataclass(frozen=True)
class Result:
    """A finished run: its directory, its summary.json and its metrics.csv as arrays."""

    run_dir: Path
    summary: dict
    metrics: dict[str, np.ndarray]  # one array per metrics.csv column, one entry per iteration

    @property
    def status(self) -> str:
        """completed | interrupted | failed."""
        return self.summary["status"]

    @property
    def final(self) -> dict[str, float]:
        """Each metric's last value (summary.json `final`)."""
        return self.summary["final"]


def run(scenario: Scenario | str | os.PathLike | None = None, out: os.PathLike | str | None = None, *,
        overrides: Sequence[str] = (), progress: bool = False, render: bool = True, record: bool = True) -> Result:
    """Fly ``scenario`` (a Scenario, a shipped name such as "paper", a TOML path, or None for the
    paper's) with ``section.key=value`` overrides into the new run directory ``out`` (default
    runs/<name>-<time>, as the CLI makes it); returns the Result. Bad input raises ScenarioError (or
    RunDirectoryError for an ``out`` that holds a run) before anything is written."""
    from mjtestbed.rundir import check_new_run_dir, default_run_dir
    from mjtestbed.runtime.assembly import run_scenario

    if not isinstance(scenario, Scenario):
        scenario = load_scenario(scenario, overrides=overrides)
    elif overrides:
        raise ValueError("overrides go with a scenario name or path, not with a Scenario object")
    if out is not None:
        out, claimed = Path(out), False
        check_new_run_dir(out)
    else:  # runs/<slug of the name>-<time>[-k], created here so that no other run takes it
        out, claimed = default_run_dir("runs", scenario.name), True
    try:
        summary = run_scenario(scenario, out, progress=progress, render=render, record=record)
    except BaseException:
        if claimed:  # the run could not start: leave no empty folder behind
            try:
                out.rmdir()
            except OSError:
                pass
        raise
    return Result(out, summary, read_metrics(out))
