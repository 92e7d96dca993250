"""Fig. 12 snapshots (mjtestbed/render.py) on real EGL renders: what is drawn where, in which colour.

Pixels are located with the renderer's camera projection, which is checked first against MuJoCo's own
OpenGL camera and against rendered spheres at known places. Colours are classified by hue (the scene's
lights brighten the palette but keep its hues): black waypoints, green points of interest, each
robot's colour for its path, footprint ring and body.
"""

from __future__ import annotations

import dataclasses
import logging

import mujoco
import numpy as np
import pytest
from matplotlib.colors import rgb_to_hsv
from matplotlib.path import Path as MplPath
from PIL import Image
from scipy import ndimage

from mjtestbed import cli
from mjtestbed.bench.output import benchmark_render
from mjtestbed.output import render
from mjtestbed.output.render import CAMERAS, SnapshotRenderer, SnapshotState
from mjtestbed.output.style import POI_COLOR, ROBOT_COLORS, poi_radii
from mjtestbed.rundir import RunDirectoryError

SIZE = (320, 240)  # the run fixture's render.width, render.height
IDENTITY = np.array([1.0, 0.0, 0.0, 0.0])


# -- fixtures --------------------------------------------------------------------------------------

@pytest.fixture(scope="module")
def run_dir(tmp_path_factory):
    """A short kinematic run (paths.npz holds shaping iterations 0..29), snapshots at 320 x 240."""
    out = tmp_path_factory.mktemp("render") / "run"
    status = cli.main(["run", "--mode", "kinematic", "--out", str(out), "--quiet", "--no-render",
                       "--set", "loop.learning_laps=0.2", "--set", "loop.shaping_iterations=30",
                       "--set", "loop.settle_periods=0", "--set", "render.snapshot_iterations=[0, 20]",
                       "--set", f"render.width={SIZE[0]}", "--set", f"render.height={SIZE[1]}"])
    assert status == 0
    return out


@pytest.fixture(scope="module")
def run(run_dir):
    return render.load_run(run_dir)


@pytest.fixture(scope="module")
def renderers(run):
    """renderers(size) -> the module's renderer of that (width, height), built on first use."""
    built = {}

    def get(size=SIZE) -> SnapshotRenderer:
        if size not in built:
            built[size] = SnapshotRenderer.for_scenario(run.scenario, width=size[0], height=size[1])
        return built[size]

    yield get
    for snapshot_renderer in built.values():
        snapshot_renderer.close()


@pytest.fixture(scope="module")
def renderer(renderers):
    return renderers(SIZE)


@pytest.fixture(scope="module")
def rendered(run, renderers):
    """rendered(iteration, camera, size) -> the image of the run's state, rendered once per module."""
    cache = {}

    def get(iteration: int, camera: str = "top", size=SIZE) -> np.ndarray:
        if (iteration, camera, size) not in cache:
            cache[iteration, camera, size] = renderers(size).render_state(run.state(iteration), camera=camera)
        return cache[iteration, camera, size]

    return get


# Far waypoints and thin lines in the perspective view need the default snapshot size to be resolved.
VIEWS = [("top", SIZE), ("perspective", (640, 480))]


# -- helpers ---------------------------------------------------------------------------------------

def _hue(rgb) -> float:
    return float(rgb_to_hsv(np.asarray(rgb, dtype=float) / 255.0)[0])


def hsv_of(image: np.ndarray) -> np.ndarray:
    """(H, W, 3) hue, saturation, value in [0, 1] of an (H, W, 3) uint8 image."""
    return rgb_to_hsv(image / 255.0)


def _hue_class(hsv: np.ndarray, hue: float, *, tolerance: float = 0.05) -> np.ndarray:
    """(H, W) bool: saturated, not dark pixels within ``tolerance`` (circular) of ``hue``."""
    distance = np.abs((hsv[..., 0] - hue + 0.5) % 1.0 - 0.5)
    return (distance < tolerance) & (hsv[..., 1] > 0.45) & (hsv[..., 2] > 0.3)


def is_green(hsv):
    return _hue_class(hsv, _hue(POI_COLOR), tolerance=0.07)


def is_robot(hsv, r):
    return _hue_class(hsv, _hue(ROBOT_COLORS[r]))


def is_dark(hsv):
    return hsv[..., 2] < 50 / 255  # the floor is >= ~100 in every channel, black geoms ~30


