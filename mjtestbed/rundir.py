"""The run directory (DESIGN.md section 5): plain files written as the run goes.

Every file is replaced atomically (write to a temporary file, then rename) or appended a whole line
at a time, so a run that is interrupted at any point, or whose disk fills, leaves readable files
behind. Every file follows the umask. A directory that already holds a run is never written into: the
caller must choose another ``--out``; a directory that could not be set up is removed again, so the
same ``--out`` works once the cause is gone.
"""

from __future__ import annotations

import csv
import errno
import io
import json
import os
import re
import tempfile
import time as wallclock
from pathlib import Path
from typing import Any, Mapping, Sequence

import numpy as np

from mjtestbed.errors import RunDirectoryError, StorageError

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
    "flown_margin_settled",
    "z_peak_growth",
    "estimation_error",
    # life-long (field events): the index of the last event started (-1 before any), and how many
    # robots have their measurement weight w_r back on (re-learning after a detected change)
    "event",
    "relearning",
)

METRICS_COLUMNS = ("iteration", "time", "phase") + METRIC_NAMES
RUN_MARKER = "summary.json"
RESERVE = ".summary.reserve"  # room kept for the last summary.json on a disk that fills (RunDirectory)
RESERVE_BYTES = 256 * 1024
# errno values that mean "this place cannot hold a run" (the user's --out: exit 2), not "the disk is
# full or failing now" (exit 1, StorageError)
_BAD_PLACE = {errno.EROFS, errno.EACCES, errno.EPERM, errno.ENOTDIR, errno.EEXIST, errno.ENAMETOOLONG,
              errno.EISDIR, errno.ELOOP}


def file_mode() -> int:
    """The mode a new file gets under the current umask (0o666 & ~umask): what open() would give.

    os.umask can only be read by setting it, so it is set back at once; called before each rename.
    """
    mask = os.umask(0o022)
    os.umask(mask)
    return 0o666 & ~mask


def atomic_write(path: Path, write) -> None:
    """Write ``path`` through ``write(stream)`` into a temporary file, then rename it over ``path``.

    A reader sees the old file or the new one, never half of one; on any error (a full disk) the old
    file stays and the temporary one is removed. mkstemp creates 0600 files (it must, in shared /tmp):
    the file is given the umask's mode before the rename, like every other file of a run.
    """
    path = Path(path)
    handle, temporary = tempfile.mkstemp(dir=path.parent, prefix=f".{path.name}.", suffix=".tmp")
    try:
        with os.fdopen(handle, "wb") as stream:
            write(stream)
            stream.flush()
            os.fchmod(stream.fileno(), file_mode())
        os.replace(temporary, path)
    except BaseException:
        Path(temporary).unlink(missing_ok=True)
        raise


def slug(name: str, *, fallback: str = "run") -> str:
    """``name`` as one safe path part: letters, digits, ``-`` and ``_`` only, at most 64 characters.

    A scenario name is free text (``../../x``, ``a/b``, a newline); used as it is in a default path it
    would write outside runs/, make subfolders, or a folder name no shell handles. Every run of other
    characters becomes one ``-``; an empty result is ``fallback``.
    """
    text = re.sub(r"[^A-Za-z0-9_-]+", "-", name).strip("-")[:64].strip("-")
    return text or fallback


def default_run_dir(root: os.PathLike, name: str) -> Path:
    """A new, empty directory ``root/<slug(name)>-<YYYYmmdd-HHMMSS>[-k]``, created (claimed) here.

    The directory is made with mkdir, which fails if it exists, so two runs started in the same second
    (or racing) never get the same one: the second takes the next ``-k``.
    """
    root = Path(root)
    stamp = f"{slug(name)}-{wallclock.strftime('%Y%m%d-%H%M%S')}"
    for k in range(1, 10_000):
        candidate = root / (stamp if k == 1 else f"{stamp}-{k}")
        try:
            root.mkdir(parents=True, exist_ok=True)
            candidate.mkdir()
        except FileExistsError:
            continue
        except OSError as error:
            raise storage_error(error, f"--out {str(candidate)!r}") from None
        return candidate
    raise RunDirectoryError(f"no free run directory under {str(root)!r} for {stamp!r}")


