"""The flown margin of a saved flight at another footprint inflation, without flying it again.

Inflation only scales the footprint that consumes Z; it changes neither the planner (which plans with
the uninflated rho) nor the flight. So the flown margin at any inflation follows from what a run
directory already holds: the true positions (trajectory.npz, one sample per control step), the period
T_r each iteration looked back over (paths.npz `periods`; the learning lap before shaping), the points
of interest and phi (paths.npz) and c (scenario.toml). The replay feeds those samples to the run's own
`FlownMargin` (one definition of the flown margin), so at the run's own inflation it gives the
metrics.csv column to the last bit, and a study can try a dozen inflations in seconds.

The flown margin never falls when the inflation grows (a larger disc holds every sample a smaller one
held), which is what makes `minimal_inflation`'s bisection exact up to its tolerance.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import tomllib

from mjtestbed.errors import RunDirectoryError
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.rundir import read_metrics
from mjtestbed.runtime.flown import FlownMargin, settled_windows, window_samples
from mjtestbed.runtime.loop import initial_paths, lap_period
from mjtestbed.scenario import Scenario, from_dict

# metrics.csv columns the replay (and a study) reads
NEEDED_METRICS = ("iteration", "time", "phase", "stability_margin", "flown_margin", "flown_margin_planning_radius",
                  "tracking_error")
NEEDED_PATHS = ("iteration", "periods", "poi", "phi")
NEEDED_TRAJECTORY = ("time", "position", "reference")


def _load(path: Path, keys: Sequence[str]) -> dict[str, np.ndarray]:
    """The arrays ``keys`` of an npz file, read in full (a truncated file fails here, not later)."""
    try:
        with np.load(path) as data:
            missing = [k for k in keys if k not in data.files]
            if missing:
                raise RunDirectoryError(f"{path}: lacks {', '.join(missing)}")
            return {k: np.array(data[k]) for k in keys}
    except RunDirectoryError:
        raise
    except Exception as exc:  # zipfile.BadZipFile, EOFError, ValueError, OSError: a damaged or missing file
        raise RunDirectoryError(f"{path}: cannot be read ({type(exc).__name__}: {exc})") from None


def read_metrics_checked(run_dir: Path, columns: Sequence[str] = NEEDED_METRICS) -> dict[str, np.ndarray]:
    """metrics.csv with ``columns``, or RunDirectoryError naming what is wrong (garbage, a missing column)."""
    path = Path(run_dir) / "metrics.csv"
    try:
        metrics = read_metrics(path)
    except Exception as exc:
        raise RunDirectoryError(f"{path}: cannot be read ({type(exc).__name__}: {exc})") from None
    missing = [c for c in columns if c not in metrics]
    if missing:
        raise RunDirectoryError(f"{path}: lacks the column(s) {', '.join(missing)}")
    return metrics


@dataclass(frozen=True)
class FlightRecord:
    """What a run directory holds of one flight, arranged for replaying its footprint.

    Row i of metrics.csv measured its flown margin after the run's (i + 1) * substeps-th sample, over
    the periods ``periods[i]`` (N,).
    """

    scenario: Scenario
    planar: np.ndarray  # (t, N, 2) true positions, environment units
    phase: np.ndarray  # (rows,) str
    periods: np.ndarray  # (rows, N) s
    ends: np.ndarray  # (rows,) samples taken when each row's flown margin was measured
    metrics: dict  # metrics.csv's columns, cut to the rows the trajectory covers
    poi: np.ndarray
    phi: np.ndarray

    @property
    def rows(self) -> int:
        return len(self.ends)

    @classmethod
    def load(cls, run_dir: Path) -> "FlightRecord":
        run_dir = Path(run_dir)
        try:
            scenario = from_dict(tomllib.loads((run_dir / "scenario.toml").read_text()))
        except Exception as exc:
            raise RunDirectoryError(f"{run_dir / 'scenario.toml'}: cannot be read ({type(exc).__name__}: {exc})") \
                from None
        metrics = read_metrics_checked(run_dir)
        paths = _load(run_dir / "paths.npz", NEEDED_PATHS)
        trajectory = _load(run_dir / "trajectory.npz", NEEDED_TRAJECTORY)
        planar = WorldFrame(scenario.world.scale, scenario.world.altitude).to_env(trajectory["position"])
        n = scenario.robots.count
        learning = np.array([lap_period(p, scenario.speeds.learning) for p in initial_paths(scenario)])
        shaping_row = {int(k): i for i, k in enumerate(paths["iteration"])}
        periods = np.full((len(metrics["iteration"]), n), np.nan)
        for i, (iteration, phase) in enumerate(zip(metrics["iteration"], metrics["phase"])):
            if phase == "learning":
                periods[i] = learning
            elif int(iteration) in shaping_row:
                periods[i] = paths["periods"][shaping_row[int(iteration)]]
        substeps = scenario.control_steps_per_iteration
        ends = substeps * np.arange(1, len(periods) + 1)
        kept = int(np.searchsorted(ends, len(planar), side="right"))  # rows whose samples were all saved
        return cls(scenario, planar, metrics["phase"][:kept], periods[:kept], ends[:kept],
                   {k: v[:kept] for k, v in metrics.items()}, paths["poi"], paths["phi"])

    def radius(self, inflation: float) -> float:
        """The consuming radius at ``inflation``: the scenario's own definition (SensorSection.consume_radius)."""
        return dataclasses.replace(self.scenario.sensor, consume_inflation=float(inflation)).consume_radius

    def flown_margins(self, inflations: Sequence[float], rows: Sequence[int] | None = None, *,
                      settled: bool = False) -> np.ndarray:
        """(len(inflations) + 1, len(rows)): the flown margin of each row at each inflation, and in the last
        line at the planning radius rho (no inflation). ``rows`` default: every row. ``settled``: the
        settled flown margin instead (metrics.csv flown_margin_settled: whole laps of the settling flown up
        to the row; NaN for a row outside settling).

        The samples fed start where the earliest requested window begins, so one row costs its window.
        """
        rows = np.arange(self.rows) if rows is None else np.asarray(rows, dtype=int) % max(self.rows, 1)
        radii = [self.radius(x) for x in inflations] + [self.scenario.sensor.rho]
        out = np.full((len(radii), len(rows)), np.nan)
        looks = [self._look_back(int(r), settled) for r in rows]  # the seconds each robot's window spans
        wanted = [j for j, look in enumerate(looks) if look is not None]
        if not wanted:
            return out
        dt = self.scenario.control_dt
        windows = {j: max((window_samples(float(t), dt) for t in looks[j]), default=0) for j in wanted}
        # every requested window lies after `first`; a window longer than the flight so far starts at 0, as in the run
        first = max(0, min(int(self.ends[rows[j]]) - windows[j] for j in wanted))
        tracker = FlownMargin(self.poi, self.phi, consumption_rate=self.scenario.sensor.consumption_rate, radii=radii,
                              n_robots=self.planar.shape[1], sample_dt=dt, longest_window=max(windows.values()))
        sample = first
        for j in sorted(wanted, key=lambda j: self.ends[rows[j]]):
            end = int(self.ends[rows[j]])
            while sample < end:
                tracker.sample(self.planar[sample])
                sample += 1
            out[:, j] = tracker.margins(looks[j])
        return out

    def _look_back(self, row: int, settled: bool) -> np.ndarray | None:
        """(N,) the seconds robot r's window of ``row`` spans: its period T_r, or with ``settled`` its
        settled window (runtime/flown.settled_windows of the settling flown up to the row); None: a
        settled window of a row outside settling."""
        if not settled:
            return self.periods[row]
        since = self._settling_since[row]
        if math.isnan(since):
            return None
        return settled_windows(self.periods[row], float(self.metrics["time"][row]) - since)

    @functools.cached_property
    def _settling_since(self) -> np.ndarray:
        """(rows,) the flight time the settling of each row began at, NaN outside settling: the end of the
        row before its run of settling rows, as the run's Run.settling_since."""
        time, out, since = self.metrics["time"], np.full(self.rows, np.nan), math.nan
        for row, phase in enumerate(self.phase):
            if phase != "settling":
                since = math.nan
                continue
            if math.isnan(since):
                since = float(time[row - 1]) if row > 0 else 0.0
            out[row] = since
        return out

    def worst_margin(self, inflation: float, rows: Sequence[int] = (-1,), *, settled: bool = False) -> float:
        """The lowest flown margin (``settled``: settled flown margin) over ``rows`` at ``inflation`` (NaN if
        any is missing)."""
        return float(np.min(self.flown_margins([inflation], rows=rows, settled=settled)[0]))

    def minimal_inflation(self, target: float, *, strict: bool = False, rows: Sequence[int] = (-1,),
                          upper: float = 1.0, tol: float = 1e-4, settled: bool = False) -> float:
        """The smallest inflation in [0, upper] whose flown margin (``settled``: settled flown margin) is
        >= ``target`` (> if ``strict``) at every one of ``rows``, to ``tol`` above the true value; inf if
        not even ``upper`` reaches it, NaN if a row has no flown margin.

        Bisection on the replay: the flown margin is a non-decreasing step function of the inflation.
        """
        def reaches(x: float) -> bool:
            margin = self.worst_margin(x, rows, settled=settled)
            return margin > target if strict else margin >= target

        if not (math.isfinite(target) and math.isfinite(self.worst_margin(upper, rows, settled=settled))):
            return math.nan
        if reaches(0.0):
            return 0.0
        if not reaches(upper):
            return math.inf
        low, high = 0.0, float(upper)
        while high - low > tol:
            middle = 0.5 * (low + high)
            if reaches(middle):
                high = middle
            else:
                low = middle
        return high


def replay_flown_margin(run_dir: Path, inflation: float, rows: Sequence[int] | None = None) -> np.ndarray:
    """The flown margin (consuming footprint at ``inflation``) of the given metrics rows of a saved run."""
    return FlightRecord.load(run_dir).flown_margins([inflation], rows=rows)[0]
