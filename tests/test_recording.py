"""The rerun recording: a small synthetic run written to a real .rrd and read back with rerun's reader."""

from __future__ import annotations

import threading
import time
from dataclasses import dataclass

import numpy as np
import pytest

from mjtestbed.errors import RecordingReadError
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.output.recording import (
    RunRecorder,
)
from mjtestbed.output.recording_read import read_recording
from mjtestbed.output.style import (
    ARENA_COLOR,
    POI_COLOR,
    ROBOT_COLORS,
    TINTED_GEOMS,
    metric_title,
    phi_colors,
    robot_colors,
)

N_ROBOTS = 3
N_ITERATIONS = 20
SAMPLES_PER_ITERATION = 5
OUTER_PERIOD = 0.1  # s; robot samples every 0.02 s, sim times such as 0.3 that are not exact in binary
RHO = 0.12
METRICS = ("lyapunov", "stability_margin")
FRAME = WorldFrame(scale=2.0, altitude=1.0)
# (w, x, y, z) with four distinct components: any reordering of the read-back is visible
KNOWN_WXYZ = np.array([1.0, 2.0, 3.0, 4.0]) / np.sqrt(30.0)
# the true phi on a 9 x 9 grid over Q: a bump towards (0.7, 0.3), distinct values
_Y, _X = np.meshgrid(np.linspace(0, 1, 9), np.linspace(0, 1, 9), indexing="ij")
PHI_GRID = 1.0 + 10.0 * np.exp(-((_X - 0.7) ** 2 + (_Y - 0.3) ** 2) / 0.1) + 0.01 * _X


@dataclass(frozen=True)
class Logged:
    """What the synthetic run logged, to compare against the read-back."""

    sim_times: np.ndarray  # (t,)
    positions: np.ndarray  # (t, N, 3)
    quaternions: np.ndarray  # (t, N, 4) wxyz
    references: np.ndarray  # (t, N, 3)
    waypoints: list  # per iteration, N arrays (n_r, 2)
    accumulation: np.ndarray  # (k, m)
    metrics: dict  # name -> (k,)
    poi: np.ndarray  # (m, 2)


def _write_run(path, *, flush_rows: int = 64) -> Logged:
    """Robots on circles about the arena centre; 20 iterations; robot 1 holds KNOWN_WXYZ."""
    rng = np.random.default_rng(7)
    poi = rng.uniform(0.1, 0.9, size=(12, 2))
    n_samples = N_ITERATIONS * SAMPLES_PER_ITERATION
    sim_times = np.arange(n_samples) * OUTER_PERIOD / SAMPLES_PER_ITERATION
    phase = sim_times[:, None] + 2.0 * np.pi * np.arange(N_ROBOTS) / N_ROBOTS
    positions = np.stack([1.0 + 0.6 * np.cos(phase), 1.0 + 0.6 * np.sin(phase), np.full_like(phase, 1.0)], axis=-1)
    yaw = phase + np.pi / 2
    quaternions = np.stack([np.cos(yaw / 2), 0 * yaw, 0 * yaw, np.sin(yaw / 2)], axis=-1)
    quaternions[:, 1] = KNOWN_WXYZ
    references = positions + 0.01
    waypoints, accumulation = [], []
    metrics = {name: rng.normal(size=N_ITERATIONS) for name in METRICS}
    with RunRecorder(
        path, n_robots=N_ROBOTS, frame=FRAME, poi=poi, footprint_radius=RHO, metric_names=METRICS, flush_rows=flush_rows,
        phi_grid=PHI_GRID,
    ) as recorder:
        for k in range(N_ITERATIONS):
            # n_r differs per robot; the iteration moves the paths
            plan = [0.5 + (0.2 + 0.01 * k) * _circle(8 + r) for r in range(N_ROBOTS)]
            z = rng.permutation(len(poi)) * (1.0 + k)  # distinct values, so their order is strict
            recorder.log_plan(
                k,
                k * OUTER_PERIOD,
                waypoints=plan,
                accumulation=z,
                metrics={name: values[k] for name, values in metrics.items()},
            )
            waypoints.append(plan)
            accumulation.append(z)
            for j in range(k * SAMPLES_PER_ITERATION, (k + 1) * SAMPLES_PER_ITERATION):
                recorder.log_robots(
                    sim_times[j], positions=positions[j], quaternions=quaternions[j], references=references[j]
                )
    return Logged(sim_times, positions, quaternions, references, waypoints, np.array(accumulation), metrics, poi)


