"""A run's final paths out of the testbed: Crazyswarm2 trajectory files (`mjtestbed export`).

The people who would fly these paths fly Crazyflies with Crazyswarm2, whose ``uploadTrajectory``
takes a ``crazyflie_py.uav_trajectory.Trajectory`` read by ``Trajectory.loadcsv``: the uav_trajectories
CSV, one header row, then one row per polynomial piece, 33 columns:
``Duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7`` (coefficients of increasing power in the
piece's own time 0 <= t <= Duration, metres, radians, seconds).

Each robot's last path of paths.npz is flown at the speeds of its LP solved on those waypoints
(paths.npz ``speeds``), exactly as the kinematic fleet flies it (planning/paths.PathFollower): along
each straight segment at constant speed, so one piece per segment is a polynomial of degree 1 (the
higher coefficients are zero). Degree-1 pieces reproduce the planned path and timetable exactly and
never exceed v_max; the velocity jumps at the corners, which the Crazyflie's controller smooths as
the testbed's controllers do (smoothed degree-7 corners would leave the path or the speed bound).
Zero-length segments take no time and get no piece.
"""

from __future__ import annotations

import csv
import io
import os
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mjtestbed.errors import RunDirectoryError
from mjtestbed.planning.paths import segment_vectors
from mjtestbed.rundir import atomic_write, check_new_run_dir, load_npz, read_scenario

FORMATS = ("crazyswarm2",)
DEGREE = 7  # uav_trajectories pieces hold 8 coefficients per axis
HEADER = ["Duration"] + [f"{axis}^{k}" for axis in ("x", "y", "z", "yaw") for k in range(DEGREE + 1)]
# The Crazyflie firmware keeps uploaded trajectories in 4096 bytes: 31 uncompressed pieces of 132 bytes
# (crazyflie-firmware src/modules/src/crtp_commander_high_level.c, TRAJECTORY_MEMORY_SIZE)
FIRMWARE_PIECES = 31


@dataclass(frozen=True)
class PiecewiseTrajectory:
    """One robot's closed path as polynomial pieces: durations (p,) s, coefficients (p, 4, 8) for
    x, y, z (m) and yaw (rad) in increasing powers of the piece's own time."""

    durations: np.ndarray
    coefficients: np.ndarray

    @property
    def period(self) -> float:
        return float(np.sum(self.durations))

    def evaluate(self, times: np.ndarray, *, derivative: int = 0) -> np.ndarray:
        """x, y, z, yaw (k, 4) (or their ``derivative``-th time derivative) at ``times`` (k,) in
        [0, period], each in the piece it falls in, as Trajectory.eval does (closed on the left piece)."""
        times = np.asarray(times, dtype=float)
        starts = np.concatenate([[0.0], np.cumsum(self.durations)])
        piece = np.clip(np.searchsorted(starts, times, side="left") - 1, 0, len(self.durations) - 1)
        local = times - starts[piece]
        coefficients = self.coefficients[piece]  # (k, 4, 8)
        powers = np.arange(DEGREE + 1)
        for _ in range(derivative):
            coefficients = coefficients[..., 1:] * powers[1:coefficients.shape[-1]]
        return np.einsum("kac,kc->ka", coefficients, local[:, None] ** np.arange(coefficients.shape[-1]))


def piecewise_linear(points: np.ndarray, speeds: np.ndarray) -> PiecewiseTrajectory:
    """The closed path through ``points`` (n, 3) m, segment j (to point j + 1, the last back to point 0)
    flown at ``speeds[j]`` m/s, as degree-1 pieces with yaw 0."""
    points, speeds = np.asarray(points, dtype=float), np.asarray(speeds, dtype=float)
    vectors = segment_vectors(points)
    lengths = np.linalg.norm(vectors, axis=1)
    keep = lengths > 0
    durations = lengths[keep] / speeds[keep]
    coefficients = np.zeros((int(keep.sum()), 4, DEGREE + 1))
    coefficients[:, :3, 0] = points[keep]
    coefficients[:, :3, 1] = vectors[keep] / durations[:, None]
    return PiecewiseTrajectory(durations=durations, coefficients=coefficients)


@dataclass(frozen=True)
class FinalPaths:
    """What an export needs from a run directory: each robot's last waypoints (N, n, 3) m in the world
    frame, their LP segment speeds (N, n) m/s, the iteration they come from, v_max m/s, the frame."""

    iteration: int
    points: np.ndarray
    speeds: np.ndarray
    v_max: float
    scale: float
    altitude: float


def load_final_paths(run_dir: os.PathLike, *, offset=(0.0, 0.0, 0.0)) -> FinalPaths:
    """The last row of paths.npz in metres and m/s, shifted by ``offset`` (m).

    Raises RunDirectoryError (naming the file) for a missing run directory, a run without a shaping
    iteration, or one made before paths.npz held the LP speeds.
    """
    path, scenario = read_scenario(run_dir)
    npz = path / "paths.npz"
    arrays = load_npz(npz, {"iteration": "k", "waypoints": "k,N,n,2", "speeds": "k,N,n"},
                      {"N": scenario.robots.count})
    if not len(arrays["iteration"]):
        raise RunDirectoryError(f"{npz}: holds no path-shaping iteration, so there is no path to export")
    speeds = arrays["speeds"][-1]
    if not np.all(np.isfinite(speeds) & (speeds > 0)):
        raise RunDirectoryError(f"{npz}: 'speeds' of iteration {int(arrays['iteration'][-1])} are not all "
                                f"positive numbers")
    w = scenario.world
    points = np.concatenate([w.scale * arrays["waypoints"][-1],
                             np.full(speeds.shape + (1,), w.altitude)], axis=-1) + np.asarray(offset, dtype=float)
    return FinalPaths(iteration=int(arrays["iteration"][-1]), points=points, speeds=w.scale * speeds,
                      v_max=w.scale * scenario.speeds.v_max, scale=w.scale, altitude=w.altitude)


