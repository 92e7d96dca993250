"""What a case's run directory says about tracking and coverage, and the inflation its flight needs.

The flown margin (runtime/flown.py) is the answer from the true flight: the margin min_q c sum_r
(share of robot r's last period T_r with q inside its consuming footprint) - phi(q) that Z actually
saw. Inflation scales only that footprint, so a case is flown once and its flown margin at any
inflation is replayed over its saved trajectory (runtime/replay.py).

A physics flight is not exactly periodic with its LP period (the robots lag, two robots have two
periods), so even in steady state the flown margin moves from row to row as its window slides over
the flight. The study therefore takes the *worst* flown margin over the last slowest period P of
settling (the rows whose window lies inside settling) and reports:

    flown_margin_rho        the worst flown margin with the planning radius rho (no inflation)
    flown_margin            ... with the inflation it flew (the scenario's, the paper's 5%)
    flown_at                ... at each inflation of sweep.inflation (replayed)
    flown_margin_settled    at the flown inflation, over the last whole laps of settling (metrics.csv's), beside
                            the worst window: where laps differ (gusts, robots holding each other) the worst
                            window is the last lap's luck, whole laps are what keeps Z bounded
    inflation_to_lp         the smallest inflation whose flown margin reaches the plan's LP margin S
                            at every row of that period
    inflation_to_positive   the smallest that keeps it > 0 there (Z bounded along this flight)
    inflation_to_lp_settled, inflation_to_positive_settled
                            the same for the settled flown margin at the last row: over whole laps. The
                            verdict reads the worst window (every lap of the last period must reach
                            S); where laps differ the whole-lap figures say what keeps Z bounded on average

all by bisection on the replay (the flown margin never falls when the inflation grows).

Verdicts only from enough data: a case gives a number only when it completed, reached settling, the
plan's S is positive (shaping converged to paths that cover every point of interest), settling lasted
three slowest periods (one to fill the flown margin's window, two to compare) and the flown margin has
settled: its worst value over the last period differs from the period before by at most
SETTLED_CHANGE. Otherwise the case is "insufficient: <why>" and no inflation is recommended from its worst
window. The whole-lap figures have their own last condition: the settled flown margin at the last row differs
from the one a slowest period earlier by at most SETTLED_CHANGE (`insufficient_laps`). Where laps differ
(outdoors the position fix's noise makes each lap's worst window luck: its worst value moves by tens from one
period to the next) the whole laps may still settle, and the verdict is then theirs alone.

Two geometric figures cross-check it: `required_inflation` = max horizontal tracking error / (rho
world.scale) over the analysis window (with it the true footprint contains the planned one at every
instant: sufficient, geometry-free) and `coverage_inflation`, the smallest inflation at which that held
for the actual points of interest. Tracking errors are horizontal (x, y) over the samples after
`warmup` seconds whose iteration is in one of the spec's `phases`.
"""

from __future__ import annotations

import json
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import tomllib

from mjtestbed.errors import RunDirectoryError
from mjtestbed.runtime.replay import FlightRecord
from mjtestbed.study.spec import Case

PAPER_INFLATION = 0.05
NAN = float("nan")
# The flown margin has settled when its worst value over the last period differs from the worst over
# the period before by at most this share of |S| (and at least 1, in the margin's units of Z per second).
SETTLED_CHANGE = 0.1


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
    profile: str = "ideal"  # the [flight] profile flown
    shaping_iterations: int = 0  # path-shaping and settling iterations flown
    settling_time: float = 0.0  # s of settling flown
    slowest_period: float = NAN  # s, the longest T_r at the last iteration
    flown_inflation: float = NAN  # the inflation the run flew (its metrics.csv flown_margin's)
    flown_margin: float = NAN  # worst over the last period, at flown_inflation (metrics.csv flown_margin)
    flown_margin_rho: float = NAN  # worst over the last period, planning radius (flown_margin_planning_radius)
    flown_change: float = NAN  # worst flown margin of the last period minus that of the period before
    flown_margin_settled: float = NAN  # over the last whole laps of settling, at flown_inflation (its last row)
    settled_change: float = NAN  # flown_margin_settled at the last row minus that one slowest period earlier
    flown_at: tuple = ()  # ((inflation, replayed worst flown margin over the last period), ...) over sweep.inflation
    inflation_to_lp: float = NAN  # smallest inflation whose flown margin >= final_margin (replay); inf: > 100%
    inflation_to_positive: float = NAN  # smallest inflation whose flown margin > 0 (replay); inf: > 100%
    inflation_to_lp_settled: float = NAN  # ... whose settled flown margin (last row) >= final_margin
    inflation_to_positive_settled: float = NAN  # ... whose settled flown margin (last row) > 0
    insufficient: str | None = "no run"  # why the case supports no verdict; None: it does
    insufficient_laps: str | None = "no run"  # ... no verdict over whole laps (settled flown margin); None: it does


