"""Composing N quadrotors into the arena of scene.xml with MuJoCo's model editing (`mujoco.MjSpec`).

The arena is scene.xml without its <include> of the robot: one file holds the floor, lights,
cameras and visual settings for the standalone scene and for the N-robot world. scene.xml is
drawn for the 2 m arena ([0, 2] x [0, 2] m, world (x, y) = 2 m/unit * q); another arena size
scales its floor, light, cameras and statistic about the world origin.

Why MjSpec: the robot file is parsed once and attached N times (each attach copies it under its
own prefix), where dm_control's PyMJCF parsed it once per robot and wrote the whole world out as
XML again (1.1 s of a 16-robot run's start, against 0.03 s). The compiled model is the one
PyMJCF composed, array for array (only the names buffer differs: PyMJCF named the arena's
unnamed skybox texture); tests/test_world.py holds the composition's structure.
"""

from __future__ import annotations

import os
import pathlib
import xml.etree.ElementTree as ElementTree

import mujoco

from mjtestbed.errors import ModelError
from mjtestbed.flight.world import quadrotor
from mjtestbed.flight.world.loading import load_spec

SCENE_ARENA_SIZE = 2.0  # m, the arena scene.xml is drawn for.
IMU_SITE_SIZE = 0.002  # m, the radius of the imu site add_missing_imu adds (drawn in group 5 only)


def robot_prefix(index: int) -> str:
    """Name prefix of robot `index` in the composed model, e.g. 'robot_0/'."""
    return f"robot_{index}/"


def load_arena(arena_size: float = SCENE_ARENA_SIZE, *,
               scene_xml: str | os.PathLike = quadrotor.SCENE_XML) -> mujoco.MjSpec:
    """The arena of `scene_xml` without any robot, scaled to a square of side `arena_size` m."""
    scene_xml = pathlib.Path(scene_xml)
    if not scene_xml.is_file():
        raise ModelError(f"{scene_xml}: MJCF file not found")
    try:
        root = ElementTree.parse(scene_xml).getroot()
    except ElementTree.ParseError as e:
        raise ModelError(f"{scene_xml}: could not parse the MJCF: {e}") from e
    for include in root.findall("include"):
        root.remove(include)
    arena = load_spec(scene_xml, xml=ElementTree.tostring(root, encoding="unicode"))

    factor = arena_size / SCENE_ARENA_SIZE
    if factor != 1.0:
        floor = arena.geom("floor")
        if floor is None:
            raise ModelError(f"{scene_xml}: the arena needs a geom named 'floor'")
        floor.pos = floor.pos * factor
        floor.size = [floor.size[0] * factor, floor.size[1] * factor, floor.size[2]]
        for element in [*arena.cameras, *arena.lights]:
            element.pos = element.pos * factor
        for camera in arena.cameras:  # an orthographic camera's fovy is a length, m
            if camera.proj == mujoco.mjtProjection.mjPROJ_ORTHOGRAPHIC:
                camera.fovy = camera.fovy * factor
        arena.stat.center = arena.stat.center * factor
        arena.stat.extent = arena.stat.extent * factor
    return arena


def free_body(robot: mujoco.MjSpec, origin) -> mujoco.MjsBody:
    """The robot's free body (the model contract): the one body of the worldbody with a free joint."""
    bodies = [body for body in robot.worldbody.bodies
              if any(joint.type == mujoco.mjtJoint.mjJNT_FREE for joint in body.joints)]  # <joint> and <freejoint>
    if len(bodies) != 1:
        raise ModelError(f"{origin}: the model must have exactly one body with a free joint under the worldbody "
                         f"(found {len(bodies)})")
    return bodies[0]


def add_missing_imu(robot: mujoco.MjSpec, body: mujoco.MjsBody) -> None:
    """A model without the imu site (e.g. Menagerie's cf2.xml) gets it at the CoM, with the gyro and
    accelerometer the lab / outdoor profiles read (quadrotor.IMU_SENSORS); a model with it is left alone."""
    if robot.site(quadrotor.IMU_SITE) is not None:
        return
    site = body.add_site(name=quadrotor.IMU_SITE, pos=[0.0, 0.0, 0.0], group=5)
    site.size[0] = IMU_SITE_SIZE  # the radius only; the other two keep MuJoCo's defaults, as size="0.002" does
    for kind, name in quadrotor.IMU_SENSORS:
        if robot.sensor(name) is None:
            robot.add_sensor(name=name, type=getattr(mujoco.mjtSensor, f"mjSENS_{kind.upper()}"),
                             objtype=mujoco.mjtObj.mjOBJ_SITE, objname=quadrotor.IMU_SITE)


def compose(n_robots: int, *, arena_size: float = SCENE_ARENA_SIZE, physics_dt: float | None = None,
            quadrotor_xml: str | os.PathLike = quadrotor.QUADROTOR_XML,
            scene_xml: str | os.PathLike = quadrotor.SCENE_XML, actuators: bool = True) -> mujoco.MjSpec:
    """The arena with `n_robots` quadrotors named robot_0/ ... robot_{N-1}/ (compile it with
    loading.compile_mjcf).

    Each robot's free joint moves from its own body to its attachment frame (a free joint must
    sit on a child of the world); the frame is the robot's root body, named by its prefix, and the
    robot's body sits at the frame's origin, so qpos of the free joint is the robot's CoM pose. The
    robot's keyframes are dropped: they would not follow the frame, initial states are set in code.
    actuators=False drops the robots' actuators too (the rotors layout's forces are then written to
    qfrc_applied by the Arena: flight/world/forces.py).
    """
    arena = load_arena(arena_size, scene_xml=scene_xml)
    if physics_dt is not None:
        arena.option.timestep = physics_dt
    quadrotor_xml = pathlib.Path(quadrotor_xml)
    robot = load_spec(quadrotor_xml)  # once: every attach below copies it
    body = free_body(robot, quadrotor_xml)
    add_missing_imu(robot, body)
    body.pos = [0.0, 0.0, 0.0]
    for joint in list(body.joints):
        robot.delete(joint)
    for key in list(robot.keys):
        robot.delete(key)
    if not actuators:
        for actuator in list(robot.actuators):
            robot.delete(actuator)
    # the world's <option> is the arena's (its timestep, integrator); a robot file's own (Menagerie's
    # cf2.xml sets RK4 and air density) would conflict with it when attached
    robot.option = arena.option
    arena.copy_during_attach = True
    for i in range(n_robots):
        frame = arena.worldbody.add_body(name=robot_prefix(i))
        frame.add_freejoint(name=robot_prefix(i))
        arena.attach(robot, prefix=robot_prefix(i), suffix="", frame=frame.add_frame())
    return arena
