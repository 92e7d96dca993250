"""Nonlinear MPC (casadi, multiple shooting, RK4) on the collective-thrust + body-rate model.

Model (controllers/model.py): state (p, v, q) (10,), input (T, omega) (4,). Every `control_dt` the
controller solves, from the measured state, over `horizon` intervals of `dt` seconds:

    min  sum_k |p_k - p_ref|^2_Qp + |v_k - v_ref|^2_Qv + |vec(q_ref^* q_k)|^2_Qq
                + (T_k - T_ref)^2 w_T + |omega_k|^2_Qw      + terminal_factor * (the state terms at N)
    s.t. RK4 dynamics, T in [4 thrust_min, 4 thrust_max * thrust_headroom], |omega_i| <= rate_max_i

and flies the first input: the collective thrust and body rates go to the inner rate loop
(controllers/inner.py), which runs in `actuate` at the physics rate. T_ref and q_ref come from the
reference acceleration by differential flatness (hover attitude at the reference yaw when there is
no acceleration). The headroom below 4 thrust_max is left to the rate loop's torques.

Warm start: the previous solution shifted by `control_dt` (interpolated when `dt` differs), its last
stage held. Corners of a polyline path: the reference over the horizon already turns the corner, so
the optimiser starts turning before it (a preview the SE(3) baseline does not have); the velocity
jump costs only through the modest velocity weight, and no acceleration impulse is fed forward.

Failures (SolverStatus not ok, or any non-finite number): the controller flies the shifted previous
plan for at most `fallback_plan_steps` control periods, then hands over to the SE(3) controller until
a solve succeeds again; each case is counted in `stats`, and `actuate` never returns NaN.
"""

from __future__ import annotations

import collections
import functools
from collections.abc import Sequence
from dataclasses import asdict, dataclass

import casadi as ca
import numpy as np
from mjtestbed.controllers.base import (
    ControllerCounts,
    ControllerStats,
    FleetReference,
    SolverStatus,
    TrackingReference,
    as_triple,
    check_rates,
)
from mjtestbed.controllers.fleet_rti import fleet_of
from mjtestbed.controllers.geometric import SE3Config, SE3Controller
from mjtestbed.controllers.hpipm import STATUS
from mjtestbed.controllers.inner import BodyRateLoop
from mjtestbed.controllers.mixer import Mixer
from mjtestbed.controllers.model import NU, NX, continuous_dynamics, discrete_step
from mjtestbed.controllers.ocp import (
    _NO_MULTIPLIERS,
    SOLVERS,
    MultipleShootingOCP,
    OcpProblem,
    OcpSolution,
    rti_outcome,
)
from mjtestbed.controllers.state import FleetState, RobotState

__all__ = ["NMPCConfig", "NMPCController", "build_problem", "stage_references"]

NY = 14  # per-stage reference: p (3), v (3), q (4), T (1), omega (3)


