"""Fig. 12 snapshots: offscreen MuJoCo renders (EGL; Mesa renders in software where there is no GPU).

A snapshot is the arena with N quadrotors at their recorded poses, decorated with user geoms added to
the MuJoCo scene after ``mjv_updateScene``:

- each robot's closed path: capsules through its waypoints at flight altitude, in the robot's colour
  (``recording.ROBOT_COLORS``: blue, red, ... as in the paper and the rerun recording);
- the waypoints: small black spheres on the path;
- the points of interest: green spheres (``recording.POI_COLOR``) centred on the floor, radius growing
  with the accumulation Z (see ``SnapshotStyle.poi_radius_range``);
- each robot's consuming sensor footprint: a ring of its colour on the floor under it, radius
  ``sensor.consume_radius * world.scale`` m;
- the quadrotors themselves, their frame and propellers tinted with their robot's colour;
- the iteration, as a label in the image's top-left corner (``style.LABEL_*``).

The top camera is orthographic (scene.xml): every height maps to the same pixel, so a waypoint at flight
altitude, the footprint ring on the floor under its robot and the points of interest it covers line
up as in the world, and the renderer frames the view on the whole arena with ``top_margin`` around it.
The perspective camera looks at the arena from one side over a floor wide enough to lie behind every
path (scene.xml's floor margin).

``SnapshotRenderer`` owns the GL context (one per renderer, reused for every snapshot: building it
costs more than a frame); ``render_snapshots`` re-renders a run directory's snapshots into
``snapshots/shaping_iter_0020_top.png`` etc.; a running loop keeps one ``SnapshotRenderer.for_scenario``
open and calls ``write_state_snapshots`` (or ``render`` + ``write_snapshot``) with its in-memory state,
which writes the same files.
"""

from __future__ import annotations

import logging
import math
import os
from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import mujoco
import numpy as np

from mjtestbed.checks import finite_array
from mjtestbed.errors import RenderError
from mjtestbed.flight.frames import WorldFrame
from mjtestbed.flight.world import quadrotor
from mjtestbed.flight.world.compose import compose, robot_prefix
from mjtestbed.flight.world.loading import compile_mjcf
from mjtestbed.output.style import (
    LABEL_BACKGROUND,
    LABEL_TEXT_COLOR,
    POI_COLOR,
    TINTED_GEOMS,
    WAYPOINT_COLOR,
    label_box,
    label_font,
    poi_radii,
    robot_colors,
)
from mjtestbed.rundir import RunDirectoryError, atomic_write, load_npz, read_scenario
from mjtestbed.scenario import Scenario

__all__ = [
    "CAMERAS",
    "RenderError",
    "RunSnapshots",
    "SnapshotRenderer",
    "SnapshotState",
    "SnapshotStyle",
    "load_run",
    "render_snapshots",
    "select_iterations",
    "snapshot_label",
    "snapshot_path",
    "write_png",
    "write_run_snapshots",
    "write_snapshot",
    "write_state_snapshots",
]

log = logging.getLogger(__name__)

CAMERAS = ("top", "perspective")  # the cameras of scene.xml
_FLOOR_LIFT = 0.002  # m: floor decorations sit this far above the floor plane (no z-fighting)


