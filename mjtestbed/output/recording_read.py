"""Read a rerun ``.rrd`` file back: the one helper through which tests and tools read a recording.

rerun 0.41 has no ``rerun.dataframe``; the file is read chunk by chunk (``rerun.chunk.RrdReader``) and
converted through pyarrow. Read only after the writing stream is closed (``RunRecorder.close``); with
``allow_partial`` a file without its footer (a killed run, a full disk) is read up to its last whole
chunk: a file cut inside a frame is first cut back to its last whole frame (`_whole_frames`).
"""

from __future__ import annotations

import dataclasses
import os
import shutil
import struct
import tempfile
import warnings
from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path
from types import MappingProxyType
from typing import Any

import numpy as np
import pyarrow as pa
import rerun as rr

from mjtestbed.errors import RecordingReadError
from mjtestbed.output.recording import ITERATION, SIM_TIME


@dataclass(frozen=True)
class RecordingContents:
    """What ``read_recording`` found in an ``.rrd`` file.

    Entity paths are written without the leading slash (``world/poi``); rerun's own entities
    (``__properties``) are left out. Components are named as rerun names them, ``Archetype:field``
    (``Transform3D:translation``, ``Points3D:positions``, ``Points3D:radii``, ``LineStrips3D:strips``).
    Times come back as seconds (float) on ``sim_time`` and integers on ``iteration``. Positions were
    stored as float32 by rerun: compare with a float32 tolerance.

    Attributes:
      path: the file read.
      application_id: the recording's application id.
      entity_paths: every entity with data.
      timelines: every timeline in the recording.
      views: the default blueprint's views as (kind, origin) pairs, e.g. ("3D", "world") and
        ("TimeSeries", "metrics/lyapunov"); empty without a blueprint.
      complete: False when read with ``allow_partial`` from a file without its footer.
      view_names: per view of ``views``, its title in the viewer.
      x_ranges: per time-series view, the (start, end) of its x axis (``TimeAxis.view_range``), the
        boundaries as in ``time_ranges``.
      time_ranges: per view of ``views``, its visible time ranges as (timeline, start, end) triples,
        each boundary ``"Infinite"``, ``("Absolute", t)`` or ``("CursorRelative", dt)`` (rerun's raw
        integers: ns on ``sim_time``); a view without any shows rerun's default (not in the mapping).
    """

    path: Path
    application_id: str
    entity_paths: frozenset[str]
    timelines: frozenset[str]
    views: frozenset[tuple[str, str]]
    complete: bool
    view_names: Mapping[tuple[str, str], str]
    time_ranges: Mapping[tuple[str, str], tuple]
    x_ranges: Mapping[tuple[str, str], tuple]
    _chunks: Mapping[str, tuple[pa.RecordBatch, ...]] = field(repr=False, compare=False)

    def components(self, entity: str) -> frozenset[str]:
        """Component names logged on ``entity`` (static or temporal)."""
        return frozenset(
            f.name for batch in self._entity(entity) for f in batch.schema if _kind(f) == "data"
        )

    def static(self, entity: str, component: str) -> np.ndarray | list:
        """The static value of ``component`` on ``entity``: its instances, e.g. (k, 3) positions."""
        rows = [
            (_row_ids(batch)[i], value)
            for batch in self._entity(entity)
            if component in batch.schema.names and not _index_names(batch)
            for i, value in _rows(batch.column(component))
        ]
        if not rows:
            raise KeyError(f"{self.path}: no static {component} on {entity}")
        return max(rows, key=lambda row: row[0])[1]  # the last one written wins

    def series(self, entity: str, component: str, *, timeline: str) -> tuple[np.ndarray, list]:
        """All temporal values of ``component`` on ``entity`` along ``timeline``, sorted by time.

        Returns (times (t,), values): values[i] holds row i's instances, an array such as (1, 3) for a
        translation or (n, 3) for n points, or a list of (n_j, 3) arrays for line strips.
        """
        rows = []
        for batch in self._entity(entity):
            if component not in batch.schema.names or timeline not in _index_names(batch):
                continue
            times, row_ids = _times(batch.column(timeline)), _row_ids(batch)
            rows += [(times[i], row_ids[i], value) for i, value in _rows(batch.column(component))]
        if not rows:
            raise KeyError(f"{self.path}: no {component} on {entity} along timeline {timeline!r}")
        rows.sort(key=lambda row: (row[0], row[1]))  # ties keep logging order (row ids grow)
        return np.array([row[0] for row in rows]), [row[2] for row in rows]

    def latest_at(self, entity: str, component: str, *, timeline: str, time: float) -> np.ndarray | list:
        """The value of ``component`` on ``entity`` shown at ``time``: the last row at or before it."""
        times, values = self.series(entity, component, timeline=timeline)
        i = np.searchsorted(times, time, side="right") - 1
        if i < 0:
            raise KeyError(f"{self.path}: no {component} on {entity} at or before {timeline}={time}")
        return values[i]

    def scalars(self, name: str, *, timeline: str = ITERATION) -> tuple[np.ndarray, np.ndarray]:
        """Metric ``metrics/<name>``: (times (t,), values (t,))."""
        times, values = self.series(f"metrics/{name}", "Scalars:scalars", timeline=timeline)
        return times, np.array([value[0] for value in values], dtype=float)

    def translations(self, entity: str, *, timeline: str = SIM_TIME) -> tuple[np.ndarray, np.ndarray]:
        """Transform3D translations of ``entity``: (times (t,), translations (t, 3)) in metres."""
        times, translations = self.series(entity, "Transform3D:translation", timeline=timeline)
        return times, np.concatenate(translations)

    def poses(self, entity: str, *, timeline: str = SIM_TIME) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Transform3D of ``entity``: (times (t,), translations (t, 3), quaternions (t, 4) x, y, z, w)."""
        times, translations = self.translations(entity, timeline=timeline)
        quat_times, quaternions = self.series(entity, "Transform3D:quaternion", timeline=timeline)
        if not np.array_equal(times, quat_times):
            raise RecordingReadError(f"{self.path}: {entity} has translations and rotations at different times")
        return times, translations, np.concatenate(quaternions)

    def _entity(self, entity: str) -> tuple[pa.RecordBatch, ...]:
        try:
            return self._chunks[entity.lstrip("/")]
        except KeyError:
            raise KeyError(f"{self.path}: no entity {entity!r}") from None


# The RRD framing (rerun 0.2x-0.41): a 12-byte file header ("RRF2", version, options), then frames of
# a 16-byte header (kind: u64, payload length: u64, little-endian) and the payload; kind 0 ends the
# stream and the footer follows.
_FILE_HEADER = 12
_FRAME_HEADER = struct.Struct("<QQ")


def _whole_frames(path: Path) -> int | None:
    """The length of the file's prefix of whole frames before any end marker, or None if it is not an
    RRD file this framing describes."""
    size = path.stat().st_size
    with open(path, "rb") as stream:
        if stream.read(4) != b"RRF2":
            return None
        offset = _FILE_HEADER
        while offset + _FRAME_HEADER.size <= size:
            stream.seek(offset)
            kind, length = _FRAME_HEADER.unpack(stream.read(_FRAME_HEADER.size))
            if kind == 0 or offset + _FRAME_HEADER.size + length > size:
                break
            offset += _FRAME_HEADER.size + length
    return offset


def read_recording(path: os.PathLike | str, *, allow_partial: bool = False) -> RecordingContents:
    """Read an ``.rrd`` file (see `_read`); with ``allow_partial`` a file cut inside a frame (a killed
    writer, a full disk) is read from a copy cut back to its last whole frame."""
    path = Path(path)
    try:
        return _read(path, allow_partial=allow_partial)
    except RecordingReadError:
        if not allow_partial or not path.is_file():
            raise
        whole = _whole_frames(path)
        if whole is None or whole >= path.stat().st_size or whole <= _FILE_HEADER:
            raise
        with tempfile.TemporaryDirectory() as folder:
            cut = Path(folder) / path.name
            with open(path, "rb") as source, open(cut, "wb") as target:
                shutil.copyfileobj(source, target)
            os.truncate(cut, whole)
            try:
                contents = _read(cut, allow_partial=True)
            except RecordingReadError as error:  # name the user's file, not the copy
                raise RecordingReadError(str(error).replace(str(cut), str(path))) from None
        return dataclasses.replace(contents, path=path, complete=False)


def _read(path: os.PathLike | str, *, allow_partial: bool = False) -> RecordingContents:
    """Read an ``.rrd`` file with rerun's own reader (``rerun.chunk.RrdReader``).

    Args:
      path: the file.
      allow_partial: also read a file without its footer (a writer that was killed before closing);
        by default such a file is refused as truncated.

    Raises:
      RecordingReadError (a ValueError) naming the file when it is missing, not an RRD file,
      truncated, or holds no recording.
    """
    path = Path(path)
    if not path.is_file():
        raise RecordingReadError(f"{path}: no such recording file")
    try:
        with warnings.catch_warnings():
            # rerun warns about footer-less files; that case is decided below
            warnings.simplefilter("ignore")
            reader = rr.chunk.RrdReader(path)
            entries = reader.recordings()
            if not entries:
                raise RecordingReadError(f"{path}: holds no recording")
            complete = True
            try:
                chunks = reader.store(store=entries[0]).stream()
            except (RuntimeError, ValueError) as error:
                if not allow_partial:
                    raise RecordingReadError(
                        f"{path}: truncated or not closed by its writer ({error}); "
                        "pass allow_partial=True to read what is there"
                    ) from error
                complete = False
                chunks = reader.stream(store=entries[0])
            batches = [chunk.to_record_batch() for chunk in chunks]
            views, view_names, time_ranges, x_ranges = _blueprint_views(reader)
    except RecordingReadError:
        raise
    except (RuntimeError, ValueError, OSError) as error:
        raise RecordingReadError(f"{path}: cannot read as a rerun recording ({error})") from error

    by_entity: dict[str, list[pa.RecordBatch]] = {}
    timelines: set[str] = set()
    for batch in batches:
        entity = batch.schema.metadata[b"rerun:entity_path"].decode().lstrip("/")
        if entity.startswith("__"):  # rerun's recording properties
            continue
        by_entity.setdefault(entity, []).append(batch)
        timelines.update(_index_names(batch))
    return RecordingContents(
        path=path,
        application_id=entries[0].application_id,
        entity_paths=frozenset(by_entity),
        timelines=frozenset(timelines),
        views=views,
        complete=complete,
        view_names=MappingProxyType(view_names),
        time_ranges=MappingProxyType(time_ranges),
        x_ranges=MappingProxyType(x_ranges),
        _chunks=MappingProxyType({entity: tuple(chunks) for entity, chunks in by_entity.items()}),
    )


def _blueprint_views(reader: rr.chunk.RrdReader) -> tuple[frozenset[tuple[str, str]], dict, dict, dict]:
    """The default blueprint's views (kind, origin), their names and time ranges (see RecordingContents).

    A view is the entity /view/<id>; its visible time ranges live on /view/<id>/VisibleTimeRanges."""
    views, names_of, ranges_of, axes_of = {}, {}, {}, {}
    for entry in reader.blueprints():
        for chunk in reader.stream(store=entry):
            batch = chunk.to_record_batch()
            entity = batch.schema.metadata[b"rerun:entity_path"].decode()
            names = set(batch.schema.names)
            if {"ViewBlueprint:class_identifier", "ViewBlueprint:space_origin"} <= names:
                kinds = batch.column("ViewBlueprint:class_identifier").to_pylist()
                origins = batch.column("ViewBlueprint:space_origin").to_pylist()
                titles = (batch.column("ViewBlueprint:display_name").to_pylist()
                          if "ViewBlueprint:display_name" in names else [None] * len(kinds))
                for kind, origin, title in zip(kinds, origins, titles):
                    if kind and origin:
                        views[entity] = (kind[0], origin[0])
                        if title:
                            names_of[entity] = title[0]
            if "TimeAxis:view_range" in names:
                column = batch.column("TimeAxis:view_range")
                for row in range(len(column)):
                    if column[row].is_valid:
                        (span,) = _spans(column.slice(row, 1).flatten())
                        axes_of[entity.rsplit("/", 1)[0]] = span
            if "VisibleTimeRanges:ranges" in names:
                column = batch.column("VisibleTimeRanges:ranges")
                for row in range(len(column)):
                    if column[row].is_valid:
                        ranges_of[entity.rsplit("/", 1)[0]] = _time_ranges(column.slice(row, 1).flatten())
    time_ranges = {views[view]: ranges for view, ranges in ranges_of.items() if view in views}
    view_names = {views[view]: name for view, name in names_of.items() if view in views}
    x_ranges = {views[view]: span for view, span in axes_of.items() if view in views}
    return frozenset(views.values()), view_names, time_ranges, x_ranges


def _boundary(union: pa.Array, i: int):
    """Element i of a TimeRangeBoundary dense union: "Infinite" (its null arm, so the arm's name is
    what tells), or (arm name, integer)."""
    code = union.type_codes[i].as_py()
    name = union.type[union.type.type_codes.index(code)].name
    return name if name == "Infinite" else (name, union.field(code).to_pylist()[union.offsets[i].as_py()])


def _spans(ranges: pa.StructArray) -> tuple:
    """(start, end) of each TimeRange in ``ranges``."""
    start, end = ranges.field("start"), ranges.field("end")
    return tuple((_boundary(start, i), _boundary(end, i)) for i in range(len(ranges)))


def _time_ranges(items: pa.StructArray) -> tuple:
    """(timeline, start, end) of each VisibleTimeRange in ``items``."""
    spans = _spans(items.field("range"))
    return tuple((items.field("timeline")[i].as_py(), *spans[i]) for i in range(len(items)))


def _kind(field_: pa.Field) -> str:
    return (field_.metadata or {}).get(b"rerun:kind", b"").decode()


def _index_names(batch: pa.RecordBatch) -> list[str]:
    return [f.name for f in batch.schema if _kind(f) == "index"]


def _row_ids(batch: pa.RecordBatch) -> list[bytes]:
    (control,) = [f.name for f in batch.schema if _kind(f) == "control"]
    return batch.column(control).to_pylist()


def _times(column: pa.Array) -> np.ndarray:
    if pa.types.is_duration(column.type):
        return column.cast(pa.duration("ns")).cast(pa.int64()).to_numpy() / 1e9
    return column.to_numpy()


def _rows(column: pa.ListArray) -> list[tuple[int, Any]]:
    """(row index, instances) of each non-null row of a component column (null: not logged in that row)."""
    return [(i, value) for i, value in enumerate(_split(column)) if value is not None]


def _split(column: pa.ListArray) -> list[Any]:
    """Each row's instances (an array, or a list for nested lists such as line strips); None if null."""
    lengths = column.value_lengths().fill_null(0).to_numpy()
    valid = column.is_valid().to_numpy(zero_copy_only=False)
    instances = _instances(column.flatten())  # flatten() honours slicing and skips null rows
    ends = np.cumsum(lengths)
    return [instances[end - n : end] if ok else None for n, end, ok in zip(lengths, ends, valid)]


def _instances(array: pa.Array) -> np.ndarray | list:
    if pa.types.is_fixed_size_list(array.type):
        return array.flatten().to_numpy(zero_copy_only=False).reshape(len(array), array.type.list_size)
    if pa.types.is_list(array.type) or pa.types.is_large_list(array.type):
        return _split(array)  # e.g. line strips: one (n, 3) array each
    return array.to_numpy(zero_copy_only=False)
