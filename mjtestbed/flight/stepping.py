"""The physics fleet's per-physics-step loop for all N robots, compiled: one call per control period.

Per physics step the fleet runs every robot's inner rate loop, the controller's motor model, the
radio latency, the rotors' gains, the clip, the gusts, the rotors' forces into qfrc_applied and their
lag (flight/world/forces.py), one MuJoCo step, and the IMU
read-out (flight/physics.py, `PhysicsFleet._steps_python`, says what each is). In Python that is
some 20 numpy calls and a MuJoCo call per step, each costing microseconds on arrays of N x 4; here
the whole control period is one numba call that calls MuJoCo's C `mj_step` itself (through the
symbol of the libmujoco the `mujoco` package loaded: the same library, the same mjModel / mjData),
so a physics step costs about one `mj_step`.

The arithmetic is the Python loop's, operation for operation (the rate loop is controllers/kernels.py's
`rate_loop_row`, which the Python loop runs too), so both give the same bits: tests/test_stepping.py
flies both side by side. The fleet takes the Python loop where this one does not apply: a robot on
the SE(3) fallback (Python `actuate`), controllers other than the NMPC, a wrench-actuated model (its
virtual-rotor lag lives in `Arena.step`), or no libmujoco to bind.

One difference in failure: MuJoCo's fatal errors (`mju_error`, e.g. an mjData arena too small for
the model) raise a Python exception from `mujoco.mj_step`; called from compiled code they abort the
process. A model that steps once steps every time (its sizes do not change in flight), so the
fleet's first physics step of a run goes through `mujoco.mj_step` (`Arena.step`).

Compiled on first use and cached (`cache=True`); numba and llvmlite are imported only with this module.
"""

from __future__ import annotations

import glob
import os

import mujoco
import numba
import numpy as np
from llvmlite import binding
from numba import types

from mjtestbed.controllers.kernels import rate_loop_row
from mjtestbed.flight.world.forces import advance_rotors, fleet_forces


def _libmujoco() -> str | None:
    """The shared library the `mujoco` package loaded (its own copy, beside its extension modules)."""
    folder = os.path.dirname(mujoco.__file__)
    found = sorted(glob.glob(os.path.join(folder, f"libmujoco.so.{mujoco.__version__}"))
                   + glob.glob(os.path.join(folder, "libmujoco*.dylib")) + glob.glob(os.path.join(folder, "mujoco.dll")))
    return found[0] if found else None


LIBRARY = _libmujoco()
if LIBRARY is not None:
    binding.load_library_permanently(LIBRARY)  # the same file the package loaded: the same handle, no second copy
AVAILABLE = LIBRARY is not None
_mj_step = types.ExternalFunction("mj_step", types.void(types.voidptr, types.voidptr))


@numba.njit(cache=True)
def _rotate_into_body(q, v, out):
    """out = R(q)^T v for a body -> world quaternion q (4,): v + w t + u x t, t = 2 u x v, u = -q_vec
    (the arithmetic of arena._rotate_into_body, in its order)."""
    ux, uy, uz = -q[1], -q[2], -q[3]
    tx = 2.0 * (uy * v[2] - uz * v[1])
    ty = 2.0 * (uz * v[0] - ux * v[2])
    tz = 2.0 * (ux * v[1] - uy * v[0])
    out[0] = v[0] + q[0] * tx + (uy * tz - uz * ty)
    out[1] = v[1] + q[0] * ty + (uz * tx - ux * tz)
    out[2] = v[2] + q[0] * tz + (ux * ty - uy * tx)


