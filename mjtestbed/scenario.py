"""Scenario files: TOML loaded into frozen dataclasses, every field validated, unknown keys rejected.

A scenario has top-level keys (name, description, seed, mode) and one table per section below. Every
field has a default, so a scenario file only says what differs; ``to_toml`` writes the scenario back
with every default filled in (the run directory's ``scenario.toml``). Errors are ``ScenarioError``s
whose message names the field and what it allows, in one line.
"""

from __future__ import annotations

import dataclasses
import importlib.resources
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import tomllib

from mjtestbed import checks, toml_writer
from mjtestbed.errors import ScenarioError
from mjtestbed.profiles import FlightRealism

FORGETTING = ("none", "exponential", "reset")  # adaptation.forgetting (planning/adaptation.py Relearning)

# the shipped scenarios: package data (the top-level scenarios/ folder, installed as mjtestbed.scenarios)
SCENARIO_DIR = Path(str(importlib.resources.files("mjtestbed.scenarios")))
MODES = ("physics", "kinematic")


def _check(condition: bool, name: str, message: str, value: Any) -> None:
    checks.require(condition, name, message, value, error=ScenarioError)


def _non_negative(name: str, value: float) -> None:
    checks.non_negative(name, value, error=ScenarioError)


def _range(name: str, value: float, low: float, high: float, *, low_open: bool = True, why: str = "") -> None:
    checks.in_range(name, value, low, high, low_open=low_open, why=why, error=ScenarioError)


def _integer(name: str, value: int, low: int, high: int, *, why: str = "") -> None:
    checks.integer_in(name, value, low, high, why=why, error=ScenarioError)


# Upper bounds (DESIGN.md section 7): what this machine and the physics can hold, far above any
# meaningful setting, so that an absurd finite value (a gain of 1e308, a rate of 1e12) is refused
# with one line instead of overflowing, eating the memory, or never finishing an iteration.
GAIN_MAX = 1e6  # gains and weights: >= 300x the paper's largest (gamma = 3000)
LENGTH_MAX = 100.0  # m: the arena's side and altitude (an indoor testbed is ~10 m)
WIND_MAX = 30.0  # m/s mean wind (a gale; a 30 g quadrotor cannot hold position in a tenth of it)
GUST_MAX = 15.0  # m/s gust standard deviation
SPEED_MAX = 10.0  # environment units / s (Q is 1 across: a lap in a fraction of a second)
CONTROL_HZ_MAX = 1000.0  # a quadrotor's position controller; above, the motors cannot follow
OUTER_HZ_MAX = 100.0
PHYSICS_DT_RANGE = (1e-5, 0.01)  # s: MuJoCo at <= 100 kHz; coarser than 10 ms is not a quadrotor
ITERATIONS_MAX = 1_000_000  # ~28 h of flight at 10 Hz: longer runs are studies, not one run
GRID_MEMORY_MAX = 2e9  # bytes a planner grid may take (this machine has a few GB for two engineers)


def grid_bytes(points: int, basis: int) -> float:
    """Memory (bytes) of the basis evaluated on ``points`` grid points: dense and sparse copies of a
    (points, basis) float64 array (planning/coverage.QuadratureGrid), the bulk of a planner's memory."""
    return 16.0 * points * (basis + 2)


def _grid(name: str, value: int, low: int, high: int, points: int, basis: int) -> None:
    """A grid size in low..high whose memory stays below GRID_MEMORY_MAX; the message gives the memory."""
    if isinstance(value, bool) or not isinstance(value, int):
        _integer(name, value, low, high)
    need = grid_bytes(points, basis)
    why = f"{value} x {value} x {basis} basis functions would need {checks.byte_size(need)}"
    _integer(name, value, low, high, why=why)
    _check(need <= GRID_MEMORY_MAX, name, f"needs {checks.byte_size(need)} ({why}), more than the "
           f"{checks.byte_size(GRID_MEMORY_MAX)} allowed", value)


@dataclass(frozen=True)
class WorldSection:
    """The MuJoCo world: Q scaled to metres and flown at a fixed altitude."""

    scale: float = 2.0  # metres per environment unit
    altitude: float = 1.0  # m
    physics_dt: float = 0.002  # s, the MuJoCo timestep
    wind_speed: float = 0.0  # m/s, mean wind along +x
    gust_intensity: float = 0.0  # m/s, standard deviation of the gusts
    # the quadrotor MJCF ("" = assets/quadrotor/quadrotor.xml); a relative path is taken from the current
    # directory. Any model of the contract (README "Other quadrotor models"), e.g. Menagerie's cf2.xml;
    # whether it is flyable is checked when the physics fleet builds it, before anything is written.
    model: str = ""

    def validate(self, prefix: str) -> None:
        for name in ("scale", "altitude"):
            _range(f"{prefix}.{name}", getattr(self, name), 0, LENGTH_MAX, why="m")
        _range(f"{prefix}.physics_dt", self.physics_dt, *PHYSICS_DT_RANGE, low_open=False, why="s, MuJoCo's step")
        _range(f"{prefix}.wind_speed", self.wind_speed, 0, WIND_MAX, low_open=False, why="m/s")
        _range(f"{prefix}.gust_intensity", self.gust_intensity, 0, GUST_MAX, low_open=False, why="m/s")
        _check(not self.model or Path(self.model).is_file(), f"{prefix}.model", "must be an MJCF file that exists",
               self.model)


