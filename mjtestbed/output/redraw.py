"""Draw a finished (or interrupted) run's pictures again from its run directory alone."""

from __future__ import annotations

import os
from pathlib import Path

from mjtestbed.errors import RunDirectoryError
from mjtestbed.output.figures import FIGURES, plot_figures
from mjtestbed.output.render import load_run, select_iterations, write_run_snapshots
from mjtestbed.rundir import METRICS_COLUMNS, read_metrics


def render_run(run_dir: os.PathLike, *, iterations=None) -> list[Path]:
    """The Fig. 12 snapshots (snapshots/) and Figs. 4-11 (figures/) of a run directory; returns the files.

    ``iterations``: path-shaping iterations to render, default the scenario's render.snapshot_iterations
    that paths.npz holds. The whole directory is checked before anything is written: a missing or
    broken run directory, or an iteration it does not hold, raises RunDirectoryError naming the file.
    """
    run = load_run(run_dir)
    chosen = select_iterations(run, iterations)  # a bad --iterations fails here, before any file is written
    metrics_csv = run.path / "metrics.csv"
    if not metrics_csv.is_file():
        raise RunDirectoryError(f"{metrics_csv}: file not found (is this a run directory?)")
    try:
        columns = read_metrics(metrics_csv)
    except (OSError, ValueError, IndexError, UnicodeDecodeError) as error:  # empty, truncated or garbage
        raise RunDirectoryError(
            f"{metrics_csv}: not a readable metrics table ({type(error).__name__}: {error})") from None
    needed = [name for name in METRICS_COLUMNS[:3] + tuple(spec.metric for spec in FIGURES) if name not in columns]
    if needed:
        raise RunDirectoryError(f"{metrics_csv}: has no column {needed[0]!r}")
    return write_run_snapshots(run, iterations=chosen) + plot_figures(run.path)