@dataclass(frozen=True)
class CaseResult:
    """A case and what its run measured; ``ran`` is whether this invocation flew it (else: cached);
    ``stale``: cached from other code than this one's, kept on purpose (--reuse-stale)."""

    case: Case
    measurement: Measurement
    ran: bool
    stale: bool = False

    @property
    def completed(self) -> bool:
        return self.measurement.status == "completed"


def _missing(status: str, error: str | None) -> Measurement:
    return Measurement(status, NAN, NAN, 0, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, NAN, error,
                       insufficient=f"no readable run ({error})" if error else "no readable run",
                       insufficient_laps=f"no readable run ({error})" if error else "no readable run")


def measure_run(run_dir: Path, *, warmup: float, phases: Sequence[str], error: str | None = None,
                inflations: Sequence[float] = ()) -> Measurement:
    """Measure one run directory (DESIGN.md section 5) over the analysis window, and replay its footprint
    at each of ``inflations``."""
    run_dir = Path(run_dir)
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
        record = FlightRecord.load(run_dir)
        trajectory = np.load(run_dir / "trajectory.npz")
    except (OSError, ValueError, KeyError, RunDirectoryError) as exc:  # a run that died before writing its files
        return _missing("missing", error or f"{type(exc).__name__}: {exc}")
    scenario, metrics = record.scenario, record.metrics
    points = {"poi": record.poi}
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
    status = summary.get("status", "missing")
    flown = _flown(record, status, inflations)
    return Measurement(
        status=summary.get("status", "missing"), sim_time=float(summary.get("sim_time", NAN)),
        wall_time=float(summary.get("wall_time", NAN)), samples=int(in_window.sum()), rms_xy=rms, p95_xy=p95,
        max_xy=largest, mean_ref_speed=speed, final_margin=_number(final.get("stability_margin")),
        mean_accumulation=_number(final.get("mean_accumulation")),
        max_accumulation=_number(final.get("max_accumulation")), missed_coverage=coverage[0],
        margin_loss=coverage[1], required_inflation=largest / rho_m, p95_inflation=p95 / rho_m,
        coverage_inflation=coverage[2], error=error or summary.get("error"),
        profile=_profile(run_dir), **flown,
    )


def _profile(run_dir: Path) -> str:
    """The [flight] profile of the run's scenario.toml; "ideal" when it has no [flight] section (today's flight)."""
    table = tomllib.loads((Path(run_dir) / "scenario.toml").read_text())
    return str(table.get("flight", {}).get("profile", "ideal"))


