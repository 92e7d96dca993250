"""The quadrotor model: file locations, element names, and its physical constants read off the model.

`read_params` fills a `mjtestbed.controllers.params.QuadrotorParams` (the single source of the physical
constants used outside MuJoCo, by the controllers' models) from a compiled `MjModel`, so the MJCF
file stays the one place where a constant is written down.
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
    body = _id(model, mujoco.mjtObj.mjOBJ_BODY, prefix + BODY)
    if not np.allclose(model.body_ipos[body], 0.0, atol=1e-9):
        raise ModelError(f"body {prefix + BODY!r}: the centre of mass must be at the body origin")
    if not np.allclose(np.abs(model.body_iquat[body]), [1, 0, 0, 0], atol=1e-9):
        raise ModelError(f"body {prefix + BODY!r}: the body axes must be the principal axes")

    sites = [_id(model, mujoco.mjtObj.mjOBJ_SITE, prefix + s) for s in ROTOR_SITES]
    for s in sites:
        if model.site_bodyid[s] != body:
            raise ModelError(f"site {model.site(s).name!r} is not on body {prefix + BODY!r}")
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
