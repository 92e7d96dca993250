"""The paper's Figs. 4-11 from a run's metrics.csv, and the same figure for any other metric column.

A figure is data (``FigureSpec``): which column, over which phases, against time or iteration, on a
log axis or not. ``build_figure`` draws one spec into a matplotlib Figure (returned, so tests and
notebooks can read its artists back), ``plot_figures`` writes every spec as PNG at print resolution
and PDF beside it (``style.save_figure``). A new metric in metrics.csv needs a FigureSpec, no code.

Every figure shades the loop's phases behind its curve (learning, shaping, settling; ``style.
PHASE_COLORS``) so a reader sees where the planner switched; quantities that converge by orders of
magnitude are drawn on a log axis, and the path-shaping figures use a symmetric-log iteration axis so
the first ~150 iterations, where everything happens, are not squeezed into the left edge.
"""

from __future__ import annotations

import json
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mjtestbed.output import style
from mjtestbed.rundir import read_metrics

PHASES = ("learning", "shaping", "settling")


@dataclass(frozen=True)
class FigureSpec:
    """One figure of one metric column.

    Attributes:
      number: figure number; the file is ``fig<NN>_<metric>.png`` (and .pdf).
      metric: the metrics.csv column plotted.
      title: the title, without "Fig. N".
      ylabel: the y label, with units.
      phases: the phases whose rows are plotted (and shaded).
      x: "time" (flight time, s) or "iteration" (the loop's iteration index).
      log: log y axis (the quantity converges over orders of magnitude); falls back to linear when a
        value is <= 0.
    """

    number: int
    metric: str
    title: str
    ylabel: str
    phases: tuple[str, ...] = PHASES
    x: str = "time"
    log: bool = False

    def __post_init__(self):
        if self.x not in ("time", "iteration"):
            raise ValueError(f"FigureSpec.x: expected 'time' or 'iteration', got {self.x!r}")
        unknown = [p for p in self.phases if p not in PHASES]
        if unknown or not self.phases:
            raise ValueError(f"FigureSpec.phases: expected some of {PHASES}, got {self.phases!r}")

    @property
    def stem(self) -> str:
        return f"fig{self.number:02d}_{self.metric}"


LEARN, SHAPE = ("learning",), ("shaping", "settling")
FIGURES = (
    FigureSpec(4, "coef_error", "Basis coefficient error",
               r"mean$_r\ \|\hat a_r - a\|$ (units of $\phi$)", LEARN, log=True),
    FigureSpec(5, "consensus_error", "Consensus error",
               r"mean$_{r,r'}\ \|\hat a_r - \hat a_{r'}\|$ (units of $\phi$)", LEARN, log=True),
    # the current error weighted by the information gathered so far: a~(t)^T Lambda(t) a~(t)
    FigureSpec(6, "integral_param_error", "Parameter error weighted by the information gathered",
               r"mean$_r\ \tilde a_r(t)^\top \Lambda_r(t)\, \tilde a_r(t)$ ($\phi^2$ s)", LEARN, log=True),
    FigureSpec(7, "lyapunov", "Lyapunov-like function in the learning phase", r"$\mathcal{V}$ (-)", LEARN),
    FigureSpec(8, "mean_waypoint_error", "Mean waypoint position error",
               r"mean $I_i^r\|\hat M_i^r \hat e_i^r + \alpha_i^r\|$ (environment units)", SHAPE,
               x="iteration", log=True),
    FigureSpec(9, "lyapunov", "Lyapunov-like function in the path shaping phase", r"$\mathcal{V}$ (-)", SHAPE,
               x="iteration"),
    FigureSpec(10, "stability_margin", "Stability margin of the persistent sensing task",
               r"$S$ (units of $Z$ / s)", SHAPE, x="iteration"),
    # over the whole run: Z rises while the robots learn (the paths are not yet shaped), then falls
    FigureSpec(11, "mean_accumulation", "Mean accumulation function value", r"mean$_q\ Z(q)$ (units of $Z$)",
               PHASES, x="time"),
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
    ("flown_margin_settled", "flown over whole laps of settling", "tab:red"),  # NaN before settling: not drawn there
)