def _flown(record: FlightRecord, status: str, inflations: Sequence[float]) -> dict:
    """The flown-margin figures of the last period of settling, and why they support no verdict (or None)."""
    metrics, loop = record.metrics, record.scenario.loop
    phase = record.phase
    settling = np.flatnonzero(phase == "settling")
    shaping = int(np.sum(phase != "learning"))
    figures: dict = {"shaping_iterations": shaping, "settling_time": len(settling) / loop.outer_hz,
                     "flown_inflation": record.scenario.sensor.consume_inflation}
    if not record.rows:
        return {**figures, "insufficient": "no iteration flown"}
    periods = record.periods[-1]
    slowest = float(np.max(periods)) if np.all(np.isfinite(periods)) else NAN
    figures["slowest_period"] = slowest
    lp = float(metrics["stability_margin"][-1])
    period_rows = max(1, math.ceil(slowest * loop.outer_hz - 1e-9)) if math.isfinite(slowest) else 0
    # the settling rows whose window (the slowest period) lies inside settling
    inside = settling[settling - settling[0] + 1 >= period_rows] if len(settling) and period_rows else settling[:0]
    last = inside[-period_rows:] if len(inside) else np.array([record.rows - 1])
    figures.update(flown_margin=float(np.min(metrics["flown_margin"][last])),
                   flown_margin_rho=float(np.min(metrics["flown_margin_planning_radius"][last])))
    settled = metrics.get("flown_margin_settled")  # (runs before it have no such column)
    if settled is not None and len(settling):
        figures["flown_margin_settled"] = float(settled[settling[-1]])
    if period_rows and len(inside) >= 2 * period_rows:
        before = inside[-2 * period_rows:-period_rows]
        figures["flown_change"] = figures["flown_margin"] - float(np.min(metrics["flown_margin"][before]))
        if settled is not None:
            figures["settled_change"] = float(settled[inside[-1]]) - float(settled[before[-1]])
    if len(inflations):
        grid = record.flown_margins(inflations, rows=last)[:-1]
        figures["flown_at"] = tuple((float(x), float(np.min(m))) for x, m in zip(inflations, grid))
    if math.isfinite(lp):
        figures["inflation_to_lp"] = record.minimal_inflation(lp, rows=last)
        figures["inflation_to_positive"] = record.minimal_inflation(0.0, strict=True, rows=last)
        if len(settling):
            last_settling = [int(settling[-1])]
            figures["inflation_to_lp_settled"] = record.minimal_inflation(lp, rows=last_settling, settled=True)
            figures["inflation_to_positive_settled"] = record.minimal_inflation(0.0, strict=True, rows=last_settling,
                                                                                settled=True)
    figures["insufficient"] = _insufficient(status, shaping, figures, lp)
    figures["insufficient_laps"] = _insufficient(status, shaping, figures, lp, whole_laps=True)
    return figures


def _insufficient(status: str, shaping: int, figures: dict, lp: float, *, whole_laps: bool = False) -> str | None:
    """Why the case gives no verdict from its worst one-lap window (or, ``whole_laps``, from its settled flown
    margin), or None. The same conditions for both but the last: the figure read must have settled."""
    if status != "completed":
        return f"the run is {status}"
    if shaping == 0:
        return "never reached path shaping"
    if figures["settling_time"] == 0:
        return "never reached settling (raise loop.shaping_iterations / loop.settle_periods)"
    if not lp > 0:
        return f"the plan's LP margin S = {lp:.3g} <= 0: shaping has not converged (raise loop.shaping_iterations)"
    slowest = figures["slowest_period"]
    if not math.isfinite(figures.get("flown_change", NAN)):
        return (f"settling lasted {figures['settling_time']:.1f} s, less than three slowest periods "
                f"(3 x {slowest:.1f} s): one fills the flown margin's window, two compare (raise loop.settle_periods)")
    tolerance = max(SETTLED_CHANGE * abs(lp), 1.0)
    if whole_laps:
        change = figures.get("settled_change", NAN)
        if not math.isfinite(change):
            return "no flown margin over whole laps (a run from before metrics.csv had flown_margin_settled)"
        if abs(change) > tolerance:
            return (f"the flown margin over whole laps has not settled (it moved by {change:+.3g} in the last "
                    f"period; at most {tolerance:.3g})")
        return None
    if abs(figures["flown_change"]) > tolerance:
        return (f"the flown margin has not settled (its worst value moved by {figures['flown_change']:+.3g} from one "
                f"period to the next; at most {tolerance:.3g})")
    return None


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

def _pct(x: float) -> str:
    if math.isinf(x):
        return "> 100%"
    return f"{100 * x:.1f}%"