@dataclass(frozen=True)
class SnapshotStyle:
    """Sizes of the decorations, in metres (a Crazyflie-class quadrotor is ~0.1 m across).

    Attributes:
      path_radius: radius of the capsules drawing the paths.
      waypoint_radius: radius of the black waypoint spheres (larger than the path, so they show).
      poi_radius_range: (at Z = 0, at the frame's largest Z) radius of the point-of-interest spheres.
        The radius is linear in Z between the two (``recording.poi_radii``): r(Z) = r0 + (r1 - r0) Z /
        max Z of the snapshot; Z <= 0 or non-finite counts as 0, and a snapshot whose Z is all 0 draws
        every point at r0. So sizes compare points within one snapshot, as in Fig. 12, and a snapshot
        rendered during the run is the same as one re-rendered from the run directory.
      footprint_line_radius: radius of the capsules drawing the footprint rings.
      footprint_segments: capsules per ring.
      emission: emission of the decorations (0..1). With none (and no specular highlight) the scene's
        headlight and sun make an upward-facing marker ~1.4-1.5x as bright as its palette colour, with
        the palette's hue.
      shadows: keep the scene's shadows (the robots' on the floor); off roughly halves the time per
        frame under Mesa's software renderer (the 2048 px shadow map).
    """

    path_radius: float = 0.008
    waypoint_radius: float = 0.016
    poi_radius_range: tuple[float, float] = (0.02, 0.07)
    footprint_line_radius: float = 0.009
    footprint_segments: int = 64
    emission: float = 0.0
    shadows: bool = True

    def __post_init__(self):
        lengths = {"path_radius": self.path_radius, "waypoint_radius": self.waypoint_radius,
                   "footprint_line_radius": self.footprint_line_radius}
        for name, value in lengths.items():
            if not (np.isfinite(value) and value > 0):
                raise ValueError(f"SnapshotStyle.{name}: expected a length > 0 (m), got {value!r}")
        r0, r1 = self.poi_radius_range
        if not (np.isfinite(r0) and np.isfinite(r1) and 0 < r0 <= r1):
            raise ValueError("SnapshotStyle.poi_radius_range: expected 0 < r0 <= r1 (m), "
                             f"got {self.poi_radius_range!r}")
        if not (isinstance(self.footprint_segments, int) and self.footprint_segments >= 3):
            raise ValueError("SnapshotStyle.footprint_segments: expected an integer >= 3, "
                             f"got {self.footprint_segments!r}")
        if not 0 <= self.emission <= 1:
            raise ValueError(f"SnapshotStyle.emission: expected a number in [0, 1], got {self.emission!r}")


@dataclass(frozen=True)
class SnapshotState:
    """What one snapshot shows (the arguments of ``SnapshotRenderer.render``).

    Attributes:
      waypoints: (N, n, 2) each robot's closed path, environment units.
      poi: (m, 2) points of interest, environment units.
      accumulation: (m,) accumulation Z at the points of interest.
      robot_positions: (N, 3) robot CoM positions, world metres.
      robot_quaternions: (N, 4) robot attitudes, w, x, y, z.
    """

    waypoints: np.ndarray
    poi: np.ndarray
    accumulation: np.ndarray
    robot_positions: np.ndarray
    robot_quaternions: np.ndarray


def _rgba(color: np.ndarray, alpha: float = 1.0) -> np.ndarray:
    return np.append(np.asarray(color, dtype=np.float32) / 255.0, np.float32(alpha)).astype(np.float32)


def _gl_renderer_string() -> str:
    """GL_RENDERER of the current context (e.g. 'llvmpipe (LLVM 15.0.6, 256 bits)' for Mesa on CPU)."""
    from OpenGL import (
        GL,  # after the context exists: PyOpenGL binds to the platform MuJoCo chose
    )

    value = GL.glGetString(GL.GL_RENDERER)
    return value.decode(errors="replace") if isinstance(value, bytes) else str(value or "")


