"""The tracking study's spec (what to sweep, how long each case flies, how to read the runs) and its cases.

A spec is a TOML file; every key is optional and defaults to DEFAULT_SPEC's value:

    name = "tracking"                  # default output directory: studies/<name>
    scenario = "paper"                 # base scenario: shipped name or file (relative to the spec file)
    seed = 0                           # optional: replaces the scenario's seed in every case
    flight_profile = "lab"             # [flight] profile of every case; "" = the scenario's (see below)
    overrides = ["loop.learning_laps=1", "loop.shaping_iterations=200", "loop.settle_periods=3.5"]
    warmup = 0.5                       # s at the start of each run left out of the tracking statistics
    phases = ["learning", "settling"]  # run phases whose samples the tracking statistics use

    [sweep]                            # the cases are the product of these lists
    speed_scale = [1.0, 2.0]           # multiplies speeds.v_min, speeds.v_max and speeds.learning
    wind = [[0.0, 0.0], [1.0, 0.3]]    # [world.wind_speed, world.gust_intensity], m/s
    controller = ["nmpc", "se3"]       # controller.kind
    horizon = [10, 20]                 # controller.options.horizon of the NMPC cases; [] = the scenario's
    inflation = [0.0, 0.025, 0.05, 0.1]  # footprint inflations the flown margin is replayed at (not flown)

Every case is one flight (controller, horizon, speed, wind). The inflation axis is not flown: inflation
only scales the footprint that consumes Z, never the flight, so the flown margin at each inflation is
replayed over the case's saved trajectory (runtime/replay.py), and the smallest inflation that reaches
the plan's margin is found by bisection on the replay. Each case flies at the scenario's own
sensor.consume_inflation (the paper's 5%), which sets its metrics.csv `flown_margin`.

`flight_profile` sets the override `flight.profile=<value>` ahead of `overrides`, but only when the
scenario knows a [flight] section (`"flight" in mjtestbed.scenario.SECTIONS`): with a scenario that
predates the flight profiles, the cases fly today's ideal flight (true state, exact model) and the
report says which profile flew. "" keeps the scenario's own profile.

`overrides` are the scenario's own `section.key=value` settings (validated like `mjtestbed run --set`),
applied to every case: the place for the iteration budgets. Keys the sweep sets may not appear there.
A case's identity is its resolved scenario: `Case.key` hashes its full TOML (every default filled in),
which names its run directory; the code that flew it is checked separately (execute.py), so a case is
flown once per study directory and code.
"""

from __future__ import annotations

import dataclasses
import hashlib
import math
import re
import types
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Mapping

from mjtestbed import scenario as scenarios
from mjtestbed.errors import ScenarioError, StudyError
from mjtestbed.scenario import ControllerSection, Scenario

CONTROLLER_KINDS = ("nmpc", "se3")
PHASES = ("learning", "shaping", "settling")
# The scenario keys each case sets from the sweep: a spec's `overrides` may not set them as well.
SWEPT_KEYS = {
    "mode": "the study (every case is a physics run)",
    "world.wind_speed": "sweep.wind",
    "world.gust_intensity": "sweep.wind",
    "controller.kind": "sweep.controller",
    "controller.options.horizon": "sweep.horizon",
}
_NAME = re.compile(r"[A-Za-z0-9][A-Za-z0-9._-]*")


def _fail(name: str, message: str, value: Any) -> None:
    raise StudyError(f"{name} {message}, got {_plain(value)!r}")


def _plain(value: Any) -> Any:
    if isinstance(value, tuple):
        return [_plain(v) for v in value]
    if isinstance(value, Wind):
        return [value.speed, value.gust]
    return value


def _is_number(x: Any) -> bool:
    return isinstance(x, (int, float)) and not isinstance(x, bool) and math.isfinite(x)


def _as_tuple(owner: Any, field: str, name: str) -> tuple:
    """The field as a tuple (lists are accepted, as TOML gives them); a frozen dataclass sets it once here."""
    value = getattr(owner, field)
    if not isinstance(value, (list, tuple)):
        _fail(name, "must be a list", value)
    value = tuple(value)
    object.__setattr__(owner, field, value)
    return value


def _check_list(values: tuple, name: str, ok, allowed: str, *, empty: bool = False) -> None:
    if not values and not empty:
        _fail(name, f"must be a non-empty list of {allowed}", values)
    if not all(ok(v) for v in values):
        _fail(name, f"must be a list of {allowed}", values)
    if len(set(values)) != len(values):
        _fail(name, "must not repeat a value", values)


@dataclass(frozen=True)
class Wind:
    """One disturbance level: mean wind along +x and the OU gusts' standard deviation, m/s."""

    speed: float = 0.0  # world.wind_speed
    gust: float = 0.0  # world.gust_intensity

    @property
    def label(self) -> str:
        return f"wind {self.speed:g}+-{self.gust:g} m/s"


