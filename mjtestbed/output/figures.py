"""The paper's Figs. 4-11 as PNG plots, drawn from a run's metrics.csv (matplotlib, Agg backend)."""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mjtestbed.rundir import read_metrics


@dataclass(frozen=True)
class FigureSpec:
    number: int
    metric: str
    title: str
    ylabel: str
    phases: tuple[str, ...]  # the phases the paper plots


FIGURES = (
    FigureSpec(4, "coef_error", "Basis coefficient error", r"mean$_r\ \|\hat a_r - a\|$", ("learning",)),
    FigureSpec(5, "consensus_error", "Consensus error", r"mean$_{r,r'}\ \|\hat a_r - \hat a_{r'}\|$", ("learning",)),
    FigureSpec(6, "integral_param_error", "Integral parameter error",
               r"mean$_r \int_0^t w_r (\tilde\phi_{p_r})^2 d\tau$", ("learning",)),
    FigureSpec(7, "lyapunov", "Lyapunov-like function in learning phase", r"$\mathcal{V}$", ("learning",)),
    FigureSpec(8, "mean_waypoint_error", "Mean waypoint position error",
               r"mean $I_i^r\|\hat M_i^r \hat e_i^r + \alpha_i^r\|$", ("shaping", "settling")),
    FigureSpec(9, "lyapunov", "Lyapunov-like function in path shaping phase", r"$\mathcal{V}$", ("shaping", "settling")),
    FigureSpec(10, "stability_margin", "Persistent sensing task's stability margin", r"$S$", ("shaping", "settling")),
    FigureSpec(11, "mean_accumulation", "Mean accumulation function value", r"mean$_q Z(q)$", ("shaping", "settling")),
)


# Fig. 13 (life-long, field events): the transition, one panel per metric against flight time
TRANSITION_PANELS = (
    FigureSpec(13, "stability_margin", "true stability margin", r"$S$", ("learning", "shaping", "settling")),
    FigureSpec(13, "coef_error", "basis coefficient error", r"mean$_r\ \|\hat a_r - a\|$", ("learning", "shaping", "settling")),
    FigureSpec(13, "mean_accumulation", "mean accumulation", r"mean$_q Z(q)$", ("learning", "shaping", "settling")),
)
TRANSITION_FILE = "fig13_transition.png"


def event_starts(metrics: dict) -> list[float]:
    """The flight times at which each field event started: the first row of each new ``event`` index."""
    if "event" not in metrics or not len(metrics["event"]):
        return []
    event = metrics["event"]
    changed = np.flatnonzero(np.diff(np.concatenate([[-1.0], event])) > 0)
    return [float(metrics["time"][i]) for i in changed if event[i] >= 0]


def plot_transition(run_dir: os.PathLike) -> Path | None:
    """figures/fig13_transition.png: margin, coef_error and mean Z against time with the field events
    (solid) and the first detection after each (dotted) marked; None for a run without events."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    metrics = read_metrics(run_dir)
    starts = event_starts(metrics)
    if not starts:
        return None
    summary_file = run_dir / "summary.json"
    events = json.loads(summary_file.read_text()).get("events", []) if summary_file.is_file() else []
    detections = [e["time"] + e["detected_after"] for e in events if e.get("detected_after") is not None]
    fig, axes = plt.subplots(len(TRANSITION_PANELS), 1, figsize=(6.0, 6.4), dpi=110, sharex=True)
    t = metrics["time"]
    for ax, spec in zip(axes, TRANSITION_PANELS):
        ax.plot(t, metrics[spec.metric], color="tab:blue", linewidth=1.0)
        if spec.metric == "coef_error":
            ax.set_yscale("symlog", linthresh=1e-2)
        if spec.metric == "stability_margin":
            ax.axhline(0.0, color="0.5", linewidth=0.8, linestyle="--")
        for k, start in enumerate(starts):
            ax.axvline(start, color="tab:red", linewidth=1.0, label="field event" if k == 0 else None)
        for k, detected in enumerate(detections):
            ax.axvline(detected, color="tab:purple", linewidth=1.0, linestyle=":",
                       label="first detection" if k == 0 else None)
        ax.set_ylabel(spec.ylabel)
        ax.set_title(spec.title, fontsize=9)
        ax.grid(True, alpha=0.3)
    axes[0].legend(fontsize=7, loc="lower right")
    axes[-1].set_xlabel("flight time (s)")
    fig.suptitle("Fig. 13: the field changes in flight", fontsize=10)
    fig.tight_layout()
    out = run_dir / "figures"
    out.mkdir(exist_ok=True)
    path = out / TRANSITION_FILE
    fig.savefig(path)
    plt.close(fig)
    return path


FLOWN_MARGINS = (  # drawn beside the LP margin in Fig. 10: what the true flight achieved
    ("flown_margin", "flown, consuming radius", "tab:orange"),
    ("flown_margin_planning_radius", r"flown, planning radius $\rho$", "tab:green"),
)


def flown_margin_gaps(metrics: dict) -> dict[str, float]:
    """At the run's last row: each flown margin minus the LP margin S (what the flight cost, or won)."""
    planned = float(metrics["stability_margin"][-1])
    return {name: float(metrics[name][-1]) - planned for name, _, _ in FLOWN_MARGINS if name in metrics}


def _draw_flown_margins(ax, x, metrics, rows) -> None:
    """The flown margins (mjtestbed.runtime.flown) next to the LP's S, where the run has them (older runs
    do not), each labelled with its distance from S at the end of the run."""
    gaps = flown_margin_gaps(metrics) if len(metrics["stability_margin"]) else {}
    for name, label, color in FLOWN_MARGINS:
        if name in gaps:
            ax.plot(x, metrics[name][rows], color=color, linewidth=0.9,
                    label=f"{label}: {metrics[name][-1]:+.1f} at the end, {gaps[name]:+.1f} from S")
    if gaps:
        ax.legend(fontsize=7, loc="lower right")


def plot_figures(run_dir: os.PathLike) -> list[Path]:
    """Write figures/fig04_coef_error.png ... fig11_mean_accumulation.png; returns the paths written."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    run_dir = Path(run_dir)
    metrics = read_metrics(run_dir)
    out = run_dir / "figures"
    out.mkdir(exist_ok=True)
    written = []
    for spec in FIGURES:
        rows = np.isin(metrics["phase"], spec.phases)
        fig, ax = plt.subplots(figsize=(5.0, 3.4), dpi=110)
        if spec.phases[0] == "learning":
            x, xlabel = metrics["time"][rows], "time (s)"
        else:
            x, xlabel = metrics["iteration"][rows], "path shaping iteration"
        planned = f"LP margin S (planned): {metrics[spec.metric][-1]:+.1f} at the end" if len(x) else "LP margin S"
        ax.plot(x, metrics[spec.metric][rows], color="tab:blue", linewidth=1.2,
                label=planned if spec.metric == "stability_margin" else None)
        if spec.metric == "stability_margin":
            _draw_flown_margins(ax, x, metrics, rows)
            ax.axhline(0.0, color="0.5", linewidth=0.8, linestyle="--")
        ax.set_title(f"Fig. {spec.number}: {spec.title}", fontsize=10)
        ax.set_xlabel(xlabel)
        ax.set_ylabel(spec.ylabel)
        ax.grid(True, alpha=0.3)
        fig.tight_layout()
        path = out / f"fig{spec.number:02d}_{spec.metric}.png"
        fig.savefig(path)
        plt.close(fig)
        written.append(path)
    transition = plot_transition(run_dir)
    if transition is not None:
        written.append(transition)
    return written
