"""The rerun recording of a run (``recording.rrd``); output/recording_read.py reads it back.

Layout (DESIGN.md section 6), every position in world metres:

- timelines ``sim_time`` (duration, seconds of flight) and ``iteration`` (sequence, outer-loop index);
- ``world/robots/robot_{r}``: Transform3D pose over ``sim_time`` (rerun quaternion order x, y, z, w),
  with a static box and axes as the body marker, drawn in the robot's own frame;
- ``world/footprints/robot_{r}``: a static circle of radius rho on the floor, in the entity's own frame,
  moved under the robot by a Transform3D translation (x, y, 0) over ``sim_time``;
- ``world/references/robot_{r}``: Points3D, the reference the controller tracks, over ``sim_time``;
- ``world/paths/robot_{r}``: a closed LineStrips3D (first waypoint repeated), per iteration;
- ``world/waypoints/robot_{r}``: Points3D of the waypoints, per iteration;
- ``world/poi``: static Points3D of the points of interest (green, on the floor), radii growing with
  the accumulation Z, per iteration;
- ``metrics/<name>``: Scalars, per iteration;
- ``world/floor``: static Mesh3D, the floor round the arena (light grey); ``world/arena``: static
  LineStrips3D, the arena's boundary; ``world/phi``: static Mesh3D on the floor coloured by the true
  phi (``style.PHI_COLORMAP``), when the recorder is given ``phi_grid``;
- ``world/poi`` also carries a label per point per iteration, ``Z=123``: the value behind its size;
- ``world/robots/robot_{r}/shape``: the quadrotor's visual geoms from its MJCF (boxes, capsule arms,
  cylinder motors and propeller discs, the LED), static, in the robot's frame, tinted like Fig. 12.

The default blueprint opens on the whole run: the 3D view from above one corner of the arena, and
one plot per metric over the full ``sim_time`` and ``iteration`` timelines (not a window round the
cursor, which shows a converged metric as a flat line).

Iteration data carries both timelines; the robots' fast streams carry ``sim_time`` only. Colours, radii
and names are logged once as static components; the time-varying components are never logged static
(a static component shadows the temporal one of the same name in the viewer).

Writing goes through one explicit ``rr.RecordingStream`` saved to a file; rows are buffered here and
sent as columns (``send_columns``), which is what keeps ``log_robots`` cheap in the physics loop.
``RunRecorder.close`` (or leaving its ``with`` block) sends the buffers and finalizes the file.
Buffers also go out, and the file is flushed, at least every ``flush_seconds`` of wall time: a run
that is killed (SIGKILL) or whose disk fills keeps a recording readable up to that last flush
(``read_recording(path, allow_partial=True)``).
"""

from __future__ import annotations

import errno
import functools
import os
import re
import threading
import time
import uuid
from collections.abc import Mapping, Sequence
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr
import rerun.blueprint as rrb

from mjtestbed.checks import finite_array
from mjtestbed.flight.frames import WorldFrame, wxyz_to_xyzw
from mjtestbed.output.style import (
    ARENA_COLOR,
    FLOOR_COLOR,
    POI_COLOR,
    POI_RADIUS_RANGE,
    TINTED_GEOMS,
    WAYPOINT_COLOR,
    metric_title,
    phi_colors,
    poi_radii,
    robot_colors,
)

__all__ = ["RunRecorder"]

SIM_TIME = "sim_time"
ITERATION = "iteration"


# Marker sizes in metres (a Crazyflie-class quadrotor is ~0.1 m across).
BODY_AXIS_LENGTH = 0.1
PATH_LINE_RADIUS = 0.006
FOOTPRINT_LINE_RADIUS = 0.004
WAYPOINT_RADIUS = 0.012
REFERENCE_RADIUS = 0.015
FOOTPRINT_SEGMENTS = 64

# s: one wait for rerun's flush, and the longest a flush may take on a disk with room (a flush writes at
# most flush_rows rows, milliseconds on a local disk)
FLUSH_WAIT = 1.0
FLUSH_PATIENCE = 120.0
DISCONNECT_WAIT_STOPPED = 2.0  # s: rerun's disconnect after its writer stopped (it returns at once, or never)

_METRIC_NAME = re.compile(r"^[A-Za-z0-9_]+$")


def _durations(seconds: Sequence[float]) -> np.ndarray:
    # rerun's TimeColumn truncates float seconds to whole ns (0.3 s -> 299999999 ns) while set_time
    # rounds; round here so columns and set_time agree.
    return np.rint(np.asarray(seconds, dtype=float) * 1e9).astype(np.int64).astype("timedelta64[ns]")


