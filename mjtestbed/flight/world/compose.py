"""Composing N quadrotors into the arena of scene.xml with dm_control's PyMJCF.

The arena is scene.xml without its <include> of the robot: one file holds the floor, lights,
cameras and visual settings for the standalone scene and for the N-robot world. scene.xml is
drawn for the 2 m arena ([0, 2] x [0, 2] m, world (x, y) = 2 m/unit * q); another arena size
scales its floor, light, cameras and statistic about the world origin.
"""

from __future__ import annotations

import os
import pathlib

from dm_control import mjcf
from lxml import etree

from mjtestbed.errors import ModelError
from mjtestbed.flight.world import quadrotor
from mjtestbed.flight.world.loading import load_mjcf

SCENE_ARENA_SIZE = 2.0  # m, the arena scene.xml is drawn for.


def robot_prefix(index: int) -> str:
    """Name prefix of robot `index` in the composed model, e.g. 'robot_0/'."""
    return f"robot_{index}/"


def load_arena(arena_size: float = SCENE_ARENA_SIZE, *,
               scene_xml: str | os.PathLike = quadrotor.SCENE_XML, actuators: bool = True) -> mjcf.RootElement:
    """The arena of `scene_xml` without any robot, scaled to a square of side `arena_size` m."""
    scene_xml = pathlib.Path(scene_xml)
    if not scene_xml.is_file():
        raise ModelError(f"{scene_xml}: MJCF file not found")
    try:
        tree = etree.parse(str(scene_xml))
        for include in tree.getroot().findall("include"):
            include.getparent().remove(include)
        arena = mjcf.from_xml_string(etree.tostring(tree, encoding="unicode"),
                                     model_dir=str(scene_xml.parent))
    except Exception as e:  # lxml syntax errors, unknown elements/attributes, bad values.
        raise ModelError(f"{scene_xml}: could not parse the MJCF: {e}") from e

    factor = arena_size / SCENE_ARENA_SIZE
    if factor != 1.0:
        floor = arena.find("geom", "floor")
        if floor is None:
            raise ModelError(f"{scene_xml}: the arena needs a geom named 'floor'")
        floor.pos = floor.pos * factor
        floor.size = [floor.size[0] * factor, floor.size[1] * factor, floor.size[2]]
        for element in arena.find_all("camera") + arena.find_all("light"):
            element.pos = element.pos * factor
        for camera in arena.find_all("camera"):  # an orthographic camera's fovy is a length, m
            if camera.projection == "orthographic":
                camera.fovy = camera.fovy * factor
        arena.statistic.center = arena.statistic.center * factor
        arena.statistic.extent = arena.statistic.extent * factor
    return arena


def free_body(robot: mjcf.RootElement, origin) -> mjcf.Element:
    """The robot's free body (the model contract): the one body of the worldbody with a free joint."""
    bodies = [body for body in robot.worldbody.find_all("body", immediate_children_only=True)
              if any(j.tag == "freejoint" or getattr(j, "type", None) == "free"
                     for j in body.find_all("joint", immediate_children_only=True))]  # <joint> and <freejoint>
    if len(bodies) != 1:
        raise ModelError(f"{origin}: the model must have exactly one body with a free joint under the worldbody "
                         f"(found {len(bodies)})")
    return bodies[0]


def add_missing_imu(robot: mjcf.RootElement, body: mjcf.Element) -> None:
    """A model without the imu site (e.g. Menagerie's cf2.xml) gets it at the CoM, with the gyro and
    accelerometer the lab / outdoor profiles read (quadrotor.IMU_SENSORS); a model with it is left alone."""
    if robot.find("site", quadrotor.IMU_SITE) is not None:
        return
    site = body.add("site", name=quadrotor.IMU_SITE, pos=[0.0, 0.0, 0.0], size=[0.002], group=5)
    for kind, name in quadrotor.IMU_SENSORS:
        if robot.find("sensor", name) is None:
            robot.sensor.add(kind, name=name, site=site)


def compose(n_robots: int, *, arena_size: float = SCENE_ARENA_SIZE, physics_dt: float | None = None,
            quadrotor_xml: str | os.PathLike = quadrotor.QUADROTOR_XML,
            scene_xml: str | os.PathLike = quadrotor.SCENE_XML, actuators: bool = True) -> mjcf.RootElement:
    """The arena with `n_robots` quadrotors named robot_0/ ... robot_{N-1}/.

    Each robot's free joint moves from its own body to its attachment frame (a free joint must
    sit on a child of the world); the frame is the robot's root body, and the robot's body sits
    at the frame's origin, so qpos of the free joint is the robot's CoM pose. The robot's
    keyframes are dropped: they would not follow the frame, initial states are set in code.
    actuators=False drops the robots' actuators too (the rotors layout's forces are then written to
    qfrc_applied by the Arena: flight/world/forces.py).
    """
    arena = load_arena(arena_size, scene_xml=scene_xml)
    if physics_dt is not None:
        arena.option.timestep = physics_dt
    for i in range(n_robots):
        robot = load_mjcf(quadrotor_xml)
        robot.model = robot_prefix(i)[:-1]
        body = free_body(robot, quadrotor_xml)
        add_missing_imu(robot, body)
        body.pos = [0.0, 0.0, 0.0]
        for joint in body.find_all("joint", immediate_children_only=True):  # includes <freejoint>
            joint.remove()
        for key in robot.find_all("key"):
            key.remove()
        if not actuators:
            for actuator in list(robot.actuator.all_children()):
                actuator.remove()
        # the world's <option> is the arena's (its timestep, integrator); a robot file's own (Menagerie's
        # cf2.xml sets RK4 and air density) would conflict with it in the composed model
        robot.option.set_attributes(**{name: None for name in robot.option.get_attributes()})
        for child in list(robot.option.all_children()):
            child.remove()
        arena.attach(robot).add("freejoint")
    return arena