def pixel_index(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(rows, columns) of the pixels nearest (k, 2) (column, row) projections."""
    ij = np.rint(pixels).astype(int)
    return ij[:, 1], ij[:, 0]


def closed_segments(pixels: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Start and end points (n, 2) of the closed polyline through (n, 2) pixels."""
    return pixels, np.roll(pixels, -1, axis=0)


def pixels_per_metre(renderer: SnapshotRenderer, z: float) -> float:
    """Image scale of the top camera, px/m, on the horizontal plane at height z."""
    a, b = renderer.project(np.array([[1.0, 1.0, z], [1.1, 1.0, z]]))
    return float(np.linalg.norm(b - a) / 0.1)


def distance_map(shape: tuple[int, int], lines=(), discs=()) -> np.ndarray:
    """(H, W) distance in pixels from each pixel to the nearest closed polyline in ``lines`` (each (n, 2)
    pixels) or filled disc in ``discs`` ((centre (2,), radius) pairs); inf where there is none. Both are
    rasterised (lines at 1/4 px steps), so distances are good to ~0.5 px."""
    marks = np.zeros(shape, dtype=bool)
    points = [np.zeros((0, 2))]
    for line in lines:
        for a, b in zip(*closed_segments(line)):
            points.append(a + np.linspace(0, 1, int(4 * np.linalg.norm(b - a)) + 2)[:, None] * (b - a))
    for centre, radius in discs:
        reach = int(np.ceil(max(radius, 0.0)))
        offsets = np.stack(np.meshgrid(np.arange(-reach, reach + 1), np.arange(-reach, reach + 1)), -1).reshape(-1, 2)
        offsets = offsets[np.hypot(*offsets.T) <= max(radius, 0.5)]
        points.append(np.rint(centre) + offsets)
    rows, columns = pixel_index(np.concatenate(points))
    inside = (rows >= 0) & (rows < shape[0]) & (columns >= 0) & (columns < shape[1])
    marks[rows[inside], columns[inside]] = True
    return ndimage.distance_transform_edt(~marks) if marks.any() else np.full(shape, np.inf)


@dataclasses.dataclass(frozen=True)
class Layout:
    """Where a snapshot's decorations land in one camera's image, pixels (column, row)."""

    shape: tuple  # (H, W) of the image
    paths: list  # per robot (n, 2): its waypoints, at flight altitude
    rings: list  # per robot (k, 2): points along its footprint ring on the floor
    robots: np.ndarray  # (N, 2) robot CoMs
    robot_radius: np.ndarray  # (N,) how far each robot's body reaches in the image
    under_robots: np.ndarray  # (N, 2) the floor points under them (ring centres, shadows)
    poi: np.ndarray  # (m, 2)
    poi_radius: np.ndarray  # (m,) each point of interest's sphere radius in the image

    def clear(self, *, paths=None, robots=None, rings=None, poi=None, shadows=None) -> np.ndarray:
        """(H, W) bool: pixels farther than the given margins (pixels; None: ignore) from every path
        (segments and waypoints), robot body, footprint ring, point-of-interest sphere and robot shadow."""
        ok = np.ones(self.shape, dtype=bool)
        for margin, lines in ((paths, self.paths), (rings, self.rings)):
            if margin is not None:
                ok &= distance_map(self.shape, lines=lines) > margin
        for margin, centres, radii in ((robots, self.robots, self.robot_radius), (poi, self.poi, self.poi_radius),
                                       (shadows, self.under_robots, self.robot_radius)):
            if margin is not None:
                ok &= distance_map(self.shape, discs=zip(centres, radii)) > margin
        return ok

    def clear_of(self, points: np.ndarray, **margins) -> np.ndarray:
        """(k,) bool: ``clear(**margins)`` at the (k, 2) pixels (False outside the image)."""
        rows, columns = pixel_index(points)
        inside = (rows >= 0) & (rows < self.shape[0]) & (columns >= 0) & (columns < self.shape[1])
        ok = np.zeros(len(points), dtype=bool)
        ok[inside] = self.clear(**margins)[rows[inside], columns[inside]]
        return ok


def layout(renderer: SnapshotRenderer, state: SnapshotState, camera: str) -> Layout:
    frame = renderer.frame
    project = lambda points: renderer.project(points, camera=camera)  # noqa: E731
    angles = np.linspace(0, 2 * np.pi, 180, endpoint=False)
    circle = renderer.footprint_radius_m * np.column_stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)])
    floor = np.column_stack([state.robot_positions[:, :2], np.zeros(len(state.robot_positions))])
    robots = project(state.robot_positions)
    # a quadrotor with its rotor discs reaches ~0.06 m from its centre; 0.08 m for its ring of pixels
    reach = state.robot_positions[:, None] + 0.08 * np.concatenate([np.eye(3), -np.eye(3)])[None]
    radius = np.linalg.norm(project(reach) - robots[:, None], axis=-1).max(axis=1)
    poi = frame.to_world(state.poi, z=0.0)
    poi_px = project(poi)
    sizes = poi_radii(state.accumulation, radius_range=renderer.style.poi_radius_range)
    poi_radius = np.linalg.norm(project(poi + sizes[:, None] * [1.0, 0.0, 0.0]) - poi_px, axis=1)
    return Layout(shape=(renderer.height, renderer.width), paths=[project(frame.to_world(w)) for w in state.waypoints],
                  rings=[project(centre + circle) for centre in floor], robots=robots, robot_radius=radius,
                  under_robots=project(floor), poi=poi_px, poi_radius=poi_radius)