# The most robots one run flies (README "Swarms"). The planner is the bound, not memory: its step grows a
# little faster than N (BENCHMARKS.md "Planner scaling": the speed LPs share one simplex run, but each
# field's coverage times stay O(N)). Measured here (CPU, `planner_step_ms`, 2026-12-16): 12.9 ms per step at
# N = 32, 43 ms at 64 and 107 ms at 96, for 0.1 s of flight each: beyond 64 robots planning alone would run
# slower than real time.
ROBOTS_MAX = 64


@dataclass(frozen=True)
class RobotsSection:
    """The team: N robots, each with a closed path of n waypoints."""

    count: int = 2
    waypoints: int = 44
    zigzag_crossings: int = 5  # levels each initial zig-zag crosses its strip at
    # the initial zig-zags tile Q in this many rows of cells (count must be a multiple): 1 = the paper's
    # vertical strips; a swarm needs rows so that its cells are not slivers (planning/paths.zigzag_paths)
    zigzag_rows: int = 1
    # Optional explicit initial paths, environment units: count lists of waypoints lists of [x, y].
    initial_paths: tuple = ()

    def validate(self, prefix: str) -> None:
        _integer(f"{prefix}.count", self.count, 1, ROBOTS_MAX,
                 why=f"at most {ROBOTS_MAX}: a planner step of 96 robots takes longer than the flight it plans")
        _integer(f"{prefix}.waypoints", self.waypoints, 3, 1000)
        _integer(f"{prefix}.zigzag_crossings", self.zigzag_crossings, 1, 1000)
        _integer(f"{prefix}.zigzag_rows", self.zigzag_rows, 1, ROBOTS_MAX)
        _check(self.count % self.zigzag_rows == 0, f"{prefix}.zigzag_rows",
               f"must divide robots.count = {self.count} (each row holds the same number of cells)", self.zigzag_rows)
        if self.initial_paths:
            paths = self.initial_paths
            _check(len(paths) == self.count, f"{prefix}.initial_paths", f"must hold {self.count} paths (robots.count)", len(paths))
            for r, path in enumerate(paths):
                name = f"{prefix}.initial_paths[{r}]"
                _check(len(path) == self.waypoints, name, f"must hold {self.waypoints} waypoints (robots.waypoints)", len(path))
                for point in path:
                    ok = len(point) == 2 and all(isinstance(c, (int, float)) and 0.0 <= c <= 1.0 for c in point)
                    _check(ok, name, "waypoints must be [x, y] inside Q = [0, 1]^2", list(point))


EVENT_KINDS = ("set", "drift")
MAX_EVENTS = 100


@dataclass(frozen=True)
class FieldEvent:
    """One change of the true field during the run (``[[field.events]]``; planning/events.py has the math).

    kind "set": the listed a_j (1-based ``indices``, like field.active) move linearly to ``values``
    over ``ramp`` seconds (0 = at once): a hot spot appears, vanishes, changes strength; a move is
    one event setting the old spot to 0 and the new one to a value. kind "drift": the hot spot at
    basis centre ``source`` slides to centre ``target`` at ``speed`` (environment units / s).
    """

    time: float = 0.0  # flight time (s) at which the event starts
    kind: str = "set"
    indices: tuple = ()
    values: tuple = ()
    ramp: float = 0.0  # s
    source: int = 0
    target: int = 0
    speed: float = 0.0

    def duration(self, grid: int) -> float:
        """Seconds the event lasts: its ramp, or a drift's distance between the centres over its speed
        (centres numbered row by row on the grid x grid lattice of spacing 1 / grid, field.grid_centres)."""
        if self.kind != "drift":
            return self.ramp
        (r0, c0), (r1, c1) = divmod(self.source - 1, grid), divmod(self.target - 1, grid)
        return float(((r1 - r0) ** 2 + (c1 - c0) ** 2) ** 0.5 / grid / self.speed)

    def validate(self, name: str, size: int) -> None:
        def index(j):
            return isinstance(j, int) and not isinstance(j, bool) and 1 <= j <= size

        def number(x):
            return isinstance(x, (int, float)) and not isinstance(x, bool) and x == x and abs(x) != float("inf")

        _check(number(self.time) and self.time >= 0, f"{name}.time", "must be a flight time >= 0 (s)", self.time)
        _check(self.kind in EVENT_KINDS, f"{name}.kind", "must be one of 'set', 'drift'", self.kind)
        if self.kind == "set":
            ok = len(self.indices) > 0 and all(index(j) for j in self.indices) and len(set(self.indices)) == len(self.indices)
            _check(ok, f"{name}.indices", f"must be a non-empty list of distinct basis indices in 1..{size}", list(self.indices))
            _check(len(self.values) == len(self.indices) and all(number(v) and v >= 0 for v in self.values),
                   f"{name}.values", f"must be {len(self.indices)} numbers >= 0 (one per index)", list(self.values))
            _check(number(self.ramp) and self.ramp >= 0, f"{name}.ramp", "must be a duration >= 0 (s)", self.ramp)
            _check(self.source == 0 and self.target == 0 and self.speed == 0, name,
                   "a 'set' event takes no source, target or speed", self.kind)
        else:
            _check(index(self.source), f"{name}.source", f"must be a basis index in 1..{size}", self.source)
            _check(index(self.target) and self.target != self.source, f"{name}.target",
                   f"must be a basis index in 1..{size} other than source", self.target)
            _check(number(self.speed) and self.speed > 0, f"{name}.speed", "must be a speed > 0 (units / s)", self.speed)
            _check(not self.indices and not self.values and self.ramp == 0, name,
                   "a 'drift' event takes no indices, values or ramp", self.kind)


