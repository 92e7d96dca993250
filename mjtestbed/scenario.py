"""Scenario files: TOML loaded into frozen dataclasses, every field validated, unknown keys rejected.

A scenario has top-level keys (name, description, seed, mode) and one table per section below. Every
field has a default, so a scenario file only says what differs; ``to_toml`` writes the scenario back
with every default filled in (the run directory's ``scenario.toml``). Errors are ``ScenarioError``s
whose message names the field and what it allows, in one line.
"""

from __future__ import annotations

import dataclasses
import types
import typing
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping, Sequence

import tomllib

from mjtestbed import checks
from mjtestbed.errors import ScenarioError
from mjtestbed.profiles import FlightRealism

SCENARIO_DIR = Path(__file__).resolve().parent.parent / "scenarios"
MODES = ("physics", "kinematic")


def _check(condition: bool, name: str, message: str, value: Any) -> None:
    checks.require(condition, name, message, value, error=ScenarioError)


def _positive(name: str, value: float) -> None:
    checks.positive(name, value, error=ScenarioError)


def _non_negative(name: str, value: float) -> None:
    checks.non_negative(name, value, error=ScenarioError)


@dataclass(frozen=True)
class WorldSection:
    """The MuJoCo world: Q scaled to metres and flown at a fixed altitude."""

    scale: float = 2.0  # metres per environment unit
    altitude: float = 1.0  # m
    physics_dt: float = 0.002  # s, the MuJoCo timestep
    wind_speed: float = 0.0  # m/s, mean wind along +x
    gust_intensity: float = 0.0  # m/s, standard deviation of the gusts

    def validate(self, prefix: str) -> None:
        for name in ("scale", "altitude", "physics_dt"):
            _positive(f"{prefix}.{name}", getattr(self, name))
        _non_negative(f"{prefix}.wind_speed", self.wind_speed)
        _non_negative(f"{prefix}.gust_intensity", self.gust_intensity)


@dataclass(frozen=True)
class RobotsSection:
    """The team: N robots, each with a closed path of n waypoints."""

    count: int = 2
    waypoints: int = 44
    zigzag_crossings: int = 5  # levels each initial zig-zag crosses its strip at
    # Optional explicit initial paths, environment units: count lists of waypoints lists of [x, y].
    initial_paths: tuple = ()

    def validate(self, prefix: str) -> None:
        _check(1 <= self.count <= 16, f"{prefix}.count", "must be an integer in 1..16", self.count)
        _check(self.waypoints >= 3, f"{prefix}.waypoints", "must be an integer >= 3", self.waypoints)
        _check(self.zigzag_crossings >= 1, f"{prefix}.zigzag_crossings", "must be an integer >= 1", self.zigzag_crossings)
        if self.initial_paths:
            paths = self.initial_paths
            _check(len(paths) == self.count, f"{prefix}.initial_paths", f"must hold {self.count} paths (robots.count)", len(paths))
            for r, path in enumerate(paths):
                name = f"{prefix}.initial_paths[{r}]"
                _check(len(path) == self.waypoints, name, f"must hold {self.waypoints} waypoints (robots.waypoints)", len(path))
                for point in path:
                    ok = len(point) == 2 and all(isinstance(c, (int, float)) and 0.0 <= c <= 1.0 for c in point)
                    _check(ok, name, "waypoints must be [x, y] inside Q = [0, 1]^2", list(point))


@dataclass(frozen=True)
class FieldSection:
    """The true sensory field phi = K^T a (unknown to the robots)."""

    sigma: float = 0.4
    rho_trunc: float = 0.2
    basis_grid: int = 5  # basis centres on a basis_grid x basis_grid lattice
    active: tuple = (3, 4, 5, 10, 15, 20, 23, 24, 25)  # 1-based indices j with a_j = value
    value: float = 60.0

    def validate(self, prefix: str) -> None:
        _positive(f"{prefix}.sigma", self.sigma)
        _positive(f"{prefix}.rho_trunc", self.rho_trunc)
        _check(self.basis_grid >= 1, f"{prefix}.basis_grid", "must be an integer >= 1", self.basis_grid)
        size = self.basis_grid**2
        ok = all(isinstance(j, int) and not isinstance(j, bool) and 1 <= j <= size for j in self.active)
        _check(ok and len(self.active) > 0, f"{prefix}.active", f"must be a non-empty list of integers in 1..{size}", list(self.active))
        _positive(f"{prefix}.value", self.value)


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
        _positive(f"{prefix}.rho", self.rho)
        _non_negative(f"{prefix}.measurement_noise", self.measurement_noise)
        _check(0 <= self.consume_inflation <= 1, f"{prefix}.consume_inflation", "must be a number in [0, 1]", self.consume_inflation)
        _positive(f"{prefix}.consumption_rate", self.consumption_rate)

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

    def validate(self, prefix: str) -> None:
        for name in ("v_min", "v_max", "learning"):
            _positive(f"{prefix}.{name}", getattr(self, name))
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
        for name in ("dt", "gain", "neighbour_weight", "sensing_weight"):
            _positive(f"{prefix}.{name}", getattr(self, name))
        _non_negative(f"{prefix}.dwell", self.dwell)
        _non_negative(f"{prefix}.poi_threshold", self.poi_threshold)
        _check(self.quadrature >= 10, f"{prefix}.quadrature", "must be an integer >= 10", self.quadrature)
        _check(self.poi_grid >= 1, f"{prefix}.poi_grid", "must be an integer >= 1", self.poi_grid)