def _circle(n: int) -> np.ndarray:
    angles = 2.0 * np.pi * np.arange(n) / n
    return np.stack([np.cos(angles), np.sin(angles)], axis=1)


def _rgb(packed: np.ndarray) -> np.ndarray:
    """rerun's packed 0xRRGGBBAA colours, shape (k,), to (k, 3) uint8."""
    packed = np.asarray(packed, dtype=np.uint32)
    return np.stack([(packed >> 24) & 0xFF, (packed >> 16) & 0xFF, (packed >> 8) & 0xFF], axis=1).astype(np.uint8)


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    path = tmp_path_factory.mktemp("recording") / "recording.rrd"
    logged = _write_run(path)
    return path, logged, read_recording(path)


def test_every_entity_for_every_robot_and_both_timelines(run):
    _, _, contents = run
    kinds = ("robots", "paths", "waypoints", "footprints", "references")
    expected = {f"world/{kind}/robot_{r}" for kind in kinds for r in range(N_ROBOTS)}
    expected |= {"world/poi"} | {f"metrics/{name}" for name in METRICS}
    assert expected <= contents.entity_paths, expected - contents.entity_paths
    # log_time is switched off: exactly the two timelines of the contract
    assert contents.timelines == {"sim_time", "iteration"}
    assert contents.complete


def test_metric_scalars_round_trip(run):
    _, logged, contents = run
    for name in METRICS:
        iterations, values = contents.scalars(name)
        np.testing.assert_array_equal(iterations, np.arange(N_ITERATIONS))
        np.testing.assert_array_equal(values, logged.metrics[name])  # float64 all the way
        times, _ = contents.scalars(name, timeline="sim_time")
        np.testing.assert_allclose(times, np.arange(N_ITERATIONS) * OUTER_PERIOD, rtol=0, atol=1e-12)


def test_robot_translation_round_trip(run):
    _, logged, contents = run
    for r in range(N_ROBOTS):
        times, translations = contents.translations(f"world/robots/robot_{r}")
        # every sample, flushed in several batches, comes back once and in time order; the times are
        # whole nanoseconds, so only rounding to the nearest one (not truncation) brings them back
        np.testing.assert_allclose(times, logged.sim_times, rtol=0, atol=1e-12)
        np.testing.assert_allclose(translations, logged.positions[:, r], atol=1e-6)  # stored as float32
    j = 37
    value = contents.latest_at(
        "world/robots/robot_2", "Transform3D:translation", timeline="sim_time", time=logged.sim_times[j]
    )
    np.testing.assert_allclose(value[0], logged.positions[j, 2], atol=1e-6)


def test_quaternions_come_back_in_rerun_order(run):
    _, logged, contents = run
    _, _, xyzw = contents.poses("world/robots/robot_1")
    w, x, y, z = KNOWN_WXYZ
    np.testing.assert_allclose(xyzw, np.tile([x, y, z, w], (len(xyzw), 1)), atol=1e-6)
    # and a yaw about z: rerun's z and w carry sin and cos of half the yaw
    _, _, xyzw0 = contents.poses("world/robots/robot_0")
    np.testing.assert_allclose(xyzw0[:, [2, 3]], logged.quaternions[:, 0, [3, 0]], atol=1e-6)


def test_paths_are_closed_strips_of_the_waypoints_in_metres(run):
    _, logged, contents = run
    for r in range(N_ROBOTS):
        iterations, strips = contents.series(f"world/paths/robot_{r}", "LineStrips3D:strips", timeline="iteration")
        np.testing.assert_array_equal(iterations, np.arange(N_ITERATIONS))
        for k in (0, N_ITERATIONS - 1):
            (strip,) = strips[k]
            expected = FRAME.to_world(logged.waypoints[k][r])
            assert len(strip) == len(expected) + 1
            np.testing.assert_array_equal(strip[0], strip[-1])  # closed
            np.testing.assert_allclose(strip[:-1], expected, atol=1e-6)
            entity = f"world/waypoints/robot_{r}"
            points = contents.latest_at(entity, "Points3D:positions", timeline="iteration", time=k)
            np.testing.assert_allclose(points, expected, atol=1e-6)