@dataclass(frozen=True)
class Sweep:
    """The axes of the study; its cases are the product of the lists (se3 cases ignore `horizon`)."""

    speed_scale: tuple = (1.0, 2.0)
    wind: tuple = (Wind(0.0, 0.0), Wind(1.0, 0.3))
    controller: tuple = ("nmpc", "se3")
    horizon: tuple = (10, 20)
    inflation: tuple = (0.0, 0.025, 0.05, 0.1)

    def __post_init__(self):
        speeds = _as_tuple(self, "speed_scale", "sweep.speed_scale")
        _check_list(speeds, "sweep.speed_scale", lambda k: _is_number(k) and k > 0, "positive numbers")
        wind = _as_tuple(self, "wind", "sweep.wind")
        _check_list(wind, "sweep.wind", lambda w: isinstance(w, Wind) and _is_number(w.speed) and _is_number(w.gust)
                    and w.speed >= 0 and w.gust >= 0, "[mean wind, gust std] pairs of numbers >= 0 (m/s)")
        kinds = _as_tuple(self, "controller", "sweep.controller")
        _check_list(kinds, "sweep.controller", lambda k: k in CONTROLLER_KINDS, "'nmpc', 'se3'")
        horizons = _as_tuple(self, "horizon", "sweep.horizon")
        _check_list(horizons, "sweep.horizon", lambda h: isinstance(h, int) and not isinstance(h, bool) and h >= 1,
                    "integers >= 1 (NMPC shooting intervals)", empty=True)
        inflations = _as_tuple(self, "inflation", "sweep.inflation")
        _check_list(inflations, "sweep.inflation", lambda x: _is_number(x) and 0 <= x <= 1, "numbers in [0, 1]")


# A short budget: 1-3 simulated seconds per case, mostly the learning lap the statistics read (0.15 of the
# initial zig-zag at the learning speed, then one shaping iteration). It never reaches settling, so it
# gives no verdict: the quick study is a smoke test of the machinery.
SHORT_BUDGET = ("loop.learning_laps=0.15", "loop.shaping_iterations=1", "loop.settle_periods=0")
# Enough for a verdict: a learning lap, shaping until the paths converge (the plan's S settles within
# ~100 iterations of the paper's scenario) and 3.5 periods of settling (3 with a margin: the period can lengthen during settling): one fills the flown margin's
# window, the worst flown margins of the next two are compared (study/analysis.py).
VERDICT_BUDGET = ("loop.learning_laps=1", "loop.shaping_iterations=200", "loop.settle_periods=3.5")


@dataclass(frozen=True)
class StudySpec:
    """A tracking study. Validated on construction; `load_spec` reads one from TOML."""

    name: str = "tracking"
    scenario: str = "paper"  # shipped scenario name or scenario file
    seed: int | None = None  # None: the scenario's seed; the same seed in every case (common random numbers)
    # [flight] profile of every case, applied only if the scenario has a [flight] section; "" = the scenario's
    flight_profile: str = "lab"
    overrides: tuple = VERDICT_BUDGET  # scenario settings "section.key=value" applied to every case
    warmup: float = 0.5  # s: the take-off (the reference ramping from rest at speeds.accel_max) is not steady tracking
    # The reshaping transient (waypoints jumping while the estimate is poor) adds a finite amount to Z
    # but cannot make it grow without bound, so by default it does not count towards the inflation.
    phases: tuple = ("learning", "settling")
    sweep: Sweep = Sweep()

    def __post_init__(self):
        if not (isinstance(self.name, str) and _NAME.fullmatch(self.name)):
            _fail("name", "must be a non-empty name of letters, digits, '.', '_' or '-'", self.name)
        if not (isinstance(self.scenario, str) and self.scenario):
            _fail("scenario", "must be a shipped scenario name or a scenario file", self.scenario)
        if self.seed is not None and not (isinstance(self.seed, int) and not isinstance(self.seed, bool)
                                          and 0 <= self.seed < 2**63):
            _fail("seed", "must be an integer in 0..2^63-1", self.seed)
        if not (isinstance(self.flight_profile, str) and (not self.flight_profile or _NAME.fullmatch(self.flight_profile))):
            _fail("flight_profile", "must be a [flight] profile name or \"\" (the scenario's)", self.flight_profile)
        overrides = _as_tuple(self, "overrides", "overrides")
        for i, override in enumerate(overrides):
            if not (isinstance(override, str) and "=" in override):
                _fail(f"overrides[{i}]", "must be a string section.key=value", override)
            key = override.partition("=")[0].strip()
            if key in SWEPT_KEYS:
                _fail(f"overrides[{i}]", f"sets {key}, which is set by {SWEPT_KEYS[key]}", override)
        if not (_is_number(self.warmup) and self.warmup >= 0):
            _fail("warmup", "must be a number of seconds >= 0", self.warmup)
        phases = _as_tuple(self, "phases", "phases")
        _check_list(phases, "phases", lambda p: p in PHASES, "'learning', 'shaping', 'settling'")
        if not isinstance(self.sweep, Sweep):
            _fail("sweep", "must be a table", self.sweep)


