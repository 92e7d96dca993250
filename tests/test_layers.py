"""The house's import rules (DESIGN.md section 2): imports run one way, and there is no cycle.

Every import of every module of mjtestbed/ and controllers/ is read with `ast` (module-level and the
lazy ones inside functions alike: a lazy import is still a dependency), without importing anything.
"""

from __future__ import annotations

import ast
import dataclasses
import graphlib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
# folder -> the package it installs as (pyproject.toml's package-dir)
PACKAGES = {"mjtestbed": "mjtestbed", "controllers": "mjtestbed.controllers"}

# Lowest first: a module may import its own layer and those below it, never one above.
LAYERS = (
    ("mjtestbed.errors",),
    ("mjtestbed.controllers",),
    ("mjtestbed.checks", "mjtestbed.toml_writer", "mjtestbed.profiles", "mjtestbed.scenario", "mjtestbed.rundir",
     "mjtestbed.provenance"),
    ("mjtestbed.planning",),
    ("mjtestbed.flight",),
    ("mjtestbed.output",),
    ("mjtestbed.runtime",),
    ("mjtestbed.study", "mjtestbed.bench"),
    ("mjtestbed.api", "mjtestbed.cli", "mjtestbed"),  # the Python run, the command and the front door
)
# Third-party packages a layer must not import (planning/ is the paper's math alone).
FORBIDDEN_THIRD_PARTY = {
    "mjtestbed.planning": ("mujoco", "dm_control", "casadi", "rerun", "matplotlib"),
    "mjtestbed.controllers": ("mujoco", "dm_control", "rerun", "matplotlib"),
    "mjtestbed.errors": ("numpy", "mujoco", "casadi", "numba"),
    # the separation filter is plain geometry, unit-tested without a simulator
    "mjtestbed.flight.separation": ("mujoco", "dm_control", "casadi", "rerun", "matplotlib"),
}


def _module_name(path: Path) -> str:
    folder, *parts = path.relative_to(ROOT).with_suffix("").parts
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join([PACKAGES[folder], *parts])


def _modules() -> dict[str, Path]:
    return {_module_name(p): p for folder in PACKAGES for p in (ROOT / folder).rglob("*.py")}


def _type_checking_only(tree: ast.AST) -> set[int]:
    """ids of the import nodes under `if TYPE_CHECKING:` (annotations only: never executed)."""
    skipped = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.If) and getattr(node.test, "id", getattr(node.test, "attr", None)) == "TYPE_CHECKING":
            skipped.update(id(child) for stmt in node.body for child in ast.walk(stmt))
    return skipped


def _imports(name: str, path: Path, *, runtime_only: bool = False) -> set[str]:
    """Every module `name` imports (absolute names; `from a import b` counts b when b is a module);
    ``runtime_only`` leaves out the imports under `if TYPE_CHECKING:`."""
    package = name if path.name == "__init__.py" else name.rpartition(".")[0]
    found = set()
    tree = ast.parse(path.read_text())
    skipped = _type_checking_only(tree) if runtime_only else set()
    for node in ast.walk(tree):
        if id(node) in skipped:
            continue
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            base = node.module or ""
            if node.level:
                up = package.split(".")[: len(package.split(".")) - node.level + 1]
                base = ".".join(up + ([base] if base else []))
            found.add(base)
            found.update(f"{base}.{alias.name}" for alias in node.names)
    return found


MODULES = _modules()
PROJECT_IMPORTS = {
    name: {m for m in _imports(name, path) if m in MODULES and m != name} for name, path in MODULES.items()
}
RUNTIME_IMPORTS = {
    name: {m for m in _imports(name, path, runtime_only=True) if m in MODULES and m != name}
    for name, path in MODULES.items()
}


def _layer(name: str) -> int:
    """The layer of a module: of the longest prefix in LAYERS that is a package it sits in, except
    that the front door `mjtestbed` covers itself only (a new module must be given a layer)."""
    best, rank = -1, None
    for i, layer in enumerate(LAYERS):
        for prefix in layer:
            inside = name == prefix or (name.startswith(prefix + ".") and prefix != "mjtestbed")
            if inside and len(prefix) > best:
                best, rank = len(prefix), i
    assert rank is not None, f"{name} is in no layer: add it to LAYERS"
    return rank