@dataclass(frozen=True)
class Recommendation:
    """The inflation one flight (controller, horizon, speed, wind) needs, from its flown margin replayed.

    ``insufficient`` is why the flight supports no verdict (then no inflation is recommended from it).
    """

    flight_label: str
    controller: str
    horizon: int | None
    speed_scale: float
    wind_speed: float
    gust_intensity: float
    v_max: float  # m/s
    profile: str
    rms_xy: float  # m
    max_xy: float  # m
    final_margin: float  # the plan's LP margin S at the last iteration
    flown_margin_rho: float  # flown margin without inflation (planning radius)
    flown_inflation: float
    flown_margin: float  # flown margin at flown_inflation
    flown_at: tuple  # ((inflation, flown margin), ...) replayed
    inflation_to_lp: float
    inflation_to_positive: float
    inflation_to_lp_settled: float  # the same over whole laps of settling (settled flown margin)
    inflation_to_positive_settled: float
    required_inflation: float  # the geometric bound max_xy / rho_m (sufficient, not necessary)
    coverage_inflation: float
    insufficient: str | None
    insufficient_laps: str | None = "not measured"  # why no verdict over whole laps either; None: one (below)
    stale: bool = False  # flown by other code than this one's (--reuse-stale)

    @property
    def paper_enough(self) -> bool:
        """The paper's 5% brings the flown margin up to the plan's S."""
        return self.insufficient is None and PAPER_INFLATION >= self.inflation_to_lp

    @property
    def verdict(self) -> str:
        """From the worst one-lap window when it settled (and the whole laps beside it); where laps differ too
        much for that (a noisy position fix, gusts: the worst lap is luck) but the whole laps settled, from
        those alone; else why neither gives one."""
        if self.insufficient is not None:
            if self.insufficient_laps is not None:
                return f"insufficient: {self.insufficient}"
            paper = "5% is enough" if PAPER_INFLATION >= self.inflation_to_lp_settled else "5% is not enough"
            return (f"over whole laps {_pct(self.inflation_to_lp_settled)} reaches the LP margin ({paper}), "
                    f"{_pct(self.inflation_to_positive_settled)} keeps the flown margin > 0; one lap gives no "
                    f"verdict: {self.insufficient}")
        paper = "5% is enough" if self.paper_enough else "5% is not enough"
        laps = (f"over whole laps {_pct(self.inflation_to_lp_settled)} and {_pct(self.inflation_to_positive_settled)}"
                if self.insufficient_laps is None else f"over whole laps no verdict: {self.insufficient_laps}")
        return (f"{_pct(self.inflation_to_lp)} reaches the LP margin ({paper}); {_pct(self.inflation_to_positive)} "
                f"keeps the flown margin > 0; {laps}")


def recommend(results: Sequence) -> tuple[Recommendation, ...]:
    """One recommendation per case (each case is one flight), in the cases' order."""
    out = []
    for result in results:
        case, m = result.case, result.measurement
        out.append(Recommendation(
            flight_label=case.flight_label, controller=case.controller, horizon=case.horizon,
            speed_scale=case.speed_scale, wind_speed=case.wind.speed, gust_intensity=case.wind.gust, v_max=case.v_max,
            profile=m.profile, rms_xy=m.rms_xy, max_xy=m.max_xy, final_margin=m.final_margin,
            flown_margin_rho=m.flown_margin_rho, flown_inflation=m.flown_inflation, flown_margin=m.flown_margin,
            flown_at=m.flown_at, inflation_to_lp=m.inflation_to_lp, inflation_to_positive=m.inflation_to_positive,
            inflation_to_lp_settled=m.inflation_to_lp_settled,
            inflation_to_positive_settled=m.inflation_to_positive_settled,
            required_inflation=m.required_inflation, coverage_inflation=m.coverage_inflation,
            insufficient=m.insufficient, insufficient_laps=m.insufficient_laps, stale=getattr(result, "stale", False)))
    return tuple(out)