def far_away_state(run, *, poi=None, accumulation=None, waypoints=None, positions=None, quaternions=None):
    """A state of the run's N robots with everything not given placed far outside the cameras' view."""
    n = run.scenario.robots.count
    offsets = np.array([[0.0, 0.0], [1e-4, 0.0], [0.0, 1e-4]])
    return SnapshotState(
        waypoints=np.array(-5.0 - np.arange(n)[:, None, None] + offsets[None]) if waypoints is None else waypoints,
        poi=np.array([[-5.0, 5.0]]) if poi is None else poi,
        accumulation=np.zeros(1) if accumulation is None else accumulation,
        robot_positions=np.column_stack([np.full(n, -9.0), -9.0 + np.arange(n), np.ones(n)]) if positions is None
        else positions,
        robot_quaternions=np.tile(IDENTITY, (n, 1)) if quaternions is None else quaternions)


def over_floor(renderer: SnapshotRenderer, pixels: np.ndarray, camera: str) -> np.ndarray:
    """(k,) bool: the (k, 2) pixels lie inside the floor plane's outline in the image."""
    floor = renderer.model.geom("floor")
    (cx, cy, _), (hx, hy, _) = floor.pos, floor.size
    corners = np.array([[cx - hx, cy - hy, 0], [cx + hx, cy - hy, 0], [cx + hx, cy + hy, 0], [cx - hx, cy + hy, 0]])
    return MplPath(renderer.project(corners, camera=camera)).contains_points(pixels)


def blob_centroids(mask: np.ndarray) -> np.ndarray:
    """(k, 2) (column, row) centroids of the connected components of ``mask``."""
    labels, count = ndimage.label(mask)
    return np.array(ndimage.center_of_mass(mask, labels, range(1, count + 1)))[:, ::-1].reshape(-1, 2)


# -- the camera projection -------------------------------------------------------------------------

@pytest.mark.parametrize("camera", CAMERAS)
def test_projection_matches_mujocos_camera_and_rendered_spheres(run, renderer, camera):
    """project() (from cam_xpos, cam_xmat, fovy) against the OpenGL camera mjv_updateScene built, and
    against known geoms: each robot's path collapsed onto one spot is a black sphere at flight altitude,
    lone points of interest are green spheres on the floor; their blobs sit where project() says."""
    spots = np.array([[0.3, 0.4], [0.7, 0.6]])
    offsets = np.array([[0.0, 0.0], [1e-4, 0.0], [0.0, 1e-4]])
    poi = np.array([[0.5, 0.5], [0.2, 0.75], [0.85, 0.3]])
    state = far_away_state(run, waypoints=spots[:, None] + offsets[None], poi=poi, accumulation=np.ones(3))
    hsv = hsv_of(renderer.render_state(state, camera=camera))

    scene = renderer.scene
    gl = mujoco.mjv_averageCamera(scene.camera[0], scene.camera[1])  # the mono camera of the two eyes
    forward, up = np.array(gl.forward, dtype=float), np.array(gl.up, dtype=float)
    points = np.random.default_rng(1).uniform([0, 0, 0], [2, 2, 1.2], size=(50, 3))
    relative = points - np.array(gl.pos, dtype=float)
    depth, x, y = relative @ forward, relative @ np.cross(forward, up), relative @ up
    # glFrustum / glOrtho(center -+ half width, bottom, top, near), the half width matching the
    # image's aspect; a perspective camera divides by depth at the near plane, an orthographic one not
    near, bottom, top = gl.frustum_near, gl.frustum_bottom, gl.frustum_top
    assert gl.orthographic == (camera == "top")
    along = np.ones_like(depth) if gl.orthographic else near / depth
    half_width = 0.5 * (top - bottom) * renderer.width / renderer.height
    ndc_x = (along * x - gl.frustum_center) / half_width
    ndc_y = (2 * along * y - (top + bottom)) / (top - bottom)
    expected = np.column_stack([(ndc_x + 1) / 2 * renderer.width - 0.5, (1 - ndc_y) / 2 * renderer.height - 0.5])
    np.testing.assert_allclose(renderer.project(points, camera=camera), expected, atol=1e-3)

    frame = renderer.frame
    for points, mask, tolerance in ((frame.to_world(spots), is_dark(hsv), 0.5),
                                    # half-buried spheres: off-axis the visible cap's centroid moves ~0.5 px
                                    (frame.to_world(poi, z=0.0), is_green(hsv), 1.0)):
        centroids = blob_centroids(mask)
        projected = renderer.project(points, camera=camera)
        nearest = np.linalg.norm(projected[:, None] - centroids[None], axis=-1).min(axis=1)
        assert np.all(nearest < tolerance), (camera, nearest)


# -- what is drawn, in which colour ----------------------------------------------------------------