class SnapshotRenderer:
    """Offscreen renders of the N-robot arena with paths, waypoints, points of interest and footprints.

    One GL context and one compiled model (the arena of scene.xml with N quadrotors, composed like
    ``world.Arena``'s) for the renderer's lifetime; use it as a context manager (or call ``close``) to
    free the context. Creating it logs the GL_RENDERER string at INFO, once, and keeps it in
    ``gl_renderer``. Not thread-safe: the GL context is current on the thread that renders.

    Args:
      n_robots: number of robots N >= 1.
      frame: environment units -> world metres (scale and flight altitude).
      footprint_radius: consuming footprint radius, environment units (``sensor.consume_radius``).
      width, height: image size in pixels.
      style: decoration sizes.
      label: ``write_state_snapshots`` writes "iteration k" into its images (``render`` draws the
        label it is given either way).
      top_margin: the top view shows the arena and this fraction of its side beyond each edge (the
        shorter image side decides, so the whole arena shows whatever the aspect ratio).
    """

    def __init__(self, n_robots: int, *, frame: WorldFrame = WorldFrame(), footprint_radius: float,
                 width: int = 640, height: int = 480, style: SnapshotStyle = SnapshotStyle(),
                 top_margin: float = 0.05, label: bool = True):
        if isinstance(n_robots, bool) or not isinstance(n_robots, (int, np.integer)) or n_robots < 1:
            raise ValueError(f"n_robots: expected an integer >= 1, got {n_robots!r}")
        if not (np.isfinite(footprint_radius) and footprint_radius > 0):
            raise ValueError(f"footprint_radius: expected a radius > 0 (environment units), got {footprint_radius!r}")
        for name, value in (("width", width), ("height", height)):
            if isinstance(value, bool) or not isinstance(value, (int, np.integer)) or not 16 <= value <= 4096:
                raise ValueError(f"{name}: expected an integer in 16..4096 (pixels), got {value!r}")
        if not (np.isfinite(top_margin) and 0 <= top_margin <= 1):
            raise ValueError(f"top_margin: expected a fraction of the arena side in [0, 1], got {top_margin!r}")
        self.n_robots = int(n_robots)
        self.label = bool(label)  # write_state_snapshots labels each image with its iteration
        self.frame = frame
        self.footprint_radius_m = float(footprint_radius) * frame.scale
        self.width, self.height = int(width), int(height)
        self.style = style
        self._colors = robot_colors(self.n_robots)

        self.model = compile_mjcf(compose(self.n_robots, arena_size=frame.scale),
                                  origin=f"{quadrotor.SCENE_XML} + {self.n_robots} x {quadrotor.QUADROTOR_XML}")
        # The offscreen buffer must hold the image; scene.xml's 1280 x 960 is only the default.
        self.model.vis.global_.offwidth = max(self.model.vis.global_.offwidth, self.width)
        self.model.vis.global_.offheight = max(self.model.vis.global_.offheight, self.height)
        for r in range(self.n_robots):
            for geom in TINTED_GEOMS:  # a geom rgba other than the default overrides its material
                self.model.geom(robot_prefix(r) + geom).rgba = _rgba(self._colors[r])
        self.data = mujoco.MjData(self.model)
        self._camera_ids = {name: mujoco.mj_name2id(self.model, mujoco.mjtObj.mjOBJ_CAMERA, name)
                            for name in CAMERAS}
        missing = [name for name, i in self._camera_ids.items() if i < 0]
        if missing:
            raise ValueError(f"{quadrotor.SCENE_XML}: no camera named {missing[0]!r}")
        self._frame_top(top_margin)
        mujoco.mj_forward(self.model, self.data)  # camera poses, for `project` before any render

        self._option = mujoco.MjvOption()  # default groups: visual geoms, no collision boxes or sites
        # model geoms + room for the decorations of a paper-sized state and then some; render checks.
        self._renderer = None
        try:
            self._renderer = mujoco.Renderer(self.model, height=self.height, width=self.width, max_geom=10_000)
        except Exception as error:  # no EGL library, no device, or mujoco imported with another backend
            raise RenderError(
                f"could not create an offscreen GL context (MUJOCO_GL={os.environ.get('MUJOCO_GL', '')!r}): "
                f"{type(error).__name__}: {error}. Headless machines need MUJOCO_GL=egl set before mujoco is "
                "first imported, and the EGL libraries (Debian: libegl1 libgl1-mesa-dri)") from error
        self.gl_renderer = _gl_renderer_string()
        log.info("offscreen rendering with GL_RENDERER %r (MUJOCO_GL=%s), %dx%d",
                 self.gl_renderer, os.environ.get("MUJOCO_GL", ""), self.width, self.height)

    @classmethod
    def for_scenario(cls, scenario: Scenario, *, width: int | None = None, height: int | None = None,
                     style: SnapshotStyle = SnapshotStyle()) -> "SnapshotRenderer":
        """The renderer a run of ``scenario`` needs; image size from its ``render`` section unless given."""
        return cls(scenario.robots.count, frame=WorldFrame(scenario.world.scale, scenario.world.altitude),
                   footprint_radius=scenario.sensor.consume_radius,
                   width=scenario.render.width if width is None else width,
                   height=scenario.render.height if height is None else height, style=style,
                   top_margin=scenario.render.top_margin, label=scenario.render.label)

    def _frame_top(self, margin: float) -> None:
        """Centres the orthographic top camera on the arena and sets its view height (fovy, m) so that
        the arena and ``margin`` of its side beyond each edge fill the image's shorter side."""
        top = self._camera_ids["top"]
        if self.model.cam_projection[top] != mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC:
            raise ValueError(f"{quadrotor.SCENE_XML}: the top camera must be orthographic (projection=...)")
        side = self.frame.scale  # the unit square's side in metres
        self.model.cam_pos[top][:2] = side / 2
        self.model.cam_fovy[top] = side * (1 + 2 * margin) * max(1.0, self.height / self.width)

    # -- lifetime ----------------------------------------------------------------------------

    def __enter__(self) -> "SnapshotRenderer":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def close(self) -> None:
        """Frees the GL context; the renderer cannot render afterwards."""
        if self._renderer is not None:
            self._renderer.close()
            self._renderer = None

    @property
    def scene(self) -> mujoco.MjvScene:
        """The MjvScene of the last render (its cameras and geoms), for inspection."""
        if self._renderer is None:
            raise RuntimeError("SnapshotRenderer.scene used after close")
        return self._renderer.scene

    # -- rendering ---------------------------------------------------------------------------

    def render(self, *, waypoints: np.ndarray, poi: np.ndarray, accumulation: np.ndarray,
               robot_positions: np.ndarray, robot_quaternions: np.ndarray, camera: str = "top",
               label: str | None = None) -> np.ndarray:
        """One snapshot, shape (H, W, 3) uint8, row 0 at the top.

        Args:
          waypoints: (N, n, 2) each robot's closed path, environment units (n >= 1).
          poi: (m, 2) points of interest, environment units.
          accumulation: (m,) accumulation Z at the points of interest.
          robot_positions: (N, 3) robot CoM positions, world metres.
          robot_quaternions: (N, 4) attitudes w, x, y, z (normalised here).
          camera: one of CAMERAS.
          label: text drawn in the image's top-left corner (``style.label_box``), e.g. "iteration 20".
        """
        if self._renderer is None:
            raise RuntimeError("SnapshotRenderer.render called after close")
        camera_id = self._camera(camera)
        n = self.n_robots
        waypoints = finite_array("waypoints", waypoints, (n, None, 2))
        if waypoints.shape[1] < 1:
            raise ValueError(f"waypoints: expected at least 1 waypoint per robot, got shape {waypoints.shape}")
        poi = finite_array("poi", poi, (None, 2))
        accumulation = np.asarray(accumulation, dtype=float)  # non-finite Z is drawn as 0 (poi_radii)
        if accumulation.shape != (len(poi),):
            raise ValueError(f"accumulation: expected shape ({len(poi)},) like poi, got {accumulation.shape}")
        positions = finite_array("robot_positions", robot_positions, (n, 3))
        quaternions = finite_array("robot_quaternions", robot_quaternions, (n, 4))
        norms = np.linalg.norm(quaternions, axis=1, keepdims=True)
        if np.any(norms < 1e-9):
            raise ValueError("robot_quaternions: expected non-zero quaternions (w, x, y, z)")

        for r in range(n):
            self.data.joint(robot_prefix(r)).qpos[:] = np.concatenate([positions[r], quaternions[r] / norms[r]])
        mujoco.mj_forward(self.model, self.data)
        self._renderer.update_scene(self.data, camera=camera_id, scene_option=self._option)
        scene = self._renderer.scene
        scene.flags[mujoco.mjtRndFlag.mjRND_SHADOW] = self.style.shadows
        self._decorate(scene, waypoints, poi, accumulation, positions)
        image = self._renderer.render()
        return image if label is None else draw_label(image, label)

    def render_state(self, state: SnapshotState, *, camera: str = "top", label: str | None = None) -> np.ndarray:
        """``render`` of a SnapshotState."""
        return self.render(waypoints=state.waypoints, poi=state.poi, accumulation=state.accumulation,
                           robot_positions=state.robot_positions, robot_quaternions=state.robot_quaternions,
                           camera=camera, label=label)

    def _camera(self, name: str) -> int:
        if name not in self._camera_ids:
            raise ValueError(f"camera: expected one of {', '.join(CAMERAS)}, got {name!r}")
        return self._camera_ids[name]

    def _decorate(self, scene: mujoco.MjvScene, waypoints: np.ndarray, poi: np.ndarray,
                  accumulation: np.ndarray, positions: np.ndarray) -> None:
        """Adds the user geoms to ``scene`` (after mjv_updateScene, which resets its geom list)."""
        style = self.style
        n_robots, n_waypoints = waypoints.shape[:2]
        segments = style.footprint_segments
        needed = n_robots * (2 * n_waypoints + segments) + len(poi)
        if scene.ngeom + needed > scene.maxgeom:
            raise ValueError(f"snapshot needs {needed} decoration geoms beside the model's {scene.ngeom}, "
                             f"more than the scene's maxgeom {scene.maxgeom}")
        world = self.frame.to_world(waypoints)  # (N, n, 3) at flight altitude
        angles = 2 * np.pi * np.arange(segments + 1) / segments
        circle = self.footprint_radius_m * np.stack([np.cos(angles), np.sin(angles), np.zeros_like(angles)], axis=1)
        waypoint_rgba = _rgba(WAYPOINT_COLOR)
        for r in range(n_robots):
            rgba = _rgba(self._colors[r])
            closed = np.concatenate([world[r], world[r][:1]])  # the path is closed
            for a, b in zip(closed[:-1], closed[1:]):
                self._connector(scene, a, b, style.path_radius, rgba)
            for point in world[r]:
                self._sphere(scene, point, style.waypoint_radius, waypoint_rgba)
            ring = circle + np.array([positions[r, 0], positions[r, 1], _FLOOR_LIFT + style.footprint_line_radius])
            for a, b in zip(ring[:-1], ring[1:]):
                self._connector(scene, a, b, style.footprint_line_radius, rgba)
        poi_rgba = _rgba(POI_COLOR)
        radii = poi_radii(accumulation, radius_range=style.poi_radius_range)
        # centred on the floor: seen from above each point is a disc of its full radius
        for point, radius in zip(self.frame.to_world(poi, z=0.0), radii):
            self._sphere(scene, point, radius, poi_rgba)

    def _new_geom(self, scene: mujoco.MjvScene, kind: int, size, pos, rgba) -> mujoco.MjvGeom:
        geom = scene.geoms[scene.ngeom]
        mujoco.mjv_initGeom(geom, kind, np.asarray(size, dtype=float), np.asarray(pos, dtype=float),
                            np.eye(3).ravel(), rgba)
        geom.emission = self.style.emission
        geom.specular = 0.0  # no white highlights: a marker keeps its hue (and the tests can classify it)
        geom.castshadow = False  # decorations are markers, not objects: no shadows on the floor
        scene.ngeom += 1
        return geom

    def _sphere(self, scene: mujoco.MjvScene, pos: np.ndarray, radius: float, rgba: np.ndarray) -> None:
        self._new_geom(scene, mujoco.mjtGeom.mjGEOM_SPHERE, (radius, radius, radius), pos, rgba)

    def _connector(self, scene: mujoco.MjvScene, a: np.ndarray, b: np.ndarray, radius: float,
                   rgba: np.ndarray) -> None:
        geom = self._new_geom(scene, mujoco.mjtGeom.mjGEOM_CAPSULE, (0.0, 0.0, 0.0), (0.0, 0.0, 0.0), rgba)
        mujoco.mjv_connector(geom, mujoco.mjtGeom.mjGEOM_CAPSULE, radius, a, b)

    # -- geometry ----------------------------------------------------------------------------

    def project(self, points: np.ndarray, *, camera: str = "top") -> np.ndarray:
        """Pixel coordinates of world points as this renderer's images show them.

        Args:
          points: (..., 3) world points, metres.
          camera: one of CAMERAS.

        Returns:
          (..., 2) (column, row) with pixel centres at integers and row 0 at the top; points behind
          the camera are NaN.
        """
        camera_id = self._camera(camera)
        points = np.asarray(points, dtype=float)
        # cam_xmat's columns are the camera's x (image right), y (image up) and z (backwards) axes.
        rotation = self.data.cam_xmat[camera_id].reshape(3, 3)
        local = (points - self.data.cam_xpos[camera_id]) @ rotation
        depth = -local[..., 2]
        fovy = self.model.cam_fovy[camera_id]
        if self.model.cam_projection[camera_id] == mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC:
            # fovy is the view's height in metres; depth does not matter
            scale = np.full(depth.shape, self.height / fovy)
        else:
            # vertical field of view fovy (degrees), the image's aspect ratio horizontally
            with np.errstate(divide="ignore", invalid="ignore"):
                scale = 0.5 * self.height / math.tan(math.radians(fovy) / 2) / depth
        with np.errstate(invalid="ignore"):
            column = 0.5 * self.width + scale * local[..., 0] - 0.5
            row = 0.5 * self.height - scale * local[..., 1] - 0.5
        pixels = np.stack([column, row], axis=-1)
        pixels[depth <= 0] = np.nan
        return pixels