def storage_error(error: OSError, what: str) -> Exception:
    """The one-line error for an OSError met while setting up ``what``: a RunDirectoryError (bad input,
    exit 2) when the place cannot hold a run (read-only, not a directory, no permission), else a
    StorageError (exit 1: a full or failing disk)."""
    reason = os.strerror(error.errno) if error.errno else str(error)
    if error.errno in _BAD_PLACE:
        return RunDirectoryError(f"{what} cannot hold a run: {reason}")
    return StorageError(error.errno or errno.EIO, f"{what}: {reason}")


def check_new_run_dir(path: Path) -> None:
    """Raise RunDirectoryError unless ``path`` can take a new run without overwriting anything."""
    path = Path(path)
    try:
        if path.exists() and not path.is_dir():
            raise RunDirectoryError(f"--out {str(path)!r} exists and is not a directory")
        if path.is_dir() and any(path.iterdir()):
            raise RunDirectoryError(f"--out {str(path)!r} is not empty; choose a new directory (an earlier run is never overwritten)")
    except OSError as error:  # e.g. a parent that is a file, or no permission to look
        raise storage_error(error, f"--out {str(path)!r}") from None


class RunDirectory:
    """Writes scenario.toml, summary.json, metrics.csv, paths.npz and trajectory.npz of one run.

    Args:
      path: the new run directory (missing or empty).
      scenario_toml: scenario.toml's text.
      n_robots, n_waypoints: the shapes of an empty paths.npz / trajectory.npz (an interrupt before
        the first shaping iteration still writes ``waypoints`` as (0, N, n, 2)).

    Setting up fails with one line (RunDirectoryError or StorageError, see `storage_error`) and removes
    whatever it had created. It also writes a small reserve file (RESERVE) that `write_summary` frees
    when the disk is full, so the last summary.json still gets written; the last summary removes it.
    """

    def __init__(self, path: os.PathLike, *, scenario_toml: str, n_robots: int = 0, n_waypoints: int = 0):
        self.path = Path(path)
        self._shape = (int(n_robots), int(n_waypoints))
        self._metrics_fd: int | None = None
        check_new_run_dir(self.path)
        created: list[Path] = []
        try:
            for directory in (self.path, self.path / "snapshots", self.path / "figures"):
                if not directory.is_dir():
                    directory.mkdir(parents=True)
                    created.append(directory)
            atomic_write(self.path / RESERVE, lambda f: f.write(bytes(RESERVE_BYTES)))
            atomic_write(self.path / "scenario.toml", lambda f: f.write(scenario_toml.encode()))
            self._metrics_fd = os.open(self.path / "metrics.csv", os.O_WRONLY | os.O_CREAT | os.O_EXCL, 0o666)
            self._write_row(METRICS_COLUMNS)
        except OSError as error:
            self._remove_created(created)
            raise storage_error(error, f"--out {str(self.path)!r}") from None
        self._paths: dict[str, list] = {"iteration": [], "time": [], "waypoints": [], "accumulation": [],
                                        "periods": [], "speeds": []}
        n = self._shape[0]
        self._trajectory = {"time": _Rows(()), "position": _Rows((n, 3)), "reference": _Rows((n, 3)),
                            "quaternion": _Rows((n, 4)), "estimate": _Rows((n, 3))}
        self._static: dict[str, np.ndarray] = {}

    def _remove_created(self, created: list[Path]) -> None:
        """Undo a failed set-up: the files written so far, then the directories made, innermost first."""
        if getattr(self, "_metrics_fd", None) is not None:
            os.close(self._metrics_fd)
            self._metrics_fd = None
        for leftover in [self.path / n for n in ("metrics.csv", "scenario.toml", RESERVE)] + list(reversed(created)):
            try:
                leftover.rmdir() if leftover in created else leftover.unlink(missing_ok=True)
            except OSError:  # e.g. a parent that is a file: nothing was made there
                pass

    def __enter__(self) -> "RunDirectory":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        if self._metrics_fd is not None:
            os.close(self._metrics_fd)
            self._metrics_fd = None

    def write_summary(self, summary: Mapping[str, Any], *, final: bool = False) -> None:
        """Replace summary.json. The ``final`` one is the run's last act: if the disk is full it frees
        the reserve and tries again; once written, the reserve goes. Raises OSError if even that fails
        (the caller reports it on stderr)."""
        text = json.dumps(summary, indent=2, sort_keys=False, allow_nan=True, default=_json_default).encode() + b"\n"
        target = self.path / "summary.json"
        try:
            atomic_write(target, lambda f: f.write(text))
        except OSError:
            if not final:
                raise
            (self.path / RESERVE).unlink(missing_ok=True)
            atomic_write(target, lambda f: f.write(text))
        if final:
            (self.path / RESERVE).unlink(missing_ok=True)

    def _write_row(self, row: Sequence[Any]) -> None:
        """One whole CSV line or none: a write the disk refuses is cut back to the last whole line."""
        buffer = io.StringIO()
        csv.writer(buffer).writerow(row)
        data = buffer.getvalue().encode()
        good = os.lseek(self._metrics_fd, 0, os.SEEK_END)
        try:
            view = memoryview(data)
            while view:
                view = view[os.write(self._metrics_fd, view):]
        except OSError:
            os.ftruncate(self._metrics_fd, good)
            raise

    def append_metrics(self, iteration: int, time: float, phase: str, metrics: Mapping[str, float]) -> None:
        self._write_row([iteration, repr(float(time)), phase] + [repr(float(metrics[n])) for n in METRIC_NAMES])

    def set_points_of_interest(self, poi: np.ndarray, phi: np.ndarray) -> None:
        self._static = {"poi": np.asarray(poi, dtype=float), "phi": np.asarray(phi, dtype=float)}

    def add_paths(self, iteration: int, time: float, paths: Sequence[np.ndarray], accumulation: np.ndarray, *,
                  periods: np.ndarray | None = None, speeds: Sequence[np.ndarray] | None = None,
                  write: bool = True) -> None:
        """Keep the waypoints (N, n, 2) and Z at the points of interest (m,) of a shaping iteration, the
        periods T_r (N,) its flown margin looked back over (NaN if not given), and the segment speeds
        (N, n) of each robot's LP solved on these waypoints (NaN if not given): with them the path can
        be flown elsewhere as it was planned (``mjtestbed export``).

        ``write`` rewrites paths.npz now (snapshot iterations); otherwise it is written at the end.
        """
        self._paths["iteration"].append(iteration)
        self._paths["time"].append(time)
        self._paths["waypoints"].append(np.stack(paths))
        self._paths["accumulation"].append(np.array(accumulation, dtype=float))
        self._paths["periods"].append(np.full(len(paths), np.nan) if periods is None else np.array(periods, dtype=float))
        shape = np.shape(np.stack(paths))[:2]
        self._paths["speeds"].append(np.full(shape, np.nan) if speeds is None else np.stack(speeds).astype(float))
        if write:
            self.flush_paths()

    def flush_paths(self) -> None:
        n_robots, n_waypoints = self._shape
        m = len(self._static.get("poi", ()))

        def stacked(key: str, empty: tuple, dtype=float) -> np.ndarray:
            values = self._paths[key]
            return np.asarray(values, dtype=dtype) if values else np.zeros(empty, dtype=dtype)

        arrays = {
            "iteration": stacked("iteration", (0,), np.int64),
            "time": stacked("time", (0,)),
            "waypoints": stacked("waypoints", (0, n_robots, n_waypoints, 2)),
            "accumulation": stacked("accumulation", (0, m)),
            "periods": stacked("periods", (0, n_robots)),  # (k, N) seconds
            "speeds": stacked("speeds", (0, n_robots, n_waypoints)),  # (k, N, n) environment units / s
            **self._static,
        }
        atomic_write(self.path / "paths.npz", lambda f: np.savez(f, **arrays))

    def add_trajectory(self, time: float, positions: np.ndarray, references: np.ndarray,
                       quaternions: np.ndarray, *, estimates: np.ndarray | None = None) -> None:
        """One sample: positions and references (N, 3) in metres, body quaternions (N, 4) w, x, y, z,
        and the robots' estimated positions (N, 3) m (default: the true positions)."""
        self._trajectory["time"].append(time)
        self._trajectory["estimate"].append(positions if estimates is None else estimates)
        self._trajectory["position"].append(positions)
        self._trajectory["reference"].append(references)
        self._trajectory["quaternion"].append(quaternions)

    def flush_trajectory(self) -> None:
        arrays = {key: rows.array() for key, rows in self._trajectory.items()}
        atomic_write(self.path / "trajectory.npz", lambda f: np.savez(f, **arrays))


