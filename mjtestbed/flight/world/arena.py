"""N quadrotors flying in one MuJoCo world: reset, rotor commands, stepping, state read-out.

Conventions: the planner's unit square Q = [0,1]^2 maps to the floor square [0, s] x [0, s] m
(s = `arena_size`, default 2 m, so world (x, y) = s * q); z is up, the floor is z = 0.
Robot r's elements are named `robot_r/...`; `QuadrotorParams` describes each of them.
"""

from __future__ import annotations

import mujoco
import numba
import numpy as np

from mjtestbed.controllers.state import FleetState, RobotState
from mjtestbed.errors import ModelError
from mjtestbed.flight.world import forces, quadrotor
from mjtestbed.flight.world.compose import compose, robot_prefix
from mjtestbed.flight.world.loading import compile_mjcf, compile_xml
from mjtestbed.flight.world.wind import Gusts, WindParams

DEFAULT_ALTITUDE = 1.0  # m
# Warnings after which MuJoCo has reset mjData to qpos0: the flight is lost for every robot. Their
# counters only ever grow until `reset` (mj_resetData) clears them.
_DIVERGED = [int(mujoco.mjtWarning.mjWARN_BADQPOS), int(mujoco.mjtWarning.mjWARN_BADQVEL),
             int(mujoco.mjtWarning.mjWARN_BADQACC)]


def _yaw_quaternions(yaws: np.ndarray) -> np.ndarray:
    """(N, 4) w, x, y, z quaternions of rotations by `yaws` (N,) rad about world z."""
    half = 0.5 * yaws
    return np.stack([np.cos(half), np.zeros_like(half), np.zeros_like(half), np.sin(half)], axis=1)


def default_positions(n_robots: int, arena_size: float, altitude: float = DEFAULT_ALTITUDE) -> np.ndarray:
    """(N, 3) start positions: evenly on a circle of radius 0.3 s around the arena centre, m."""
    centre = np.array([arena_size / 2, arena_size / 2])
    if n_robots == 1:
        xy = centre[None]
    else:
        angles = 2 * np.pi * np.arange(n_robots) / n_robots
        xy = centre + 0.3 * arena_size * np.stack([np.cos(angles), np.sin(angles)], axis=1)
    return np.column_stack([xy, np.full(n_robots, altitude)])


