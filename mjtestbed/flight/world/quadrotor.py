"""The quadrotor model: file locations, element names, and its physical constants read off the model.

`read_params` fills a `mjtestbed.controllers.params.QuadrotorParams` (the single source of the physical
constants used outside MuJoCo, by the controllers' models) from a compiled `MjModel`, so the MJCF
file stays the one place where a constant is written down.

Two layouts fly (the model contract, README "Other quadrotor models"):

- ``rotors`` (assets/quadrotor/quadrotor.xml): sites rotor1-4 on the free body, each with a thrust
  actuator thrust1-4 (filter dynamics: the motor lag; gear [0 0 1 0 0 +-k]: the yaw reaction torque),
  drag actuators drag_x/y/z and the site imu. The N-robot Arena reads these actuators' constants and
  flies them in code, as generalized forces in qfrc_applied (flight/world/forces.py), without actuators.
- ``wrench`` (MuJoCo Menagerie's bitcraze_crazyflie_2/cf2.xml): one site ``actuation`` at the CoM on
  the free body with a ``body_thrust`` actuator (gear [0 0 1 0 0 0]) and ``x_moment``, ``y_moment``,
  ``z_moment`` actuators (gear +-1 about one body axis). The controllers command four rotor thrusts;
  the arena maps them to the wrench through the allocation matrix of *virtual rotors* (the geometry,
  spin and yaw coefficient of quadrotor.xml's rotors, whose limits are body_thrust's range / 4). Such a
  model has no motor lag: the arena runs the virtual rotors' first-order lag in code with
  quadrotor.xml's time constant, so the controllers' model and RobotState.rotor_thrusts still hold.
  It has no drag actuators (no wind, drag 0) and may have no IMU: compose adds the site imu and the
  sensors body_gyro / body_linacc at the CoM when they are missing.
"""

from __future__ import annotations

import functools
import importlib.resources
import pathlib

import mujoco
import numpy as np

from mjtestbed.controllers.params import QuadrotorParams
from mjtestbed.errors import ModelError
from mjtestbed.flight.world.loading import compile_xml

# package data: the top-level assets/ folder, installed as mjtestbed.assets
ASSETS_DIR = pathlib.Path(str(importlib.resources.files("mjtestbed.assets"))) / "quadrotor"
QUADROTOR_XML = ASSETS_DIR / "quadrotor.xml"
SCENE_XML = ASSETS_DIR / "scene.xml"

# Element names inside quadrotor.xml (without any robot prefix).
BODY = "quadrotor"
IMU_SITE = "imu"
ROTOR_SITES = ("rotor1", "rotor2", "rotor3", "rotor4")
THRUST_ACTUATORS = ("thrust1", "thrust2", "thrust3", "thrust4")
# Drag actuators, one per body axis: ctrl is the air velocity along that axis (m/s).
DRAG_ACTUATORS = ("drag_x", "drag_y", "drag_z")
HOVER_KEY = "hover"
# The wrench layout (Menagerie's cf2.xml): collective thrust and the three body moments on one site
WRENCH_SITE = "actuation"
WRENCH_ACTUATORS = ("body_thrust", "x_moment", "y_moment", "z_moment")
IMU_SENSORS = (("gyro", "body_gyro"), ("accelerometer", "body_linacc"))

_FILTER_DYNTYPES = (int(mujoco.mjtDyn.mjDYN_FILTER), int(mujoco.mjtDyn.mjDYN_FILTEREXACT))


def _id(model: mujoco.MjModel, objtype: mujoco.mjtObj, name: str) -> int:
    i = mujoco.mj_name2id(model, objtype, name)
    if i < 0:
        kind = mujoco.mju_type2Str(objtype)
        raise ModelError(f"model has no {kind} named {name!r}")
    return i


def _frozen(a) -> np.ndarray:
    a = np.array(a, dtype=float)
    a.setflags(write=False)
    return a


def layout(model: mujoco.MjModel, *, prefix: str = "") -> str:
    """"rotors" or "wrench": which of the two layouts the robot `prefix` has (ModelError if neither)."""
    has = lambda name: mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, prefix + name) >= 0  # noqa: E731
    if has(THRUST_ACTUATORS[0]):
        return "rotors"
    if has(WRENCH_ACTUATORS[0]):
        return "wrench"
    raise ModelError(f"robot {prefix!r}: neither rotor sites {', '.join(ROTOR_SITES)} with actuators "
                     f"{', '.join(THRUST_ACTUATORS)} nor a wrench "
                     f"({', '.join(WRENCH_ACTUATORS)}) on a site {WRENCH_SITE!r}; see README 'Other quadrotor models'")