@dataclass(frozen=True)
class FieldSection:
    """The true sensory field phi = K^T a (unknown to the robots), and how it changes in flight."""

    sigma: float = 0.4
    rho_trunc: float = 0.2
    basis_grid: int = 5  # basis centres on a basis_grid x basis_grid lattice
    active: tuple = (3, 4, 5, 10, 15, 20, 23, 24, 25)  # 1-based indices j with a_j = value
    value: float = 60.0
    events: tuple = ()  # FieldEvent, in time order ([[field.events]])

    @classmethod
    def from_table(cls, table: Mapping[str, Any], prefix: str) -> "FieldSection":
        table = dict(table)
        raw = table.pop("events", [])
        _check(isinstance(raw, (list, tuple)) and all(isinstance(e, Mapping) for e in raw), f"{prefix}.events",
               "must be a list of tables ([[field.events]])", raw)
        _check(len(raw) <= MAX_EVENTS, f"{prefix}.events", f"must hold at most {MAX_EVENTS} events", len(raw))
        events = []
        for k, event in enumerate(raw):
            name = f"{prefix}.events[{k}]"
            _check("time" in event, f"{name}.time", "is required (the flight time of the event, s)", dict(event))
            events.append(_build(FieldEvent, event, name))
        return dataclasses.replace(_build(cls, table, prefix), events=tuple(events))

    def validate(self, prefix: str) -> None:
        # below 1e-3 a basis function is narrower than any quadrature cell (a delta); above 10 it is
        # flat over Q = [0, 1]^2
        _range(f"{prefix}.sigma", self.sigma, 1e-3, 10.0, low_open=False)
        _range(f"{prefix}.rho_trunc", self.rho_trunc, 1e-3, 10.0, low_open=False)
        _integer(f"{prefix}.basis_grid", self.basis_grid, 1, 30, why="30 x 30 = 900 basis functions")
        size = self.basis_grid**2
        ok = all(isinstance(j, int) and not isinstance(j, bool) and 1 <= j <= size for j in self.active)
        _check(ok and len(self.active) > 0, f"{prefix}.active", f"must be a non-empty list of integers in 1..{size}", list(self.active))
        _range(f"{prefix}.value", self.value, 0, GAIN_MAX)
        ended = 0.0
        for k, event in enumerate(self.events):
            name = f"{prefix}.events[{k}]"
            event.validate(name, size)
            _check(event.time >= ended - 1e-9, f"{name}.time",
                   f"must not be before the previous event has ended (t = {ended:g} s): events in time order, not overlapping",
                   event.time)
            ended = event.time + event.duration(self.basis_grid)


@dataclass(frozen=True)
class SensorSection:
    """The sensor footprint and how it consumes the accumulation field."""

    rho: float = 0.12  # planning footprint radius, environment units
    consume_inflation: float = 0.05  # the consuming footprint is rho * (1 + consume_inflation)
    consumption_rate: float = 1200.0  # c, per second
    # std of the noise on each phi measurement (phi units); 0 = exact. Drawn from a generator seeded
    # by the scenario seed (loop.measurement_rng), never from numpy's global state.
    measurement_noise: float = 0.0

    def validate(self, prefix: str) -> None:
        _range(f"{prefix}.rho", self.rho, 0, 1.5, why="environment units; Q is 1 across")
        _range(f"{prefix}.measurement_noise", self.measurement_noise, 0, GAIN_MAX, low_open=False)
        _check(0 <= self.consume_inflation <= 1, f"{prefix}.consume_inflation", "must be a number in [0, 1]", self.consume_inflation)
        _range(f"{prefix}.consumption_rate", self.consumption_rate, 0, GAIN_MAX, why="per second")

    @property
    def consume_radius(self) -> float:
        return self.rho * (1.0 + self.consume_inflation)


@dataclass(frozen=True)
class SpeedsSection:
    """Speed bounds of the LP and the learning-phase speed, environment units per second."""

    v_min: float = 0.05
    v_max: float = 0.5
    learning: float = 0.25
    # the share eta of v_max that the path deformation may add to a reference's speed: each waypoint
    # moves at most eta * v_max / outer_hz per iteration and the reference flies along its path at
    # most (1 - eta) * v_max while its path deforms (informative.limit_waypoint_steps)
    deformation_share: float = 0.25
    # physics mode: how fast a reference takes up a change of the speed under it (new LP speeds, the
    # deformation cap set or lifted; PathFollower.accel_limit), environment units / s^2; inf steps it.
    # 0.5 = 1 m/s^2 at the paper's 2 m per unit, the limit Crazyswarm's trajectory tool flies Crazyflies
    # at (whoenig/uav_trajectories README: genTrajectory --v_max 1.0 --a_max 1.0). Kinematic runs step.
    accel_max: float = 0.5

    def validate(self, prefix: str) -> None:
        for name in ("v_min", "v_max", "learning"):
            _range(f"{prefix}.{name}", getattr(self, name), 0, SPEED_MAX, why="environment units / s")
        _check(isinstance(self.accel_max, (int, float)) and not isinstance(self.accel_max, bool) and self.accel_max > 0,
               f"{prefix}.accel_max", "must be a positive number (environment units / s^2; inf steps speed changes)",
               self.accel_max)
        _check(self.v_min < self.v_max, f"{prefix}.v_min", f"must be below speeds.v_max = {self.v_max}", self.v_min)
        _check(self.v_min <= self.learning <= self.v_max, f"{prefix}.learning", "must lie in [v_min, v_max]", self.learning)
        top = 1.0 - self.v_min / self.v_max  # the slowed reference must not fall below v_min
        _check(0 < self.deformation_share <= top, f"{prefix}.deformation_share",
               f"must lie in (0, 1 - v_min / v_max = {top:g}]", self.deformation_share)