# -- run directories ---------------------------------------------------------------------------

def draw_label(image: np.ndarray, text: str) -> np.ndarray:
    """``image`` (H, W, 3) uint8 with ``text`` on a dark box in its top-left corner (``style.label_box``).

    Drawn into the pixels rather than the 3D scene so it is the same size in every camera and never
    hidden by a robot; the top view's margins beside the arena leave room for it.
    """
    from PIL import Image, ImageDraw

    height = image.shape[0]
    left, top, right, bottom = label_box(text, height)
    picture = Image.fromarray(image)
    draw = ImageDraw.Draw(picture, "RGBA")
    draw.rectangle((left, top, right, bottom), fill=tuple(int(c) for c in LABEL_BACKGROUND))
    draw.multiline_text((2 * left, 2 * top), text, font=label_font(height),
                        fill=tuple(int(c) for c in LABEL_TEXT_COLOR))
    return np.asarray(picture)


def snapshot_label(iteration: int) -> str:
    """The label of a snapshot of path-shaping iteration ``iteration``."""
    return f"iteration\n{int(iteration)}"


def snapshot_path(snapshots_dir: os.PathLike, iteration: int, camera: str) -> Path:
    """``snapshots_dir/shaping_iter_0020_top.png``: DESIGN.md's stem with the camera appended."""
    return Path(snapshots_dir) / f"shaping_iter_{int(iteration):04d}_{camera}.png"