@dataclass(frozen=True)
class AdaptationSection:
    """The adaptation law (17)-(23)."""

    gamma: float = 3000.0
    adaptation_gain: float = 1.0  # Gamma = adaptation_gain * identity
    consensus: float = 20.0  # zeta * l_rr' (the paper's D_max is large, so constant)
    learning_weight: float = 3.0  # w_r during the learning phase
    max_distance: float = 0.0  # D_max in environment units; 0 means unlimited (the paper's choice)

    def validate(self, prefix: str) -> None:
        for name in ("gamma", "adaptation_gain", "learning_weight"):
            _positive(f"{prefix}.{name}", getattr(self, name))
        _non_negative(f"{prefix}.consensus", self.consensus)
        _non_negative(f"{prefix}.max_distance", self.max_distance)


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
        _positive(f"{prefix}.control_hz", self.control_hz)
        _positive(f"{prefix}.outer_hz", self.outer_hz)
        _positive(f"{prefix}.learning_laps", self.learning_laps)
        _check(self.shaping_iterations >= 0, f"{prefix}.shaping_iterations", "must be an integer >= 0", self.shaping_iterations)
        _non_negative(f"{prefix}.convergence_tol", self.convergence_tol)
        _non_negative(f"{prefix}.settle_periods", self.settle_periods)
        _check(self.max_settle_iterations >= 0, f"{prefix}.max_settle_iterations", "must be an integer >= 0", self.max_settle_iterations)


@dataclass(frozen=True)
class ControllerSection:
    """The flight controller (physics mode): its kind and its own options, validated by controllers/."""

    kind: str = "nmpc"
    options: Mapping[str, Any] = dataclasses.field(default_factory=dict)

    def validate(self, prefix: str) -> None:
        _check(self.kind in ("nmpc", "se3"), f"{prefix}.kind", "must be one of 'nmpc', 'se3'", self.kind)
        from controllers import (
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
        ok = all(isinstance(k, int) and not isinstance(k, bool) and k >= 0 for k in self.snapshot_iterations)
        _check(ok, f"{prefix}.snapshot_iterations", "must be a list of integers >= 0", list(self.snapshot_iterations))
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

    def validate(self) -> None:
        _check(self.mode in MODES, "mode", "must be one of 'physics', 'kinematic'", self.mode)
        _check(0 <= self.seed < 2**63, "seed", "must be an integer in 0..2^63-1", self.seed)
        for name in SECTIONS:
            getattr(self, name).validate(name)
        ratio = self.loop.control_hz / self.loop.outer_hz
        _check(_is_integer(ratio) and ratio >= 1, "loop.control_hz", f"must be an integer multiple of loop.outer_hz = {self.loop.outer_hz}", self.loop.control_hz)
        if self.mode == "physics":
            steps = self.control_dt / self.world.physics_dt
            _check(_is_integer(steps) and steps >= 1, "world.physics_dt", f"must divide the control period 1/loop.control_hz = {self.control_dt}", self.world.physics_dt)
            try:
                self.flight.resolved().check_rates(self.world.physics_dt)
            except ValueError as error:
                raise ScenarioError(str(error)) from None

    # The run's rates, derived here once (validate checked that they divide): the fleet, the loop and
    # the controllers' configs all read them from these.
    @property
    def control_dt(self) -> float:
        """The control period, s (1 / loop.control_hz)."""
        return 1.0 / self.loop.control_hz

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


def load(path: str | Path, *, overrides: Sequence[str] = ()) -> Scenario:
    """Load and validate a scenario file, then apply ``section.key=value`` overrides (validated alike)."""
    table = read_toml(path, what="scenario file", error=ScenarioError)
    for override in overrides:
        apply_override(table, override)
    return from_dict(table)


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
    """The scenario as TOML with every default filled in; ``from_dict(tomllib.loads(...))`` reads it back."""
    table = to_dict(scenario)
    lines = [f"{key} = {_toml_value(value)}" for key, value in table.items() if key not in SECTIONS]
    for section in SECTIONS:
        items = table[section]
        nested = {k: v for k, v in items.items() if isinstance(v, dict)}
        lines.append(f"\n[{section}]")
        lines += [f"{key} = {_toml_value(value)}" for key, value in items.items() if key not in nested]
        for key, value in nested.items():
            lines.append(f"\n[{section}.{key}]")
            lines += [f"{k} = {_toml_value(v)}" for k, v in value.items()]
    return "\n".join(lines) + "\n"


def _toml_value(value: Any) -> str:
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, (int, float)):
        return repr(value)
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list):
        return "[" + ", ".join(_toml_value(v) for v in value) + "]"
    if isinstance(value, dict):
        return "{" + ", ".join(f"{k} = {_toml_value(v)}" for k, v in value.items()) + "}"
    raise TypeError(f"cannot write {value!r} as TOML")