class _Rows:
    """Float rows of one shape, appended one at a time (copied) into an array that doubles when full.

    Why not a list of rows: trajectory.npz is rewritten every 50 iterations (a cut run keeps it), and
    stacking every row so far each time cost ~10 ms at 16 robots late in a run; here a flush reads the
    rows as they lie."""

    def __init__(self, shape: tuple, capacity: int = 1024):
        self.shape = tuple(shape)
        self._data = np.empty((capacity, *self.shape))
        self._count = 0

    def append(self, row) -> None:
        row = np.asarray(row, dtype=float)
        if row.shape != self.shape:
            raise ValueError(f"a row of shape {self.shape} expected, got {row.shape}")
        if self._count == len(self._data):
            self._data = np.concatenate([self._data, np.empty_like(self._data)])
        self._data[self._count] = row
        self._count += 1

    def array(self) -> np.ndarray:
        """(rows, *shape): the rows so far (a view, valid until the next append)."""
        return self._data[: self._count]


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


def load_npz(path: Path, shapes: dict[str, str], dims: dict[str, int]) -> dict[str, np.ndarray]:
    """The arrays ``shapes`` names from the .npz file ``path``, as floats.

    ``shapes`` maps each key to its shape, e.g. "k,N,n,2": digits are sizes, names are sizes that must
    agree across arrays (bound in ``dims`` by the first array that has them, or beforehand). An empty
    array stands for "no rows yet" (a run stopped early) whatever its shape. Raises RunDirectoryError
    naming the file and the key.
    """
    if not path.is_file():
        raise RunDirectoryError(f"{path}: file not found (is this a run directory?)")
    try:
        with np.load(path, allow_pickle=False) as npz:
            arrays = {key: np.asarray(npz[key]) for key in shapes if key in npz.files}
    except Exception as error:  # truncated or garbage files: zipfile, pickle and format errors
        raise RunDirectoryError(f"{path}: not a readable .npz file ({type(error).__name__}: {error})") from None
    missing = [key for key in shapes if key not in arrays]
    if missing:
        raise RunDirectoryError(f"{path}: has no array {missing[0]!r}")
    # arrays with rows first: they fix the sizes the empty ones are given
    for key in sorted(shapes, key=lambda key: arrays[key].size == 0):
        names, array = shapes[key].split(","), arrays[key]
        if array.size == 0 and array.ndim != len(names):
            array = array.reshape([0] + [int(d) if d.isdigit() else dims.get(d, 0) for d in names[1:]])
        wanted = "(" + ", ".join(d if d.isdigit() or d not in dims else f"{d}={dims[d]}" for d in names) + ")"
        if not (np.issubdtype(array.dtype, np.number) and array.ndim == len(names)):
            raise RunDirectoryError(f"{path}: {key!r} has {array.dtype} of shape {array.shape}, expected numbers "
                                    f"of shape {wanted}")
        for size, d in zip(array.shape, names):
            if size != (int(d) if d.isdigit() else dims.setdefault(d, size)):
                raise RunDirectoryError(f"{path}: {key!r} has shape {array.shape}, expected {wanted} "
                                        f"(N = robots.count of scenario.toml)")
        arrays[key] = array.astype(float)
    return arrays


def read_scenario(run_dir: os.PathLike):
    """(the run directory as a Path, its scenario.toml loaded): what every reader of a run directory
    (render, export, compare) starts from. Raises RunDirectoryError naming the directory or the file."""
    from mjtestbed import scenario as scenarios

    path = Path(run_dir)
    if not path.is_dir():
        raise RunDirectoryError(f"{path}: no such run directory")
    toml = path / "scenario.toml"
    if not toml.is_file():
        raise RunDirectoryError(f"{toml}: file not found (is this a run directory?)")
    try:
        return path, scenarios.load(toml)
    except scenarios.ScenarioError as error:
        raise RunDirectoryError(f"{toml}: {error}") from None