def write_png(path: os.PathLike, image: np.ndarray) -> Path:
    """Writes an (H, W, 3) uint8 image as PNG, atomically (a reader never sees half a file)."""
    from PIL import Image

    path = Path(path)
    image = np.asarray(image)
    if image.ndim != 3 or image.shape[2] != 3 or image.dtype != np.uint8:
        raise ValueError(f"image: expected an (H, W, 3) uint8 array, got {image.dtype} of shape {image.shape}")
    atomic_write(path, lambda stream: Image.fromarray(image).save(stream, format="PNG"))
    return path


def write_snapshot(run_dir: os.PathLike, iteration: int, image: np.ndarray, *, camera: str) -> Path:
    """Writes one rendered snapshot (H, W, 3) uint8 to ``run_dir/snapshots/`` under its standard name."""
    snapshots = Path(run_dir) / "snapshots"
    snapshots.mkdir(exist_ok=True)
    return write_png(snapshot_path(snapshots, iteration, camera), image)


def write_state_snapshots(renderer: SnapshotRenderer, run_dir: os.PathLike, iteration: int, state: SnapshotState, *,
                          cameras: Sequence[str] = CAMERAS) -> list[Path]:
    """Renders ``state`` from each camera and writes ``run_dir/snapshots/shaping_iter_<iteration>_<camera>.png``.

    What a running loop calls at a snapshot iteration, with its in-memory state and a renderer it
    keeps open for the run (``SnapshotRenderer.for_scenario``).
    """
    return [write_snapshot(run_dir, iteration, renderer.render_state(state, camera=camera,
                                                                      label=snapshot_label(iteration) if renderer.label else None),
                           camera=camera)
            for camera in cameras]