@pytest.mark.parametrize("camera, size", VIEWS)
def test_waypoints_dark_and_points_of_interest_green(run, renderers, rendered, camera, size):
    state, renderer = run.state(20), renderers(size)
    image = rendered(20, camera, size)
    hsv = hsv_of(image)
    where = layout(renderer, state, camera)
    k = size[0] / SIZE[0]  # margins in pixels grow with the image

    waypoints = np.concatenate(where.paths)
    world = renderer.frame.to_world(np.concatenate(state.waypoints))
    # spheres at least 3 px across, seen against the floor (the far sky is dark too); the robots fly
    # on their paths, above them
    radius_px = np.linalg.norm(renderer.project(world + [renderer.style.waypoint_radius, 0, 0], camera=camera)
                               - waypoints, axis=1)
    visible = where.clear_of(waypoints, robots=1) & (radius_px >= 1.5) & over_floor(renderer, waypoints, camera)
    assert visible.sum() > 0.5 * len(waypoints)
    # the darkest pixel within 1 px: a sphere a few px across can have its centre pixel half path line
    darkest = ndimage.minimum_filter(image.max(axis=-1), size=3)
    assert np.all(darkest[pixel_index(waypoints[visible])] < 50)

    # points of interest that no path, waypoint, robot or ring covers in this view
    clear = where.clear_of(where.poi, paths=4 * k, robots=2 * k, rings=3 * k)
    assert clear.sum() >= 10, clear.sum()
    assert np.all(is_green(hsv)[pixel_index(where.poi[clear])])
    # and no green on the path lines themselves, though they cross points of interest
    midpoints = np.concatenate([(a + b) / 2 for a, b in (closed_segments(p) for p in where.paths)])
    assert not np.any(is_green(hsv)[pixel_index(midpoints[where.clear_of(midpoints, robots=1)])])


@pytest.mark.parametrize("camera, size", VIEWS)
def test_paths_and_footprint_rings_in_robot_colours(run, renderers, rendered, camera, size):
    """Robot r's path (between its waypoints) and footprint ring are drawn in robot r's colour."""
    state, renderer = run.state(20), renderers(size)
    hsv = hsv_of(rendered(20, camera, size))
    where = layout(renderer, state, camera)
    k = size[0] / SIZE[0]  # margins in pixels grow with the image
    n_robots = run.scenario.robots.count
    colours = [is_robot(hsv, r) for r in range(n_robots)]
    for r in range(n_robots):
        others = [q for q in range(n_robots) if q != r]
        own, foreign = colours[r], np.any([colours[q] for q in others], axis=0)
        # the other robots' paths and rings, every robot and every point of interest are in the way
        obstacles = dataclasses.replace(where, paths=[where.paths[q] for q in others],
                                        rings=[where.rings[q] for q in others]).clear(
            paths=4 * k, robots=2 * k, rings=4 * k, poi=2 * k)
        starts, ends = closed_segments(where.paths[r])
        long_enough = np.linalg.norm(ends - starts, axis=1) > 8 * k  # the path shows between the spheres
        mids = ((starts + ends) / 2)[long_enough]
        mids = mids[obstacles[pixel_index(mids)]]
        assert len(mids) >= 10
        rows, columns = pixel_index(mids)
        assert own[rows, columns].mean() > 0.9
        assert not np.any(foreign[rows, columns])

        ring = where.rings[r]
        ring = ring[obstacles[pixel_index(ring)] & where.clear_of(ring, paths=4 * k)]  # its own path crosses it
        assert len(ring) >= 40, len(ring)  # of 180
        # the ring is ~1.5 px wide at 320 x 240: some pixel of its 3 x 3 neighbourhood is robot r's colour
        rows, columns = pixel_index(ring)
        assert ndimage.maximum_filter(own, size=3)[rows, columns].mean() > 0.95
        assert not np.any(foreign[rows, columns])


def test_footprint_ring_has_the_consuming_radius(run, renderer, rendered):
    """Top view (image plane parallel to the floor): robot r's ring pixels lie on a circle around the
    point under the robot, of radius consume_radius * scale metres, all the way round."""
    state = run.state(20)
    hsv = hsv_of(rendered(20, "top"))
    where = layout(renderer, state, "top")
    assert renderer.footprint_radius_m == pytest.approx(run.scenario.sensor.consume_radius * run.scenario.world.scale)
    ring_px = renderer.footprint_radius_m * pixels_per_metre(renderer, 0.0)
    rows, columns = np.indices(hsv.shape[:2])
    for r, centre in enumerate(where.under_robots):
        radius = np.hypot(columns - centre[0], rows - centre[1])
        band = (np.abs(radius - ring_px) < 0.3 * ring_px) & is_robot(hsv, r)
        band &= distance_map(where.shape, lines=[where.paths[r]]) > 4  # its own path crosses it
        assert band.sum() > 30
        assert np.median(radius[band]) == pytest.approx(ring_px, abs=0.75)
        angles = np.arctan2(rows[band] - centre[1], columns[band] - centre[0])
        sectors = np.unique(np.floor((angles + np.pi) / (2 * np.pi) * 36).astype(int)).size
        assert sectors >= 24, sectors  # most of the circle; the path and the robot hide the rest