def test_controllers_import_nothing_of_mjtestbed():
    """controllers/ stands alone (the model constants come in as its own QuadrotorParams)."""
    for name, deps in PROJECT_IMPORTS.items():
        if name.startswith("mjtestbed.controllers"):
            outside = sorted(m for m in deps if not m.startswith("mjtestbed.controllers") and m != "mjtestbed")
            assert not outside, f"{name} imports {outside}"


def test_every_module_has_a_layer():
    for name in MODULES:
        _layer(name)


@pytest.mark.parametrize("name", sorted(MODULES))
def test_imports_run_downward(name):
    upward = sorted(m for m in PROJECT_IMPORTS[name]
                    if _layer(m) > _layer(name) and not name.startswith(m + "."))  # a package's own __init__
    assert not upward, f"{name} (layer {_layer(name)}) imports {upward} from higher layers"


@pytest.mark.parametrize("prefix", sorted(FORBIDDEN_THIRD_PARTY))
def test_third_party_kept_out(prefix):
    for name, path in MODULES.items():
        if name == prefix or name.startswith(prefix + "."):
            bad = sorted(m for m in _imports(name, path) if m.split(".")[0] in FORBIDDEN_THIRD_PARTY[prefix])
            assert not bad, f"{name} imports {bad}"


def test_no_import_cycle():
    # a package imports its own submodules through __init__; the edge parent -> child is not a cycle's.
    # Imports for annotations only (under TYPE_CHECKING) never run, so they close no cycle.
    graph = {name: {m for m in deps if not m.startswith(name + ".")} for name, deps in RUNTIME_IMPORTS.items()}
    try:
        graphlib.TopologicalSorter(graph).prepare()
    except graphlib.CycleError as error:
        pytest.fail(f"import cycle: {' -> '.join(error.args[1])}")


def test_the_checker_sees_a_cycle_and_an_upward_import(tmp_path):
    """The rules above can fail: a two-module cycle and a planning -> flight import are caught."""
    graph = {"a": {"b"}, "b": {"a"}}
    with pytest.raises(graphlib.CycleError):
        graphlib.TopologicalSorter(graph).prepare()
    assert _layer("mjtestbed.flight.physics") > _layer("mjtestbed.planning.planner")
    source = tmp_path / "x.py"
    source.write_text("from mjtestbed.flight import physics\nimport mjtestbed.controllers.nmpc as n\n")
    assert {"mjtestbed.flight", "mjtestbed.flight.physics", "mjtestbed.controllers.nmpc"} <= _imports("mjtestbed.planning.x", source)


def test_planner_settings_come_from_the_scenario_only():
    """PlannerSettings has no defaults of its own: every value is the scenario's (one default each)."""
    from mjtestbed import scenario as scenarios
    from mjtestbed.planning.planner import PlannerSettings
    from mjtestbed.runtime.loop import planner_settings

    assert all(f.default is dataclasses.MISSING for f in dataclasses.fields(PlannerSettings))
    scenario = scenarios.load(scenarios.default_path(), overrides=[
        "sensor.consumption_rate=777", "planner.gain=12", "speeds.v_max=0.4", "sensor.rho=0.1"])
    settings = planner_settings(scenario)
    assert (settings.consumption_rate, settings.gain, settings.v_max, settings.rho) == (777.0, 12.0, 0.4, 0.1)


def test_front_door_exports_resolve_and_import_nothing_heavy():
    """`import mjtestbed` pulls in neither numpy nor MuJoCo; each exported name resolves to its object."""
    import subprocess
    import sys

    code = ("import sys, mjtestbed; heavy = [m for m in ('numpy', 'mujoco', 'numba', 'casadi') if m in sys.modules];"
            "print(heavy); s = mjtestbed.load_scenario('paper', overrides=['mode=kinematic']); print(s.mode)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True, cwd=ROOT).stdout
    assert out.split("\n")[:2] == ["[]", "kinematic"]
    import mjtestbed

    for name in mjtestbed.__all__:
        assert getattr(mjtestbed, name) is not None
    with pytest.raises(AttributeError):
        mjtestbed.no_such_thing  # noqa: B018