@dataclass(frozen=True)
class RunSnapshots:
    """What a run directory holds for the snapshots (loaded and checked by ``load_run``).

    Attributes:
      path: the run directory.
      scenario: the scenario as run (``mjtestbed.scenario.Scenario``).
      iteration: (k,) path-shaping iterations in paths.npz.
      time: (k,) sim time at the start of each of them, s.
      waypoints: (k, N, n, 2) environment units.
      accumulation: (k, m) Z at the points of interest.
      poi: (m, 2) points of interest, environment units.
      trajectory_time: (t,) s.
      positions: (t, N, 3) robot positions, m.
      quaternions: (t, N, 4) robot attitudes, w, x, y, z.
    """

    path: Path
    scenario: Scenario
    iteration: np.ndarray
    time: np.ndarray
    waypoints: np.ndarray
    accumulation: np.ndarray
    poi: np.ndarray
    trajectory_time: np.ndarray
    positions: np.ndarray
    quaternions: np.ndarray

    def available(self) -> str:
        """The iterations paths.npz holds, for messages: '0..29' or '0, 20, 200, 1130'."""
        its = self.iteration.tolist()
        if not its:
            return "none"
        if its == list(range(its[0], its[-1] + 1)):
            return f"{its[0]}..{its[-1]}"
        return ", ".join(map(str, its))

    def state(self, iteration: int) -> SnapshotState:
        """The state at path-shaping iteration ``iteration``: its waypoints and Z, and the robots at the
        trajectory sample nearest the iteration's start time.

        Raises:
          RunDirectoryError: the iteration is not in paths.npz, or its waypoints or robot poses are not
            finite numbers (a crashed flight: the message names the file and the time).
        """
        ks = np.flatnonzero(self.iteration == iteration)
        if not len(ks):
            raise RunDirectoryError(f"{self.path / 'paths.npz'}: no path-shaping iteration {iteration}; "
                                    f"available: {self.available()}")
        k = int(ks[0])
        sample = int(np.argmin(np.abs(self.trajectory_time - self.time[k])))
        state = SnapshotState(waypoints=self.waypoints[k], poi=self.poi, accumulation=self.accumulation[k],
                              robot_positions=self.positions[sample], robot_quaternions=self.quaternions[sample])
        if not (np.all(np.isfinite(state.waypoints)) and np.all(np.isfinite(state.poi))):
            raise RunDirectoryError(f"{self.path / 'paths.npz'}: iteration {iteration} has non-finite waypoints "
                                    "or points of interest")
        if not (np.all(np.isfinite(state.robot_positions)) and np.all(np.isfinite(state.robot_quaternions))):
            raise RunDirectoryError(f"{self.path / 'trajectory.npz'}: non-finite robot pose at t = "
                                    f"{self.trajectory_time[sample]:.3f} s (iteration {iteration})")
        return state