class Arena:
    """N Crazyflie-class quadrotors composed into the arena of scene.xml.

    The rotor commands set with `apply_rotor_thrusts` hold until the next call; `step` advances
    the physics. Drag (and wind, through the drag) is part of the model: see quadrotor.xml.

    The rotors layout (quadrotor.xml) flies without MuJoCo actuators: the composed world has none, and
    each step the rotors' thrusts, yaw reaction torques and drag, with the constants of the robot file's
    actuators, are written to qfrc_applied (flight/world/forces.py: MuJoCo's site transmissions cost
    O(N^2) per step). The motor lag runs in code as MuJoCo's filterexact did: `rotor_thrusts()` are the
    thrusts now produced (the old `act`), `rotor_commands()` the commands (the old `ctrl`).
    """

    def __init__(self, n_robots: int, *, physics_dt: float = 0.002,
                 initial_positions: np.ndarray | None = None,
                 initial_yaws: np.ndarray | None = None,
                 wind: WindParams | None = None,
                 rng: np.random.Generator | None = None,
                 arena_size: float = 2.0,
                 model_xml=quadrotor.QUADROTOR_XML):
        """Builds the world and resets it to hover at the initial states.

        Args:
            n_robots: number of quadrotors, >= 1.
            physics_dt: physics time step, s.
            initial_positions: (N, 3) start CoM positions in the world frame, m; default: a circle of
                radius 0.3 arena_size around the arena centre at 1 m altitude.
            initial_yaws: (N,) start headings about world z, rad; default 0.
            wind: optional wind; None is still air.
            rng: the source of the gusts' randomness; default `np.random.default_rng(0)`, so an
                Arena is deterministic unless given another generator.
            arena_size: side of the square arena, m; floor and cameras are scaled to it.
            model_xml: the quadrotor MJCF (quadrotor.xml, or another of the model contract's layouts).

        Raises:
            ValueError: an argument has the wrong shape or value (the message names it).
            ModelError: the MJCF files are missing or malformed.
        """
        if isinstance(n_robots, bool) or not isinstance(n_robots, (int, np.integer)) or n_robots < 1:
            raise ValueError(f"n_robots: expected an integer >= 1, got {n_robots!r}")
        if not (np.isfinite(physics_dt) and physics_dt > 0):
            raise ValueError(f"physics_dt: expected a time step > 0 (s), got {physics_dt!r}")
        if not (np.isfinite(arena_size) and arena_size > 0):
            raise ValueError(f"arena_size: expected a length > 0 (m), got {arena_size!r}")
        self.n_robots = int(n_robots)
        self.arena_size = float(arena_size)

        if initial_positions is None:
            initial_positions = default_positions(self.n_robots, self.arena_size)
        self._initial_positions = self._checked(initial_positions, (self.n_robots, 3), "initial_positions")
        if initial_yaws is None:
            initial_yaws = np.zeros(self.n_robots)
        self._initial_yaws = self._checked(initial_yaws, (self.n_robots,), "initial_yaws")

        try:  # the robot file alone: its layout and, for the rotors, the constants of its actuators
            robot = compile_xml(model_xml)
            self.layout = quadrotor.layout(robot)
            self._forces = forces.RotorForces(robot, float(physics_dt)) if self.layout == "rotors" else None
        except ModelError as error:  # name the file the user gave
            raise ModelError(error if str(model_xml) in str(error) else f"{model_xml}: {error}") from None
        root = compose(self.n_robots, arena_size=self.arena_size, physics_dt=float(physics_dt),
                       quadrotor_xml=model_xml, actuators=self._forces is None)
        self.model = compile_mjcf(root, origin=f"{quadrotor.SCENE_XML} + {self.n_robots} x {model_xml}")
        self.data = mujoco.MjData(self.model)
        self._warnings = self.data.warning.number  # a live view of MuJoCo's warning counts (crashed reads it)

        try:
            if self._forces is not None:  # all robots are the same model: one params.
                self.params = self._forces.params
            else:
                self.params = quadrotor.read_params(self.model, prefix=robot_prefix(0))
                for r in range(1, self.n_robots):
                    quadrotor.read_params(self.model, prefix=robot_prefix(r))
            self._index_robots()
        except ModelError as error:  # name the file the user gave
            raise ModelError(f"{model_xml}: {error}") from None

        if self.layout == "wrench" and wind is not None:
            raise ModelError(f"{model_xml}: a wrench-actuated model has no drag actuators, so it cannot fly in wind")
        self.wind = wind
        self._rng = rng if rng is not None else np.random.default_rng(0)
        self._gusts = (Gusts(wind, self.n_robots, self.model.opt.timestep, self._rng)
                       if wind is not None else None)
        self.reset()

    @staticmethod
    def _checked(value, shape: tuple[int, ...], name: str) -> np.ndarray:
        array = np.array(value, dtype=float)
        if array.shape != shape or not np.all(np.isfinite(array)):
            raise ValueError(f"{name}: expected finite numbers of shape {shape}, got shape {array.shape}")
        return array

    def _index_robots(self) -> None:
        """Caches each robot's addresses in qpos, qvel (and a wrench model's ctrl), arrays indexed [robot, k].

        Both layouts hold the rotors' thrusts in `_rotors` (N, 4) and their commands in `_rotor_commands`,
        lagged in code at every step. The rotors layout's reach MuJoCo through qfrc_applied (with the drag
        of the body-frame air velocity `_air`, N x 3); a wrench model (quadrotor.layout) has no rotor
        actuators: its virtual rotors reach MuJoCo as the wrench A @ thrusts.
        """
        m = self.model
        name2id = lambda t, n: mujoco.mj_name2id(m, t, n)  # noqa: E731
        joints = [name2id(mujoco.mjtObj.mjOBJ_JOINT, robot_prefix(r)) for r in range(self.n_robots)]
        qpos = m.jnt_qposadr[joints]
        qvel = m.jnt_dofadr[joints]
        self._pos_idx = qpos[:, None] + np.arange(3)
        self._quat_idx = qpos[:, None] + np.arange(3, 7)
        self._vel_idx = qvel[:, None] + np.arange(3)
        self._rate_idx = qvel[:, None] + np.arange(3, 6)
        self._dof_idx = qvel[:, None] + np.arange(6)
        self._rotors = np.zeros((self.n_robots, 4))  # the rotors' thrusts (after the lag), N
        self._rotor_commands = np.zeros((self.n_robots, 4))
        if self.layout == "rotors":
            self._air = np.zeros((self.n_robots, 3))  # each robot's air velocity in its body frame, m/s
            self._lag = self._forces.lag
            self._force_constants = self._forces.constants()
            body = lambda r: int(m.site_bodyid[name2id(mujoco.mjtObj.mjOBJ_SITE,  # noqa: E731
                                                       robot_prefix(r) + quadrotor.ROTOR_SITES[0])])
        else:
            wrenches = [quadrotor.wrench_actuators(m, prefix=robot_prefix(r)) for r in range(self.n_robots)]
            self._wrench_idx = np.array([ids for ids, _, _ in wrenches])  # (N, 4)
            self._wrench_sign = np.array([signs for _, signs, _ in wrenches])
            self._wrench_range = np.array([ranges for _, _, ranges in wrenches])  # (N, 4, 2)
            self._allocation = self.params.allocation_matrix()
            self._lag = 1.0 - np.exp(-m.opt.timestep / self.params.motor_time_constant)  # filterexact, per step
            body = lambda r: name2id(mujoco.mjtObj.mjOBJ_BODY, quadrotor.body_name(m, prefix=robot_prefix(r)))  # noqa: E731
        self._body_ids = np.array([body(r) for r in range(self.n_robots)])

    @property
    def time(self) -> float:
        """Simulated time since the last reset, s."""
        return float(self.data.time)

    @property
    def physics_dt(self) -> float:
        return float(self.model.opt.timestep)

    # -- Commands and stepping ---------------------------------------------------------------

    def reset(self) -> None:
        """Back to the initial poses at rest, every rotor commanding and producing hover thrust.

        Gusts are drawn afresh from their stationary distribution with the arena's generator,
        which is not rewound: a second run after `reset` sees other gusts than the first.
        """
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[self._pos_idx] = self._initial_positions
        self.data.qpos[self._quat_idx] = _yaw_quaternions(self._initial_yaws)
        self._rotors[:], self._rotor_commands[:] = self.params.hover_thrust, self.params.hover_thrust  # spun up
        if self._gusts is not None:
            self._gusts.reset()
        self._set_air_velocity()
        self._set_forces()
        mujoco.mj_forward(self.model, self.data)

    def apply_rotor_thrusts(self, thrusts: np.ndarray) -> None:
        """Sets the rotor thrust commands, N.

        Args:
            thrusts: (N, 4) commanded thrust of each robot's rotors 1-4, N; clipped to
                [thrust_min, thrust_max].
        """
        thrusts = np.asarray(thrusts, dtype=float)
        if thrusts.shape != (self.n_robots, 4):
            raise ValueError(f"thrusts: expected shape ({self.n_robots}, 4), got {thrusts.shape}")
        if not np.isfinite(thrusts).all():
            raise ValueError("thrusts: expected finite numbers, got NaN or inf")
        self.apply_checked_rotor_thrusts(thrusts)

    def apply_checked_rotor_thrusts(self, thrusts: np.ndarray) -> None:
        """`apply_rotor_thrusts` for a caller whose commands are already a finite float (N, 4) array
        (the physics fleet: its controllers never command NaN); this runs at the physics rate."""
        # (np.clip costs twice as much on arrays this small)
        self._rotor_commands[:] = np.minimum(np.maximum(thrusts, self.params.thrust_min), self.params.thrust_max)

    def _set_forces(self) -> None:
        """What MuJoCo gets from the rotors now: qfrc_applied (rotors layout: forces.fleet_forces) or the
        wrench actuators' ctrl."""
        if self.layout == "rotors":
            d = self.data
            forces.fleet_forces(d.qpos, d.qvel, d.qfrc_applied, self._quat_idx, self._dof_idx, self._rotors,
                                self._air, *self._force_constants)
        else:
            self._set_wrench()

    def _set_wrench(self) -> None:
        """A wrench model's ctrl: the virtual rotors' wrench A @ thrusts, in each actuator's gear sign,
        clipped to its ctrlrange (a model's moment range may be far smaller than four rotors give)."""
        wrench = self._rotors @ self._allocation.T * self._wrench_sign  # (N, 4): T, tau_x, tau_y, tau_z
        self.data.ctrl[self._wrench_idx] = np.minimum(np.maximum(wrench, self._wrench_range[..., 0]),
                                                      self._wrench_range[..., 1])

    def step(self, n_steps: int = 1) -> None:
        """Advances the physics by `n_steps` time steps of `physics_dt`."""
        if isinstance(n_steps, bool) or not isinstance(n_steps, (int, np.integer)) or n_steps < 1:
            raise ValueError(f"n_steps: expected an integer >= 1, got {n_steps!r}")
        # the lag in code: the force from the thrusts at the step's start, then the thrusts move on (filterexact)
        for _ in range(n_steps):
            if self._gusts is not None:  # the body-frame air velocity changes as the robots turn.
                self._gusts.advance()
                self._set_air_velocity()
            self._set_forces()
            mujoco.mj_step(self.model, self.data)
            forces.advance_rotors(self._rotors, self._rotor_commands, self._lag)

    def _set_air_velocity(self) -> None:
        """Each robot's air velocity in its body frame, for its drag (`_air`; zero in still air)."""
        if self._gusts is None:
            return
        wind = self._gusts.velocities()  # (N, 3) world frame
        self._air[:] = _rotate_into_body(self.data.qpos[self._quat_idx], wind)

    # -- Read-out ----------------------------------------------------------------------------

    def positions(self) -> np.ndarray:
        """(N, 3) CoM positions in the world frame, m."""
        return self.data.qpos[self._pos_idx]

    def quaternions(self) -> np.ndarray:
        """(N, 4) body orientations w, x, y, z (body -> world)."""
        return self.data.qpos[self._quat_idx]

    def state(self, robot: int) -> RobotState:
        """The state of robot `robot` (0-based)."""
        if not 0 <= robot < self.n_robots:
            raise ValueError(f"robot: expected 0 <= robot < {self.n_robots}, got {robot!r}")
        d = self.data
        return RobotState(
            position=d.qpos[self._pos_idx[robot]].copy(),
            velocity=d.qvel[self._vel_idx[robot]].copy(),
            quaternion=d.qpos[self._quat_idx[robot]].copy(),
            body_rates=d.qvel[self._rate_idx[robot]].copy(),
            rotor_thrusts=self._rotors[robot].copy(),
        )

    def states(self) -> list[RobotState]:
        return [self.state(r) for r in range(self.n_robots)]

    def fleet_state(self) -> FleetState:
        """Every robot's state at once (copies), for what runs per physics step."""
        d = self.data
        return FleetState(d.qpos[self._pos_idx], d.qvel[self._vel_idx], d.qpos[self._quat_idx],
                          d.qvel[self._rate_idx], self.rotor_thrusts())

    def rotor_thrusts(self) -> np.ndarray:
        """(N, 4) the thrust each rotor produces now (after the motor lag), N (a copy)."""
        return self._rotors.copy()

    def rotor_commands(self) -> np.ndarray:
        """(N, 4) the rotors' commanded thrusts, after the clip to [thrust_min, thrust_max], N (a copy)."""
        return self._rotor_commands.copy()

    def crashed(self) -> np.ndarray:
        """(N,) bool: robot r has a non-finite state, is upside down, or touches anything.

        "Touches" is any contact of its body with the floor or another robot. The flags are for
        the current state, except that after MuJoCo had to reset a diverged simulation (a NaN/inf
        position, velocity or acceleration) every robot counts as crashed until `reset`.
        """
        d = self.data
        warnings = self._warnings.tolist()  # plain ints: ~0.5 us, where the fancy index and any() took 3
        if any(warnings[w] for w in _DIVERGED):  # MuJoCo found a NaN/inf state and reset the simulation
            return np.ones(self.n_robots, dtype=bool)
        crashed = np.empty(self.n_robots, dtype=bool)
        _state_faults(d.qpos, d.qvel, self._pos_idx, self._quat_idx, self._vel_idx, crashed)
        if d.ncon:
            bodies = self.model.geom_bodyid[d.contact.geom[: d.ncon]].ravel()
            crashed |= np.isin(self._body_ids, bodies)
        return crashed