def test_green_blobs_match_points_of_interest_ordered_by_z(run, renderer):
    """The run's points of interest with iteration 20's Z, paths and robots moved out of view: one green
    blob per point, at the point, and larger blobs for larger Z."""
    z = run.state(20).accumulation
    assert np.ptp(z) > 0
    image = renderer.render_state(far_away_state(run, poi=run.poi, accumulation=z), camera="top")

    labels, count = ndimage.label(is_green(hsv_of(image)))
    assert count == len(run.poi)
    centres = renderer.project(renderer.frame.to_world(run.poi, z=0.0))
    at_centres = labels[pixel_index(centres)]
    assert np.all(at_centres > 0) and len(np.unique(at_centres)) == len(run.poi)
    areas = ndimage.sum_labels(np.ones_like(labels), labels, at_centres)

    # the documented mapping, in pixels: blobs whose radii differ by >= 1 px are ordered like Z
    r0, r1 = renderer.style.poi_radius_range
    radius_px = (r0 + (r1 - r0) * np.clip(z, 0, None) / z.max()) * pixels_per_metre(renderer, 0.0)
    apart = radius_px[:, None] - radius_px[None, :] >= 1.0
    assert apart.sum() > 100
    assert np.all((areas[:, None] > areas[None, :])[apart])
    # equal Z, equal size (within a pixel of radius); Z = 0 still shows (r0 is 1.7 px here)
    same = np.isclose(z[:, None], z[None, :])
    equivalent_radius = np.sqrt(areas / np.pi)
    assert np.all(np.abs(equivalent_radius[:, None] - equivalent_radius[None, :])[same] < 1.0)
    assert np.all(areas >= 4)


def test_robots_drawn_at_their_poses_in_their_colours(run, renderer):
    positions = np.array([[0.6, 1.4, 1.0], [1.4, 0.6, 1.0]])
    level = far_away_state(run, positions=positions)
    half = np.sqrt(0.5)
    # robot 0 rolled onto its side, robot 1 level
    rolled = dataclasses.replace(level, robot_quaternions=np.array([[half, half, 0, 0], IDENTITY]))
    projected = renderer.project(positions)
    rows, columns = np.indices((renderer.height, renderer.width))
    near = [np.hypot(columns - c, rows - r) < 15 for c, r in projected]

    hsv = hsv_of(renderer.render_state(level))
    areas = []
    for r in range(2):
        own = is_robot(hsv, r) & near[r]
        assert own.sum() >= 20
        assert np.allclose(ndimage.center_of_mass(own)[::-1], projected[r], atol=1.0)
        assert not np.any(is_robot(hsv, 1 - r) & near[r])  # the robots are told apart by colour
        areas.append(own.sum())
    tilted = hsv_of(renderer.render_state(rolled))
    assert (is_robot(tilted, 0) & near[0]).sum() < 0.5 * areas[0]  # seen edge-on from above
    assert (is_robot(tilted, 1) & near[1]).sum() == areas[1]


def test_iteration_20_differs_from_0_where_the_paths_moved(run, renderer, rendered):
    before, after = rendered(0), rendered(20)
    changed = np.abs(before.astype(int) - after.astype(int)).max(axis=-1) > 30
    at0, at20 = layout(renderer, run.state(0), "top"), layout(renderer, run.state(20), "top")

    # where a waypoint of one iteration lies clear of everything drawn in the other, the image changed
    for here, there in ((at20, at0), (at0, at20)):
        points = np.concatenate(here.paths)
        clear = there.clear_of(points, paths=5, robots=3, rings=4, poi=2, shadows=3) & here.clear_of(points, robots=1)
        assert clear.sum() >= 10
        assert np.all(changed[pixel_index(points[clear])])

    # ... and little changed anywhere else: away from both iterations' paths, robots, rings, robot
    # shadows and points of interest (whose Z, hence size, changed too)
    elsewhere = (at0.clear(paths=4, robots=3, rings=3, poi=2, shadows=3)
                 & at20.clear(paths=4, robots=3, rings=3, poi=2, shadows=3))
    assert elsewhere.mean() > 0.4
    assert changed[elsewhere].mean() < 0.002
    assert changed[~elsewhere].mean() > 0.05


def test_same_state_renders_bit_identical(run, renderer, rendered):
    """Again after another state (nothing of it stays in the scene); the render command's PNG, from
    another renderer, is compared in test_render_command_writes_the_snapshots."""
    first = rendered(20)
    assert not np.array_equal(rendered(0), first)
    assert np.array_equal(renderer.render_state(run.state(20)), first)


