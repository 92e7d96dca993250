"""The run directory (DESIGN.md section 5): plain files written as the run goes.

Every file is replaced atomically (write to a temporary file, then rename) or appended line by line
and flushed, so a run that is interrupted at any point leaves readable files behind. A directory that
already holds a run is never written into: the caller must choose another ``--out``.
"""

from __future__ import annotations

import csv
import json
import os
import tempfile
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from mjtestbed.errors import RunDirectoryError

# metrics.csv's columns after iteration, time, phase (DESIGN.md section 5); runtime/metrics.py computes them
METRIC_NAMES = (
    "coef_error",
    "consensus_error",
    "integral_param_error",
    "lyapunov",
    "mean_waypoint_error",
    "stability_margin",
    "stability_margin_est",
    "mean_accumulation",
    "max_accumulation",
    "tracking_error",
    # from the true flight (runtime/flown.py)
    "flown_margin",
    "flown_margin_planning_radius",
    "z_peak_growth",
    "estimation_error",
    # life-long (field events): the index of the last event started (-1 before any), and how many
    # robots have their measurement weight w_r back on (re-learning after a detected change)
    "event",
    "relearning",
)

METRICS_COLUMNS = ("iteration", "time", "phase") + METRIC_NAMES
RUN_MARKER = "summary.json"


def atomic_write(path: Path, write) -> None:
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as stream:
            write(stream)
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def check_new_run_dir(path: Path) -> None:
    """Raise RunDirectoryError unless ``path`` can take a new run without overwriting anything."""
    path = Path(path)
    if path.exists() and not path.is_dir():
        raise RunDirectoryError(f"--out {str(path)!r} exists and is not a directory")
    if path.is_dir() and any(path.iterdir()):
        raise RunDirectoryError(f"--out {str(path)!r} is not empty; choose a new directory (an earlier run is never overwritten)")


class RunDirectory:
    """Writes scenario.toml, summary.json, metrics.csv, paths.npz and trajectory.npz of one run."""

    def __init__(self, path: os.PathLike, *, scenario_toml: str):
        self.path = Path(path)
        check_new_run_dir(self.path)
        self.path.mkdir(parents=True, exist_ok=True)
        (self.path / "snapshots").mkdir(exist_ok=True)
        (self.path / "figures").mkdir(exist_ok=True)
        atomic_write(self.path / "scenario.toml", lambda f: f.write(scenario_toml.encode()))
        self._metrics_file = open(self.path / "metrics.csv", "w", newline="")
        self._metrics = csv.writer(self._metrics_file)
        self._metrics.writerow(METRICS_COLUMNS)
        self._metrics_file.flush()
        self._paths: dict[str, list] = {"iteration": [], "time": [], "waypoints": [], "accumulation": [],
                                        "periods": []}
        self._trajectory: dict[str, list] = {"time": [], "position": [], "reference": [], "quaternion": [],
                                             "estimate": []}
        self._static: dict[str, np.ndarray] = {}

    def __enter__(self) -> "RunDirectory":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if not self._metrics_file.closed:
            self._metrics_file.close()

    def write_summary(self, summary: Mapping[str, Any]) -> None:
        text = json.dumps(summary, indent=2, sort_keys=False, allow_nan=True, default=_json_default)
        atomic_write(self.path / "summary.json", lambda f: f.write(text.encode() + b"\n"))

    def append_metrics(self, iteration: int, time: float, phase: str, metrics: Mapping[str, float]) -> None:
        self._metrics.writerow([iteration, repr(float(time)), phase] + [repr(float(metrics[n])) for n in METRIC_NAMES])
        self._metrics_file.flush()

    def set_points_of_interest(self, poi: np.ndarray, phi: np.ndarray) -> None:
        self._static = {"poi": np.asarray(poi, dtype=float), "phi": np.asarray(phi, dtype=float)}

    def add_paths(self, iteration: int, time: float, paths: Sequence[np.ndarray], accumulation: np.ndarray, *,
                  periods: np.ndarray | None = None, write: bool = True) -> None:
        """Keep the waypoints (N, n, 2) and Z at the points of interest (m,) of a shaping iteration, and
        the periods T_r (N,) its flown margin looked back over (NaN if not given).

        ``write`` rewrites paths.npz now (snapshot iterations); otherwise it is written at the end.
        """
        self._paths["iteration"].append(iteration)
        self._paths["time"].append(time)
        self._paths["waypoints"].append(np.stack(paths))
        self._paths["accumulation"].append(np.array(accumulation, dtype=float))
        self._paths["periods"].append(np.full(len(paths), np.nan) if periods is None else np.array(periods, dtype=float))
        if write:
            self.flush_paths()

    def flush_paths(self) -> None:
        arrays = {
            "iteration": np.asarray(self._paths["iteration"], dtype=np.int64),
            "time": np.asarray(self._paths["time"], dtype=float),
            "waypoints": np.asarray(self._paths["waypoints"], dtype=float),
            "accumulation": np.asarray(self._paths["accumulation"], dtype=float),
            "periods": np.asarray(self._paths["periods"], dtype=float),  # (k, N) seconds
            **self._static,
        }
        atomic_write(self.path / "paths.npz", lambda f: np.savez(f, **arrays))

    def add_trajectory(self, time: float, positions: np.ndarray, references: np.ndarray,
                       quaternions: np.ndarray, *, estimates: np.ndarray | None = None) -> None:
        """One sample: positions and references (N, 3) in metres, body quaternions (N, 4) w, x, y, z,
        and the robots' estimated positions (N, 3) m (default: the true positions)."""
        self._trajectory["time"].append(time)
        self._trajectory["estimate"].append(np.array(positions if estimates is None else estimates, dtype=float))
        self._trajectory["position"].append(np.array(positions, dtype=float))
        self._trajectory["reference"].append(np.array(references, dtype=float))
        self._trajectory["quaternion"].append(np.array(quaternions, dtype=float))

    def flush_trajectory(self) -> None:
        arrays = {key: np.asarray(values, dtype=float) for key, values in self._trajectory.items()}
        atomic_write(self.path / "trajectory.npz", lambda f: np.savez(f, **arrays))


def _json_default(value: Any) -> Any:
    if isinstance(value, np.generic):
        return value.item()
    if isinstance(value, np.ndarray):
        return value.tolist()
    raise TypeError(f"cannot write {type(value).__name__} to JSON")


def read_metrics(path: os.PathLike) -> dict[str, np.ndarray]:
    """metrics.csv of a run directory (or the file itself) as columns; phase as a str array."""
    path = Path(path)
    if path.is_dir():
        path = path / "metrics.csv"
    with open(path, newline="") as stream:
        rows = list(csv.reader(stream))
    header, body = rows[0], rows[1:]
    columns = {name: [row[i] for row in body] for i, name in enumerate(header)}
    return {
        name: np.asarray(values) if name == "phase" else np.asarray(values, dtype=float)
        for name, values in columns.items()
    }