@dataclass(frozen=True)
class PlannerSection:
    """The informative-path law (11)-(16), in the paper's per-iteration units."""

    dt: float = 0.01  # the paper's integrator step: the planner time of one outer-loop iteration
    gain: float = 90.0  # K
    neighbour_weight: float = 6.0  # W_n
    sensing_weight: float = 150.0  # W_s
    dwell: float = 0.009  # tau_dwell
    quadrature: int = 100  # quadrature grid resolution for the Voronoi integrals
    poi_grid: int = 10  # the points of interest are the cells of a poi_grid x poi_grid grid ...
    poi_threshold: float = 1.0  # ... whose (estimated) phi exceeds this

    def validate(self, prefix: str) -> None:
        _range(f"{prefix}.dt", self.dt, 0, 1.0)
        for name in ("gain", "neighbour_weight", "sensing_weight"):
            _range(f"{prefix}.{name}", getattr(self, name), 0, GAIN_MAX)
        _range(f"{prefix}.dwell", self.dwell, 0, 1.0, low_open=False)
        _range(f"{prefix}.poi_threshold", self.poi_threshold, 0, GAIN_MAX, low_open=False)

    def validate_grids(self, prefix: str, basis_size: int) -> None:
        """The grids against the memory they take with ``basis_size`` basis functions (field.basis_grid)."""
        q = self.quadrature
        points = q * q if isinstance(q, int) and not isinstance(q, bool) and 0 < q <= 10**6 else 0
        _grid(f"{prefix}.quadrature", q, 10, 2000, points, basis_size)
        # the accumulation Z at every point of interest is kept per shaping iteration (paths.npz)
        g = self.poi_grid
        _integer(f"{prefix}.poi_grid", g, 1, 100, why=f"{g} x {g} points of interest, each a speed-LP row")


@dataclass(frozen=True)
class AdaptationSection:
    """The adaptation law (17)-(23)."""

    gamma: float = 3000.0
    adaptation_gain: float = 1.0  # Gamma = adaptation_gain * identity
    consensus: float = 20.0  # zeta * l_rr' (the paper's D_max is large, so constant)
    learning_weight: float = 3.0  # w_r during the learning phase
    max_distance: float = 0.0  # D_max in environment units; 0 means unlimited (the paper's choice)
    # life-long (planning/adaptation.py Relearning): after the learning phase the robots watch the
    # residual phi_measured - K^T a_hat; an alarm turns w_r back on for relearn_time s and applies the
    # forgetting to Lambda_r, lambda_r. Without a change nothing trips, so "none" is the paper's law.
    forgetting: str = "none"  # none | exponential | reset
    forgetting_time: float = 5.0  # tau (s) of the exponential forgetting
    relearn_time: float = 30.0  # s of re-learning after an alarm; 0 = never (detection only reported)
    detection_window: float = 1.0  # s of residuals averaged
    detection_floor: float = 5.0  # phi units of residual a learned estimate may leave
    # physics mode: a measurement whose believed position lies within this many position-fix stds
    # (FlightRealism.fix_error_std: mocap_position_std, or GNSS drift and white noise together) of a basis
    # truncation circle is not learnt from (Planner._basis_values says why); 0 learns from every one (the
    # paper's exact positions). 2 by measurement (swarm16, learning lap, seeds 0..3): lab (0.5 mm fix) 1
    # and 2 mm bands alike; outdoor (14.9 mm) 15 and 30 mm bands alike, 0 three to four times worse
    # (README, "Measurements")
    truncation_guard: float = 2.0

    def validate(self, prefix: str) -> None:
        _range(f"{prefix}.gamma", self.gamma, 0, 1e3 * GAIN_MAX)
        for name in ("adaptation_gain", "learning_weight"):
            _range(f"{prefix}.{name}", getattr(self, name), 0, GAIN_MAX)
        _range(f"{prefix}.consensus", self.consensus, 0, GAIN_MAX, low_open=False)
        _range(f"{prefix}.max_distance", self.max_distance, 0, 10.0, low_open=False, why="environment units")
        _check(self.forgetting in FORGETTING, f"{prefix}.forgetting", f"must be one of {', '.join(map(repr, FORGETTING))}",
               self.forgetting)
        _check(0 < self.forgetting_time <= 1e6, f"{prefix}.forgetting_time", "must be a time in (0, 1e6] s", self.forgetting_time)
        _check(0 <= self.relearn_time <= 1e6, f"{prefix}.relearn_time", "must be a time in [0, 1e6] s", self.relearn_time)
        _check(0 < self.detection_window <= 100, f"{prefix}.detection_window", "must be a time in (0, 100] s",
               self.detection_window)
        _non_negative(f"{prefix}.detection_floor", self.detection_floor)
        _range(f"{prefix}.truncation_guard", self.truncation_guard, 0, 10.0, low_open=False, why="position-fix stds")


