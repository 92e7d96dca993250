"""What a case's run directory says about tracking and coverage, and the inflation each flight needs.

The criterion. The speed LP plans with footprint radius rho around the *reference*; Z is consumed by
the footprint of radius rho (1 + inflation) around the *true* position. If the horizontal tracking
error e never exceeds rho * inflation, the true footprint contains the planned one at every instant
(|q - p| <= |q - ref| + e <= rho (1 + inflation)), so every point gets at least the coverage the plan
counted on, the true margin is at least the planned margin S, and Z stays bounded whenever S > 0.
The inflation a flight needs is therefore

    required_inflation = max_t,r e_xy / (rho * world.scale)      (over the analysis window)

set beside the paper's 5%. It is sufficient and geometry-free. Two figures measured on the same
trajectory cross-check it: `coverage_inflation`, the smallest inflation at which the true footprint
contained the planned one at every sample for the actual points of interest (never above
`required_inflation`), and, per flown inflation, `margin_loss` D = c * max_q (planned - true mean
footprint count at q): the margin the tracking error cost (true margin >= S - D over whole periods).
D is 0 for every inflation >= coverage_inflation.

The analysis window is the samples after `warmup` seconds whose outer-loop iteration is in one of
the spec's `phases`. Errors are horizontal (x, y): the footprint is a disc in the plane, altitude
error does not move it (metrics.csv's tracking_error is 3-D).
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import tomllib

from mjtestbed.rundir import read_metrics
from mjtestbed.scenario import from_dict
from mjtestbed.study.spec import Case

PAPER_INFLATION = 0.05
NAN = float("nan")


@dataclass(frozen=True)
class Measurement:
    """The figures of one run directory (NaN where the run left nothing to measure)."""

    status: str  # summary.json's status, or "missing"
    sim_time: float  # s
    wall_time: float  # s
    samples: int  # control-rate samples in the analysis window
    rms_xy: float  # m, RMS over the window and the robots of |position - reference| in x, y
    p95_xy: float  # m
    max_xy: float  # m
    mean_ref_speed: float  # m/s, mean speed of the references in the window
    final_margin: float  # the true stability margin S at the last iteration
    mean_accumulation: float  # final mean_q Z
    max_accumulation: float  # final max_q Z
    missed_coverage: float  # share of planned footprint-point contacts the true footprint missed
    margin_loss: float  # D = c * max_q (planned - true mean footprint count), >= 0
    required_inflation: float  # max_xy / rho_m
    p95_inflation: float  # p95_xy / rho_m
    coverage_inflation: float  # smallest inflation whose true footprint held the planned one at every sample
    error: str | None = None


@dataclass(frozen=True)
class CaseResult:
    """A case and what its run measured; ``ran`` is whether this invocation flew it (else: cached)."""

    case: Case
    measurement: Measurement
    ran: bool

    @property
    def completed(self) -> bool:
        return self.measurement.status == "completed"


def _missing(status: str, error: str | None) -> Measurement:
    return Measurement(status, NAN, NAN, 0, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, error)


def measure_run(run_dir: Path, *, warmup: float, phases: Sequence[str], error: str | None = None) -> Measurement:
    """Measure one run directory (DESIGN.md section 5) over the analysis window."""
    run_dir = Path(run_dir)
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        scenario = from_dict(tomllib.loads((run_dir / "scenario.toml").read_text()))
        trajectory = np.load(run_dir / "trajectory.npz")
        points = np.load(run_dir / "paths.npz")
        metrics = read_metrics(run_dir)
    except (OSError, ValueError, KeyError) as exc:  # a run that died before writing its files
        return _missing("missing", error or f"{type(exc).__name__}: {exc}")
    final = summary.get("final") or {}
    time = trajectory["time"]
    position, reference = trajectory["position"], trajectory["reference"]
    in_window = np.zeros(len(time), dtype=bool)
    if len(time) and len(metrics["time"]):
        # a sample at time t belongs to the iteration whose flight started before t (the loop's order)
        row = np.clip(np.searchsorted(metrics["time"], time, side="left") - 1, 0, len(metrics["time"]) - 1)
        in_window = (time > warmup + 1e-9) & np.isin(metrics["phase"][row], list(phases))
    world, sensor = scenario.world, scenario.sensor
    rho_m = sensor.rho * world.scale
    error_xy = np.linalg.norm(position[..., :2] - reference[..., :2], axis=-1)[in_window]  # (t, N)
    speed = NAN
    if in_window.sum() >= 2:
        steps = np.flatnonzero(in_window[1:] & in_window[:-1])
        if len(steps):
            dt = time[steps + 1] - time[steps]
            speed = float(np.mean(np.linalg.norm(reference[steps + 1, :, :2] - reference[steps, :, :2], axis=-1)
                                  / dt[:, None]))
    if error_xy.size:
        rms, p95, largest = (float(np.sqrt(np.mean(error_xy**2))), float(np.percentile(error_xy, 95)),
                             float(np.max(error_xy)))
    else:
        rms = p95 = largest = NAN
    coverage = _coverage(points["poi"], position[in_window] / world.scale, reference[in_window] / world.scale,
                         rho=sensor.rho, radius=sensor.consume_radius, consumption_rate=sensor.consumption_rate)
    return Measurement(
        status=summary.get("status", "missing"), sim_time=float(summary.get("sim_time", NAN)),
        wall_time=float(summary.get("wall_time", NAN)), samples=int(in_window.sum()), rms_xy=rms, p95_xy=p95,
        max_xy=largest, mean_ref_speed=speed, final_margin=_number(final.get("stability_margin")),
        mean_accumulation=_number(final.get("mean_accumulation")),
        max_accumulation=_number(final.get("max_accumulation")), missed_coverage=coverage[0],
        margin_loss=coverage[1], required_inflation=largest / rho_m, p95_inflation=p95 / rho_m,
        coverage_inflation=coverage[2], error=error or summary.get("error"),
    )


def _number(value) -> float:
    return NAN if value is None else float(value)


def _coverage(poi: np.ndarray, position: np.ndarray, reference: np.ndarray, *, rho: float, radius: float,
              consumption_rate: float) -> tuple[float, float, float]:
    """(missed share, margin loss D, coverage inflation) of true vs planned footprints; env units, (t, N, 2+)."""
    if len(position) == 0 or len(poi) == 0:
        return NAN, NAN, NAN
    to_ref = np.linalg.norm(reference[:, :, None, :2] - poi[None, None], axis=-1)  # (t, N, m)
    to_pos = np.linalg.norm(position[:, :, None, :2] - poi[None, None], axis=-1)
    planned, real = to_ref <= rho, to_pos <= radius
    contacts = int(planned.sum())
    missed = float((planned & ~real).sum() / contacts) if contacts else 0.0
    deficit = np.mean(planned.sum(axis=1) - real.sum(axis=1), axis=0)  # (m,) mean footprint count lost
    loss = consumption_rate * max(0.0, float(np.max(deficit)))
    needed = max(0.0, float(np.max(to_pos[planned])) / rho - 1.0) if contacts else 0.0
    return missed, loss, needed


# -- the inflation each flight needs -------------------------------------------------------------------

@dataclass(frozen=True)
class Recommendation:
    """The inflation one flight (controller, horizon, speed, wind) needs, from its cases' measurements."""

    flight_label: str
    controller: str
    horizon: int | None
    speed_scale: float
    wind_speed: float
    gust_intensity: float
    v_max: float  # m/s
    max_xy: float  # m
    p95_xy: float  # m
    required_inflation: float  # the criterion: max_xy / rho_m
    p95_inflation: float  # the same from the 95th percentile (not sufficient: for comparison)
    coverage_inflation: float  # exact on this trajectory and these points of interest
    flown: tuple  # the inflations flown for this flight
    lossless: tuple  # the flown inflations whose true footprint lost no planned coverage (margin_loss == 0)
    consistent: bool  # every flown inflation >= required_inflation was lossless, and Z fell with inflation
    final_margin: float  # S of the plan: Z stays bounded with the required inflation only if S > 0
    paper_enough: bool  # the paper's 5% >= required_inflation

    @property
    def verdict(self) -> str:
        if not math.isfinite(self.required_inflation):
            return "no tracking samples in the analysis window: lower warmup or widen phases"
        need = f"{100 * self.required_inflation:.1f}%"
        paper = "5% is enough" if self.paper_enough else "5% is not enough"
        if not self.final_margin > 0:
            return (f"needs {need} ({paper}); the plan's own S = {self.final_margin:.3g} <= 0 (budget too short?), "
                    "so no inflation carries the LP's guarantee yet")
        return f"Z bounded from {need} ({paper})"