def load_run(run_dir: os.PathLike) -> RunSnapshots:
    """Reads and checks scenario.toml, paths.npz and trajectory.npz of a run directory.

    Raises:
      RunDirectoryError: the directory or one of the files is missing, unreadable or inconsistent
        (the message names the file).
    """
    path, scenario = read_scenario(run_dir)

    dims = {"N": scenario.robots.count}
    paths = load_npz(path / "paths.npz", {"iteration": "k", "time": "k", "waypoints": "k,N,n,2",
                                           "accumulation": "k,m", "poi": "m,2"}, dims)
    trajectory = load_npz(path / "trajectory.npz", {"time": "t", "position": "t,N,3", "quaternion": "t,N,4"}, dims)
    if len(paths["iteration"]) and not len(trajectory["time"]):
        raise RunDirectoryError(f"{path / 'trajectory.npz'}: holds no samples, so the robots' poses are unknown")
    return RunSnapshots(path=path, scenario=scenario, iteration=paths["iteration"].astype(np.int64),
                        time=paths["time"], waypoints=paths["waypoints"], accumulation=paths["accumulation"],
                        poi=paths["poi"], trajectory_time=trajectory["time"], positions=trajectory["position"],
                        quaternions=trajectory["quaternion"])


def select_iterations(run: RunSnapshots, iterations: Sequence[int] | None) -> list[int]:
    """The iterations to render: ``iterations`` (each must be in paths.npz), or by default the scenario's
    ``render.snapshot_iterations`` that paths.npz holds.

    Raises:
      RunDirectoryError: a requested iteration is not in paths.npz (the message names it and what is).
    """
    held = set(run.iteration.tolist())
    if iterations is None:
        wanted = list(run.scenario.render.snapshot_iterations)
        chosen = [k for k in wanted if k in held]
        if len(chosen) < len(wanted):
            log.info("%s: skipping snapshot iterations %s, not in paths.npz (available: %s)", run.path,
                     [k for k in wanted if k not in held], run.available())
        return sorted(set(chosen))
    missing = [int(k) for k in iterations if int(k) not in held]
    if missing:
        raise RunDirectoryError(f"{run.path / 'paths.npz'}: no path-shaping iteration {missing[0]} "
                                f"(--iterations); available: {run.available()}")
    return sorted({int(k) for k in iterations})