DEFAULT_SPEC = StudySpec()
# A smoke test, said so in its report: two short NMPC runs (under a minute here) that never reach
# settling, so every verdict is "insufficient"; tools/inflation_study.toml is sized for verdicts.
QUICK_SPEC = StudySpec(name="tracking-quick", overrides=SHORT_BUDGET,
                       sweep=Sweep(speed_scale=(1.0, 2.0), wind=(Wind(),), controller=("nmpc",), horizon=(),
                                   inflation=(0.0, 0.05)))

_SPEC_KEYS = {f.name for f in dataclasses.fields(StudySpec)}
_SWEEP_KEYS = {f.name for f in dataclasses.fields(Sweep)}


def spec_from_table(table: Mapping[str, Any], *, base_dir: Path | None = None, defaults: StudySpec = DEFAULT_SPEC
                    ) -> StudySpec:
    """A validated spec from a parsed TOML table; keys it leaves out keep `defaults`' values.

    A relative `scenario` path is taken relative to ``base_dir`` (the spec file's folder) when a file is there.
    """
    for key in table:
        if key not in _SPEC_KEYS:
            raise StudyError(f"{key} is not a study setting; allowed: {', '.join(sorted(_SPEC_KEYS))}")
    fields = {k: v for k, v in table.items() if k != "sweep"}
    if "sweep" in table:
        sweep = table["sweep"]
        if not isinstance(sweep, Mapping):
            _fail("sweep", "must be a table", sweep)
        for key in sweep:
            if key not in _SWEEP_KEYS:
                raise StudyError(f"sweep.{key} is not a sweep axis; allowed: {', '.join(sorted(_SWEEP_KEYS))}")
        axes = dict(sweep)
        if "wind" in axes:
            axes["wind"] = _winds(axes["wind"])
        fields["sweep"] = dataclasses.replace(defaults.sweep, **axes)
    if base_dir is not None and isinstance(fields.get("scenario"), str):
        relative = Path(base_dir) / fields["scenario"]
        if not Path(fields["scenario"]).is_absolute() and relative.is_file():
            fields["scenario"] = str(relative.resolve())
    return dataclasses.replace(defaults, **fields)


def _winds(value: Any) -> tuple:
    if not isinstance(value, (list, tuple)):
        _fail("sweep.wind", "must be a list of [mean wind, gust std] pairs (m/s)", value)
    winds = []
    for i, pair in enumerate(value):
        if isinstance(pair, Wind):
            winds.append(pair)
            continue
        if isinstance(pair, str):  # the command line's MEAN:GUST
            mean, _, gust = pair.partition(":")
            try:
                pair = (float(mean), float(gust or 0.0))
            except ValueError:
                _fail(f"--wind {pair}", "must look like MEAN:GUST in m/s, e.g. 1:0.3", pair)
        if not (isinstance(pair, (list, tuple)) and len(pair) == 2 and all(_is_number(v) for v in pair)):
            _fail(f"sweep.wind[{i}]", "must be a [mean wind, gust std] pair of numbers (m/s)", pair)
        winds.append(Wind(float(pair[0]), float(pair[1])))
    return tuple(winds)


def load_spec(path: str | Path) -> StudySpec:
    """Read and validate a study spec file."""
    path = Path(path)
    table = scenarios.read_toml(path, what="study spec", error=StudyError)
    return spec_from_table(table, base_dir=path.parent)


def override_spec(spec: StudySpec, *, overrides: tuple | list = (), wind: tuple | list | None = None,
                  **changes: Any) -> StudySpec:
    """The spec with command-line changes: None leaves a field as it is, ``overrides`` are appended.

    ``changes`` may name StudySpec fields and sweep axes alike; ``wind`` takes (mean, gust) pairs or
    "MEAN:GUST" strings.
    """
    changes = {k: v for k, v in changes.items() if v is not None}
    if wind is not None:
        changes["wind"] = _winds(wind)
    unknown = set(changes) - _SPEC_KEYS - _SWEEP_KEYS
    if unknown:
        raise TypeError(f"override_spec: unknown field(s) {', '.join(sorted(unknown))}")
    axes = {k: changes.pop(k) for k in list(changes) if k in _SWEEP_KEYS}
    if axes:
        changes["sweep"] = dataclasses.replace(spec.sweep, **axes)
    if overrides:
        changes["overrides"] = tuple(spec.overrides) + tuple(overrides)
    return dataclasses.replace(spec, **changes)