@dataclass(frozen=True)
class LoopSection:
    """Rates and the run's length."""

    control_hz: float = 50.0  # tracking controller (and, in kinematic mode, the Z / measurement substep)
    outer_hz: float = 10.0  # informative-path and adaptation laws
    learning_laps: float = 1.0  # laps of the initial paths in the learning phase
    shaping_iterations: int = 1500  # budget of path-shaping iterations
    convergence_tol: float = 1e-3  # shaping converges when mean_waypoint_error falls below this ...
    settle_periods: float = 3.0  # ... then the run goes on for this many periods of the slowest path
    max_settle_iterations: int = 5000

    def validate(self, prefix: str) -> None:
        _range(f"{prefix}.control_hz", self.control_hz, 0, CONTROL_HZ_MAX, why="Hz")
        _range(f"{prefix}.outer_hz", self.outer_hz, 0, OUTER_HZ_MAX, why="Hz")
        _range(f"{prefix}.learning_laps", self.learning_laps, 0, 100.0)
        _integer(f"{prefix}.shaping_iterations", self.shaping_iterations, 0, ITERATIONS_MAX)
        _range(f"{prefix}.convergence_tol", self.convergence_tol, 0, 1.0, low_open=False)
        _range(f"{prefix}.settle_periods", self.settle_periods, 0, 1000.0, low_open=False)
        _integer(f"{prefix}.max_settle_iterations", self.max_settle_iterations, 0, ITERATIONS_MAX)


@dataclass(frozen=True)
class ControllerSection:
    """The flight controller (physics mode): its kind and its own options, validated by controllers/."""

    kind: str = "nmpc"
    options: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def validate(self, prefix: str) -> None:
        _check(self.kind in ("nmpc", "se3"), f"{prefix}.kind", "must be one of 'nmpc', 'se3'", self.kind)
        from mjtestbed.controllers import (
            config_class,  # the controller's own config dataclass validates its options
        )

        config = config_class(self.kind)
        rates = {"control_dt", "physics_dt"}  # set from loop.control_hz and world.physics_dt
        for key in self.options:
            if key in rates:
                raise ScenarioError(f"{prefix}.options.{key} is set by the scenario's rates (loop.control_hz, world.physics_dt)")
            if key not in config.__dataclass_fields__:
                allowed = ", ".join(sorted(set(config.__dataclass_fields__) - rates))
                raise ScenarioError(f"{prefix}.options.{key} is not a setting of the {self.kind!r} controller; allowed: {allowed}")
        try:
            config(**self.options)
        except (TypeError, ValueError) as error:
            raise ScenarioError(f"{prefix}.options: {error}") from None


@dataclass(frozen=True)
class RenderSection:
    """Fig. 12 snapshots: which path-shaping iterations to render, at which size, framed how.

    ``top_margin``: the orthographic top view shows the arena and this fraction of its side beyond
    each edge (0.05: 0.1 m round the 2 m arena). ``label``: write "iteration k" into each image.
    """

    snapshot_iterations: tuple = (0, 20, 1130)
    width: int = 640
    height: int = 480
    top_margin: float = 0.05
    label: bool = True

    def validate(self, prefix: str) -> None:
        _check(0 <= self.top_margin <= 1, f"{prefix}.top_margin", "must be a number in [0, 1] (fraction of the "
               "arena side)", self.top_margin)
        ok = all(isinstance(k, int) and not isinstance(k, bool) and 0 <= k <= ITERATIONS_MAX for k in self.snapshot_iterations)
        _check(ok and len(self.snapshot_iterations) <= 100, f"{prefix}.snapshot_iterations",
               f"must be a list of at most 100 integers in 0..{ITERATIONS_MAX}", list(self.snapshot_iterations))
        _check(16 <= self.width <= 4096, f"{prefix}.width", "must be an integer in 16..4096", self.width)
        _check(16 <= self.height <= 4096, f"{prefix}.height", "must be an integer in 16..4096", self.height)


@dataclass(frozen=True)
class FlightSection:
    """How real the flight is (physics mode; kinematic runs ignore it): a profile (mjtestbed/profiles.py:
    ideal, lab, outdoor) and any of its constants overridden one by one, e.g. ``flight.mocap_latency``.

    Only the overrides given are held (``overrides``), so scenario.toml writes ``profile`` and exactly
    those, and reads back equal; ``resolved()`` is the profile's constants with the overrides put over
    them, which summary.json records under ``flight``. In the TOML the overrides sit flat in [flight].
    """

    profile: str = "lab"
    overrides: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    @classmethod
    def from_table(cls, table: Mapping[str, Any], prefix: str) -> "FlightSection":
        overrides = {}
        for key, value in table.items():
            if key == "profile":
                continue
            _check(isinstance(value, (int, float)) and not isinstance(value, bool), f"{prefix}.{key}",
                   "must be a number", value)
            overrides[key] = float(value)
        profile = table.get("profile", cls.profile)
        _check(isinstance(profile, str), f"{prefix}.profile", "must be a string", profile)
        return cls(profile=profile, overrides=types.MappingProxyType(overrides))

    def as_table(self) -> dict:
        return {"profile": self.profile, **self.overrides}

    def resolved(self):
        """The profile's constants with the overrides: a ``mjtestbed.profiles.FlightRealism``."""
        try:
            return FlightRealism.resolve(self.profile, self.overrides)
        except ValueError as error:
            raise ScenarioError(str(error)) from None

    def validate(self, prefix: str) -> None:
        self.resolved()