def test_poi_on_the_floor_green_and_sized_like_z(run):
    _, logged, contents = run
    positions = contents.static("world/poi", "Points3D:positions")
    np.testing.assert_allclose(positions, FRAME.to_world(logged.poi, z=0.0), atol=1e-6)
    assert (_rgb(contents.static("world/poi", "Points3D:colors")) == [44, 160, 44]).all()
    iterations, radii = contents.series("world/poi", "Points3D:radii", timeline="iteration")
    assert len(iterations) == N_ITERATIONS
    for k in (0, 9, N_ITERATIONS - 1):
        z = logged.accumulation[k]
        np.testing.assert_array_equal(np.argsort(radii[k]), np.argsort(z))
        assert np.all(np.diff(radii[k][np.argsort(z)]) > 0)  # strictly, since the Z are distinct


def test_footprint_is_a_circle_of_rho_on_the_floor_under_the_robot(run):
    _, logged, contents = run
    for r in range(N_ROBOTS):
        entity = f"world/footprints/robot_{r}"
        (circle,) = contents.static(entity, "LineStrips3D:strips")
        np.testing.assert_allclose(np.linalg.norm(circle[:, :2], axis=1), RHO * FRAME.scale, atol=1e-6)
        np.testing.assert_array_equal(circle[:, 2], 0.0)
        np.testing.assert_allclose(circle[0], circle[-1], atol=1e-6)  # closed
        _, centres = contents.translations(entity)
        expected = logged.positions[:, r] * [1.0, 1.0, 0.0]
        np.testing.assert_allclose(centres, expected, atol=1e-6)


def test_references_round_trip(run):
    _, logged, contents = run
    times, values = contents.series("world/references/robot_0", "Points3D:positions", timeline="sim_time")
    np.testing.assert_allclose(times, logged.sim_times, rtol=0, atol=1e-12)
    np.testing.assert_allclose(np.concatenate(values), logged.references[:, 0], atol=1e-6)


def test_static_styling_uses_the_robot_palette(run):
    _, _, contents = run
    for r in range(N_ROBOTS):
        for kind, archetype in (("paths", "LineStrips3D"), ("footprints", "LineStrips3D"), ("references", "Points3D")):
            color = _rgb(contents.static(f"world/{kind}/robot_{r}", f"{archetype}:colors"))
            np.testing.assert_array_equal(color[0], ROBOT_COLORS[r])
    # blue then red, and the palette cycles past its end
    assert ROBOT_COLORS[0, 2] > ROBOT_COLORS[0, 0] and ROBOT_COLORS[1, 0] > ROBOT_COLORS[1, 2]
    np.testing.assert_array_equal(robot_colors(len(ROBOT_COLORS) + 1)[-1], ROBOT_COLORS[0])


def test_default_blueprint_has_the_world_view_and_one_plot_per_metric(run):
    _, _, contents = run
    assert ("3D", "world") in contents.views
    assert {("TimeSeries", f"metrics/{name}") for name in METRICS} <= contents.views


def test_blueprint_plots_open_on_the_whole_run_with_readable_titles(run):
    """Every metric plot's visible range is -inf..+inf on both timelines (the whole run, not a window
    round the cursor), and its title is the metric's readable title."""
    _, _, contents = run
    for name in METRICS:
        view = ("TimeSeries", f"metrics/{name}")
        ranges = {timeline: (start, end) for timeline, start, end in contents.time_ranges[view]}
        assert ranges == {"sim_time": ("Infinite", "Infinite"), "iteration": ("Infinite", "Infinite")}
        assert contents.x_ranges[view] == ("Infinite", "Infinite")  # the x axis opens on all of it
        assert contents.view_names[view] == metric_title(name) and "_" not in contents.view_names[view]