def test_render_rejects_bad_state(run, renderer):
    good = run.state(0)
    with pytest.raises(ValueError, match="waypoints"):
        renderer.render_state(dataclasses.replace(good, waypoints=good.waypoints[:1]))
    with pytest.raises(ValueError, match="accumulation"):
        renderer.render_state(dataclasses.replace(good, accumulation=good.accumulation[:-1]))
    with pytest.raises(ValueError, match="robot_quaternions"):
        renderer.render_state(dataclasses.replace(good, robot_quaternions=np.zeros((2, 4))))
    with pytest.raises(ValueError, match="camera"):
        renderer.render_state(good, camera="side")


# -- the orthographic top view: one map ------------------------------------------------------------

def ortho_pixels(run, size, points: np.ndarray) -> np.ndarray:
    """(k, 2) (column, row) of world points (k, 3) in the top view, from the scenario alone: the view is
    centred on the arena, render.top_margin of its side beyond each edge fills the shorter image side,
    image right = +x, image up = +y, and height does not matter (orthographic). Independent of
    SnapshotRenderer.project and of MuJoCo."""
    width, height = size
    side = run.scenario.world.scale
    view_height = side * (1 + 2 * run.scenario.render.top_margin) * max(1.0, height / width)
    per_metre = height / view_height
    points = np.asarray(points, dtype=float)
    return np.column_stack([(width - 1) / 2 + per_metre * (points[:, 0] - side / 2),
                            (height - 1) / 2 - per_metre * (points[:, 1] - side / 2)])


# decorations thin enough that every waypoint and point of interest is its own blob
THIN = render.SnapshotStyle(path_radius=0.001, waypoint_radius=0.012, poi_radius_range=(0.012, 0.02),
                            footprint_line_radius=0.006)


@pytest.fixture(scope="module")
def thin(run):
    with SnapshotRenderer.for_scenario(run.scenario, width=640, height=480, style=THIN) as thin_renderer:
        yield thin_renderer


def test_top_view_frames_the_whole_arena_and_ignores_height(run, renderer):
    side = run.scenario.world.scale
    corners = np.array([[0, 0], [side, 0], [side, side], [0, side]], dtype=float)
    for z in (0.0, run.scenario.world.altitude, 2.5):
        points = np.column_stack([corners, np.full(4, z)])
        np.testing.assert_allclose(renderer.project(points), ortho_pixels(run, SIZE, points), atol=1e-6)
    pixels = ortho_pixels(run, SIZE, np.column_stack([corners, np.zeros(4)]))
    margin = run.scenario.render.top_margin * side * SIZE[1] / (side * (1 + 2 * run.scenario.render.top_margin))
    assert pixels[:, 1].min() == pytest.approx(margin - 0.5, abs=1e-6)  # the small margin, above and below
    assert np.all((pixels >= 0) & (pixels <= np.array(SIZE) - 1))
    # the label sits in the margin beside the arena, so it hides nothing of the map
    left, top, right, bottom = render.label_box(render.snapshot_label(1130), SIZE[1])
    assert right < pixels[:, 0].min()


def test_top_snapshot_waypoints_and_points_of_interest_at_their_orthographic_pixels(run, thin):
    """Every waypoint (dark, at flight altitude) and every point of interest (green, on the floor) is a
    blob centred within 2 px of the orthographic projection of its world position; and each robot's
    footprint ring is centred on the robot's projection."""
    state = run.state(20)
    image = thin.render_state(state)
    hsv = hsv_of(image)
    frame = thin.frame
    robots = ortho_pixels(run, (640, 480), state.robot_positions)

    waypoints = ortho_pixels(run, (640, 480), frame.to_world(np.concatenate(state.waypoints)))
    labels, _ = ndimage.label(is_dark(hsv))
    near_robot = np.linalg.norm(waypoints[:, None] - robots[None], axis=-1).min(axis=1) < 15  # its dark arms
    others = np.linalg.norm(waypoints[:, None] - waypoints[None], axis=-1)
    np.fill_diagonal(others, np.inf)
    alone = ~near_robot & (others.min(axis=1) > 8)  # spheres ~7 px across: blobs of their own
    assert alone.sum() > 0.4 * len(waypoints), alone.sum()
    at = labels[pixel_index(waypoints[~near_robot])]
    assert np.all(at > 0)  # every waypoint away from a robot is drawn where it projects
    for point, label in zip(waypoints[alone], labels[pixel_index(waypoints[alone])]):
        centre = np.array(ndimage.center_of_mass(labels == label))[::-1]
        assert np.linalg.norm(centre - point) < 2.0, (point, centre)

    poi = ortho_pixels(run, (640, 480), frame.to_world(state.poi, z=0.0))
    # a waypoint or a robot's arms (at flight altitude, drawn above the floor) right over a point of
    # interest hide it; which points that is depends on where the run put the robots at iteration 20
    hidden = ((np.linalg.norm(poi[:, None] - waypoints[None], axis=-1).min(axis=1) < 4)
              | (np.linalg.norm(poi[:, None] - robots[None], axis=-1).min(axis=1) < 15))
    assert hidden.sum() <= 3 + 2 * len(robots)
    poi = poi[~hidden]
    green, _ = ndimage.label(is_green(hsv))
    at = green[pixel_index(poi)]
    assert np.all(at > 0)
    whole = [label for label in at if np.sum(at == label) == 1]  # one point per blob (a path may cut one)
    assert len(whole) > 0.8 * len(poi)
    for label in whole:
        centre = np.array(ndimage.center_of_mass(green == label))[::-1]
        assert np.linalg.norm(centre - poi[list(at).index(label)]) < 2.0

    ring_px = thin.footprint_radius_m * 480 / (run.scenario.world.scale * (1 + 2 * run.scenario.render.top_margin))
    rows, columns = np.indices(hsv.shape[:2])
    for r, centre in enumerate(robots):
        radius = np.hypot(columns - centre[0], rows - centre[1])
        ring = is_robot(hsv, r) & (np.abs(radius - ring_px) < 0.25 * ring_px)
        assert ring.sum() > 50
        # least-squares circle through the ring's pixels: x^2 + y^2 = 2 a x + 2 b y + c
        x, y = columns[ring].astype(float), rows[ring].astype(float)
        a, b, c = np.linalg.lstsq(np.column_stack([2 * x, 2 * y, np.ones_like(x)]), x**2 + y**2, rcond=None)[0]
        assert np.hypot(a - centre[0], b - centre[1]) < 1.0, (r, (a, b), centre)
        assert np.sqrt(c + a**2 + b**2) == pytest.approx(ring_px, abs=1.0)