@dataclass(frozen=True)
class HealthSection:
    """When a run that keeps flying is a broken run (runtime/stops.py): it then ends ``failed``, exit 1."""

    # m a robot may be from its reference; 0 = the arena's diagonal, sqrt(2 scale^2 + altitude^2)
    max_reference_distance: float = 0.0
    # a controller whose fallbacks (previous plan or SE(3)) flew more than this share of its updates
    # fails the run (checked once it made fallback_min_updates updates) ...
    fallback_fail_share: float = 0.5
    # ... and one above this share is warned about at the run's end (stderr and summary.json)
    fallback_warn_share: float = 0.05
    fallback_min_updates: int = 50  # one second at 50 Hz: the first failed solves are not yet a share

    def validate(self, prefix: str) -> None:
        _range(f"{prefix}.max_reference_distance", self.max_reference_distance, 0, 1e4, low_open=False, why="m")
        _range(f"{prefix}.fallback_fail_share", self.fallback_fail_share, 0, 1.0, low_open=False)
        _range(f"{prefix}.fallback_warn_share", self.fallback_warn_share, 0, self.fallback_fail_share,
               low_open=False, why="at most health.fallback_fail_share")
        _integer(f"{prefix}.fallback_min_updates", self.fallback_min_updates, 1, ITERATIONS_MAX)


@dataclass(frozen=True)
class SeparationSection:
    """The safety layer that keeps the quadrotors apart (flight/separation.py): a control-barrier filter on
    the references, acting only when two robots come near. Off by default: the paper's two robots pass
    within the filter distance, and its numbers are those of the unfiltered paths."""

    enabled: bool = False
    # m guaranteed between the true centres: two hulls of assets/quadrotor (0.112 x 0.112 m boxes, same
    # yaw) are disjoint beyond their diagonal 0.112 sqrt(2) = 0.158 m (Crazyswarm's collision ellipsoid,
    # 0.12 m horizontal radius, Hoenig et al., IEEE T-RO 2018, is smaller: it leaves out the propellers)
    distance: float = 0.16
    # m each robot may be off its reference; the references are kept distance + 2 tracking_allowance apart.
    # The lab profile tracks the paper's paths at 1.7 cm RMS; its largest errors, 3-6 cm, come where the
    # filter stops a robot (tests/test_separation.py encounters 3.9 / 2.8 cm; swarm16 seeds 0..5 6.2-8.0 cm)
    tracking_allowance: float = 0.10
    rate: float = 10.0  # 1/s, the barrier's rate: a pair closes on the filter distance at most e^-(rate t)
    recovery_gain: float = 2.0  # 1/s: a reference moved aside returns to its path with this rate ...
    recovery_speed: float = 0.2  # m/s: ... adding at most this to its speed

    def validate(self, prefix: str) -> None:
        _range(f"{prefix}.distance", self.distance, 0, LENGTH_MAX, why="m")
        _range(f"{prefix}.tracking_allowance", self.tracking_allowance, 0, 1.0, low_open=False, why="m")
        _range(f"{prefix}.rate", self.rate, 0, CONTROL_HZ_MAX, why="1/s")
        _range(f"{prefix}.recovery_gain", self.recovery_gain, 0, CONTROL_HZ_MAX, why="1/s")
        _range(f"{prefix}.recovery_speed", self.recovery_speed, 0, SPEED_MAX, low_open=False, why="m/s")


SECTIONS = {
    "world": WorldSection,
    "robots": RobotsSection,
    "field": FieldSection,
    "sensor": SensorSection,
    "speeds": SpeedsSection,
    "planner": PlannerSection,
    "adaptation": AdaptationSection,
    "loop": LoopSection,
    "controller": ControllerSection,
    "render": RenderSection,
    "flight": FlightSection,
    "health": HealthSection,
    "separation": SeparationSection,
}