def _time_columns(timelines: Sequence[str], times: Sequence[tuple]) -> list[rr.TimeColumn]:
    """rerun index columns from per-row time stamps (one tuple per row, ordered like ``timelines``)."""
    return [
        rr.TimeColumn(name, duration=_durations(values))
        if name == SIM_TIME
        else rr.TimeColumn(name, sequence=np.asarray(values, dtype=np.int64))
        for name, values in zip(timelines, zip(*times))
    ]


class _Buffer:
    """Rows waiting to go out through ``send_columns``: one time stamp per timeline and a dict of
    component batches per row. Appending only stores references (callers hand over fresh arrays), so
    the physics loop pays little; the work happens once per flush.

    Args:
      archetype: the rerun archetype whose ``columns`` builds the component columns.
      timelines: the timeline names, in the order of each row's time stamps.
    """

    def __init__(self, archetype: Any, timelines: tuple[str, ...]):
        self.archetype = archetype
        self.timelines = timelines
        self._times: list[tuple] = []
        self._rows: list[dict[str, Any]] = []

    def __len__(self) -> int:
        return len(self._rows)

    def append(self, times: tuple, **components: Any) -> None:
        self._times.append(times)
        self._rows.append(components)

    def _drain(self, indexes: dict) -> tuple[list[rr.TimeColumn], list[dict[str, Any]]]:
        """The rows and their index columns; ``indexes`` holds the index columns this flush has made, by
        time stamps: the buffers written together (a robot sample's, an iteration's) share theirs."""
        key = (self.timelines, tuple(self._times))
        if key not in indexes:
            indexes[key] = _time_columns(self.timelines, self._times)
        rows, self._times, self._rows = self._rows, [], []
        return indexes[key], rows


class _EntitiesBuffer(_Buffer):
    """Rows of N entities with any number of instances each: a row's component is a sequence of N
    batches, batch r going to entity r (robot r's n_r waypoints (n_r, 3) or its list of line strips, a
    metric's one value (1,)), the same instance count for every component of an entity's row.

    One archetype ``columns`` call converts all N entities' rows to arrow at flush (rerun's per-call
    validation is most of a send's cost); entity r sends its slice of each component, partitioned into
    its rows: the very values a per-entity ``columns`` makes (tests/test_recording.py holds them to it).

    Args:
      entities: the N entity paths.
      archetype, timelines: as for _Buffer.
    """

    def __init__(self, entities: Sequence[str], archetype: Any, timelines: tuple[str, ...]):
        super().__init__(archetype, timelines)
        self.entities = tuple(entities)

    def __len__(self) -> int:
        return len(self._rows) * len(self.entities)

    def flush(self, stream: rr.RecordingStream, indexes: dict) -> None:
        if not self._rows:
            return
        index_columns, rows = self._drain(indexes)
        t, n = len(rows), len(self.entities)
        data, counts = {}, None
        for name in rows[0]:
            batches = [row[name][r] for r in range(n) for row in rows]  # entity-major: entity r's rows r t .. (r + 1) t
            if counts is None:  # instances per (entity, row)
                counts = np.array([len(batch) for batch in batches], dtype=np.int64).reshape(n, t)
            if isinstance(batches[0], list):  # line strips
                items = [item for batch in batches for item in batch]
                # equal-length strips as one (k, n, 3) array: rerun's fast path (a list costs ~80 us a strip)
                data[name] = np.stack(items) if len({item.shape for item in items}) == 1 else items
            else:
                data[name] = np.concatenate(batches)
        flat = [(column.descriptor, column.component_batch.as_arrow_array()) for column in self.archetype.columns(**data)]
        sizes = counts.sum(axis=1)
        starts = np.cumsum(sizes) - sizes
        for r, entity in enumerate(self.entities):
            lengths = None if np.all(counts[r] == 1) else counts[r]  # None: one instance a row, rerun's default
            columns = [rr.ComponentColumn(descriptor, _ArrowBatch(array.slice(int(starts[r]), int(sizes[r]))), lengths=lengths)
                       for descriptor, array in flat]
            stream.send_columns(entity, indexes=index_columns, columns=columns)