def flown_margin_gaps(metrics: dict) -> dict[str, float]:
    """At the run's last row: each flown margin minus the LP margin S (what the flight cost, or won); a
    margin the run has no value of at its end (the settled one of a run that never settled) is left out."""
    planned = float(metrics["stability_margin"][-1])
    return {name: float(metrics[name][-1]) - planned for name, _, _ in FLOWN_MARGINS
            if name in metrics and np.isfinite(metrics[name][-1])}


def _draw_flown_margins(ax, x, metrics, rows) -> None:
    """The flown margins (mjtestbed.runtime.flown) next to the LP's S, where the run has them (older runs
    do not), each labelled with its distance from S at the end of the run."""
    gaps = flown_margin_gaps(metrics) if len(metrics["stability_margin"]) else {}
    for name, label, color in FLOWN_MARGINS:
        if name in gaps:
            ax.plot(x, metrics[name][rows], color=color, linewidth=0.9,
                    label=f"{label}: {metrics[name][-1]:+.1f} at the end, {gaps[name]:+.1f} from S")


def shade_phases(ax, x: np.ndarray, phases: np.ndarray) -> list:
    """An axvspan per contiguous run of one phase, from its first x to the next phase's first x (the
    last to its own last x); gid ``phase:<name>``, labelled once per phase. Returns the patches."""
    patches, labelled = [], set()
    if not len(x):
        return patches
    starts = np.flatnonzero(np.r_[True, phases[1:] != phases[:-1]])
    ends = np.r_[starts[1:], len(x) - 1]
    for start, end in zip(starts, ends):
        name = str(phases[start])
        patch = ax.axvspan(x[start], x[end], color=style.PHASE_COLORS.get(name, "0.9"), alpha=style.PHASE_ALPHA,
                           linewidth=0, zorder=0, label=None if name in labelled else name)
        patch.set_gid(f"phase:{name}")
        labelled.add(name)
        patches.append(patch)
    return patches


def build_figure(metrics: dict, spec: FigureSpec):
    """The matplotlib Figure of ``spec`` drawn from ``metrics`` (``rundir.read_metrics``'s columns).

    Raises KeyError naming the column if metrics.csv has no ``spec.metric``.
    """
    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.ticker import ScalarFormatter

    if spec.metric not in metrics:
        raise KeyError(f"metrics.csv has no column {spec.metric!r}")
    rows = np.isin(metrics["phase"], spec.phases)
    x = np.asarray(metrics[spec.x], dtype=float)[rows]
    y = np.asarray(metrics[spec.metric], dtype=float)[rows]
    with matplotlib.rc_context(style.plot_rc()):
        fig, ax = style.new_figure()
        shade_phases(ax, x, np.asarray(metrics["phase"])[rows])
        is_margin = spec.metric == "stability_margin"
        label = f"LP margin S (planned): {y[-1]:+.1f} at the end" if is_margin and len(y) else None
        ax.plot(x, y, color="tab:blue", label=label, zorder=3)
        if is_margin:
            _draw_flown_margins(ax, x, metrics, rows)
            ax.axhline(0.0, color="0.5", linewidth=0.8, linestyle="--")
        finite = y[np.isfinite(y)]
        if spec.log and len(finite) and np.all(finite > 0):
            ax.set_yscale("log")
        if spec.x == "iteration":
            ax.set_xscale("symlog", linthresh=10.0)  # the transient gets room, the long tail still shows
            ax.xaxis.set_major_formatter(ScalarFormatter())  # 0, 10, 100, 1000 rather than 10^k
        if len(x):
            ax.set_xlim(x[0], x[-1])
        style.finish_axes(ax, title=spec.title, ylabel=spec.ylabel, legend=True,
                          xlabel="flight time (s)" if spec.x == "time" else "iteration (path shaping from 0)")
    return fig


def plot_figures(run_dir: os.PathLike, specs=FIGURES) -> list[Path]:
    """Writes figures/fig04_coef_error.png and .pdf ... for each spec; returns the paths written."""
    run_dir = Path(run_dir)
    metrics = read_metrics(run_dir)
    out = run_dir / "figures"
    out.mkdir(exist_ok=True)
    written = []
    for spec in specs:
        written += style.save_figure(build_figure(metrics, spec), out / spec.stem)
    transition = plot_transition(run_dir)
    if transition is not None:
        written.append(transition)
    return written