@dataclass(frozen=True)
class Scenario:
    name: str = "unnamed"
    description: str = ""
    seed: int = 0
    mode: str = "physics"
    world: WorldSection = dataclasses.field(default_factory=WorldSection)
    robots: RobotsSection = dataclasses.field(default_factory=RobotsSection)
    field: FieldSection = dataclasses.field(default_factory=FieldSection)
    sensor: SensorSection = dataclasses.field(default_factory=SensorSection)
    speeds: SpeedsSection = dataclasses.field(default_factory=SpeedsSection)
    planner: PlannerSection = dataclasses.field(default_factory=PlannerSection)
    adaptation: AdaptationSection = dataclasses.field(default_factory=AdaptationSection)
    loop: LoopSection = dataclasses.field(default_factory=LoopSection)
    controller: ControllerSection = dataclasses.field(default_factory=ControllerSection)
    render: RenderSection = dataclasses.field(default_factory=RenderSection)
    flight: FlightSection = dataclasses.field(default_factory=FlightSection)
    health: HealthSection = dataclasses.field(default_factory=HealthSection)
    separation: SeparationSection = dataclasses.field(default_factory=SeparationSection)

    def validate(self) -> None:
        _check(self.mode in MODES, "mode", "must be one of 'physics', 'kinematic'", self.mode)
        _check(0 <= self.seed < 2**63, "seed", "must be an integer in 0..2^63-1", self.seed)
        for name in SECTIONS:
            getattr(self, name).validate(name)
        self.planner.validate_grids("planner", self.field.basis_grid**2)
        ratio = self.loop.control_hz / self.loop.outer_hz
        _check(_is_integer(ratio) and ratio >= 1, "loop.control_hz", f"must be an integer multiple of loop.outer_hz = {self.loop.outer_hz}", self.loop.control_hz)
        budget = self.time_budget
        for k, event in enumerate(self.field.events):
            end = event.time + event.duration(self.field.basis_grid)
            _check(end <= budget, f"field.events[{k}]",
                   f"must end within the run's budget of {budget:g} s of flight ((loop.shaping_iterations + "
                   f"loop.max_settle_iterations) / loop.outer_hz); it ends at", end)
        for name in ("rate", "recovery_gain"):  # the discrete barrier and pull back hold for gain * dt < 1
            value = getattr(self.separation, name)
            _check(value * self.control_dt < 1, f"separation.{name}",
                   f"must be below loop.control_hz = {self.loop.control_hz:g} (the filter's step is one control period)", value)
        _check(self.adaptation.detection_window >= self.control_dt, "adaptation.detection_window",
               f"must hold at least one control period ({self.control_dt:g} s)", self.adaptation.detection_window)
        if self.mode == "physics":
            steps = self.control_dt / self.world.physics_dt
            _check(_is_integer(steps) and steps >= 1, "world.physics_dt", f"must divide the control period 1/loop.control_hz = {self.control_dt}", self.world.physics_dt)
            try:
                self.flight.resolved().check_rates(self.world.physics_dt)
            except ValueError as error:
                raise ScenarioError(str(error)) from None
        for name in ("name", "description"):
            text = getattr(self, name)
            _check(len(text) <= 1000, name, "must be at most 1000 characters", text[:40] + "...")
            _check(not any(0xD800 <= ord(c) <= 0xDFFF for c in text), name, "must be valid unicode (no lone surrogates)", text)

    # The run's rates, derived here once (validate checked that they divide): the fleet, the loop and
    # the controllers' configs all read them from these.
    @property
    def control_dt(self) -> float:
        """The control period, s (1 / loop.control_hz)."""
        return 1.0 / self.loop.control_hz

    @property
    def time_budget(self) -> float:
        """A sane bound (s) on a run's flight: its shaping and settling budgets at outer_hz. Field events
        must end within it (an event or a ramp longer than any run is a mistake in the file)."""
        return (self.loop.shaping_iterations + self.loop.max_settle_iterations) / self.loop.outer_hz

    @property
    def outer_dt(self) -> float:
        """The flight time of one outer-loop iteration, s (1 / loop.outer_hz)."""
        return 1.0 / self.loop.outer_hz

    @property
    def control_steps_per_iteration(self) -> int:
        """Control periods per outer-loop iteration."""
        return int(round(self.loop.control_hz / self.loop.outer_hz))

    @property
    def physics_steps_per_control(self) -> int:
        """MuJoCo steps per control period (physics mode)."""
        return int(round(self.control_dt / self.world.physics_dt))

    def replace(self, **changes) -> "Scenario":
        scenario = dataclasses.replace(self, **changes)
        scenario.validate()
        return scenario


def _is_integer(x: float) -> bool:
    return abs(x - round(x)) < 1e-9


def _coerce(name: str, value: Any, annotation: Any) -> Any:
    """Check ``value`` against a field's type; ints are accepted where floats are expected."""
    kind = annotation if isinstance(annotation, type) else typing.get_origin(annotation)
    if kind is float:
        _check(isinstance(value, (int, float)) and not isinstance(value, bool), name, "must be a number", value)
        return float(value)
    if kind is int:
        _check(isinstance(value, int) and not isinstance(value, bool), name, "must be an integer", value)
        return value
    if kind is str:
        _check(isinstance(value, str), name, "must be a string", value)
        return value
    if kind is bool:
        _check(isinstance(value, bool), name, "must be true or false", value)
        return value
    if kind is tuple:
        _check(isinstance(value, (list, tuple)), name, "must be a list", value)
        return tuple(_freeze(v) for v in value)
    if kind in (Mapping, dict) or kind is typing.get_origin(Mapping[str, Any]):
        _check(isinstance(value, Mapping), name, "must be a table", value)
        return types.MappingProxyType(dict(value))
    raise TypeError(f"unsupported field type {annotation!r} for {name}")


def _freeze(value: Any) -> Any:
    return tuple(_freeze(v) for v in value) if isinstance(value, (list, tuple)) else value