@dataclass(frozen=True)
class NMPCConfig:
    """NMPC settings; the field names are those of a scenario's [controller] section (kind = "nmpc").

    Attributes:
      horizon: number of shooting intervals N (>= 1).
      dt: shooting interval, s; the horizon spans horizon * dt seconds.
      control_dt: period of `update` (one solve), s.
      physics_dt: period of `actuate` (the inner rate loop), s.
      solver: one of "rti", "sqpmethod", "fatrop", "ipopt" (see controllers/ocp.py). The default
        "rti" was chosen by benchmark (BENCHMARKS.md, NMPC): the only one under 1 ms per call that
        meets the tracking goals; "ipopt" is the reference in the tests.
      max_iter: iteration limit of fatrop and ipopt (>= 0; 0 forces a failure, for tests).
      sqp_iterations: SQP iterations per call of "rti" and "sqpmethod" (1 = real-time iteration;
        0 forces a failure, for tests).
      tol: convergence tolerance of the solvers.
      jit: compile the "rti" solver's QP-data function with gcc -O3, cached in the user cache
        directory (falls back to un-jitted without a compiler); the nlpsol solvers always run
        un-jitted (controllers/ocp.py says why).
      position_weight, velocity_weight: (3,) world x, y, z.
      attitude_weight: (3,) on the vector part of q_ref^* q (body x, y, z).
      thrust_weight: on (T - T_ref), 1/N^2.
      rate_weight: (3,) on the body rates.
      terminal_factor: terminal weight = terminal_factor * the stage's state weights.
      rate_max: (3,) body-rate bounds, rad/s.
      thrust_headroom: share of 4 thrust_max the collective thrust may use, in (0, 1].
      rate_gain: (3,) inner rate-loop gains, 1/s.
      lag_compensation: motor-lag lead of the inner loop, >= 0.
      fallback_plan_steps: control periods the previous plan may be flown after failures (>= 0).
    """

    horizon: int = 10
    dt: float = 0.08
    control_dt: float = 0.02
    physics_dt: float = 0.002
    solver: str = "rti"
    max_iter: int = 50
    sqp_iterations: int = 1
    tol: float = 1e-6
    jit: bool = True
    position_weight: tuple = (200.0, 200.0, 400.0)
    velocity_weight: tuple = (10.0, 10.0, 20.0)
    attitude_weight: tuple = (1.0, 1.0, 20.0)
    thrust_weight: float = 50.0
    rate_weight: tuple = (0.05, 0.05, 0.05)
    terminal_factor: float = 5.0
    rate_max: tuple = (6.0, 6.0, 3.0)
    thrust_headroom: float = 0.85
    rate_gain: tuple = (20.0, 20.0, 10.0)
    lag_compensation: float = 1.0
    fallback_plan_steps: int = 5

    def __post_init__(self):
        if not (isinstance(self.horizon, (int, np.integer)) and self.horizon >= 1):
            raise ValueError(f"nmpc.horizon must be an integer >= 1, got {self.horizon!r}")
        if not (np.isfinite(self.dt) and self.dt > 0):
            raise ValueError(f"nmpc.dt must be a positive number of seconds, got {self.dt!r}")
        check_rates(self.control_dt, self.physics_dt, owner="nmpc")
        if self.control_dt > self.horizon * self.dt:
            raise ValueError(f"nmpc.control_dt ({self.control_dt}) must not exceed the horizon "
                             f"horizon * dt = {self.horizon * self.dt}")
        if self.solver not in SOLVERS:
            raise ValueError(f"nmpc.solver must be one of {', '.join(SOLVERS)}, got {self.solver!r}")
        for name in ("max_iter", "sqp_iterations", "fallback_plan_steps"):
            value = getattr(self, name)
            if not (isinstance(value, (int, np.integer)) and value >= 0):
                raise ValueError(f"nmpc.{name} must be an integer >= 0, got {value!r}")
        if not (np.isfinite(self.tol) and self.tol > 0):
            raise ValueError(f"nmpc.tol must be > 0, got {self.tol!r}")
        for name in ("position_weight", "velocity_weight", "attitude_weight", "rate_weight"):
            object.__setattr__(self, name, as_triple(getattr(self, name), f"nmpc.{name}", allow_zero=True))
        for name in ("rate_max", "rate_gain"):
            object.__setattr__(self, name, as_triple(getattr(self, name), f"nmpc.{name}"))
        for name in ("thrust_weight", "terminal_factor", "lag_compensation"):
            value = getattr(self, name)
            if not (np.isfinite(value) and value >= 0):
                raise ValueError(f"nmpc.{name} must be >= 0, got {value!r}")
        if not (0 < self.thrust_headroom <= 1):
            raise ValueError(f"nmpc.thrust_headroom must be in (0, 1], got {self.thrust_headroom!r}")
        if not isinstance(self.jit, (bool, np.bool_)):
            raise ValueError(f"nmpc.jit must be true or false, got {self.jit!r}")

    @property
    def iteration_limit(self) -> int:
        return self.sqp_iterations if self.solver in ("rti", "sqpmethod") else self.max_iter


def _quat_error(q_ref, q):
    """Vector part of q_ref^* (x) q (casadi): small-angle half rotation from q_ref to q."""
    w_r, v_r = q_ref[0], q_ref[1:4]
    return w_r * q[1:4] - q[0] * v_r - ca.cross(v_r, q[1:4])


def _params_key(params) -> str:
    fields = ("mass", "inertia", "rotor_positions", "rotor_spin", "yaw_torque_coef", "thrust_min",
              "thrust_max", "motor_time_constant", "linear_drag", "gravity")
    return repr([np.round(np.asarray(getattr(params, f), dtype=float), 12).tolist() for f in fields])


def build_problem(params, config: NMPCConfig) -> OcpProblem:
    """The NMPC's OcpProblem for `params` and `config` (symbolic; compiled by MultipleShootingOCP)."""
    x = ca.SX.sym("x", NX)
    u = ca.SX.sym("u", NU)
    y = ca.SX.sym("y", NY)
    state_terms = ca.vertcat(x[0:3] - y[0:3], x[3:6] - y[3:6], _quat_error(y[6:10], x[6:10]))
    stage = ca.Function("stage_residual", [x, u, y], [ca.vertcat(state_terms, u[0] - y[10], u[1:4] - y[11:14])])
    terminal = ca.Function("terminal_residual", [x, y], [state_terms])
    c = config
    state_w = np.r_[c.position_weight, c.velocity_weight, c.attitude_weight]
    stage_w = np.diag(np.r_[state_w, c.thrust_weight, c.rate_weight])
    terminal_w = np.diag(c.terminal_factor * state_w)
    lbu = np.r_[4 * params.thrust_min, -np.asarray(c.rate_max)]
    ubu = np.r_[4 * params.thrust_max * c.thrust_headroom, np.asarray(c.rate_max)]
    step = discrete_step(continuous_dynamics(params), c.dt)
    shape = {k: v for k, v in asdict(c).items() if k not in ("control_dt", "physics_dt", "solver", "max_iter",
                                                             "sqp_iterations", "tol", "jit", "rate_gain",
                                                             "lag_compensation", "fallback_plan_steps")}
    key = f"quadrotor-nmpc|{_params_key(params)}|{sorted(shape.items())}"
    return OcpProblem(key, c.horizon, step, stage, terminal, stage_w, terminal_w, lbu, ubu)