def test_iteration_label_in_the_image(run, renderer, rendered):
    labelled = renderer.render_state(run.state(20), label=render.snapshot_label(20))
    plain = rendered(20)
    left, top, right, bottom = render.label_box(render.snapshot_label(20), SIZE[1])
    inside = np.zeros(plain.shape[:2], dtype=bool)
    inside[top:bottom + 1, left:right + 1] = True
    changed = np.abs(labelled.astype(int) - plain.astype(int)).max(axis=-1) > 20
    assert changed[inside].mean() > 0.5  # the dark box, and the text on it
    assert not changed[~inside].any()
    assert (labelled[inside].max(axis=-1) > 200).sum() > 20  # light text strokes
    other = renderer.render_state(run.state(20), label=render.snapshot_label(1130))
    assert not np.array_equal(other[inside], labelled[inside])  # it says which iteration


def test_perspective_floor_lies_behind_every_path(run, renderers, rendered):
    """Any path in the arena at flight altitude, and the paths the run drew (their coloured pixels), lie
    over the floor in the perspective view."""
    renderer = renderers((640, 480))
    side, altitude = run.scenario.world.scale, run.scenario.world.altitude
    edge = np.linspace(0, side, 21)
    square = np.concatenate([np.column_stack([edge, np.zeros(21)]), np.column_stack([edge, np.full(21, side)]),
                             np.column_stack([np.zeros(21), edge]), np.column_stack([np.full(21, side), edge])])
    above = np.column_stack([square, np.full(len(square), altitude)])
    pixels = renderer.project(above, camera="perspective")
    assert np.all((pixels >= 0) & (pixels <= [639, 479]))  # in view
    assert np.all(over_floor(renderer, pixels, "perspective"))
    hsv = hsv_of(rendered(20, "perspective", (640, 480)))
    rows, columns = np.nonzero(np.any([is_robot(hsv, r) for r in range(run.scenario.robots.count)], axis=0))
    assert len(rows) > 500
    assert np.all(over_floor(renderer, np.column_stack([columns, rows]).astype(float), "perspective"))


# -- run directories and the CLI -------------------------------------------------------------------

@pytest.mark.slow
def test_render_command_writes_the_snapshots_and_logs_the_gl_renderer(run_dir, renderer, rendered, caplog, capsys):
    with caplog.at_level(logging.INFO, logger="mjtestbed.output.render"):
        assert cli.main(["render", str(run_dir)]) == 0
    printed = capsys.readouterr().out.splitlines()  # one line that says what was written where
    assert len(printed) == 1 and printed[0].startswith("rendered: ") and printed[0].endswith(f" file(s) into {run_dir}")
    assert int(printed[0].split()[1]) >= 4 + 8, printed  # four snapshots and Figs. 4-11
    # one renderer for all four snapshots, its GL_RENDERER logged once
    logged = [record.getMessage() for record in caplog.records if "GL_RENDERER" in record.getMessage()]
    assert isinstance(renderer.gl_renderer, str) and renderer.gl_renderer.strip()
    assert len(logged) == 1 and renderer.gl_renderer in logged[0]

    snapshots = sorted(p.name for p in (run_dir / "snapshots").iterdir())
    assert snapshots == [f"shaping_iter_{k:04d}_{c}.png" for k in (0, 20) for c in sorted(CAMERAS)]
    # what the command wrote is the render of the state at that iteration, pixel for pixel, though
    # another renderer (GL context) drew it
    written = np.asarray(Image.open(run_dir / "snapshots" / "shaping_iter_0020_top.png").convert("RGB"))
    assert written.shape == (SIZE[1], SIZE[0], 3)
    # ... with its iteration label
    assert np.array_equal(written, render.draw_label(rendered(20), render.snapshot_label(20)))
    assert len(list((run_dir / "figures").glob("fig*.png"))) == 8