def spec_to_toml(spec: StudySpec) -> str:
    """The spec as a TOML study file; `load_spec` reads it back to an equal spec."""
    from mjtestbed.toml_writer import value as _toml_value  # the one TOML writer (strings escaped)

    lines = [f"name = {_toml_value(spec.name)}", f"scenario = {_toml_value(spec.scenario)}"]
    if spec.seed is not None:
        lines.append(f"seed = {spec.seed}")
    lines.append(f"flight_profile = {_toml_value(spec.flight_profile)}")
    lines += [f"overrides = {_toml_value(list(spec.overrides))}", f"warmup = {_toml_value(spec.warmup)}",
              f"phases = {_toml_value(list(spec.phases))}", "", "[sweep]"]
    for axis in _SWEEP_KEYS_ORDERED:
        lines.append(f"{axis} = {_toml_value(_plain(getattr(spec.sweep, axis)))}")
    return "\n".join(lines) + "\n"


_SWEEP_KEYS_ORDERED = tuple(f.name for f in dataclasses.fields(Sweep))


# -- cases ---------------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Case:
    """One physics run of the study (one flight): the sweep's values and the scenario they resolve to."""

    controller: str
    horizon: int | None  # NMPC shooting intervals in effect; None for se3
    speed_scale: float
    wind: Wind
    inflation: float  # the consuming footprint's inflation it flew with (metrics.csv flown_margin's)
    scenario: Scenario
    toml: str  # the resolved scenario, every default filled in: what the run directory's scenario.toml holds
    key: str  # hash of `toml`: the case's run directory name and cache key

    @property
    def flight(self) -> tuple:
        """Everything that shapes the flight (inflation does not: it is replayed, never flown)."""
        return (self.controller, self.horizon, self.speed_scale, self.wind)

    @property
    def flight_label(self) -> str:
        controller = self.controller if self.horizon is None else f"{self.controller} h={self.horizon}"
        return f"{controller}, speed x{self.speed_scale:g}, {self.wind.label}"

    @property
    def label(self) -> str:
        return self.flight_label

    @property
    def flight_profile(self) -> str:
        """The [flight] profile the case flies: "ideal" for a scenario without a [flight] section (today's flight)."""
        flight = getattr(self.scenario, "flight", None)
        return str(getattr(flight, "profile", "ideal")) if flight is not None else "ideal"

    @property
    def v_max(self) -> float:
        """The case's speed bound in m/s."""
        return self.scenario.speeds.v_max * self.scenario.world.scale


def case_key(toml: str) -> str:
    return hashlib.sha256(toml.encode()).hexdigest()[:16]


def scenario_path(spec: StudySpec) -> Path:
    """The spec's base scenario file (a shipped name or a path)."""
    try:
        return scenarios.resolve_path(spec.scenario)  # the `run` command's lookup
    except ScenarioError as error:
        raise StudyError(f"scenario: {error}") from None


def expand_cases(spec: StudySpec) -> tuple[Case, ...]:
    """Every case of the spec, each scenario validated, in sweep order; raises before anything runs."""
    profile = (f"flight.profile={spec.flight_profile}",) if spec.flight_profile and "flight" in scenarios.SECTIONS else ()
    base = scenarios.load(scenario_path(spec), overrides=profile + tuple(spec.overrides))
    seed = base.seed if spec.seed is None else spec.seed
    sweep = spec.sweep
    from mjtestbed.controllers import config_class

    cases: dict[str, Case] = {}
    for kind in sweep.controller:
        # switching controller drops the base scenario's options, which belong to the other kind
        options = dict(base.controller.options) if base.controller.kind == kind else {}
        if kind == "nmpc":
            default = options.get("horizon", config_class("nmpc").__dataclass_fields__["horizon"].default)
            horizons = sweep.horizon or (default,)
        else:
            horizons = (None,)
        for horizon in horizons:
            # the horizon in effect is always written out, so that it is part of the case's hash
            case_options = options if horizon is None else {**options, "horizon": horizon}
            controller = ControllerSection(kind=kind, options=types.MappingProxyType(dict(case_options)))
            for scale in sweep.speed_scale:
                speeds = dataclasses.replace(base.speeds, v_min=base.speeds.v_min * scale,
                                             v_max=base.speeds.v_max * scale, learning=base.speeds.learning * scale)
                for wind in sweep.wind:
                    world = dataclasses.replace(base.world, wind_speed=float(wind.speed),
                                                gust_intensity=float(wind.gust))
                    scenario = base.replace(mode="physics", seed=seed, controller=controller, speeds=speeds,
                                            world=world)
                    toml = scenarios.to_toml(scenario)
                    case = Case(kind, horizon, float(scale), wind, float(base.sensor.consume_inflation), scenario,
                                toml, case_key(toml))
                    cases.setdefault(case.key, case)
    return tuple(cases.values())
