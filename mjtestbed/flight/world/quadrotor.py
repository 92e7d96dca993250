"""The quadrotor model: file locations, element names and its physical constants.

`QuadrotorParams` is the single source of the physical constants used outside MuJoCo (the
controllers' models): it is read off a compiled `MjModel`, so the MJCF file stays the one place
where a constant is written down.
"""

from __future__ import annotations

import dataclasses
import functools
import pathlib

import mujoco
import numpy as np

from mjtestbed.errors import ModelError
from mjtestbed.flight.world.loading import compile_xml

ASSETS_DIR = pathlib.Path(__file__).resolve().parents[3] / "assets" / "quadrotor"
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


@dataclasses.dataclass(frozen=True, eq=False)
class QuadrotorParams:
    """Physical constants of one quadrotor, in SI units, read off a compiled MJCF model.

    Frames: body x forward, y left, z up; the body origin is the centre of mass and the body
    axes are its principal axes.

    Attributes:
        mass: total mass of the robot (all of its bodies), kg.
        inertia: (3,) principal moments of inertia about the CoM, kg m^2.
        rotor_positions: (4, 3) rotor sites (thrust application points) in the body frame, m.
        rotor_spin: (4,) +1/-1, the sign of rotor k's reaction torque: the yaw torque about body z
            is rotor_spin[k] * yaw_torque_coef * thrust_k. +1 is a rotor spinning clockwise seen from
            above (its angular velocity points along -z).
        yaw_torque_coef: reaction torque per newton of thrust, m.
        thrust_min: lowest thrust of one rotor, N.
        thrust_max: highest thrust of one rotor, N.
        motor_time_constant: first-order lag from commanded to produced thrust, s.
        linear_drag: (3,) body-frame linear drag coefficients, N/(m/s): the drag force along body
            axis i is -linear_drag[i] * (v_body[i] - w_body[i]), v the velocity of the CoM and w the
            wind, both expressed in the body frame.
        gravity: magnitude of gravitational acceleration, m/s^2.
    """

    mass: float
    inertia: np.ndarray
    rotor_positions: np.ndarray
    rotor_spin: np.ndarray
    yaw_torque_coef: float
    thrust_min: float
    thrust_max: float
    motor_time_constant: float
    linear_drag: np.ndarray
    gravity: float

    @classmethod
    def from_model(cls, model: mujoco.MjModel, *, prefix: str = "") -> "QuadrotorParams":
        """Reads the constants of the robot whose element names start with `prefix`.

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

        return cls(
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

    @classmethod
    def default(cls) -> "QuadrotorParams":
        """The constants of `QUADROTOR_XML` (compiled once per process)."""
        return _default_params()

    @property
    def hover_thrust(self) -> float:
        """Thrust per rotor that balances gravity, m g / 4, N."""
        return self.mass * self.gravity / 4.0

    @property
    def arm_length(self) -> float:
        """Distance from the CoM to a rotor axis in the body xy plane, m."""
        return float(np.mean(np.linalg.norm(self.rotor_positions[:, :2], axis=1)))

    def allocation_matrix(self) -> np.ndarray:
        """(4, 4) matrix A with [T, tau_x, tau_y, tau_z] = A @ thrusts (N, N m), body frame.

        Row 0 is the collective thrust along body z; rows 1-2 are r_k x (0, 0, f_k) (roll torque
        y_k f_k, pitch torque -x_k f_k); row 3 the rotors' reaction torques.
        """
        x, y = self.rotor_positions[:, 0], self.rotor_positions[:, 1]
        return np.stack([np.ones(4), y, -x, self.rotor_spin * self.yaw_torque_coef])


@functools.lru_cache(maxsize=1)
def _default_params() -> QuadrotorParams:
    return QuadrotorParams.from_model(compile_xml(QUADROTOR_XML))