def flat_attitudes(thrust_vectors: np.ndarray, yaws: np.ndarray | None = None) -> np.ndarray:
    """Quaternions (n, 4) with body z along thrust_vectors (n, 3) and heading yaws (n,) rad (None: 0).

    q = q_yaw (x) q_tilt, q_tilt the shortest rotation taking e3 to R_z(yaw)^T b3: exact for the
    thrust direction, and the heading of body x is yaw up to the tilt's second-order twist.
    """
    if yaws is None:  # zero yaw (every path reference): the general formulas below with c = 1, s = 0
        out = np.empty((len(thrust_vectors), 4))
        _kernels().zero_yaw_attitudes(thrust_vectors, out)
        return out
    b3 = thrust_vectors / np.sqrt(np.einsum("ij,ij->i", thrust_vectors, thrust_vectors))[:, None]
    c, s = np.cos(yaws), np.sin(yaws)
    # tilt = (1 + l_z, -l_y, l_x, 0) / norm with l = R_z(yaw)^T b3; thrust straight down is excluded upstream
    tilt_w, tilt_x, tilt_y = 1.0 + b3[:, 2], s * b3[:, 0] - c * b3[:, 1], c * b3[:, 0] + s * b3[:, 1]
    scale = 1.0 / np.sqrt(tilt_w * tilt_w + tilt_x * tilt_x + tilt_y * tilt_y)
    # the Hamilton product (cos(yaw/2), 0, 0, sin(yaw/2)) (x) tilt, written out (tilt has no z part)
    yaw_w, yaw_z = np.cos(yaws / 2) * scale, np.sin(yaws / 2) * scale
    return np.stack([yaw_w * tilt_w, yaw_w * tilt_x - yaw_z * tilt_y, yaw_w * tilt_y + yaw_z * tilt_x,
                     yaw_z * tilt_w], axis=1)


def stage_references(params, reference: TrackingReference | FleetReference) -> np.ndarray:
    """Per-stage references (H+1, 14) [p, v, q_ref, T_ref, omega_ref] of a TrackingReference; of a
    FleetReference, every robot's at once: (N, H+1, 14).

    T_ref and q_ref by differential flatness from the acceleration (zero if absent), with the
    drag of the reference velocity (body ~ world near hover) included; omega_ref = 0. Each stage's
    row depends on that stage's sample alone, so the fleet's samples are taken as one (N (H+1), 3)
    batch: the same operations per row as one robot's (tests/test_controllers_contract.py holds them
    equal). The rows are nmpc_kernels.reference_rows' (with the zero-yaw attitude), the attitudes at a
    yaw flat_attitudes' from its thrust vectors.
    """
    position = reference.position
    rows = position.shape[:-1]
    out = np.empty(rows + (NY,))
    flat = out.reshape(-1, NY)
    force = np.empty((len(flat), 3))
    acceleration = _NO_ACCELERATION if reference.acceleration is None else reference.acceleration.reshape(-1, 3)
    mass, gravity = params.mass, params.gravity
    _kernels().reference_rows(position.reshape(-1, 3), reference.velocity.reshape(-1, 3), acceleration,
                              np.asarray(params.linear_drag, dtype=float), mass, mass * gravity,
                              0.1 * mass * gravity,  # never ask for thrust down
                              reference.yaw is None, flat, force)
    if reference.yaw is not None:
        flat[:, 6:10] = flat_attitudes(force, reference.yaw.reshape(-1))
    return out


def _state_vectors(positions: np.ndarray, velocities: np.ndarray, quaternions: np.ndarray) -> np.ndarray:
    """The OCP's state vectors (n, 10) [p, v, q] of n measured states (n, 3), (n, 3), (n, 4), each
    quaternion normalised to the w >= 0 one of q and -q (the same attitude; the cost's error term
    wants w > 0), row by row (nmpc_kernels.state_rows: one robot's vector is the same whether it comes
    alone or in a fleet); a zero quaternion gives NaN (the state is then not finite)."""
    x = np.empty((len(positions), NX))
    _kernels().state_rows(positions, velocities, quaternions, x)
    return x


@functools.cache
def _kernels():
    """controllers/nmpc_kernels.py, imported on first use (numba stays off the CLI's start-up path)."""
    from mjtestbed.controllers import nmpc_kernels

    return nmpc_kernels


_NO_ACCELERATION = np.zeros((0, 3))


@functools.cache
def _node_times(horizon: int, dt: float) -> np.ndarray:
    """The shooting nodes k * dt, k = 0..horizon (read-only), one array for all controllers of one
    horizon: a fleet's FleetReference then carries the very array each controller checks against."""
    times = np.arange(horizon + 1) * dt
    times.setflags(write=False)
    return times


class _FleetChecks:
    """What `update_many` checks of a fleet's controllers that holds as long as they are the same ones
    (`NMPCController._fleet_checks`): checked once, not per control period (~1.3 us per robot and period, measured).

    Attributes:
      controllers: the controllers, in order.
      uniform: they share their model and shooting nodes (the batched stage references and states apply).
      rti: the RealTimeIteration they all solve on (`NMPCController._shared_rti`), or None.
      shifts: each solves by "rti" on one horizon, dt and control_dt (one batch of shifted plans applies).
      fallbacks: their SE(3) fallbacks, in order.
      one_rate_loop: their rate loops share one key (one batch of `actuate_many` / `rate_loop_batch`).
      hover_thrusts: (n,) their hover thrusts, N (read-only).
      records: their all-ok fleet steps' records (`_FleetRecords`).
    """

    def __init__(self, controllers: tuple):
        first = controllers[0]
        nodes, shape = first._node_times, (first.config.horizon, first.config.dt, first.control_dt)
        self.controllers = controllers
        self.uniform = all(c.params is first.params and c._node_times is nodes for c in controllers)
        self.rti = NMPCController._shared_rti(controllers)
        self.shifts = all(c.config.solver == "rti" and (c.config.horizon, c.config.dt, c.control_dt) == shape
                          for c in controllers)
        self.fallbacks = [c.fallback for c in controllers]
        self.one_rate_loop = all(c.rate_loop.key == first.rate_loop.key for c in controllers)
        self.hover_thrusts = np.array([c._hover_thrust for c in controllers])
        self.hover_thrusts.setflags(write=False)
        self.records = _FleetRecords(controllers)

    @property
    def step(self):
        """Their one-call step (controllers/fleet_rti.py), or None: looked up on the RealTimeIteration at
        each call (fleet_of keeps it there, built on the first call), not kept here."""
        return None if self.rti is None else fleet_of(self.rti)