def recommend(results: Sequence[CaseResult]) -> tuple[Recommendation, ...]:
    """One recommendation per flight, from its completed cases (flights with none are left out)."""
    flights: dict[tuple, list[CaseResult]] = {}
    for result in results:
        if result.completed:
            flights.setdefault(result.case.flight, []).append(result)
    recommendations = []
    for group in flights.values():
        group = sorted(group, key=lambda r: r.case.inflation)
        case = group[0].case
        # Inflation only scales the consuming footprint, so every case of a flight flew the same trajectory;
        # the worst figure over them is taken in case they did not.
        required = max(r.measurement.required_inflation for r in group)
        lossless = tuple(r.case.inflation for r in group if r.measurement.margin_loss == 0.0)
        covering = [r for r in group if r.case.inflation >= required]
        z = [r.measurement.mean_accumulation for r in group]
        consistent = all(r.measurement.margin_loss == 0.0 for r in covering) and all(
            later <= earlier for earlier, later in zip(z, z[1:]))
        recommendations.append(Recommendation(
            flight_label=case.flight_label, controller=case.controller, horizon=case.horizon,
            speed_scale=case.speed_scale, wind_speed=case.wind.speed, gust_intensity=case.wind.gust, v_max=case.v_max,
            max_xy=max(r.measurement.max_xy for r in group), p95_xy=max(r.measurement.p95_xy for r in group),
            required_inflation=required, p95_inflation=max(r.measurement.p95_inflation for r in group),
            coverage_inflation=max(r.measurement.coverage_inflation for r in group),
            flown=tuple(r.case.inflation for r in group), lossless=lossless, consistent=consistent,
            final_margin=min(r.measurement.final_margin for r in group),
            paper_enough=bool(PAPER_INFLATION >= required) if math.isfinite(required) else False,
        ))
    return tuple(recommendations)