def _csv_text(rows) -> bytes:
    stream = io.StringIO()
    csv.writer(stream, lineterminator="\n").writerows(rows)
    return stream.getvalue().encode()


def _number(x: float) -> str:
    return repr(float(x))  # round-trips exactly; loadcsv reads any float


def export_crazyswarm2(run_dir: os.PathLike, out: os.PathLike, *, offset=(0.0, 0.0, 0.0)) -> list[Path]:
    """Write robot_<r>.csv (uav_trajectories pieces), robot_<r>_waypoints.csv (t, x, y, z, speed) and
    README.md into the new directory ``out``; returns the files written.

    Everything is read and checked before ``out`` is created: bad input writes nothing.
    """
    out = Path(out)
    check_new_run_dir(out)
    final = load_final_paths(run_dir, offset=offset)
    trajectories = [piecewise_linear(p, s) for p, s in zip(final.points, final.speeds)]
    out.mkdir(parents=True, exist_ok=True)
    written = []
    for r, (trajectory, points, speeds) in enumerate(zip(trajectories, final.points, final.speeds)):
        rows = [HEADER] + [[_number(d)] + [_number(c) for c in coefficients.ravel()]
                           for d, coefficients in zip(trajectory.durations, trajectory.coefficients)]
        written.append(out / f"robot_{r}.csv")
        atomic_write(written[-1], lambda f, rows=rows: f.write(_csv_text(rows)))
        lengths = np.linalg.norm(segment_vectors(points), axis=1)
        arrival = np.concatenate([[0.0], np.cumsum(lengths / speeds)])  # the timetable, back at point 0
        timed = [["t", "x", "y", "z", "speed"]] + [
            [_number(t)] + [_number(c) for c in points[j % len(points)]] + [_number(speeds[j % len(points)])]
            for j, t in enumerate(arrival)]
        written.append(out / f"robot_{r}_waypoints.csv")
        atomic_write(written[-1], lambda f, timed=timed: f.write(_csv_text(timed)))
    readme = _readme(run_dir, final, trajectories, offset)
    written.append(out / "README.md")
    atomic_write(written[-1], lambda f: f.write(readme.encode()))
    return written


def _readme(run_dir, final: FinalPaths, trajectories, offset) -> str:
    pieces = [len(t.durations) for t in trajectories]
    lines = [
        "# Crazyswarm2 trajectories",
        "",
        f"Exported by `mjtestbed export` from `{Path(run_dir)}` (path-shaping iteration {final.iteration}, the",
        "last in paths.npz): each robot's final closed path flown at its LP speed profile.",
        "",
        "- `robot_<r>.csv`: the uav_trajectories format that `crazyflie_py.uav_trajectory.Trajectory.loadcsv`",
        "  reads and `cf.uploadTrajectory(0, 0, trajectory)` uploads: a header row, then one row per",
        "  piece: `Duration, x^0..x^7, y^0..y^7, z^0..z^7, yaw^0..yaw^7`, coefficients of increasing power",
        "  of the piece's own time t in [0, Duration]. One piece per path segment, degree 1 (constant speed",
        "  along a straight segment; coefficients 2-7 are zero); yaw is 0. The last piece ends where the",
        "  first begins: `cf.startTrajectory(0, timescale=1.0, relative=False)` flies one lap; start it",
        "  again at its end to fly the path persistently.",
        "- `robot_<r>_waypoints.csv`: the timetable: `t` (s) at which the robot reaches each waypoint",
        "  `x, y, z` (m), `speed` (m/s) on the segment that starts there; the last row is waypoint 0 again,",
        "  one period later.",
        "",
        "Units: metres, seconds, radians. World frame: x, y = environment units * world.scale",
        f"({final.scale:g} m per unit; the arena [0, 1]^2 is [0, {final.scale:g}]^2 m), z = world.altitude",
        f"({final.altitude:g} m), plus the arena offset ({', '.join(f'{c:g}' for c in offset)}) m added to every",
        "point (`mjtestbed export --offset DX DY DZ`: e.g. minus half the arena to centre it on the motion",
        "capture origin).",
        f"Speeds are the LP's, at most v_max = {final.v_max:g} m/s.",
        "",
        "| robot | pieces | period (s) | fastest segment (m/s) |",
        "| --- | --- | --- | --- |",
    ]
    for r, (t, speeds) in enumerate(zip(trajectories, final.speeds)):
        lines.append(f"| {r} | {len(t.durations)} | {t.period:.2f} | {float(np.max(speeds)):.3f} |")
    if max(pieces) > FIRMWARE_PIECES:
        lines += ["", f"Note: the Crazyflie firmware's trajectory memory (4096 bytes) holds {FIRMWARE_PIECES} "
                  "uncompressed pieces;", f"these paths have up to {max(pieces)}: fly them in the Crazyswarm2 "
                  "simulator, or upload them in parts", "(one trajectory id per part, started one after the other)."]
    return "\n".join(lines) + "\n"