class _FleetRecords:
    """The per-robot records of a fleet's control periods in which every robot's step was ok, kept for all
    robots at once: one append per period (the new iterates, iteration counts, times, costs, commands)
    instead of ~2 us of Python per robot and period (a solution object, the counters, the deques, the
    status count, the command). A robot is attached (its `_records` is (this, row)) from the first such
    period on; its record fields (`_record_field`) are brought up to date from here on their first read
    or write (`apply`), which detaches it: the values its own `_record` of each period would have left
    (tests/test_fleet_rti.py compares them field by field). Every robot is applied when the log grows
    past `LIMIT` periods. While every robot is attached, the plans each flies are the rows of the last
    period's new iterates and its commands their first inputs (`_shifted_plans`, `rate_loop_batch`)."""

    LIMIT = 1000  # periods kept before every robot's records are applied (memory: two (n,) lists a period)

    def __init__(self, controllers: tuple):
        first = controllers[0]
        self.controllers = controllers
        self.horizon, self.nw = first.config.horizon, first.ocp._nw
        self.status, self.return_status = rti_outcome(True, "", True)  # every robot's outcome here
        self.attached, self.start = [False] * len(controllers), [0] * len(controllers)
        self.missing = len(controllers)  # robots not attached
        self.iterations: list[list] = []  # per period, every robot's (steps taken)
        self.seconds: list[list] = []  # per period, every robot's solve time
        self.last: tuple | None = None  # the last period's (new iterates (n, N+1, nx+nu), costs, commands (n, 4))

    def record(self, out: np.ndarray, costs: list, iterations: list, seconds: list, commands: np.ndarray) -> None:
        """One period in which every robot's step was ok: robot i's results are row i."""
        if len(self.seconds) >= self.LIMIT:
            for controller in self.controllers:
                if controller._records is not None and controller._records[0] is self:
                    controller._sync()
            self.iterations.clear()
            self.seconds.clear()
        if self.missing:
            for row, controller in enumerate(self.controllers):
                if not self.attached[row]:
                    if controller._records is not None:  # pending in another fleet's records
                        controller._sync()
                    controller._records = (self, row)
                    self.attached[row], self.start[row] = True, len(self.seconds)
            self.missing = 0
        self.iterations.append(iterations)
        self.seconds.append(seconds)
        self.last = (out, costs, commands)

    def apply(self, controller: "NMPCController", row: int) -> None:
        """Robot `row`'s pending periods into its own record fields (written under their storage names), as
        its `_record` of each would have left them; detached."""
        self.attached[row] = False
        self.missing += 1
        start = self.start[row]
        periods = len(self.seconds) - start
        if not periods:
            return
        d, n = vars(controller), self.horizon
        d["_updates_"] += periods
        d["_solves_"] += periods
        d["_solve_times_"].extend([seconds[row] for seconds in self.seconds[start:]])
        d["_iterations_"].extend([iterations[row] for iterations in self.iterations[start:]])
        counts, code = d["_status_counts_"], self.status.code
        counts[code] = counts.get(code, 0) + periods
        out, costs, commands = self.last
        d["_last_status_"] = self.status
        d["_last_solve_"] = d["_plan_"] = OcpSolution.of_fields(
            out[row, :, :NX], out[row, :n, NX:], self.status, self.iterations[-1][row], self.seconds[-1][row],
            costs[row], out[row].reshape(-1)[: self.nw], _NO_MULTIPLIERS, _NO_MULTIPLIERS, self.return_status)
        d["_plan_age_"] = d["_consecutive_failures_"] = 0
        d["_mode_"] = "nmpc"
        d["_command_"] = commands[row]


def _record_field(name: str) -> property:
    """A per-robot record of NMPCController (counters, statuses, plan, command), stored as name + "_": its
    read or write first applies the periods pending for the robot in its fleet's records (_FleetRecords)."""
    slot = name + "_"

    def get(self):
        if self._records is not None:
            self._sync()
        return self.__dict__[slot]

    def set(self, value):
        if self._records is not None:
            self._sync()
        self.__dict__[slot] = value

    return property(get, set, doc=f"{name} (a record field: see _record_field)")