class _FanOutBuffer(_Buffer):
    """Rows of N entities with one instance each: a row's batches have shape (N, d), row r going to
    entity r. One append per sample for all robots keeps the physics loop's cost flat in N.

    Args:
      entities: the N entity paths.
      archetype, timelines: as for _Buffer.
      convert: component name -> function applied to that component's stacked (t, N, d) array at flush.
    """

    def __init__(
        self,
        entities: Sequence[str],
        archetype: Any,
        timelines: tuple[str, ...],
        *,
        convert: Mapping[str, Any] = MappingProxyType({}),
    ):
        super().__init__(archetype, timelines)
        self.entities = tuple(entities)
        self.convert = convert

    def __len__(self) -> int:
        return len(self._rows) * len(self.entities)

    def flush(self, stream: rr.RecordingStream, indexes: dict) -> None:
        if not self._rows:
            return
        index_columns, rows = self._drain(indexes)
        t, n = len(rows), len(self.entities)
        stacked = {}
        for name in rows[0]:
            column = np.stack([row[name] for row in rows])  # (t, N, d)
            column = self.convert[name](column) if name in self.convert else column
            stacked[name] = column.swapaxes(0, 1).reshape(n * t, -1)  # entity-major: entity r's rows r t .. (r + 1) t
        # one conversion to arrow for all N entities (rerun's per-call validation is most of a send's
        # cost); entity r sends its slice of each component, the very values a per-entity columns() makes
        flat = [(column.descriptor, column.component_batch.as_arrow_array())
                for column in self.archetype.columns(**stacked)]
        for r, entity in enumerate(self.entities):
            columns = [rr.ComponentColumn(descriptor, _ArrowBatch(array.slice(r * t, t))) for descriptor, array in flat]
            stream.send_columns(entity, indexes=index_columns, columns=columns)


class _ArrowBatch:
    """An arrow array as a rerun component batch (what rr.ComponentColumn partitions into rows)."""

    def __init__(self, array: pa.Array):
        self._array = array

    def as_arrow_array(self) -> pa.Array:
        return self._array


_FLOOR = np.array([1.0, 1.0, 0.0])  # (x, y, z) -> (x, y, 0)
FLOOR_MARGIN = 0.25  # the floor reaches this fraction of the arena side beyond each edge
PHI_LIFT = 0.001  # m: the phi map sits this far above the floor (no z-fighting)


def whole_run() -> list[rrb.VisibleTimeRange]:
    """Visible time ranges from -inf to +inf on both timelines: a plot queries the whole run."""
    infinite = rrb.TimeRangeBoundary.infinite()
    return [rrb.VisibleTimeRange(timeline, start=infinite, end=infinite) for timeline in (SIM_TIME, ITERATION)]


def _plot(origin: str, name: str) -> rrb.TimeSeriesView:
    """A metric's plot over the whole run: the data it queries (time_ranges) and its x axis (view_range)
    both span -inf..+inf, so it opens on the run's first to last iteration rather than on a window
    round the cursor; no legend (the title names the one series)."""
    infinite = rrb.TimeRangeBoundary.infinite()
    return rrb.TimeSeriesView(origin=origin, name=name, time_ranges=whole_run(),
                              axis_x=rrb.TimeAxis(view_range=rrb.TimeRange(start=infinite, end=infinite)),
                              plot_legend=rrb.PlotLegend(visible=False))


def _default_blueprint(metric_names: Sequence[str], arena_size: float = 2.0) -> rrb.Blueprint:
    plots = [_plot(f"metrics/{name}", metric_title(name)) for name in metric_names]
    if not plots:  # nothing declared: one plot of whatever is logged under metrics/
        plots = [_plot("metrics", "metrics")]
    centre = [arena_size / 2, arena_size / 2, 0.0]
    eye = rrb.EyeControls3D(position=[arena_size * 0.5, -arena_size * 0.9, arena_size * 1.3], look_target=centre,
                            eye_up=[0.0, 0.0, 1.0])
    return rrb.Blueprint(
        rrb.Horizontal(
            # a light background so the black waypoints and coloured paths read as in the paper's figures
            rrb.Spatial3DView(origin="world", name="world", background=[255, 255, 255], eye_controls=eye),
            # two columns: each plot wide enough for its title
            rrb.Grid(*plots, name="metrics", grid_columns=2),
            column_shares=[3, 2],
        ),
        # "following": the cursor sits at the newest data, so the viewer opens on the end of the run
        # (the shaped paths, the settled Z) rather than replaying it from t = 0
        rrb.TimePanel(timeline=SIM_TIME, play_state="following"),
        # the scene and the plots get the width; the side panels open with one click
        rrb.BlueprintPanel(state="collapsed"),
        rrb.SelectionPanel(state="collapsed"),
        collapse_panels=False,
    )