@numba.njit(cache=True)
def _state_faults(qpos, qvel, pos_idx, quat_idx, vel_idx, out):  # pragma: no cover (compiled)
    """out (N,) bool: robot r's position, quaternion or velocity (qpos / qvel at its index rows) is not
    finite, or it is upside down: its body z axis points down, R[2, 2] = 1 - 2 (x^2 + y^2) < 0 for its
    quaternion (w, x, y, z). Compiled: Arena.crashed runs every control period and these were ~15 numpy
    calls on a few elements each (tests/test_world.py holds it to that numpy formulation)."""
    for r in range(len(out)):
        finite = True
        for k in range(pos_idx.shape[1]):
            finite = finite and np.isfinite(qpos[pos_idx[r, k]])
        for k in range(quat_idx.shape[1]):
            finite = finite and np.isfinite(qpos[quat_idx[r, k]])
        for k in range(vel_idx.shape[1]):
            finite = finite and np.isfinite(qvel[vel_idx[r, k]])
        x, y = qpos[quat_idx[r, 1]], qpos[quat_idx[r, 2]]
        out[r] = not finite or 1 - 2 * (x * x + y * y) < 0


def _rotate_into_body(quats: np.ndarray, vectors: np.ndarray) -> np.ndarray:
    """(N, 3) R_r^T v_r for body->world quaternions `quats` (N, 4) and world `vectors` (N, 3)."""
    # v' = v + w t + u x t with t = 2 u x v, u = -q_vec (the inverse rotation).
    w, u = quats[:, :1], -quats[:, 1:]
    t = 2.0 * _cross(u, vectors)
    return vectors + w * t + _cross(u, t)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Row-wise a x b for (N, 3) arrays; np.cross costs ~50x more on arrays this small."""
    return np.column_stack([a[:, 1] * b[:, 2] - a[:, 2] * b[:, 1],
                            a[:, 2] * b[:, 0] - a[:, 0] * b[:, 2],
                            a[:, 0] * b[:, 1] - a[:, 1] * b[:, 0]])