class NMPCController:
    """The casadi NMPC with an inner body-rate loop. See the module docstring."""

    kind = "nmpc"

    # the records a fleet step writes for all robots at once (_FleetRecords), applied on their first use
    _updates, _solves = _record_field("_updates"), _record_field("_solves")
    _solve_times, _iterations = _record_field("_solve_times"), _record_field("_iterations")
    _status_counts, _last_status = _record_field("_status_counts"), _record_field("_last_status")
    _last_solve, _plan, _plan_age = _record_field("_last_solve"), _record_field("_plan"), _record_field("_plan_age")
    _consecutive_failures = _record_field("_consecutive_failures")
    _mode, _command = _record_field("_mode"), _record_field("_command")

    def __init__(self, params, config: NMPCConfig | None = None):
        self._records: tuple[_FleetRecords, int] | None = None  # (the fleet's records, row) while attached
        self.params = params
        self.config = NMPCConfig() if config is None else config
        c = self.config
        self.control_dt = c.control_dt
        self.physics_dt = c.physics_dt
        self.mixer = Mixer(params)
        self.rate_loop = BodyRateLoop(params, c.rate_gain, lag_compensation=c.lag_compensation, mixer=self.mixer)
        self.fallback = SE3Controller(params, SE3Config(control_dt=c.control_dt, physics_dt=c.physics_dt),
                                      mixer=self.mixer)
        self.problem = build_problem(params, c)
        self.ocp = MultipleShootingOCP(self.problem, solver=c.solver, max_iter=c.iteration_limit, tol=c.tol,
                                       jit=c.jit)
        self._node_times = _node_times(c.horizon, c.dt)
        self._hover_u = np.r_[params.mass * params.gravity, 0.0, 0.0, 0.0]
        self._hover_thrust = float(params.hover_thrust)  # (read per control period by rate_loop_batch)
        self._shift_tables: dict[float, tuple] = {}
        self._plan: OcpSolution | None = None
        self._checks: _FleetChecks | None = None  # the same-configuration checks of the fleet this one leads
        self._reset_counters()

    # -- Protocol ----------------------------------------------------------------------------------
    @property
    def reference_times(self) -> np.ndarray:
        """(horizon+1,) the shooting nodes, k * dt."""
        return self._node_times

    @property
    def plan(self) -> OcpSolution | None:
        """The plan being flown (last successful solution: X (N+1, 10), U (N, 4)), or None."""
        return self._plan

    @property
    def last_solve(self) -> OcpSolution | None:
        """The last solve's result (successful or not), or None before the first."""
        return self._last_solve

    @property
    def command(self) -> np.ndarray | None:
        """(4,) the (T, omega) the inner rate loop tracks now; None while the SE(3) fallback flies."""
        return None if self._mode == "se3" else self._command.copy()

    @property
    def counts(self) -> ControllerCounts:
        return ControllerCounts(updates=self._updates, solves=self._solves, failures=self._failures,
                                fallback_plan=self._fallback_plan, fallback_se3=self._fallback_se3,
                                non_finite_commands=self._non_finite)

    @property
    def stats(self) -> ControllerStats:
        times = np.array(self._solve_times) * 1e3
        have = len(times) > 0
        return ControllerStats(
            updates=self._updates, solves=self._solves, failures=self._failures,
            fallback_plan=self._fallback_plan, fallback_se3=self._fallback_se3,
            non_finite_commands=self._non_finite, last_status=self._last_status,
            status_counts=dict(self._status_counts),
            solve_time_median_ms=float(np.median(times)) if have else float("nan"),
            solve_time_p99_ms=float(np.percentile(times, 99)) if have else float("nan"),
            iterations_mean=float(np.mean(self._iterations)) if have else float("nan"),
            last_message=self._last_message)

    def reset(self, state: RobotState) -> None:
        self._plan = None
        self._reset_counters()
        self.fallback.reset(state)
        self._command = self._hover_u.copy()

    def update(self, state: RobotState, reference: TrackingReference) -> None:
        if np.array_equal(reference.times, self._node_times):  # the fleet samples at the nodes already
            y_ref = stage_references(self.params, reference)
        else:
            y_ref = stage_references(self.params, reference.resample(self._node_times))
        self._update(state, reference, y_ref)

    @staticmethod
    def update_many(controllers: Sequence["NMPCController"], states: FleetState, references: FleetReference) -> None:
        """`update` of n NMPC controllers, robot i's state and reference being states.robot(i) and
        references[i], with the same result as each one's `update`.

        When they share their model and shooting nodes (a fleet's controllers do) and the references
        are sampled at those nodes, the work around the solves is done for all robots at once: every
        robot's stage references in one `stage_references`, the measured state vectors in one array,
        and (each flying its last plan, solved by "rti") the warm starts as one batch of shifted
        plans; then each robot's solve: when all solve by "rti" on one RealTimeIteration, every robot's
        steps in one compiled call (controllers/fleet_rti.py, `_update_fleet`), else one by one. Row by
        row these are the per-robot operations in their order (tests/test_controllers_contract.py and
        tests/test_fleet_rti.py hold update_many equal to each robot's update, to the bit).
        """
        first = controllers[0]
        nodes = first._node_times
        fleet = NMPCController._fleet_checks(controllers)
        if not (fleet.uniform and (references.times is nodes or np.array_equal(references.times, nodes))):
            for i, controller in enumerate(controllers):
                controller.update(states.robot(i), references[i])
            return
        y_refs = stage_references(first.params, references)
        x0s = _state_vectors(states.position, states.velocity, states.quaternion)
        # None: every state finite (the common case, one scalar check), else the finite rows
        finite = None if np.isfinite(x0s).all() else np.isfinite(x0s).all(axis=1)
        guesses = NMPCController._shifted_plans(controllers, fleet)
        step = fleet.step
        if step is not None:
            NMPCController._update_fleet(controllers, step, fleet, references, y_refs, x0s, finite, guesses)
            return
        for i, controller in enumerate(controllers):
            guess = None if guesses is None else (guesses[0][i], guesses[1][i])
            ok = True if finite is None else bool(finite[i])
            controller._update(states.robot(i), references[i], y_refs[i], x0s[i], ok, guess)

    @staticmethod
    def _fleet_checks(controllers: Sequence["NMPCController"]) -> "_FleetChecks":
        """The same-configuration checks of these controllers, made once per fleet: a controller's params,
        nodes, OCP, config and control_dt are set at its construction and never change, so the checks of
        one sequence of controllers hold while it holds the same controllers (kept on the first one)."""
        first = controllers[0]
        cached = first._checks
        members = tuple(controllers)
        if cached is None or cached.controllers != members:  # (tuple equality: identity, element by element)
            cached = first._checks = _FleetChecks(members)
        return cached

    @staticmethod
    def _shared_rti(controllers: Sequence["NMPCController"]):
        """The one RealTimeIteration every controller solves by "rti" on (the fleet's: one problem) with one
        iteration count >= 1, whose one-call step (controllers/fleet_rti.py, `fleet_of`) can step them all;
        else None."""
        ocp = controllers[0].ocp
        rti, max_iter = ocp.function, ocp.max_iter
        if not (ocp.solver == "rti" and max_iter >= 1
                and all(c.ocp.function is rti and c.ocp.max_iter == max_iter for c in controllers)):
            return None
        return rti

    @staticmethod
    def _update_fleet(controllers: Sequence["NMPCController"], fleet, checks: _FleetChecks, references: FleetReference,
                      y_refs: np.ndarray, x0s: np.ndarray, finite: np.ndarray | None,
                      guesses: tuple[np.ndarray, np.ndarray] | None) -> None:
        """`_update` of every controller with the steps of all robots in one `fleet.step_many` (the steps of
        ocp.py's `_solve_rti`, to the bit): the fallbacks' updates in one `SE3Controller.update_rows` (the
        reference of robot i is built only if its fallback reads it), the robots whose state is not
        finite (finite: their rows False; None: every state finite) failed as in `_update`, every other
        robot's iterate loaded as `RealTimeIteration.load` does. A solution's solve_time is the robot's own
        wall time inside the call. checks: the controllers' `_fleet_checks`. The common case (every state
        finite, every step feasible and finite: every robot's outcome rti_outcome's RTI_STEP) builds no
        index lists, checks no robot alone and writes every robot's records at once (`_FleetRecords`)."""
        first = controllers[0]
        n, nx = first.config.horizon, NX
        ocp = first.ocp
        SE3Controller.update_rows(checks.fallbacks, references)
        everyone = finite is None
        rows = None if everyone else np.flatnonzero(finite)
        grids = np.zeros((len(controllers) if everyone else len(rows), n + 1, nx + NU))
        if guesses is not None:
            grids[:, :, :nx] = guesses[0] if everyone else guesses[0][rows]
            grids[:, :n, nx:] = guesses[1] if everyone else guesses[1][rows]
        else:
            for j, i in enumerate(range(len(controllers)) if everyone else rows):
                grids[j, :, :nx], grids[j, :n, nx:] = controllers[i]._warm_start(x0s[i])[:2]
        grids[:, 0, :nx] = x0s if everyone else x0s[rows]
        refs = y_refs if everyone else np.ascontiguousarray(y_refs[rows])
        if len(grids):
            out, costs, qp_status, done, feasible, seconds = fleet.step_many(grids, refs, ocp.max_iter)
            # each robot's solution as _solve_rti gives it: views of its row of the new iterates
            Xs, Us, ws = out[:, :, :nx], out[:, :n, nx:], out.reshape(len(grids), -1)[:, : ocp._nw]
            commands = out[:, 0, nx:].copy()  # each robot's first input, as _record copies it
            if everyone and feasible.all() and np.isfinite(ws).all():
                checks.records.record(out, costs.tolist(), done.tolist(), seconds.tolist(), commands)
                return
            usable = np.isfinite(ws).all(axis=1).tolist()
            costs, qp_status, done = costs.tolist(), qp_status.tolist(), done.tolist()
            feasible, seconds = feasible.tolist(), seconds.tolist()
        j, solution = 0, OcpSolution.of_fields
        for i, controller in enumerate(controllers):
            controller._updates += 1
            if not (everyone or finite[i]):
                controller._fail(SolverStatus.NOT_FINITE, "the measured state is not finite")
                continue
            status, return_status = rti_outcome(feasible[j], STATUS[qp_status[j]], usable[j])
            controller._record(solution(Xs[j], Us[j], status, done[j], seconds[j], costs[j], ws[j], _NO_MULTIPLIERS,
                                        _NO_MULTIPLIERS, return_status), commands[j])
            j += 1

    @staticmethod
    def _shifted_plans(controllers: Sequence["NMPCController"],
                       fleet: "_FleetChecks | None" = None) -> tuple[np.ndarray, np.ndarray] | None:
        """Every controller's `_warm_start` guess (X (n, N+1, 10), U (n, N, 4)) as one batch of `_shifted`,
        when each flies its last plan (age 0), solved by "rti" (no multipliers), on one shift table; else None.
        fleet: the controllers' `_fleet_checks`, if the caller has them."""
        first = controllers[0]
        fleet = fleet or NMPCController._fleet_checks(controllers)
        if not fleet.shifts:
            return None
        below, above, weight, u_index = first._shift_table(first.control_dt)
        records = fleet.records
        if not records.missing and records.last is not None:
            # every robot attached: the plan robot i flies (age 0) is row i of the last new iterates
            out = records.last[0]
            plans_X, plans_U = out[:, :, :NX], out[:, : len(u_index), NX:]
        else:
            plans = [c._plan for c in controllers]
            if any(plan is None for plan in plans) or any(c._plan_age for c in controllers):
                return None
            plans_X, plans_U = np.array([plan.X for plan in plans]), np.array([plan.U for plan in plans])
        X, U = np.empty((len(controllers), len(below), NX)), np.empty((len(controllers), len(u_index), NU))
        _kernels().shifted_rows(plans_X, plans_U, below, above, weight, u_index, X, U)
        return X, U

    def _update(self, state: RobotState, reference: TrackingReference, y_ref: np.ndarray, x0: np.ndarray | None = None,
                finite: bool | None = None, guess: tuple[np.ndarray, np.ndarray] | None = None) -> None:
        """One update towards `reference`, whose stage references at the nodes are y_ref (H+1, NY);
        x0, finite, guess: the state vector, whether it is finite, and the warm start's (X, U) if
        update_many computed them already."""
        self._updates += 1
        self.fallback.update(state, reference)
        if x0 is None:
            x0 = _state_vectors(state.position[None], state.velocity[None], state.quaternion[None])[0]
            finite = bool(np.isfinite(x0).all())
        if not finite:
            self._fail(SolverStatus.NOT_FINITE, "the measured state is not finite")
            return
        X_guess, U_guess, lam_g, lam_x = self._warm_start(x0) if guess is None else (*guess, None, None)
        self._record(self.ocp.solve(x0, y_ref, X_guess=X_guess, U_guess=U_guess, lam_g=lam_g, lam_x=lam_x))

    def _record(self, solution: OcpSolution, command: np.ndarray | None = None) -> None:
        """A solve's result: counted, and flown if it is ok, else a failure (`_fail`). command: a copy of
        solution.U[0] if the caller has one (the fleet copies every robot's at once)."""
        self._last_solve = solution
        self._solves += 1
        self._solve_times.append(solution.solve_time)
        self._iterations.append(solution.iterations)
        status = self._last_status = solution.status
        self._status_counts[status.code] = self._status_counts.get(status.code, 0) + 1
        if status.ok:
            self._plan, self._plan_age, self._consecutive_failures = solution, 0, 0
            self._mode = "nmpc"
            self._command = solution.U[0].copy() if command is None else command
        else:
            self._fail(status, status.describe(self.config.solver) + f" ({solution.return_status})")

    def actuate(self, state: RobotState) -> np.ndarray:
        return self.actuate_many([self], FleetState.of_robot(state))[0]

    @staticmethod
    def actuate_many(controllers: Sequence["NMPCController"], states: FleetState) -> np.ndarray:
        """`actuate` of n NMPC controllers at once, robot i's state being states.robot(i): (n, 4) N.

        The inner rate loops of the robots that fly their plan run as one batch per rate-loop key
        (controllers built from the same params and config share one); robots on the SE(3)
        fallback run it one by one. A non-finite command is replaced by hover thrust and counted.
        """
        first = controllers[0]
        key = first.rate_loop.key
        if all(c._mode != "se3" and c.rate_loop.key == key for c in controllers):
            # the fleet's common case (one rate-loop key, every robot on its plan): one batch, no
            # bookkeeping; the same arithmetic as below
            thrusts = first.rate_loop.thrusts_many(np.array([c._command for c in controllers]),
                                                   states.body_rates, states.rotor_thrusts)
            if np.isfinite(thrusts).all():
                return thrusts
            return NMPCController._replace_non_finite(controllers, thrusts)
        thrusts = np.empty((len(controllers), 4))
        batches: dict[tuple, list[int]] = {}
        for i, controller in enumerate(controllers):
            if controller._mode == "se3":
                thrusts[i] = controller.fallback.actuate(states.robot(i))
            else:
                batches.setdefault(controller.rate_loop.key, []).append(i)
        for rows in batches.values():
            setpoints = np.array([controllers[i]._command for i in rows])
            select = slice(None) if len(rows) == len(controllers) else rows  # (a slice does not copy)
            thrusts[select] = controllers[rows[0]].rate_loop.thrusts_many(setpoints, states.body_rates[select],
                                                                          states.rotor_thrusts[select])
        if not np.isfinite(thrusts).all():
            return NMPCController._replace_non_finite(controllers, thrusts)
        return thrusts

    @staticmethod
    def rate_loop_batch(controllers: Sequence["NMPCController"]) -> tuple[BodyRateLoop, np.ndarray, np.ndarray] | None:
        """What `actuate_many` runs until the next `update`, for a compiled per-physics-step loop that
        runs it in its place: (the rate loop, setpoints (n, 4) [T, omega], hover thrusts (n,) N, the
        replacement of a non-finite command) when every controller flies its plan with one rate-loop
        key; None otherwise (some robot is on the SE(3) fallback: call `actuate_many`). The caller
        reports the non-finite commands it replaced with `count_non_finite`."""
        fleet = NMPCController._fleet_checks(controllers)
        records = fleet.records
        if not records.missing and records.last is not None and fleet.one_rate_loop:
            # every robot attached (on its plan): its command is row i of the last period's
            return controllers[0].rate_loop, records.last[2].copy(), fleet.hover_thrusts.copy()
        key = controllers[0].rate_loop.key
        if not all(c._mode != "se3" and c.rate_loop.key == key for c in controllers):
            return None
        return (controllers[0].rate_loop, np.array([c._command for c in controllers]),
                np.array([c._hover_thrust for c in controllers]))

    def count_non_finite(self, count: int) -> None:
        """`count` commands of this controller were not finite and were replaced by hover thrust."""
        self._non_finite += int(count)

    @staticmethod
    def _replace_non_finite(controllers: Sequence["NMPCController"], thrusts: np.ndarray) -> np.ndarray:
        """The last line of defence: a non-finite command row becomes hover thrust, counted."""
        for i in np.flatnonzero(~np.isfinite(thrusts).all(axis=1)):
            controllers[i]._non_finite += 1
            thrusts[i] = controllers[i].params.hover_thrust
        return thrusts

    def compute(self, state: RobotState, reference: TrackingReference) -> np.ndarray:
        self.update(state, reference)
        return self.actuate(state)

    # -- internals ---------------------------------------------------------------------------------
    def _sync(self) -> None:
        """Apply the periods pending for this robot in its fleet's records (_FleetRecords.apply); detached."""
        records, row = self._records
        self._records = None
        records.apply(self, row)

    def _reset_counters(self) -> None:
        self._updates = self._solves = self._failures = 0
        self._fallback_plan = self._fallback_se3 = self._non_finite = 0
        self._consecutive_failures = 0
        self._plan_age = 0
        self._solve_times = collections.deque(maxlen=100_000)
        self._iterations = collections.deque(maxlen=100_000)
        self._status_counts: dict[str, int] = {}
        self._last_status = SolverStatus.NOT_RUN
        self._last_message = ""
        self._last_solve = None
        self._mode = "nmpc"
        self._command = self._hover_u.copy()

    def _shifted(self, solution: OcpSolution, shift: float) -> tuple[np.ndarray, np.ndarray]:
        """The solution's X (N+1, 10), U (N, 4) advanced by `shift` seconds, the end held."""
        below, above, weight, u_index = self._shift_table(shift)
        X, U = np.empty((len(below), NX)), np.empty((len(u_index), NU))
        _kernels().shifted_rows(solution.X[None], solution.U[None], below, above, weight, u_index, X[None], U[None])
        return X, U

    def _shift_table(self, shift: float):
        """Node indices and weights of `_shifted` for one shift, computed once per shift (a few exist).

        Returns (below (N+1,), above (N+1,), weight (N+1,), u_index (N,)): X(t_k + shift) =
        X[below] + weight (X[above] - X[below]) (the quaternions then normalised: nmpc_kernels.shifted_rows),
        and the input interval that holds at t_k + shift.
        """
        table = self._shift_tables.get(shift)
        if table is None:
            c = self.config
            t = np.minimum(self._node_times + shift, self._node_times[-1])
            below = np.minimum(np.floor(t / c.dt + 1e-9).astype(int), c.horizon - 1)
            weight = np.clip((t - self._node_times[below]) / c.dt, 0.0, 1.0)
            u_index = np.minimum((t[:-1] / c.dt + 1e-9).astype(int), c.horizon - 1)
            table = self._shift_tables[shift] = (below, below + 1, weight, u_index)
        return table

    def _warm_start(self, x0: np.ndarray):
        """Initial guess: the current plan shifted to now, else hover at the measured state."""
        if self._plan is None:
            X = np.tile(x0, (self.config.horizon + 1, 1))
            U = np.tile(self._hover_u, (self.config.horizon, 1))
            return X, U, None, None
        X, U = self._shifted(self._plan, (self._plan_age + 1) * self.control_dt)
        # multipliers help SQP only when the shift is exactly one stage; interior-point solvers
        # start from their own barrier multipliers anyway
        if self.config.solver == "sqpmethod" and self._plan_age == 0 and self.config.dt == self.control_dt:
            return X, U, self._plan.lam_g, self._plan.lam_x
        return X, U, None, None

    def _fail(self, status: SolverStatus, message: str) -> None:
        self._failures += 1
        self._consecutive_failures += 1
        self._last_status = status
        if self._plan is not None:
            self._plan_age += 1
        age_s = self._plan_age * self.control_dt
        if (self._plan is not None and self._consecutive_failures <= self.config.fallback_plan_steps
                and age_s < self.config.horizon * self.config.dt):
            self._fallback_plan += 1
            self._mode = "nmpc"
            self._command = self._plan.U[min(int(age_s / self.config.dt + 1e-9), self.config.horizon - 1)].copy()
            self._last_message = f"{message}: flying the previous plan ({self._plan_age} periods old)"
        else:
            self._fallback_se3 += 1
            self._mode = "se3"
            self._plan = None  # stale: the next solve starts again from the measured state
            self._last_message = f"{message}: SE(3) fallback"
