"""Independent checks of a run directory's flight quantities: plain loops over trajectory.npz.

Nothing here uses mjtestbed.runtime.flown: the flown margin is recounted sample by sample over each window of a spread of rows
(no running sums, no ring buffer), from the files a user has (scenario.toml, metrics.csv, paths.npz,
trajectory.npz).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import tomllib

from mjtestbed.rundir import read_metrics


def horizontal_speeds(run_dir: Path, key: str) -> tuple[np.ndarray, np.ndarray]:
    """(t - 1, N) |dx/dt| of trajectory.npz[key] in the horizontal plane (m/s) by finite differences
    between its samples, and the sample steps (t - 1,) in seconds."""
    trajectory = np.load(Path(run_dir) / "trajectory.npz")
    steps = np.diff(trajectory["time"])
    moves = np.linalg.norm(np.diff(trajectory[key][:, :, :2], axis=0), axis=-1)
    return moves / steps[:, None], steps


def flown_margins_by_loops(run_dir: Path, rows) -> dict[str, np.ndarray]:
    """The flown margins of the given metrics rows recounted: {"flown_margin", "flown_margin_planning_radius",
    "flown_margin_settled"}, each (len(rows),). A loop over the window's samples, one point of interest ... at
    a time is slow in Python, so the check takes a spread of rows rather than all of them.

    Row k's window for robot r is the last round(T_r * control_hz) trajectory samples up to the end
    of the row's flight (time + 1 / outer_hz), or all of them if fewer exist; T_r is paths.npz
    `periods` in shaping and settling, the lap of the initial path at the learning speed in learning.
    The settled margin (consuming radius, settling rows only, NaN elsewhere) takes K_r whole periods instead:
    as many as fit in the settling flown by the row's end (from the first row of its run of settling rows),
    but no more than in two periods of the slowest robot, and at least one.
    """
    run_dir = Path(run_dir)
    scenario = tomllib.loads((run_dir / "scenario.toml").read_text())
    sensor, loop = scenario["sensor"], scenario["loop"]
    c, scale = sensor["consumption_rate"], scenario["world"]["scale"]
    radii = {"flown_margin": sensor["rho"] * (1 + sensor["consume_inflation"]),
             "flown_margin_planning_radius": sensor["rho"]}
    metrics, paths = read_metrics(run_dir), np.load(run_dir / "paths.npz")
    trajectory = np.load(run_dir / "trajectory.npz")
    planar = trajectory["position"][:, :, :2] / scale  # (t, N, 2) environment units
    times = trajectory["time"]
    poi, phi = paths["poi"], paths["phi"]
    initial = paths["waypoints"][0]
    laps = [np.sum(np.linalg.norm(np.roll(p, -1, 0) - p, axis=1)) / scenario["speeds"]["learning"] for p in initial]
    shaping_row = {int(k): i for i, k in enumerate(paths["iteration"])}
    settled_radius = radii["flown_margin"]
    out = {name: np.full(len(rows), np.nan) for name in (*radii, "flown_margin_settled")}
    for i, row in enumerate(rows):
        iteration, start, phase = metrics["iteration"][row], metrics["time"][row], metrics["phase"][row]
        periods = laps if phase == "learning" else paths["periods"][shaping_row[int(iteration)]]
        end = int(np.searchsorted(times, start + 1.0 / loop["outer_hz"] + 1e-9, side="right"))
        names, lap_counts = dict(radii), {name: np.ones(len(periods)) for name in radii}
        if phase == "settling":
            settling_from = row
            while settling_from > 0 and metrics["phase"][settling_from - 1] == "settling":
                settling_from -= 1
            span = min(start + 1.0 / loop["outer_hz"] - metrics["time"][settling_from], 2 * max(periods))
            names["flown_margin_settled"] = settled_radius
            lap_counts["flown_margin_settled"] = np.array([max(1.0, np.floor(span / t + 1e-9)) for t in periods])
        for name, radius in names.items():
            covered = np.zeros(len(poi))
            for r, period in enumerate(periods):
                window = int(np.floor(lap_counts[name][r] * period * loop["control_hz"] + 0.5))
                first = max(0, end - window)
                inside = np.zeros(len(poi))
                for sample in planar[first:end, r]:  # count the window sample by sample
                    inside += (sample[0] - poi[:, 0]) ** 2 + (sample[1] - poi[:, 1]) ** 2 <= radius**2
                covered += inside / (end - first)
            out[name][i] = np.min(c * covered - phi)
    return out
