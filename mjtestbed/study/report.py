"""A study's report: the case table and the recommendations (CSV and Markdown), study.json, two plots.

The CSV tables hold only what the runs measured (no wall times, no cache flags), so the same spec and
seeds give byte-identical tables on either backend and after any resume; results.md adds the notes a
reader needs (which flight profile flew, no verdict at all, stale cases kept with --reuse-stale) and
study.json keeps the rest.
"""

from __future__ import annotations

import csv
import io
import json
import math
from pathlib import Path
from typing import Any, Callable

from mjtestbed import provenance
from mjtestbed.study.analysis import PAPER_INFLATION, CaseResult, Recommendation
from mjtestbed.study.spec import spec_to_toml


def scenario_sections():
    from mjtestbed.scenario import SECTIONS

    return SECTIONS


def summary_rows(study) -> list[dict]:
    """The short summary the command prints (or --json): one entry per flight."""
    rows = []
    for r, rec in zip(study.results, study.recommendations):
        rows.append({"key": r.case.key, "flight": rec.flight_label, "profile": rec.profile,
                     "status": r.measurement.status, "cached": not r.ran, "stale": r.stale,
                     "lp_margin": rec.final_margin, "flown_margin_rho": rec.flown_margin_rho,
                     "inflation_to_lp": None if rec.insufficient else rec.inflation_to_lp,
                     "inflation_to_positive": None if rec.insufficient else rec.inflation_to_positive,
                     "inflation_to_lp_settled": None if rec.insufficient_laps else rec.inflation_to_lp_settled,
                     "verdict": rec.verdict})
    return rows

# (column, value of a CaseResult, Markdown format)
CASE_COLUMNS: tuple[tuple[str, Callable[[CaseResult], Any], str], ...] = (
    ("key", lambda r: r.case.key, "s"),
    ("controller", lambda r: r.case.controller, "s"),
    ("horizon", lambda r: r.case.horizon, "s"),
    ("speed_scale", lambda r: r.case.speed_scale, "g"),
    ("v_max_mps", lambda r: r.case.v_max, ".2f"),
    ("wind_mps", lambda r: r.case.wind.speed, "g"),
    ("gust_mps", lambda r: r.case.wind.gust, "g"),
    ("profile", lambda r: r.measurement.profile, "s"),
    ("status", lambda r: r.measurement.status, "s"),
    ("sim_time_s", lambda r: r.measurement.sim_time, ".1f"),
    ("shaping_iterations", lambda r: r.measurement.shaping_iterations, "d"),
    ("settling_time_s", lambda r: r.measurement.settling_time, ".1f"),
    ("slowest_period_s", lambda r: r.measurement.slowest_period, ".1f"),
    ("samples", lambda r: r.measurement.samples, "d"),
    ("rms_xy_m", lambda r: r.measurement.rms_xy, ".4f"),
    ("p95_xy_m", lambda r: r.measurement.p95_xy, ".4f"),
    ("max_xy_m", lambda r: r.measurement.max_xy, ".4f"),
    ("mean_ref_speed_mps", lambda r: r.measurement.mean_ref_speed, ".2f"),
    ("final_margin", lambda r: r.measurement.final_margin, ".1f"),
    ("flown_margin_rho", lambda r: r.measurement.flown_margin_rho, ".1f"),
    ("flown_inflation", lambda r: r.measurement.flown_inflation, "pct"),
    ("flown_margin", lambda r: r.measurement.flown_margin, ".1f"),
    ("flown_change", lambda r: r.measurement.flown_change, ".2f"),
    ("flown_margin_settled", lambda r: r.measurement.flown_margin_settled, ".1f"),
    ("settled_change", lambda r: r.measurement.settled_change, ".2f"),
    ("flown_at", lambda r: " ".join(f"{100 * x:g}%:{m:.2f}" for x, m in r.measurement.flown_at), "s"),
    ("inflation_to_lp", lambda r: r.measurement.inflation_to_lp, "pct"),
    ("inflation_to_positive", lambda r: r.measurement.inflation_to_positive, "pct"),
    ("inflation_to_lp_settled", lambda r: r.measurement.inflation_to_lp_settled, "pct"),
    ("inflation_to_positive_settled", lambda r: r.measurement.inflation_to_positive_settled, "pct"),
    ("mean_accumulation", lambda r: r.measurement.mean_accumulation, ".2f"),
    ("max_accumulation", lambda r: r.measurement.max_accumulation, ".2f"),
    ("missed_coverage", lambda r: r.measurement.missed_coverage, "pct"),
    ("required_inflation", lambda r: r.measurement.required_inflation, "pct"),
    ("coverage_inflation", lambda r: r.measurement.coverage_inflation, "pct"),
    ("insufficient", lambda r: r.measurement.insufficient, "s"),
    ("insufficient_laps", lambda r: r.measurement.insufficient_laps, "s"),
)

RECOMMENDATION_COLUMNS: tuple[tuple[str, Callable[[Recommendation], Any], str], ...] = (
    ("flight", lambda r: r.flight_label + (" (stale)" if r.stale else ""), "s"),
    ("profile", lambda r: r.profile, "s"),
    ("rms_xy_m", lambda r: r.rms_xy, ".4f"),
    ("lp_margin", lambda r: r.final_margin, ".1f"),
    ("flown_margin_rho", lambda r: r.flown_margin_rho, ".1f"),
    ("flown_margin", lambda r: r.flown_margin, ".1f"),
    ("flown_inflation", lambda r: r.flown_inflation, "pct"),
    ("inflation_to_lp", lambda r: r.inflation_to_lp if r.insufficient is None else None, "pct"),
    ("inflation_to_positive", lambda r: r.inflation_to_positive if r.insufficient is None else None, "pct"),
    ("inflation_to_lp_settled", lambda r: r.inflation_to_lp_settled if r.insufficient_laps is None else None, "pct"),
    ("inflation_to_positive_settled",
     lambda r: r.inflation_to_positive_settled if r.insufficient_laps is None else None, "pct"),
    ("paper_inflation", lambda r: PAPER_INFLATION, "pct"),
    ("required_inflation", lambda r: r.required_inflation, "pct"),
    ("verdict", lambda r: r.verdict, "s"),
)