def test_default_iterations_skip_the_ones_the_run_lacks(run):
    wanted = dataclasses.replace(run.scenario.render, snapshot_iterations=(0, 20, 1130))
    longer = dataclasses.replace(run, scenario=run.scenario.replace(render=wanted))
    assert render.select_iterations(longer, None) == [0, 20]
    assert render.select_iterations(run, [20, 3]) == [3, 20]
    with pytest.raises(RunDirectoryError, match=r"1130.*0\.\.29"):
        render.select_iterations(run, [0, 1130])


def _copy_run(run_dir, target, *, without=(), replace=None):
    target.mkdir()
    for name in ("scenario.toml", "paths.npz", "trajectory.npz", "metrics.csv"):
        if name not in without:
            (target / name).write_bytes((run_dir / name).read_bytes())
    for name, content in (replace or {}).items():
        (target / name).write_bytes(content)
    return target


def _paths_without_waypoints(run_dir) -> bytes:
    import io

    with np.load(run_dir / "paths.npz") as npz:
        arrays = {key: npz[key] for key in npz.files if key != "waypoints"}
    buffer = io.BytesIO()
    np.savez(buffer, **arrays)
    return buffer.getvalue()


BROKEN = {
    "missing directory": (None, "no such run directory"),
    "no scenario.toml": (dict(without=("scenario.toml",)), "scenario.toml"),
    "bad scenario.toml": (dict(replace={"scenario.toml": b"[robots]\ncount = 'two'\n"}), "scenario.toml"),
    "no paths.npz": (dict(without=("paths.npz",)), "paths.npz"),
    "corrupt paths.npz": (dict(replace={"paths.npz": b"PK\x03\x04 not really a zip"}), "paths.npz"),
    "paths.npz without waypoints": ("waypoints", "'waypoints'"),
    "no trajectory.npz": (dict(without=("trajectory.npz",)), "trajectory.npz"),
    "no metrics.csv": (dict(without=("metrics.csv",)), "metrics.csv"),
    "garbage metrics.csv": (dict(replace={"metrics.csv": b"iteration,time\n1,2,3,4\n"}), "metrics.csv"),
}


@pytest.mark.parametrize("case", sorted(BROKEN))
def test_render_command_on_broken_run_dir_exits_2_with_one_line(run_dir, tmp_path, capsys, case):
    how, named = BROKEN[case]
    target = tmp_path / "run"
    if how == "waypoints":
        _copy_run(run_dir, target, replace={"paths.npz": _paths_without_waypoints(run_dir)})
    elif how is not None:
        _copy_run(run_dir, target, **how)
    assert cli.main(["render", str(target)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("mjtestbed: error: "), err
    assert named in err and str(target) in err
    assert not (target / "snapshots").exists() and not (target / "figures").exists()


def test_render_command_names_a_missing_iteration(run_dir, tmp_path, capsys):
    target = _copy_run(run_dir, tmp_path / "run")
    assert cli.main(["render", str(target), "--iterations", "0", "1130"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "1130" in err and "0..29" in err, err
    assert not (target / "snapshots").exists()  # nothing written, not even iteration 0


def test_run_stopped_before_path_shaping_has_no_snapshots(run_dir, tmp_path):
    """paths.npz and trajectory.npz as an early interrupt leaves them (no rows yet): nothing to render,
    not an error."""
    import io

    with np.load(run_dir / "paths.npz") as npz:
        poi, phi = npz["poi"], npz["phi"]
    files = {}
    for name, arrays in (("paths.npz", dict(iteration=np.zeros(0, np.int64), time=np.zeros(0), waypoints=np.zeros(0),
                                            accumulation=np.zeros(0), poi=poi, phi=phi)),
                         ("trajectory.npz", dict(time=np.zeros(0), position=np.zeros(0), reference=np.zeros(0),
                                                 quaternion=np.zeros(0)))):
        buffer = io.BytesIO()
        np.savez(buffer, **arrays)
        files[name] = buffer.getvalue()
    target = _copy_run(run_dir, tmp_path / "run", replace=files)
    assert render.load_run(target).waypoints.shape == (0, 2, 0, 2)
    assert render.render_snapshots(target) == []
    with pytest.raises(RunDirectoryError, match="available: none"):
        render.render_snapshots(target, iterations=[0])


@pytest.mark.slow
def test_benchmark_render_reports_times():
    figures = benchmark_render(sizes=((64, 48),), repeats=1)
    assert figures["gl_renderer"]
    for key in ("init_ms_64x48", "snapshot_ms_64x48_top", "snapshot_ms_64x48_perspective", "png_ms_64x48",
                "snapshot_ms_64x48_top_no_shadows"):
        assert 0 < figures[key] < 60_000