def _build(cls: type, table: Mapping[str, Any], prefix: str) -> Any:
    hints = typing.get_type_hints(cls)
    known = {f.name for f in dataclasses.fields(cls)}
    for key in table:
        if key not in known:
            where = f"{prefix}.{key}" if prefix else key
            raise ScenarioError(f"{where} is not a known setting; allowed: {', '.join(sorted(known))}")
    values = {}
    for f in dataclasses.fields(cls):
        if f.name not in table:
            continue
        name = f"{prefix}.{f.name}" if prefix else f.name
        if f.name in SECTIONS and not prefix:
            _check(isinstance(table[f.name], Mapping), name, "must be a table", table[f.name])
            section = SECTIONS[f.name]
            values[f.name] = (section.from_table(table[f.name], f.name) if hasattr(section, "from_table")
                              else _build(section, table[f.name], f.name))
        else:
            values[f.name] = _coerce(name, table[f.name], hints[f.name])
    return cls(**values)


def from_dict(table: Mapping[str, Any]) -> Scenario:
    """A validated scenario from a parsed TOML table."""
    scenario = _build(Scenario, table, "")
    scenario.validate()
    if scenario.world.model:  # absolute, so the run's scenario.toml reads back from any directory
        scenario = dataclasses.replace(scenario, world=dataclasses.replace(
            scenario.world, model=str(Path(scenario.world.model).resolve())))
    return scenario


def read_toml(path: str | Path, *, what: str, error: type[ValueError]) -> dict:
    """The table of a TOML file; a missing or malformed file raises ``error`` naming ``what`` and the path."""
    path = Path(path)
    if not path.is_file():
        raise error(f"{what} {str(path)!r} does not exist")
    try:
        return tomllib.loads(path.read_text())
    except (tomllib.TOMLDecodeError, UnicodeDecodeError) as problem:
        raise error(f"{what} {str(path)!r} is not valid TOML: {problem}") from None
    except RecursionError:  # tomllib parses nested arrays and inline tables recursively
        raise error(f"{what} {str(path)!r} is nested too deeply to read") from None
    except OSError as problem:
        raise error(f"{what} {str(path)!r} cannot be read: {problem.strerror or problem}") from None


def load(path: str | Path, *, overrides: Sequence[str] = ()) -> Scenario:
    """Load and validate a scenario file, then apply ``section.key=value`` overrides (validated alike)."""
    table = read_toml(path, what="scenario file", error=ScenarioError)
    try:
        for override in overrides:
            apply_override(table, override)
        return from_dict(table)
    except RecursionError:  # a value nested thousands deep (in the file or a --set)
        raise ScenarioError(f"scenario {str(path)!r}: a value is nested too deeply") from None


def load_scenario(name: str | Path | None = None, *, overrides: Sequence[str] = ()) -> Scenario:
    """A shipped scenario by name (``"paper"``, ``"four_robots"``) or a scenario file by path (None: the
    paper's), with ``section.key=value`` overrides applied and validated like the file."""
    return load(resolve_path(None if name is None else str(name)), overrides=overrides)


def apply_override(table: dict, override: str) -> None:
    """Apply one ``section.key=value`` override to a raw table; the value is read as TOML."""
    key, sep, text = override.partition("=")
    key = key.strip()
    if not sep or not key:
        raise ScenarioError(f"--set {override!r} must look like section.key=value")
    try:
        value = tomllib.loads(f"v = {text.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        value = text.strip()  # a bare word, e.g. mode=kinematic
    *sections, leaf = key.split(".")
    node = table
    for i, section in enumerate(sections):
        child = node.setdefault(section, {})
        if not isinstance(child, dict):
            raise ScenarioError(f"--set {key}: {'.'.join(sections[: i + 1])} is not a table")
        node = child
    node[leaf] = value


def shipped() -> list[Path]:
    """The scenario files shipped in scenarios/."""
    return sorted(SCENARIO_DIR.glob("*.toml"))


def default_path() -> Path:
    return SCENARIO_DIR / "paper.toml"


def resolve_path(name: str | None) -> Path:
    """The scenario file named by ``name``: a path to a file, or the name of a shipped scenario
    (``paper``, ``four_robots``); None is the default (paper). Anything else raises ScenarioError
    listing the shipped names."""
    if name is None:
        return default_path()
    path = Path(name)
    if path.is_file():
        return path
    shipped_file = SCENARIO_DIR / f"{name}.toml"
    if shipped_file.is_file():
        return shipped_file
    names = ", ".join(p.stem for p in shipped())
    raise ScenarioError(f"scenario {name!r} is neither a file nor a shipped scenario ({names})")


def to_dict(scenario: Scenario) -> dict:
    def plain(value):
        if hasattr(value, "as_table"):  # a section that writes itself (FlightSection: only its overrides)
            return plain(value.as_table())
        if dataclasses.is_dataclass(value):
            return {f.name: plain(getattr(value, f.name)) for f in dataclasses.fields(value)}
        if isinstance(value, tuple):
            return [plain(v) for v in value]
        if isinstance(value, Mapping):
            return {k: plain(v) for k, v in value.items()}
        return value

    return plain(scenario)


def to_toml(scenario: Scenario) -> str:
    """The scenario as TOML with every default filled in, every string escaped (toml_writer);
    ``from_dict(tomllib.loads(...))`` reads it back equal."""
    return toml_writer.dumps(to_dict(scenario))