CRITERION = (
    "lp_margin is the plan's margin S (speed LP on the waypoints) at the last iteration; flown_margin_rho and "
    "flown_margin are the margin Z actually saw along the true flight (its worst over the last slowest period of "
    "settling), with the planning radius rho and with the flown inflation. inflation_to_lp is the smallest "
    "footprint inflation whose flown margin reaches S over that period, inflation_to_positive the smallest that "
    "keeps it > 0 (Z bounded along this flight); both by bisection on a replay of the footprint over the saved "
    "trajectory (mjtestbed/runtime/replay.py). "
    "required_inflation = max horizontal tracking error / (rho x world.scale) is the geometric bound (sufficient, "
    "not necessary). A flight that did not complete, never settled for three periods, ended with S <= 0 or whose "
    "worst flown margin still moved from one period to the next is 'insufficient' and recommends nothing from its "
    "worst window. flown_margin_settled (results) is the flown margin over the last whole laps of settling: where "
    "laps differ (gusts, a noisy position fix, robots holding each other) the worst window is the last lap's luck, "
    "whole laps keep Z bounded; inflation_to_lp_settled and inflation_to_positive_settled are the inflations that "
    "bring it to S and above 0 (the verdict's 'over whole laps'), given where it settled too (settled_change within "
    "the same bound; else insufficient_laps says why): then a flight whose worst window never settles still "
    "gets a verdict, over whole laps alone.")

def _csv_value(value: Any) -> str:
    if value is None:
        return ""
    if isinstance(value, float):
        return repr(value)  # full precision: the tables are compared across backends
    return str(value)


def _md_value(value: Any, form: str) -> str:
    if value is None:
        return "-"
    if isinstance(value, float) and math.isinf(value) and form == "pct":
        return "> 100%"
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
    stale = [r for r in study.results if r.stale]
    verdicts = [r for r in study.recommendations if r.insufficient is None or r.insufficient_laps is None]
    profiles = sorted({r.measurement.profile for r in study.results if r.measurement.status != "missing"})
    notes = []
    if "ideal" in profiles:
        notes.append("Flown on the ideal flight (true state, exact model): " + (
            "this scenario has no [flight] section, so flight_profile was not applied; regenerate with the lab "
            "profile once it exists." if "flight" not in scenario_sections() else "the spec asked for it."))
    if not verdicts:
        notes.append("**No verdict**: no case has enough data (see each verdict's reason); a study this short, "
                     "such as `--quick`, is a smoke test of the machinery, not a measurement.")
    if stale:
        notes.append(f"**Stale cases**: {len(stale)} case(s) were flown by other code than this one's "
                     f"({provenance.code_fingerprint()}) and kept on purpose (--reuse-stale): "
                     + ", ".join(r.case.key for r in stale) + ".")
    files["results.md"] = "\n".join([
        f"# Tracking study `{spec.name}`", "",
        f"Base scenario `{spec.scenario}`, flight profile(s) {', '.join(profiles) or '-'}, settings {budget}; seed "
        f"{'of the scenario' if spec.seed is None else spec.seed} in every case; code {provenance.code_fingerprint()}. "
        f"Tracking statistics over {', '.join(spec.phases)} after {spec.warmup:g} s; errors horizontal (x, y).", "",
        *[line for note in notes for line in (note, "")],
        "## Inflation each flight needs", "", _markdown(study.recommendations, RECOMMENDATION_COLUMNS), "",
        CRITERION, "", "## Cases", "", _markdown(study.results, CASE_COLUMNS), "",
        "![tracking error against speed](tracking_vs_speed.png) ![flown margin against inflation](margin_vs_inflation.png)",
        "",
    ])
    files["study.json"] = json.dumps({
        "spec": spec_to_toml(spec), "backend": study.backend,
        "code": provenance.code_fingerprint(),
        "cases": [{"key": r.case.key, "label": r.case.label, "status": r.measurement.status, "ran": r.ran,
                   "stale": r.stale, "wall_time": r.measurement.wall_time, "error": r.measurement.error,
                   "verdict": rec.verdict} for r, rec in zip(study.results, study.recommendations)],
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

    # flown margin against inflation (replayed), with each flight's LP margin S dashed
    fig, ax = style.new_figure(1)
    colours = plt.get_cmap("tab20").colors  # a dozen flights stay distinguishable
    for i, r in enumerate(done):
        if not r.measurement.flown_at:
            continue
        colour = colours[i % len(colours)]
        x, margin = zip(*r.measurement.flown_at)
        ax.plot([100 * v for v in x], margin, marker="o", color=colour, label=r.case.flight_label)
        ax.axhline(r.measurement.final_margin, color=colour, linestyle="--", linewidth=0.8)
    ax.axvline(100 * PAPER_INFLATION, color="0.5", linestyle=":", linewidth=1)
    ax.axhline(0.0, color="0.5", linewidth=0.8)
    style.finish_axes(ax, title="flown margin at the end of settling (solid), LP margin S (dashed)", legend=True,
                      xlabel="consuming footprint inflation (%)", ylabel="margin (units of Z / s)")
    written += style.save_figure(fig, out / "margin_vs_inflation")
    return written