@numba.njit(cache=True)
def fly_steps(model, data, steps, estimated, qpos, qvel, qfrc_applied, sensordata,
              rotors, rotor_commands, air, lag, rotor_pos, yaw, drag, imu_pos, implicit, weight,
              pos_idx, quat_idx, rate_idx, dof_idx, imu_idx,
              setpoints, hover, inertia_gains, gyroscopic, inverse, lo, hi, lag_compensation, rotor_min, rotor_max,
              rates, produced, alpha, ring, ring_at, gains, rate_offsets, imu_batch, rates_batch,
              step, every, fix_steps, fix_positions, fix_quaternions,
              windy, gust, gust_a, gust_b, gust_draws, wind_mean, non_finite):
    """`steps` physics steps of N robots; returns (step, ring_at, fixes taken).

    model, data: the mjModel / mjData addresses. qpos ... sensordata: numpy views of mjData's arrays;
    the *_idx arrays index them per robot (rows of N). The arena's rotors (flight/world/forces.py): their
    thrusts (N, 4, the lag's state, moved on after each step by `lag`), commands (N, 4) and body-frame
    air velocities (N, 3), updated here; rotor_pos ... weight the constants of `forces.robot_forces`,
    which writes each robot's generalized force to qfrc_applied before every step. Rate loop: setpoints
    (N, 4) held over the period, hover (N,) thrust replacing a non-finite command (counted in non_finite
    (N,)), the loop's constants (`BodyRateLoop.kernel_constants`); rotor_min / rotor_max clip the commands.

    estimated: the rate loop flies on `rates` (N, 3) and `produced` (N, 4), the estimate's (updated
    here: the gyro less its bias, and the motor model's thrusts with gain `alpha`); commands go through
    the radio FIFO `ring` (delay + 1, N, 4) at index ring_at and are scaled by `gains` (N, 4); each
    step's IMU sample goes to imu_batch[k] (gyro at the step's start, specific force), the rates
    flown on to rates_batch[k]; every `every`-th step (counting from `step`) the true pose is
    recorded for the motion capture (fix_steps, fix_positions, fix_quaternions). Otherwise the rate
    loop reads the true rates and rotor thrusts and commands MuJoCo directly.

    windy: each robot's air velocity in its body frame goes to `air` before every step, the gusts
    advanced first (g <- a g + b xi, xi = gust_draws[k]; no draws: a steady wind).
    """
    n = setpoints.shape[0]
    delay = ring.shape[0] - 1
    commands = np.empty((n, 4))
    wrench = np.empty(4)  # the rate loop's scratch
    state_rates = np.empty(3)
    wind = np.empty(3)
    fixes = 0
    for k in range(steps):
        for r in range(n):
            if estimated:
                rate_loop_row(setpoints[r], rates[r], produced[r], inertia_gains, gyroscopic, inverse, lo, hi,
                              lag_compensation, commands[r], wrench)
            else:
                for i in range(3):
                    state_rates[i] = qvel[rate_idx[r, i]]
                rate_loop_row(setpoints[r], state_rates, rotors[r], inertia_gains, gyroscopic, inverse, lo, hi,
                              lag_compensation, commands[r], wrench)
            if not (np.isfinite(commands[r, 0]) and np.isfinite(commands[r, 1]) and np.isfinite(commands[r, 2])
                    and np.isfinite(commands[r, 3])):
                commands[r, :] = hover[r]
                non_finite[r] += 1
        if estimated:
            for r in range(n):
                for i in range(4):
                    produced[r, i] += (commands[r, i] - produced[r, i]) * alpha
            sent = commands
            if delay > 0:
                ring[ring_at] = commands
                ring_at = (ring_at + 1) % (delay + 1)
                sent = ring[ring_at]  # the oldest: written `delay` steps ago
            for r in range(n):
                for i in range(4):
                    rotor_commands[r, i] = min(max(sent[r, i] * gains[r, i], rotor_min), rotor_max)
        else:
            for r in range(n):
                for i in range(4):
                    rotor_commands[r, i] = min(max(commands[r, i], rotor_min), rotor_max)
        if windy:
            for r in range(n):
                for i in range(3):
                    if gust_draws.shape[0] > 0:
                        gust[r, i] = gust_a * gust[r, i] + gust_b * gust_draws[k, r, i]
                    wind[i] = wind_mean[i] + gust[r, i]
                _rotate_into_body(qpos[quat_idx[r]], wind, air[r])
        fleet_forces(qpos, qvel, qfrc_applied, quat_idx, dof_idx, rotors, air, rotor_pos, yaw, drag, imu_pos, implicit,
                     weight)
        _mj_step(model, data)
        advance_rotors(rotors, rotor_commands, lag)
        if estimated:
            for r in range(n):
                for i in range(6):
                    imu_batch[k, r, i] = sensordata[imu_idx[r, i]]
                for i in range(3):
                    rates[r, i] = imu_batch[k, r, i] + rate_offsets[k, r, i]
                    rates_batch[k, r, i] = rates[r, i]
            step += 1
            if step % every == 0:
                fix_steps[fixes] = step
                for r in range(n):
                    for i in range(3):
                        fix_positions[fixes, r, i] = qpos[pos_idx[r, i]]
                    for i in range(4):
                        fix_quaternions[fixes, r, i] = qpos[quat_idx[r, i]]
                fixes += 1
    return step, ring_at, fixes


class ArenaSteps:
    """An arena's addresses and index arrays for `fly_steps`, read once (the arena's layout is fixed)."""

    def __init__(self, arena):
        m, d = arena.model, arena.data
        self.model, self.data = m._address, d._address
        self.arrays = (d.qpos, d.qvel, d.qfrc_applied, d.sensordata)
        # the arena's rotor state (arrays it owns, updated in place) and the forces' constants
        self.rotors = (arena._rotors, arena._rotor_commands, arena._air, float(arena._lag), *arena._force_constants)
        as_index = lambda a: np.ascontiguousarray(a, dtype=np.int64)  # noqa: E731
        self.pos_idx, self.quat_idx = as_index(arena._pos_idx), as_index(arena._quat_idx)
        self.rate_idx, self.dof_idx = as_index(arena._rate_idx), as_index(arena._dof_idx)
        gusts = arena._gusts
        self.windy = gusts is not None
        self.gusts = gusts
        self.rotor_limits = (float(arena.params.thrust_min), float(arena.params.thrust_max))

    @staticmethod
    def applies(arena) -> bool:
        """Whether `fly_steps` can fly this arena: the rotors layout (forces in qfrc_applied) and a libmujoco to call."""
        return AVAILABLE and arena.layout == "rotors"

    def wind(self, steps: int) -> tuple:
        """(windy, gust (N, 3), a, b, draws (steps or 0, N, 3), mean (3,)) for one call of `steps` steps."""
        if not self.windy:
            empty = np.zeros((0, 1, 3))
            return False, np.zeros((1, 3)), 0.0, 0.0, empty, np.zeros(3)
        gust, a, b, mean = self.gusts.advance_with()
        return True, gust, a, b, self.gusts.draws(steps), np.asarray(mean, dtype=float)