def body_name(model: mujoco.MjModel, *, prefix: str = "") -> str:
    """The robot's free body: the body of its rotor1 site (rotors) or of its actuation site (wrench)."""
    site = ROTOR_SITES[0] if layout(model, prefix=prefix) == "rotors" else WRENCH_SITE
    return model.body(int(model.site_bodyid[_id(model, mujoco.mjtObj.mjOBJ_SITE, prefix + site)])).name


def wrench_actuators(model: mujoco.MjModel, *, prefix: str = "") -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """A wrench robot's actuator ids (4,) for [T, tau_x, tau_y, tau_z], the sign of each gear (4,) (ctrl
    = sign * the wanted component) and their ctrlranges (4, 2); ModelError unless the layout holds."""
    site = _id(model, mujoco.mjtObj.mjOBJ_SITE, prefix + WRENCH_SITE)
    if not (np.allclose(model.site_pos[site], 0.0, atol=1e-9) and np.allclose(np.abs(model.site_quat[site]), [1, 0, 0, 0])):
        raise ModelError(f"site {prefix + WRENCH_SITE!r} must sit at the body origin (the CoM), with the body's axes")
    ids, signs = [], []
    for axis, name in zip((2, 3, 4, 5), WRENCH_ACTUATORS):
        a = _id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, prefix + name)
        gear = model.actuator_gear[a]
        others = np.delete(gear, axis)
        if (model.actuator_trntype[a] != int(mujoco.mjtTrn.mjTRN_SITE) or model.actuator_trnid[a, 0] != site
                or not np.allclose(others, 0.0) or abs(abs(gear[axis]) - 1.0) > 1e-9
                or model.actuator_dyntype[a] != int(mujoco.mjtDyn.mjDYN_NONE)
                or not np.allclose(model.actuator_gainprm[a, :1], 1.0) or model.actuator_biastype[a] != 0):
            raise ModelError(f"actuator {prefix + name!r}: must be a motor on site {prefix + WRENCH_SITE!r} with gear "
                             f"+-1 in entry {axis} only")
        if not model.actuator_ctrllimited[a]:
            raise ModelError(f"actuator {prefix + name!r}: needs a ctrlrange (the most it can give)")
        ids.append(a)
        signs.append(np.sign(gear[axis]))
    if signs[0] < 0:
        raise ModelError(f"actuator {prefix + WRENCH_ACTUATORS[0]!r}: gear must push along +z")
    return np.array(ids), np.array(signs), model.actuator_ctrlrange[ids].copy()


def _wrench_params(model: mujoco.MjModel, prefix: str, body: int) -> QuadrotorParams:
    """The wrench layout: the model's mass, inertia and thrust range on virtual rotors.

    The virtual rotors have quadrotor.xml's X geometry, spin and yaw coefficient, each limited to
    body_thrust's range / 4. The model's moment actuators must give at least what those rotors can
    command about hover (4 * arm * headroom about x and y, 4 * k * headroom about z; headroom = the
    smaller of thrust_max - hover and hover - thrust_min): a clip the controllers do not know of makes
    them fly on moments they do not get. Menagerie's cf2.xml as published (+-1e-5 N m, an angular
    acceleration of 0.4 rad/s^2) is refused so, naming the range it needs; shrinking the virtual arm to
    match such a range was tried and the controllers (tuned for a Crazyflie) still crashed.
    """
    _, _, ranges = wrench_actuators(model, prefix=prefix)
    rotors = default_params()
    low, high = ranges[0]
    mass, gravity = float(model.body_subtreemass[body]), float(np.linalg.norm(model.opt.gravity))
    hover = mass * gravity / 4.0
    if not (low >= 0 and high / 4.0 > hover):
        raise ModelError(f"actuator {prefix + WRENCH_ACTUATORS[0]!r}: ctrlrange [{low:g}, {high:g}] N cannot lift "
                         f"{mass:g} kg (needs at least [0, {4 * hover:.4g}])")
    headroom = 4.0 * min(high / 4.0 - hover, hover - low / 4.0)  # 4 delta: the most 4 rotors give about hover
    arm = float(np.max(np.abs(rotors.rotor_positions[:, :2])))
    needed = headroom * np.array([arm, arm, rotors.yaw_torque_coef])
    for name, (lo, hi), need in zip(WRENCH_ACTUATORS[1:], ranges[1:], needed):
        if min(-lo, hi) < need * (1 - 1e-9):
            raise ModelError(f"actuator {prefix + name!r}: ctrlrange [{lo:g}, {hi:g}] N m is less than the "
                             f"+-{need:.3g} N m the controllers' rotor model commands (widen it; see README "
                             f"'Other quadrotor models')")
    return QuadrotorParams(
        mass=mass,
        inertia=_frozen(model.body_inertia[body]),
        rotor_positions=rotors.rotor_positions,
        rotor_spin=rotors.rotor_spin,
        yaw_torque_coef=rotors.yaw_torque_coef,
        thrust_min=float(low) / 4.0,
        thrust_max=float(high) / 4.0,
        motor_time_constant=rotors.motor_time_constant,  # run in code by the arena (the model has no lag)
        linear_drag=_frozen(np.zeros(3)),
        gravity=gravity,
    )