def test_time_ranges_read_back_tell_a_window_from_the_whole_run(tmp_path):
    """The read-back decodes finite boundaries too, so the test above could fail."""
    import rerun as rr
    import rerun.blueprint as rrb

    window = rrb.VisibleTimeRange("sim_time", start=rrb.TimeRangeBoundary.cursor_relative(seconds=-30),
                                  end=rrb.TimeRangeBoundary.absolute(seconds=5.0))
    stream = rr.RecordingStream("window-test")
    stream.save(tmp_path / "w.rrd", default_blueprint=rrb.Blueprint(
        rrb.TimeSeriesView(origin="metrics/a", name="a", time_ranges=window)))
    stream.log("metrics/a", rr.Scalars(1.0))
    stream.disconnect()
    ((timeline, start, end),) = read_recording(tmp_path / "w.rrd").time_ranges[("TimeSeries", "metrics/a")]
    assert timeline == "sim_time" and start == ("CursorRelative", -30 * 10**9) and end == ("Absolute", 5 * 10**9)


def test_floor_arena_boundary_and_phi_map_on_the_floor(run):
    _, _, contents = run
    side = FRAME.scale
    floor = contents.static("world/floor", "Mesh3D:vertex_positions")
    assert floor[:, :2].min() < 0 and floor[:, :2].max() > side and np.all(floor[:, 2] == 0)  # wider than the arena
    (boundary,) = contents.static("world/arena", "LineStrips3D:strips")
    np.testing.assert_allclose(boundary, [[0, 0, 0], [side, 0, 0], [side, side, 0], [0, side, 0], [0, 0, 0]], atol=1e-6)
    assert (_rgb(contents.static("world/arena", "LineStrips3D:colors")) == ARENA_COLOR).all()

    vertices = contents.static("world/phi", "Mesh3D:vertex_positions")
    colours = _rgb(contents.static("world/phi", "Mesh3D:vertex_colors"))
    triangles = contents.static("world/phi", "Mesh3D:triangle_indices")
    g = len(PHI_GRID)
    assert vertices.shape == (g * g, 3) and len(triangles) == 2 * (g - 1) ** 2 and triangles.max() == g * g - 1
    assert np.all((vertices[:, 2] > 0) & (vertices[:, 2] < 0.01))  # just above the floor
    # vertex (j, i) sits at (i, j) / (g - 1) of the arena and has phi_grid[j, i]'s colour
    j, i = 2, 6
    np.testing.assert_allclose(vertices[j * g + i, :2], np.array([i, j]) / (g - 1) * side, atol=1e-6)
    np.testing.assert_array_equal(colours, phi_colors(PHI_GRID.ravel()))
    brightest = np.argmax(colours.astype(int).sum(axis=1))  # viridis: yellow at the top
    assert np.unravel_index(brightest, PHI_GRID.shape) == np.unravel_index(np.argmax(PHI_GRID), PHI_GRID.shape)


def test_robots_drawn_as_their_mjcf_geoms_tinted_like_fig12(run):
    _, _, contents = run
    for r in range(N_ROBOTS):
        base = f"world/robots/robot_{r}/shape"
        assert len(contents.static(f"{base}/boxes", "Boxes3D:half_sizes")) == 2  # PCB, battery
        assert len(contents.static(f"{base}/capsules", "Capsules3D:lengths")) == 4  # arms
        radii = contents.static(f"{base}/cylinders", "Cylinders3D:radii")
        colours = _rgb(contents.static(f"{base}/cylinders", "Cylinders3D:colors"))
        props = np.isclose(radii, 0.0225)
        assert props.sum() == 4 and (~props).sum() == 4  # 45 mm propeller discs, motors
        assert (colours[props] == ROBOT_COLORS[r]).all() and not (colours[~props] == ROBOT_COLORS[r]).all(axis=1).any()
        assert "prop1" in TINTED_GEOMS
        centres = contents.static(f"{base}/cylinders", "Cylinders3D:centers")
        np.testing.assert_allclose(np.abs(centres[:, :2]), 0.032527, atol=1e-5)  # on the arms' ends
        # each arm runs between the centre and a motor: one cap at each (rerun: translation + length * z)
        from scipy.spatial.transform import Rotation

        starts = contents.static(f"{base}/capsules", "Capsules3D:translations")
        lengths = contents.static(f"{base}/capsules", "Capsules3D:lengths")
        axes = Rotation.from_quat(contents.static(f"{base}/capsules", "Capsules3D:quaternions")).apply([0, 0, 1])
        ends = starts + lengths[:, None] * axes
        for a, b in zip(starts, ends):
            near, far = sorted((a, b), key=np.linalg.norm)
            np.testing.assert_allclose(near, 0.0, atol=1e-5)
            np.testing.assert_allclose(np.abs(far), [0.032527, 0.032527, 0.0], atol=1e-5)