class RunRecorder:
    """Writes a run to one ``.rrd`` file; use it as a context manager.

    Args:
      path: the ``.rrd`` file to create. An existing file is refused (FileExistsError) unless
        ``overwrite`` is true, so an earlier run's recording is never lost by accident.
      n_robots: number of robots N (>= 1).
      frame: the map from environment units to world metres; every env-unit input goes through it.
      poi: points of interest, shape (m, 2), environment units; drawn on the floor.
      footprint_radius: sensor footprint radius rho, environment units (> 0).
      metric_names: the metrics ``log_plan`` will log, one ``metrics/<name>`` entity and one plot each.
        When given, other names are refused (they would be missing from the default blueprint); when
        empty, any name matching [A-Za-z0-9_]+ is accepted and the blueprint shows one plot of all.
      application_id: rerun application id.
      overwrite: replace an existing file at ``path``.
      flush_rows: buffered rows (over all entities) that trigger a ``send_columns`` of every buffer.
        Larger batches mean fewer, bigger chunks: faster and smaller files; the file lags by at most
        this many rows until ``flush`` or ``close`` ... The default holds a 16-robot run's ~100 entities
        to chunks of hundreds of rows, a few MB in memory (benchmark_recording at N = 16, 400 iterations:
        1.45 ms CPU per iteration and 9.6 MB at 5000 rows, ~50 rows a chunk; 0.82 ms and 7.0 MB at 50000) ...
      flush_seconds: ... or by this many seconds of wall time: then the buffers are sent and the file
        flushed, so that a killed run loses at most this much.
      poi_radius_range: POI marker radius in metres at Z = 0 and at the frame's largest Z.
      phi_grid: the true phi at the vertices of a (g, g) grid over the unit square Q (row j at
        y = j / (g - 1), column i at x = i / (g - 1)), drawn on the floor as ``world/phi``; None: no map.
      body_shape: draw each robot as its MJCF's visual geoms (``world/robots/robot_r/shape``).
    """

    def __init__(
        self,
        path: os.PathLike | str,
        *,
        n_robots: int,
        frame: WorldFrame,
        poi: np.ndarray,
        footprint_radius: float,
        metric_names: Sequence[str] = (),
        application_id: str = "mjtestbed",
        overwrite: bool = False,
        flush_rows: int = 50_000,
        flush_seconds: float = 1.0,
        poi_radius_range: tuple[float, float] = POI_RADIUS_RANGE,
        phi_grid: np.ndarray | None = None,
        body_shape: bool = True,
    ):
        if int(n_robots) != n_robots or n_robots < 1:
            raise ValueError(f"n_robots must be a positive integer, got {n_robots!r}")
        poi = np.asarray(poi, dtype=float)
        if poi.ndim != 2 or poi.shape[1] != 2:
            raise ValueError(f"poi must have shape (m, 2), got {poi.shape}")
        if not (np.isfinite(footprint_radius) and footprint_radius > 0):
            raise ValueError(f"footprint_radius must be a positive number, got {footprint_radius!r}")
        for name in metric_names:
            _check_metric_name(name)
        if flush_rows < 1:
            raise ValueError(f"flush_rows must be >= 1, got {flush_rows!r}")
        if phi_grid is not None:
            phi_grid = np.asarray(phi_grid, dtype=float)
            if phi_grid.ndim != 2 or phi_grid.shape[0] != phi_grid.shape[1] or phi_grid.shape[0] < 2:
                raise ValueError(f"phi_grid must have shape (g, g) with g >= 2, got {phi_grid.shape}")
        self.path = Path(path)
        self.n_robots = int(n_robots)
        self.frame = frame
        self.n_poi = len(poi)
        self._metric_names = tuple(metric_names)
        self._flush_rows = int(flush_rows)
        if not flush_seconds > 0:
            raise ValueError(f"flush_seconds must be > 0, got {flush_seconds!r}")
        self._flush_seconds = float(flush_seconds)
        self._last_flush = time.monotonic()
        self._poi_radius_range = poi_radius_range
        self._closed = False

        # Claim the path atomically before rerun opens it (O_EXCL): two runs racing for one directory
        # cannot both write, and an existing recording survives unless overwrite is asked for.
        flags = os.O_WRONLY | os.O_CREAT | (os.O_TRUNC if overwrite else os.O_EXCL)
        try:
            os.close(os.open(self.path, flags, 0o666))  # the umask decides, like every file of a run
        except FileExistsError:
            raise FileExistsError(f"{self.path} exists; pass overwrite=True to replace it") from None

        try:
            self._stream = rr.RecordingStream(application_id, recording_id=uuid.uuid4())
            # send_columns adds no wall-clock log_time; this keeps any row-wise log from adding one
            # (a third timeline, bytes, and run-to-run differences)
            self._stream.set_log_time_enabled(False)
            arena_size = float(frame.to_world(np.array([[1.0, 0.0]]))[0, 0] - frame.to_world(np.zeros((1, 2)))[0, 0])
            self._stream.save(self.path, default_blueprint=_default_blueprint(self._metric_names, arena_size))
        except BaseException:
            self.path.unlink(missing_ok=True)  # no empty placeholder left to look like a recording
            raise

        robots = [f"robot_{r}" for r in range(self.n_robots)]
        both = (ITERATION, SIM_TIME)
        self._robots = _FanOutBuffer(
            [f"world/robots/{name}" for name in robots],
            rr.Transform3D,
            (SIM_TIME,),
            convert={"quaternion": wxyz_to_xyzw},  # once per flush, not per sample
        )
        self._footprints = _FanOutBuffer([f"world/footprints/{name}" for name in robots], rr.Transform3D, (SIM_TIME,))
        self._references = _FanOutBuffer([f"world/references/{name}" for name in robots], rr.Points3D, (SIM_TIME,))
        self._waypoints = _EntitiesBuffer([f"world/waypoints/{name}" for name in robots], rr.Points3D, both)
        self._paths = _EntitiesBuffer([f"world/paths/{name}" for name in robots], rr.LineStrips3D, both)
        self._poi = _EntitiesBuffer(["world/poi"], rr.Points3D, both)
        self._metrics: set[str] = set()  # the metrics styled so far
        # metric rows by the names they carry (an iteration's metrics go out as one buffer of entities)
        self._metric_rows: dict[tuple[str, ...], _EntitiesBuffer] = {}
        self._pending = 0  # rows in all buffers
        self._log_static(poi_world=frame.to_world(poi, z=0.0), footprint_radius=footprint_radius)
        self._log_ground(phi_grid)
        if body_shape:
            self._log_shapes()
        # the scene on disk before any row: a recording cut short (a full disk, a kill) holds it whatever
        # order rerun's batcher would have sent its chunks in with the first rows
        self._flush_stream()

    # -- context manager -------------------------------------------------------------------------
    def __enter__(self) -> RunRecorder:
        return self

    def __exit__(self, *exc_info: object) -> None:
        self.close()  # also on errors and Ctrl-C: an interrupted run keeps a readable recording

    # -- logging ---------------------------------------------------------------------------------
    def log_robots(
        self,
        sim_time: float,
        *,
        positions: np.ndarray,
        quaternions: np.ndarray,
        references: np.ndarray | None = None,
    ) -> None:
        """Robots' poses at ``sim_time`` (seconds), moving their footprints along.

        Args:
          positions: world positions, shape (N, 3), metres.
          quaternions: body orientations, shape (N, 4), MuJoCo order (w, x, y, z).
          references: the references the controllers track, shape (N, 3), metres; None to skip.
        """
        self._check_open()
        positions = finite_array("positions", positions, (self.n_robots, 3), finite=False, copy=True)
        quaternions = finite_array("quaternions", quaternions, (self.n_robots, 4), finite=False, copy=True)
        if references is not None:
            references = finite_array("references", references, (self.n_robots, 3), finite=False, copy=True)
        floor = positions * _FLOOR  # the footprint's centre, under the robot
        times = (float(sim_time),)
        self._robots.append(times, translation=positions, quaternion=quaternions)
        self._footprints.append(times, translation=floor)
        if references is not None:
            self._references.append(times, positions=references)
        self._pending += self.n_robots * (2 if references is None else 3)
        self._maybe_flush()

    def log_plan(
        self,
        iteration: int,
        sim_time: float,
        *,
        waypoints: Sequence[np.ndarray],
        accumulation: np.ndarray,
        metrics: Mapping[str, float] | None = None,
    ) -> None:
        """One outer-loop iteration: paths, waypoints, POI sizes by Z, and metric values.

        Args:
          iteration: the outer-loop index k.
          sim_time: flight time in seconds at this iteration.
          waypoints: N arrays, robot r's of shape (n_r, 2), environment units (closed paths).
          accumulation: Z at the points of interest, shape (m,).
          metrics: metric name -> value (NaN allowed; the plot shows a gap).
        """
        self._check_open()
        # validate everything before buffering anything: a refused call logs nothing
        if len(waypoints) != self.n_robots:
            raise ValueError(f"waypoints must hold {self.n_robots} arrays (one per robot), got {len(waypoints)}")
        planar = [_polygon(points, f"waypoints[{r}]") for r, points in enumerate(waypoints)]
        # every robot's waypoints through the frame at once (elementwise: each robot's own values)
        world = np.split(self.frame.to_world(np.concatenate(planar)), np.cumsum([len(p) for p in planar])[:-1])
        z = finite_array("accumulation", accumulation, (self.n_poi,), finite=False, copy=True)
        radii = poi_radii(z, radius_range=self._poi_radius_range)
        metrics = {name: np.array([float(value)]) for name, value in (metrics or {}).items()}
        for name in metrics:
            self._style_metric(name)  # first sight of an undeclared name: style it (or refuse it)
        times = (int(iteration), float(sim_time))
        self._waypoints.append(times, positions=world)
        # repeat the first waypoint: the path is closed
        self._paths.append(times, strips=[[np.concatenate([points, points[:1]])] for points in world])
        self._poi.append(times, radii=[radii], labels=[np.array([f"Z={value:.0f}" for value in z.tolist()])])
        if metrics:
            names = tuple(metrics)
            if names not in self._metric_rows:
                self._metric_rows[names] = _EntitiesBuffer([f"metrics/{name}" for name in names], rr.Scalars,
                                                           (ITERATION, SIM_TIME))
            self._metric_rows[names].append(times, scalars=list(metrics.values()))
        self._pending += 2 * self.n_robots + 1 + len(metrics)
        self._maybe_flush()

    def flush(self) -> None:
        """Send every buffered row to the stream and wait until rerun has written it to the file."""
        self._check_open()
        self._send_buffers()
        self._flush_stream()

    def close(self) -> None:
        """Send the buffers and finalize the file (footer included). Idempotent."""
        if self._closed:
            return
        self._closed = True
        try:
            self._send_buffers()
            self._flush_stream()
        except BaseException:
            self._disconnect(DISCONNECT_WAIT_STOPPED)  # the error that stopped the writer is the one to report
            raise
        if not self._disconnect(FLUSH_PATIENCE):
            raise OSError(errno.EIO, f"{self.path}: the recording's writer did not finish the file in "
                                     f"{FLUSH_PATIENCE:g} s ({self._free_bytes()} bytes free)")

    def _disconnect(self, wait: float) -> bool:
        """rerun's disconnect(), which finalizes the file sink and writes the footer (chunk manifest) that
        read_recording checks (a file without it is treated as truncated); whether it returned within
        `wait` seconds. After its writer stopped on a full disk, disconnect (and rerun's exit hook, which
        does the same) can wait forever (rerun-sdk 0.41, tests/test_faults.py): so it runs in a thread of
        its own, and if that is still waiting the exit hook is dropped, so that the process still ends;
        the file then stays as its last whole flush left it."""
        raised: list[BaseException] = []

        def disconnect():
            try:
                self._stream.disconnect()
            except BaseException as error:  # handed to the caller below
                raised.append(error)

        worker = threading.Thread(target=disconnect, name="rerun-disconnect", daemon=True)
        worker.start()
        worker.join(wait)
        if worker.is_alive():
            rr.unregister_shutdown()
            return False
        if raised:
            raise raised[0]
        return True

    # -- internals -------------------------------------------------------------------------------
    def _log_static(self, *, poi_world: np.ndarray, footprint_radius: float) -> None:
        log = self._stream.log
        log("world", rr.ViewCoordinates.RIGHT_HAND_Z_UP, static=True)
        # POI positions are fixed; their radii are temporal, so they are not logged static here.
        log("world/poi", rr.Points3D.from_fields(positions=poi_world, colors=POI_COLOR), static=True)
        # rho in metres, through the frame's own map (a length: difference of two mapped points)
        ends = self.frame.to_world(np.array([[footprint_radius, 0.0], [0.0, 0.0]]))
        rho_m = float(np.linalg.norm(ends[0, :2] - ends[1, :2]))
        angles = np.linspace(0.0, 2.0 * np.pi, FOOTPRINT_SEGMENTS + 1)  # first point repeated: closed
        circle = np.stack([rho_m * np.cos(angles), rho_m * np.sin(angles), np.zeros_like(angles)], axis=1)
        for r, color in enumerate(robot_colors(self.n_robots)):
            label = f"robot_{r}"
            log(f"world/robots/{label}", rr.TransformAxes3D(BODY_AXIS_LENGTH), static=True)
            log(
                f"world/footprints/{label}",
                rr.LineStrips3D([circle], colors=color, radii=FOOTPRINT_LINE_RADIUS),
                static=True,
            )
            log(f"world/paths/{label}", rr.LineStrips3D.from_fields(colors=color, radii=PATH_LINE_RADIUS), static=True)
            log(
                f"world/waypoints/{label}",
                rr.Points3D.from_fields(colors=WAYPOINT_COLOR, radii=WAYPOINT_RADIUS),
                static=True,
            )
            log(
                f"world/references/{label}",
                rr.Points3D.from_fields(colors=color, radii=REFERENCE_RADIUS),
                static=True,
            )
        for name in self._metric_names:
            self._style_metric(name)

    def _log_ground(self, phi_grid: np.ndarray | None) -> None:
        """The floor (a little wider than the arena), the arena's boundary and the true phi map."""
        log = self._stream.log
        square = np.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [0.0, 1.0]])
        floor = self.frame.to_world((square - 0.5) * (1 + 2 * FLOOR_MARGIN) + 0.5, z=0.0)
        log("world/floor", rr.Mesh3D(vertex_positions=floor, triangle_indices=[[0, 1, 2], [0, 2, 3]],
                                     albedo_factor=FLOOR_COLOR), static=True)
        boundary = self.frame.to_world(np.concatenate([square, square[:1]]), z=0.0)
        log("world/arena", rr.LineStrips3D([boundary], colors=ARENA_COLOR, radii=FOOTPRINT_LINE_RADIUS,
                                           labels="arena"), static=True)
        if phi_grid is None:
            return
        g = len(phi_grid)
        ys, xs = np.meshgrid(np.linspace(0.0, 1.0, g), np.linspace(0.0, 1.0, g), indexing="ij")
        vertices = self.frame.to_world(np.column_stack([xs.ravel(), ys.ravel()]), z=PHI_LIFT)
        corner = (np.arange(g - 1)[:, None] * g + np.arange(g - 1)[None, :]).ravel()  # each cell's (i, j)
        triangles = np.concatenate([np.column_stack([corner, corner + 1, corner + g + 1]),
                                    np.column_stack([corner, corner + g + 1, corner + g])])
        log("world/phi", rr.Mesh3D(vertex_positions=vertices, triangle_indices=triangles,
                                   vertex_colors=phi_colors(phi_grid.ravel())), static=True)

    def _log_shapes(self) -> None:
        """Each robot as its quadrotor.xml visual geoms, in its own frame (a child of its pose)."""
        shapes = quadrotor_shape()
        for r, color in enumerate(robot_colors(self.n_robots)):
            for kind, geoms in shapes.items():
                colors = [color if g["name"] in TINTED_GEOMS else g["rgb"] for g in geoms]
                entity = f"world/robots/robot_{r}/shape/{kind}"
                quaternions = [wxyz_to_xyzw(g["quat"]) for g in geoms]
                if kind == "boxes":
                    archetype = rr.Boxes3D(half_sizes=[g["size"] for g in geoms], centers=[g["pos"] for g in geoms],
                                           quaternions=quaternions, colors=colors, fill_mode="solid")
                elif kind == "spheres":
                    archetype = rr.Ellipsoids3D(half_sizes=[[g["size"][0]] * 3 for g in geoms],
                                                centers=[g["pos"] for g in geoms], colors=colors, fill_mode="solid")
                elif kind == "cylinders":
                    archetype = rr.Cylinders3D(lengths=[2 * g["size"][1] for g in geoms],
                                               radii=[g["size"][0] for g in geoms], centers=[g["pos"] for g in geoms],
                                               quaternions=quaternions, colors=colors, fill_mode="solid")
                else:  # capsules: rerun's start at one end cap's centre and run along their +z
                    archetype = rr.Capsules3D(lengths=[2 * g["size"][1] for g in geoms],
                                              radii=[g["size"][0] for g in geoms],
                                              translations=[g["pos"] - g["size"][1] * g["axis"] for g in geoms],
                                              quaternions=quaternions, colors=colors)
                self._stream.log(entity, archetype, static=True)

    def _style_metric(self, name: str) -> None:
        if name in self._metrics:
            return
        if self._metric_names and name not in self._metric_names:
            raise ValueError(f"metric {name!r} was not declared; declared: {', '.join(self._metric_names)}")
        _check_metric_name(name)
        self._stream.log(f"metrics/{name}", rr.SeriesLines(names=name), static=True)
        self._metrics.add(name)

    def _maybe_flush(self) -> None:
        if self._pending >= self._flush_rows:
            self._send_buffers()
        if time.monotonic() - self._last_flush >= self._flush_seconds:
            self._send_buffers()
            self._flush_stream()  # on disk now, not only in rerun's batcher
            self._last_flush = time.monotonic()

    def _flush_stream(self) -> None:
        """rerun's flush, waited for FLUSH_WAIT seconds at a time. Its writer thread dying (it does on a
        full disk) becomes an OSError naming the file and the space left, instead of rerun's "File-writer
        thread shut down"; so does a flush that cannot finish with the disk nearly full, since on ENOSPC
        rerun's flush sometimes never returns (it waits for a writer that has stopped; rerun-sdk 0.41,
        tests/test_faults.py). A slow disk with room is waited for up to FLUSH_PATIENCE seconds."""
        deadline = time.monotonic() + FLUSH_PATIENCE
        while True:
            try:
                self._stream.flush(timeout_sec=FLUSH_WAIT)
                return
            except RuntimeError as error:
                free = self._free_bytes()
                full = free is not None and free < 1 << 20
                left = "free space unknown" if free is None else f"{free} bytes free"
                if full or "timed out" not in str(error):
                    code = errno.ENOSPC if full else errno.EIO
                    raise OSError(code, f"{self.path}: the recording's writer stopped ({error}; {left})") from None
                if time.monotonic() >= deadline:
                    raise OSError(errno.EIO, f"{self.path}: the recording's writer did not finish a flush in "
                                             f"{FLUSH_PATIENCE:g} s ({left})") from None

    def _free_bytes(self) -> int | None:
        try:
            stat = os.statvfs(self.path.parent)
        except OSError:
            return None
        return stat.f_bavail * stat.f_frsize

    def _send_buffers(self) -> None:
        indexes: dict = {}  # this flush's index columns, shared by the buffers with the same time stamps
        # the iterations' metrics and plans (small) before the robots' streams (the bulk): a file cut
        # short (a full disk) keeps the metrics of every iteration its last whole flush sent
        buffers = [*self._metric_rows.values(), self._poi, self._waypoints, self._paths, self._robots,
                   self._footprints, self._references]
        for buffer in buffers:
            buffer.flush(self._stream, indexes)
        self._pending = 0

    def _check_open(self) -> None:
        if self._closed:
            raise RuntimeError(f"recorder for {self.path} is closed")