def read_params(model: mujoco.MjModel, *, prefix: str = "") -> QuadrotorParams:
    """The constants of the robot whose element names start with `prefix`.

    Args:
        model: a compiled model holding the quadrotor, alone or attached (e.g. `robot_0/`).
        prefix: the robot's name prefix, e.g. "robot_3/"; "" for quadrotor.xml itself.

    Raises:
        ModelError: an element is missing or the model breaks an assumption the controllers
            rely on (CoM at the body origin, principal axes = body axes, filter motor dynamics,
            equal rotors).
    """
    name = body_name(model, prefix=prefix)
    body = _id(model, mujoco.mjtObj.mjOBJ_BODY, name)
    if not np.allclose(model.body_ipos[body], 0.0, atol=1e-9):
        raise ModelError(f"body {name!r}: the centre of mass must be at the body origin")
    if not np.allclose(np.abs(model.body_iquat[body]), [1, 0, 0, 0], atol=1e-9):
        raise ModelError(f"body {name!r}: the body axes must be the principal axes")
    if layout(model, prefix=prefix) == "wrench":
        return _wrench_params(model, prefix, body)

    sites = [_id(model, mujoco.mjtObj.mjOBJ_SITE, prefix + s) for s in ROTOR_SITES]
    for s in sites:
        if model.site_bodyid[s] != body:
            raise ModelError(f"site {model.site(s).name!r} is not on body {name!r}")
    acts = [_id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, prefix + a) for a in THRUST_ACTUATORS]
    for a, s in zip(acts, sites):
        name = model.actuator(a).name
        if model.actuator_trntype[a] != int(mujoco.mjtTrn.mjTRN_SITE) or model.actuator_trnid[a, 0] != s:
            raise ModelError(f"actuator {name!r} must act on site {model.site(s).name!r}")
        if model.actuator_dyntype[a] not in _FILTER_DYNTYPES:
            raise ModelError(f"actuator {name!r}: dyntype must be filter or filterexact")
        if not np.allclose(model.actuator_gear[a, :5], [0, 0, 1, 0, 0]):
            raise ModelError(f"actuator {name!r}: gear must be [0 0 1 0 0 +-k]")

    yaw = model.actuator_gear[acts, 5]
    taus = model.actuator_dynprm[acts, 0]
    ranges = model.actuator_ctrlrange[acts]
    if not (np.allclose(np.abs(yaw), abs(yaw[0])) and np.allclose(taus, taus[0])
            and np.allclose(ranges, ranges[0])):
        raise ModelError(f"robot {prefix!r}: the four rotors must share k, tau and ctrlrange")
    if not np.all(model.actuator_ctrllimited[acts]):
        raise ModelError(f"robot {prefix!r}: rotor actuators need a ctrlrange (thrust limits)")

    drag = []
    for axis, name in enumerate(DRAG_ACTUATORS):
        a = _id(model, mujoco.mjtObj.mjOBJ_ACTUATOR, prefix + name)
        gear = np.zeros(6)
        gear[axis] = 1.0
        b = model.actuator_gainprm[a, 0]
        if (model.actuator_trnid[a, 0] != _id(model, mujoco.mjtObj.mjOBJ_SITE, prefix + IMU_SITE)
            or not np.allclose(model.actuator_gear[a], gear)
            or not np.isclose(model.actuator_biasprm[a, 2], -b)):
            raise ModelError(f"actuator {prefix + name!r}: must be gain b, bias -b*velocity on "
                             f"site {prefix + IMU_SITE!r} along body axis {axis}")
        drag.append(b)

    return QuadrotorParams(
        mass=float(model.body_subtreemass[body]),
        inertia=_frozen(model.body_inertia[body]),
        rotor_positions=_frozen(model.site_pos[sites]),
        rotor_spin=_frozen(np.sign(yaw)),
        yaw_torque_coef=float(abs(yaw[0])),
        thrust_min=float(ranges[0, 0]),
        thrust_max=float(ranges[0, 1]),
        motor_time_constant=float(taus[0]),
        linear_drag=_frozen(drag),
        gravity=float(np.linalg.norm(model.opt.gravity)),
    )


@functools.lru_cache(maxsize=1)
def default_params() -> QuadrotorParams:
    """The constants of `QUADROTOR_XML` (compiled once per process)."""
    return read_params(compile_xml(QUADROTOR_XML))