def test_poi_labelled_with_their_z(run):
    _, logged, contents = run
    iterations, labels = contents.series("world/poi", "Points3D:labels", timeline="iteration")
    assert len(iterations) == N_ITERATIONS
    assert list(labels[3]) == [f"Z={value:.0f}" for value in logged.accumulation[3]]
    assert (_rgb(contents.static("world/poi", "Points3D:colors")) == POI_COLOR).all()


def test_existing_recording_is_not_overwritten_unless_asked(run, tmp_path):
    path, logged, _ = run
    before = path.read_bytes()
    with pytest.raises(FileExistsError, match="recording.rrd"):
        RunRecorder(path, n_robots=1, frame=FRAME, poi=logged.poi, footprint_radius=RHO)
    assert path.read_bytes() == before  # no lost data
    copy = tmp_path / "copy.rrd"
    copy.write_bytes(before)
    with RunRecorder(copy, n_robots=1, frame=FRAME, poi=logged.poi, footprint_radius=RHO, overwrite=True):
        pass
    assert "world/robots/robot_0" in read_recording(copy).entity_paths
    assert "world/robots/robot_2" not in read_recording(copy).entity_paths  # really replaced


def test_unreadable_files_raise_a_value_error_naming_the_file(run, tmp_path):
    path, _, _ = run
    data = path.read_bytes()
    missing = tmp_path / "missing.rrd"
    with pytest.raises(RecordingReadError, match="missing.rrd"):
        read_recording(missing)
    half = tmp_path / "half.rrd"
    half.write_bytes(data[: len(data) // 2])
    with pytest.raises(ValueError, match="half.rrd"):
        read_recording(half)
    junk = tmp_path / "junk.rrd"
    junk.write_bytes(b"not a rerun file " * 8)
    with pytest.raises(RecordingReadError, match="junk.rrd"):
        read_recording(junk)
    # a writer killed before closing leaves no footer: refused by default, readable when asked
    no_footer = tmp_path / "no_footer.rrd"
    no_footer.write_bytes(data[:-8])
    with pytest.raises(RecordingReadError, match="no_footer.rrd"):
        read_recording(no_footer)
    partial = read_recording(no_footer, allow_partial=True)
    assert not partial.complete and "world/poi" in partial.entity_paths


def test_interrupted_run_keeps_what_was_logged_and_buffers_copies(tmp_path):
    path = tmp_path / "interrupted.rrd"
    positions = np.array([[0.5, 0.5, 1.0]])
    with pytest.raises(KeyboardInterrupt):
        with RunRecorder(path, n_robots=1, frame=FRAME, poi=np.zeros((1, 2)), footprint_radius=RHO) as recorder:
            recorder.log_robots(0.0, positions=positions, quaternions=np.array([[1.0, 0, 0, 0]]))
            positions[0, 0] = 9.0  # the caller reuses its array (as MuJoCo's data.xpos is reused)
            recorder.log_robots(0.02, positions=positions, quaternions=np.array([[1.0, 0, 0, 0]]))
            raise KeyboardInterrupt
    contents = read_recording(path)  # closed on the way out: footer present
    _, translations = contents.translations("world/robots/robot_0")
    np.testing.assert_allclose(translations[:, 0], [0.5, 9.0])
    with pytest.raises(RuntimeError, match="closed"):
        recorder.log_robots(0.04, positions=positions, quaternions=np.array([[1.0, 0, 0, 0]]))


def test_bad_inputs_are_refused_with_the_argument_named(tmp_path):
    path = tmp_path / "bad.rrd"
    poi = np.zeros((3, 2))
    with RunRecorder(path, n_robots=2, frame=FRAME, poi=poi, footprint_radius=RHO, metric_names=["lyapunov"]) as rec:
        with pytest.raises(ValueError, match="positions"):
            rec.log_robots(0.0, positions=np.zeros((3, 3)), quaternions=np.zeros((2, 4)))
        with pytest.raises(ValueError, match="accumulation"):
            rec.log_plan(0, 0.0, waypoints=[np.zeros((4, 2))] * 2, accumulation=np.zeros(2))
        with pytest.raises(ValueError, match="lyapnov"):  # a typo is refused, not plotted nowhere
            rec.log_plan(0, 0.0, waypoints=[np.zeros((4, 2))] * 2, accumulation=np.zeros(3), metrics={"lyapnov": 1})
    # the refused calls logged nothing (only the static styling is there)
    contents = read_recording(path)
    with pytest.raises(KeyError):
        contents.series("world/paths/robot_0", "LineStrips3D:strips", timeline="iteration")
    with pytest.raises(KeyError):
        contents.translations("world/robots/robot_0")


def test_robot_streams_are_sent_per_entity_as_rerun_builds_them_one_by_one():
    """_FanOutBuffer converts all N entities' rows to arrow at once and sends each entity its slice: the
    arrays sent equal, to the bit, what the archetype's columns() makes of that entity's rows alone."""
    import rerun as rr

    from mjtestbed.flight.frames import wxyz_to_xyzw
    from mjtestbed.output.recording import _FanOutBuffer

    rng = np.random.default_rng(2)
    entities = [f"world/robots/robot_{r}" for r in range(5)]
    buffer = _FanOutBuffer(entities, rr.Transform3D, ("sim_time",), convert={"quaternion": wxyz_to_xyzw})
    translations, quaternions = rng.normal(size=(7, 5, 3)), rng.normal(size=(7, 5, 4))
    for k in range(7):
        buffer.append((0.02 * k,), translation=translations[k], quaternion=quaternions[k])
    stream = _SentColumns()
    buffer.flush(stream, {})
    for r, entity in enumerate(entities):
        plain = [(c.component_descriptor(), c.as_arrow_array()) for c in
                 rr.Transform3D.columns(translation=translations[:, r], quaternion=wxyz_to_xyzw(quaternions[:, r]))]
        assert [d for d, _ in stream.sent[entity]] == [d for d, _ in plain]
        assert all(a.equals(b) and a.type == b.type for (_, a), (_, b) in zip(stream.sent[entity], plain)), entity


class _SentColumns:
    """A stand-in for the recording stream: what send_columns was given, per entity, as arrow."""

    def __init__(self):
        self.sent, self.times = {}, {}

    def send_columns(self, entity, *, indexes, columns):
        self.sent[entity] = [(c.component_descriptor(), c.as_arrow_array()) for c in columns]
        self.times[entity] = [(t.timeline_name(), t.as_arrow_array()) for t in indexes]


def _per_entity_columns(archetype, rows, lengths):
    """What the recorder sent before it batched entities: one columns() call for one entity's rows
    (components concatenated, or equal line strips stacked), partitioned into its rows unless each
    holds one instance."""
    data = {}
    for name in rows[0]:
        batches = [row[name] for row in rows]
        if isinstance(batches[0], list):
            data[name] = np.stack([item for batch in batches for item in batch])
        else:
            data[name] = np.concatenate(batches)
    columns = archetype.columns(**data)
    if any(length != 1 for length in lengths):
        columns = columns.partition(lengths)
    return [(c.component_descriptor(), c.as_arrow_array()) for c in columns]


@pytest.mark.parametrize("kind", ["waypoints", "paths", "poi", "metrics"])
def test_plan_streams_are_sent_per_entity_as_rerun_builds_them_one_by_one(kind):
    """_EntitiesBuffer converts all entities' rows to arrow at once and sends each entity its slice,
    partitioned into its rows: to the bit, what the archetype's columns() makes of that entity's rows
    alone, robots with different numbers of waypoints included; the index columns too."""
    import rerun as rr

    from mjtestbed.output.recording import ITERATION, SIM_TIME, _EntitiesBuffer

    rng = np.random.default_rng(3)
    t, sizes = 6, [5, 8, 3]
    if kind == "metrics":
        archetype, sizes = rr.Scalars, [1, 1, 1, 1]
        rows = [[{"scalars": rng.normal(size=1)} for _ in sizes] for _ in range(t)]
    elif kind == "poi":
        archetype, sizes = rr.Points3D, [7]
        rows = [[{"radii": rng.uniform(size=7), "labels": np.array([f"Z={v:.0f}" for v in rng.uniform(0, 900, 7)])}]
                for _ in range(t)]
    elif kind == "paths":
        archetype = rr.LineStrips3D
        rows = [[{"strips": [rng.normal(size=(n + 1, 3))]} for n in sizes] for _ in range(t)]
    else:
        archetype = rr.Points3D
        rows = [[{"positions": rng.normal(size=(n, 3))} for n in sizes] for _ in range(t)]
    entities = [f"world/{kind}/robot_{r}" for r in range(len(sizes))]
    buffer = _EntitiesBuffer(entities, archetype, (ITERATION, SIM_TIME))
    for k, row in enumerate(rows):
        buffer.append((k, 0.1 * k), **{name: [entity_row[name] for entity_row in row] for name in row[0]})
    stream = _SentColumns()
    buffer.flush(stream, {})
    for r, entity in enumerate(entities):
        lengths = [1 if kind == "paths" else len(next(iter(row[r].values()))) for row in rows]
        plain = _per_entity_columns(archetype, [row[r] for row in rows], lengths)
        assert [d for d, _ in stream.sent[entity]] == [d for d, _ in plain]
        assert all(a.equals(b) and a.type == b.type for (_, a), (_, b) in zip(stream.sent[entity], plain)), entity
        times = [(name, array) for name, array in stream.times[entity]]
        assert [name for name, _ in times] == [ITERATION, SIM_TIME]
        assert times[0][1].to_pylist() == list(range(t))


@pytest.mark.parametrize("flush_stops", [True, False])
def test_a_writer_that_never_returns_ends_the_recording_with_one_error_not_a_hang(tmp_path, monkeypatch, flush_stops):
    """On a full disk rerun-sdk 0.41's flush, and then its disconnect, sometimes wait forever for a file
    writer that has stopped (tests/test_faults.py's real full disk hung 2 runs in 8 before this guard).
    Played on a real recording whose stream's flush times out (or succeeds) and whose disconnect blocks:
    close() raises one OSError within seconds and drops rerun's exit hook, which would block the same way."""
    from mjtestbed.output import recording

    monkeypatch.setattr(recording, "FLUSH_PATIENCE", 0.3)
    monkeypatch.setattr(recording, "DISCONNECT_WAIT_STOPPED", 0.3)
    dropped = []
    monkeypatch.setattr(recording.rr, "unregister_shutdown", lambda: dropped.append(True))
    recorder = RunRecorder(tmp_path / "stuck.rrd", n_robots=1, frame=FRAME, poi=np.zeros((1, 2)), footprint_radius=RHO)
    stream, release = recorder._stream, threading.Event()
    real_disconnect = stream.disconnect

    def timed_out(timeout_sec):
        time.sleep(min(timeout_sec, 0.05))
        raise RuntimeError("Flush timed out - not all log messages were sent")

    if flush_stops:
        monkeypatch.setattr(stream, "flush", timed_out)
    monkeypatch.setattr(stream, "disconnect", release.wait)
    start = time.monotonic()
    expected = "did not finish a flush in 0.3 s" if flush_stops else "did not finish the file in 0.3 s"
    with pytest.raises(OSError, match=expected):
        recorder.close()
    assert time.monotonic() - start < 3.0 and dropped == [True]
    release.set()
    real_disconnect()