_SHAPE_KINDS = {"box": "boxes", "sphere": "spheres", "cylinder": "cylinders", "capsule": "capsules"}


@functools.lru_cache(maxsize=1)
def quadrotor_shape() -> dict[str, list[dict]]:
    """The visual geoms of quadrotor.xml (group 2) in the robot body's frame, grouped by rerun kind:
    name, pos (3,), quat (w, x, y, z), size (MuJoCo's), axis (the geom's z axis), rgb (its material's).

    Read from the compiled MJCF, so the recording draws the robot that flies, not a hand-made copy.
    """
    import mujoco

    from mjtestbed.flight.world.quadrotor import QUADROTOR_XML

    model = mujoco.MjModel.from_xml_path(str(QUADROTOR_XML))
    data = mujoco.MjData(model)
    mujoco.mj_forward(model, data)
    body = 1  # the robot's root body
    origin, rotation = data.xpos[body], data.xmat[body].reshape(3, 3)
    shapes: dict[str, list[dict]] = {}
    for g in range(model.ngeom):
        kind = _SHAPE_KINDS.get(mujoco.mjtGeom(model.geom_type[g]).name.removeprefix("mjGEOM_").lower())
        if model.geom_group[g] != 2 or kind is None:
            continue
        frame = rotation.T @ data.geom_xmat[g].reshape(3, 3)  # the geom's axes in the body frame
        quat = np.zeros(4)
        mujoco.mju_mat2Quat(quat, frame.ravel())
        material = model.geom_matid[g]
        rgba = model.mat_rgba[material] if material >= 0 else model.geom_rgba[g]
        shapes.setdefault(kind, []).append({
            "name": model.geom(g).name, "pos": rotation.T @ (data.geom_xpos[g] - origin), "quat": quat,
            "size": model.geom_size[g].copy(), "axis": frame[:, 2], "rgb": (255 * rgba[:3]).round().astype(np.uint8)})
    return shapes


def _check_metric_name(name: str) -> None:
    if not _METRIC_NAME.match(name):
        raise ValueError(f"metric name {name!r} must match [A-Za-z0-9_]+ (it becomes the path metrics/{name})")


def _polygon(points: np.ndarray, name: str) -> np.ndarray:
    points = np.asarray(points, dtype=float)
    if points.ndim != 2 or points.shape[1] != 2 or len(points) < 2:
        raise ValueError(f"{name} must have shape (n, 2) with n >= 2, got {points.shape}")
    return points
