"""The paper's Figs. 4-11 as PNG plots, drawn from a run's metrics.csv (matplotlib, Agg backend)."""

from __future__ import annotations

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
    return written