def write_run_snapshots(run: RunSnapshots, *, iterations: Sequence[int] | None = None,
                        cameras: Sequence[str] = CAMERAS, width: int | None = None,
                        height: int | None = None) -> list[Path]:
    """Renders ``run``'s snapshots into its ``snapshots/`` directory; returns the files written.

    Every check (iterations, cameras) happens before the first file is written.
    """
    chosen = select_iterations(run, iterations)
    for camera in cameras:
        if camera not in CAMERAS:
            raise ValueError(f"cameras: expected names from {', '.join(CAMERAS)}, got {camera!r}")
    if not chosen:
        log.warning("%s: no snapshot to render (paths.npz holds iterations %s)", run.path, run.available())
        return []
    states = {iteration: run.state(iteration) for iteration in chosen}  # every state checked up front
    written = []
    with SnapshotRenderer.for_scenario(run.scenario, width=width, height=height) as renderer:
        for iteration, state in states.items():
            written += write_state_snapshots(renderer, run.path, iteration, state, cameras=cameras)
    return written


def render_snapshots(run_dir: os.PathLike, *, iterations: Sequence[int] | None = None,
                     cameras: Sequence[str] = CAMERAS) -> list[Path]:
    """Re-renders a run directory's Fig. 12 snapshots into ``run_dir/snapshots/``.

    Args:
      run_dir: a run directory (DESIGN.md section 5).
      iterations: path-shaping iterations to render; default the scenario's render.snapshot_iterations
        that paths.npz holds.
      cameras: names from CAMERAS; one PNG per iteration and camera.

    Returns:
      The PNG files written, ``snapshots/shaping_iter_0020_top.png`` etc.

    Raises:
      RunDirectoryError: the run directory is missing or broken, or an iteration is not in it.
    """
    return write_run_snapshots(load_run(run_dir), iterations=iterations, cameras=cameras)
