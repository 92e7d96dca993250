"""A study's report: the case table and the recommendations (CSV and Markdown), study.json, two plots.

The tables hold only what the runs measured (no wall times, no cache flags), so the same spec and seeds
give byte-identical tables on either backend and after any resume; study.json keeps the rest.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Callable

from mjtestbed.study.analysis import PAPER_INFLATION, CaseResult, Recommendation
from mjtestbed.study.spec import spec_to_toml

# (column, value of a CaseResult, Markdown format)
CASE_COLUMNS: tuple[tuple[str, Callable[[CaseResult], Any], str], ...] = (
    ("key", lambda r: r.case.key, "s"),
    ("controller", lambda r: r.case.controller, "s"),
    ("horizon", lambda r: r.case.horizon, "s"),
    ("speed_scale", lambda r: r.case.speed_scale, "g"),
    ("v_max_mps", lambda r: r.case.v_max, ".2f"),
    ("wind_mps", lambda r: r.case.wind.speed, "g"),
    ("gust_mps", lambda r: r.case.wind.gust, "g"),
    ("inflation", lambda r: r.case.inflation, "pct"),
    ("status", lambda r: r.measurement.status, "s"),
    ("sim_time_s", lambda r: r.measurement.sim_time, ".1f"),
    ("samples", lambda r: r.measurement.samples, "d"),
    ("rms_xy_m", lambda r: r.measurement.rms_xy, ".4f"),
    ("p95_xy_m", lambda r: r.measurement.p95_xy, ".4f"),
    ("max_xy_m", lambda r: r.measurement.max_xy, ".4f"),
    ("mean_ref_speed_mps", lambda r: r.measurement.mean_ref_speed, ".2f"),
    ("final_margin", lambda r: r.measurement.final_margin, ".1f"),
    ("margin_loss", lambda r: r.measurement.margin_loss, ".1f"),
    ("mean_accumulation", lambda r: r.measurement.mean_accumulation, ".2f"),
    ("max_accumulation", lambda r: r.measurement.max_accumulation, ".2f"),
    ("missed_coverage", lambda r: r.measurement.missed_coverage, "pct"),
    ("required_inflation", lambda r: r.measurement.required_inflation, "pct"),
    ("coverage_inflation", lambda r: r.measurement.coverage_inflation, "pct"),
)

RECOMMENDATION_COLUMNS: tuple[tuple[str, Callable[[Recommendation], Any], str], ...] = (
    ("flight", lambda r: r.flight_label, "s"),
    ("max_xy_m", lambda r: r.max_xy, ".4f"),
    ("p95_xy_m", lambda r: r.p95_xy, ".4f"),
    ("required_inflation", lambda r: r.required_inflation, "pct"),
    ("p95_inflation", lambda r: r.p95_inflation, "pct"),
    ("coverage_inflation", lambda r: r.coverage_inflation, "pct"),
    ("paper_inflation", lambda r: PAPER_INFLATION, "pct"),
    ("lossless_flown", lambda r: " ".join(f"{100 * x:g}%" for x in r.lossless), "s"),
    ("consistent", lambda r: r.consistent, "s"),
    ("final_margin", lambda r: r.final_margin, ".1f"),
    ("verdict", lambda r: r.verdict, "s"),
)

CRITERION = (
    "required_inflation = max horizontal tracking error / (rho x world.scale) over the analysis window: with "
    "it the true consuming footprint contains the planned one at every instant, so the true margin is at least "
    "the plan's S and Z stays bounded whenever S > 0. coverage_inflation is the smallest inflation at which that "
    "held for these points of interest on this trajectory (<= required); margin_loss D = c max_q(planned - true "
    "mean footprint count) is what the tracking error cost each flown inflation (0 from coverage_inflation on).")


def _csv_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # full precision: the tables are compared across backends
    return str(value)


def _md_value(value: Any, form: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and not math.isfinite(value):
        return "nan"
    if form == "pct":
        return f"{100 * value:.1f}%"
    if form == "s":
        return str(value)
    return format(value, form)


def _csv(rows, columns) -> str:
    stream = io.StringIO()
    writer = csv.writer(stream, lineterminator="\n")
    writer.writerow([name for name, _, _ in columns])
    for row in rows:
        writer.writerow([_csv_value(get(row)) for _, get, _ in columns])
    return stream.getvalue()


def _markdown(rows, columns) -> str:
    lines = ["| " + " | ".join(name for name, _, _ in columns) + " |", "|" + " --- |" * len(columns)]
    lines += ["| " + " | ".join(_md_value(get(row), form) for _, get, form in columns) + " |" for row in rows]
    return "\n".join(lines)


def write_report(study) -> list[Path]:
    """Write the report of a `StudyResult` into its directory; returns the files written."""
    out = Path(study.out)
    spec = study.spec
    files = {
        "results.csv": _csv(study.results, CASE_COLUMNS),
        "recommendations.csv": _csv(study.recommendations, RECOMMENDATION_COLUMNS),
    }
    budget = ", ".join(spec.overrides) or "the scenario's"
    files["results.md"] = "\n".join([
        f"# Tracking study `{spec.name}`", "",
        f"Base scenario `{spec.scenario}`, settings {budget}; seed "
        f"{'of the scenario' if spec.seed is None else spec.seed} in every case. Tracking statistics over "
        f"{', '.join(spec.phases)} after {spec.warmup:g} s; errors horizontal (x, y).", "",
        "## Inflation each flight needs", "", _markdown(study.recommendations, RECOMMENDATION_COLUMNS), "",
        CRITERION, "", "## Cases", "", _markdown(study.results, CASE_COLUMNS), "",
        "![tracking error against speed](tracking_vs_speed.png) ![final margin against inflation](margin_vs_inflation.png)",
        "",
    ])
    files["study.json"] = json.dumps({
        "spec": spec_to_toml(spec), "backend": study.backend,
        "cases": [{"key": r.case.key, "label": r.case.label, "status": r.measurement.status, "ran": r.ran,
                   "wall_time": r.measurement.wall_time, "error": r.measurement.error} for r in study.results],
    }, indent=2, allow_nan=True) + "\n"
    written = []
    for name, text in files.items():
        (out / name).write_text(text)
        written.append(out / name)
    written += _plots(study, out)
    return written


def _plots(study, out: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    from mjtestbed.output import style  # the one look of Figs. 4-11

    with matplotlib.rc_context(style.plot_rc()):
        return _draw_plots(study, out, plt, style)


def _draw_plots(study, out: Path, plt, style) -> list[Path]:
    done = [r for r in study.results if r.completed]
    written = []

    # tracking error against speed: one line per controller (and wind level); inflation does not change a flight
    fig, axes = style.new_figure(2)
    lines: dict[tuple, dict[float, CaseResult]] = {}
    for r in done:
        lines.setdefault((r.case.controller, r.case.horizon, r.case.wind), {}).setdefault(r.case.v_max, r)
    for (controller, horizon, wind), points in lines.items():
        label = (controller if horizon is None else f"{controller} h={horizon}") + f", {wind.label}"
        speeds = sorted(points)
        for ax, figure in zip(axes, ("rms_xy", "max_xy")):
            ax.plot(speeds, [getattr(points[v].measurement, figure) for v in speeds], marker="o", label=label)
    for ax, title in zip(axes, ("RMS horizontal tracking error", "max horizontal tracking error")):
        style.finish_axes(ax, title=title, xlabel="speed bound v_max (m/s)", ylabel=f"{title.split()[0]} error (m)",
                          legend=ax is axes[0])
    written += style.save_figure(fig, out / "tracking_vs_speed")

    # final margin against inflation: the plan's S, and S - D with what the tracking error cost
    fig, axes = style.new_figure(2)
    flights: dict[tuple, list[CaseResult]] = {}
    for r in done:
        flights.setdefault(r.case.flight, []).append(r)
    colours = plt.get_cmap("tab20").colors  # a dozen flights stay distinguishable
    for i, group in enumerate(flights.values()):
        group.sort(key=lambda r: r.case.inflation)
        x = [100 * r.case.inflation for r in group]
        margin = [r.measurement.final_margin for r in group]
        colour = colours[i % len(colours)]
        axes[0].plot(x, margin, marker="o", color=colour, label=group[0].case.flight_label)
        axes[0].plot(x, [s - r.measurement.margin_loss for s, r in zip(margin, group)], marker=".", linestyle="--",
                     color=colour)
        axes[1].plot(x, [r.measurement.mean_accumulation for r in group], marker="o", color=colour)
    for ax in axes:
        ax.axvline(100 * PAPER_INFLATION, color="0.5", linestyle=":", linewidth=1)
    axes[0].axhline(0.0, color="0.5", linewidth=0.8)
    style.finish_axes(axes[0], title="final true margin S (solid) and S - D (dashed)", legend=True,
                      xlabel="consuming footprint inflation (%)", ylabel="S, S - D (units of Z / s)")
    style.finish_axes(axes[1], title="final mean accumulation Z", xlabel="consuming footprint inflation (%)",
                      ylabel="mean Z (units of Z)")
    written += style.save_figure(fig, out / "margin_vs_inflation")
    return written
