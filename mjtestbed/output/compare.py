"""Two runs side by side (`mjtestbed compare RUN_A RUN_B`): their final metrics, the differences, and
one figure with both runs' margins and mean Z over time, so comparing runs needs no files opened by hand.

The final value of a metric is its last row in metrics.csv (what summary.json ``final`` holds for a
finished run; an interrupted or failed run's last row is what it reached). Differences are B - A.
"""

from __future__ import annotations

import json
import math
import os
from pathlib import Path

import numpy as np

from mjtestbed.errors import RunDirectoryError
from mjtestbed.rundir import METRIC_NAMES, read_metrics

MARGINS = (("stability_margin", "-", "S (LP)"), ("flown_margin", "--", "flown"))


def _read_run(path: Path) -> tuple[dict, dict]:
    """(summary.json, metrics.csv columns) of a run directory; RunDirectoryError naming the file."""
    if not path.is_dir():
        raise RunDirectoryError(f"{path}: no such run directory")
    summary_path, metrics_path = path / "summary.json", path / "metrics.csv"
    for file in (summary_path, metrics_path):
        if not file.is_file():
            raise RunDirectoryError(f"{file}: file not found (is this a run directory?)")
    try:
        summary = json.loads(summary_path.read_text())
        metrics = read_metrics(metrics_path)
    except (OSError, ValueError, IndexError, UnicodeDecodeError) as error:
        raise RunDirectoryError(f"{path}: not a readable run ({type(error).__name__}: {error})") from None
    if "time" not in metrics or not len(metrics["time"]):
        raise RunDirectoryError(f"{metrics_path}: holds no iteration yet")
    return summary, metrics


def _final(metrics: dict, name: str) -> float:
    return float(metrics[name][-1]) if name in metrics and len(metrics[name]) else float("nan")


def compare_runs(run_a: os.PathLike, run_b: os.PathLike, *, figure: os.PathLike | None = None) -> dict:
    """Both runs' final metrics and B - A, and the figure written (default RUN_B/compare_with_<A>.png).

    Both runs are read and the figure's path checked before anything is written: a missing run, an
    unreadable one or an existing figure raises RunDirectoryError and writes nothing.
    """
    a, b = Path(run_a), Path(run_b)
    (summary_a, metrics_a), (summary_b, metrics_b) = _read_run(a), _read_run(b)
    figure = Path(figure) if figure is not None else b / f"compare_with_{a.resolve().name}.png"
    if figure.exists():
        raise RunDirectoryError(f"--out {str(figure)!r} exists; choose another file (nothing is overwritten)")
    if not figure.parent.is_dir():
        raise RunDirectoryError(f"--out {str(figure)!r}: no directory {str(figure.parent)!r}")
    rows = {}
    for name in METRIC_NAMES:
        va, vb = _final(metrics_a, name), _final(metrics_b, name)
        rows[name] = {"a": va, "b": vb, "difference": vb - va}
    result = {
        "a": {"run": str(a), "status": summary_a.get("status"), "mode": summary_a.get("mode"),
              "seed": summary_a.get("seed"), "sim_time": summary_a.get("sim_time")},
        "b": {"run": str(b), "status": summary_b.get("status"), "mode": summary_b.get("mode"),
              "seed": summary_b.get("seed"), "sim_time": summary_b.get("sim_time")},
        "final": rows,
        "figure": str(figure),
    }
    _plot(figure, (a.resolve().name, metrics_a), (b.resolve().name, metrics_b))
    return result


def format_comparison(comparison: dict) -> str:
    """The comparison as a text table: one row per metric, A, B and B - A."""
    a, b = comparison["a"], comparison["b"]
    width = max(len(name) for name in comparison["final"])
    lines = [f"A: {a['run']} ({a['status']}, {a['mode']}, seed {a['seed']}, {a['sim_time']:.1f} s)",
             f"B: {b['run']} ({b['status']}, {b['mode']}, seed {b['seed']}, {b['sim_time']:.1f} s)",
             f"{'metric':<{width}}  {'A':>12}  {'B':>12}  {'B - A':>12}"]
    for name, row in comparison["final"].items():
        lines.append(f"{name:<{width}}  " + "  ".join(_cell(row[k]) for k in ("a", "b", "difference")))
    lines.append(f"figure: {comparison['figure']}")
    return "\n".join(lines)


def _cell(value: float) -> str:
    return f"{'nan':>12}" if math.isnan(value) else f"{value:>12.5g}"


def _plot(path: Path, *runs: tuple[str, dict]) -> None:
    """Margins (S and, where the run has it, the flown margin) and mean Z over time, both runs."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (top, bottom) = plt.subplots(2, 1, figsize=(6.4, 5.6), dpi=110, sharex=True)
    for (label, metrics), color in zip(runs, ("tab:blue", "tab:red")):
        t = metrics["time"]
        for name, style, what in MARGINS:
            if name in metrics and np.any(np.isfinite(metrics[name])):
                top.plot(t, metrics[name], style, color=color, linewidth=1.0, label=f"{label}: {what}")
        bottom.plot(t, metrics["mean_accumulation"], color=color, linewidth=1.0, label=label)
    top.axhline(0.0, color="0.5", linewidth=0.8, linestyle=":")
    top.set_ylabel("stability margin")
    top.set_title("Margins (S planned, flown) and mean accumulation", fontsize=10)
    bottom.set_ylabel(r"mean$_q Z(q)$")
    bottom.set_xlabel("time (s)")
    for ax in (top, bottom):
        ax.grid(True, alpha=0.3)
        ax.legend(fontsize=7)
    fig.tight_layout()
    fig.savefig(path)
    plt.close(fig)
