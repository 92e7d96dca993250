"""The package as a user installs it: a wheel and an sdist built from the project's files, the wheel in
a fresh virtual environment outside the checkout, run from another directory."""

from __future__ import annotations

import subprocess
import sys
import tarfile
import venv
import zipfile
from pathlib import Path

import pytest
import tomllib

ROOT = Path(__file__).resolve().parent.parent


def test_every_package_folder_is_listed_in_pyproject():
    """pyproject lists the packages by hand (package-dir maps three top-level folders): none forgotten."""
    listed = set(tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["setuptools"]["packages"])
    found = {str(p.parent.relative_to(ROOT)).replace("/", ".") for p in (ROOT / "mjtestbed").rglob("__init__.py")}
    found |= {"mjtestbed.controllers", "mjtestbed.scenarios", "mjtestbed.assets"}
    assert listed == found


@pytest.fixture(scope="module")
def dist(tmp_path_factory):
    """The wheel and sdist, built from a copy of the tracked files (the checkout stays clean)."""
    source = tmp_path_factory.mktemp("source")
    subprocess.run(["tar", "-C", str(ROOT), "--exclude=.git", "--exclude=runs", "--exclude=studies",
                    "--exclude=__pycache__", "--exclude=*.egg-info", "--exclude=build", "--exclude=dist",
                    "-cf", str(source / "src.tar"), "."], check=True)
    (source / "src").mkdir()
    subprocess.run(["tar", "-C", str(source / "src"), "-xf", str(source / "src.tar")], check=True)
    out = tmp_path_factory.mktemp("dist")
    built = subprocess.run([sys.executable, "-m", "build", "--no-isolation", "--wheel", "--sdist", "--outdir",
                            str(out), str(source / "src")], capture_output=True, text=True)
    assert built.returncode == 0, built.stdout[-2000:] + built.stderr[-2000:]
    return next(out.glob("*.whl")), next(out.glob("*.tar.gz"))


@pytest.mark.slow
def test_wheel_and_sdist_carry_the_scenarios_and_models_under_one_name(dist):
    wheel, sdist = dist
    names = zipfile.ZipFile(wheel).namelist()
    for needed in ("mjtestbed/scenarios/paper.toml", "mjtestbed/scenarios/four_robots.toml",
                   "mjtestbed/assets/quadrotor/quadrotor.xml", "mjtestbed/assets/quadrotor/scene.xml",
                   "mjtestbed/assets/quadrotor/README.md", "mjtestbed/controllers/nmpc.py",
                   "mjtestbed/controllers/hpipm.py", "mjtestbed/planning/cells.py"):
        assert needed in names, needed
    assert not [n for n in names if n.startswith("controllers/")]  # no top-level `controllers` package
    members = tarfile.open(sdist).getnames()
    assert any(n.endswith("scenarios/paper.toml") for n in members)
    assert any(n.endswith("assets/quadrotor/quadrotor.xml") for n in members)


@pytest.mark.slow
def test_wheel_installs_in_a_fresh_venv_and_flies_from_another_directory(dist, tmp_path):
    wheel, _ = dist
    env_dir = tmp_path / "venv"
    # the dependencies (MuJoCo, casadi, ...) come from this interpreter's site-packages; the package
    # itself only from the wheel (a PathFinder hit in the venv comes before any editable install)
    venv.create(env_dir, system_site_packages=True, with_pip=True)
    python = env_dir / "bin" / "python"
    subprocess.run([python, "-m", "pip", "install", "--quiet", "--no-deps", "--no-index", str(wheel)], check=True)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()

    def run(*args, check=True):
        return subprocess.run(args, cwd=elsewhere, capture_output=True, text=True, check=check, timeout=600)

    located = run(python, "-c", "import mjtestbed; print(mjtestbed.__file__)").stdout.strip()
    assert located.startswith(str(env_dir)), located
    listed = run(env_dir / "bin" / "mjtestbed", "scenarios").stdout
    assert "paper" in listed and "four_robots" in listed
    flown = run(env_dir / "bin" / "mjtestbed", "run", "--mode", "kinematic", "--out", "kin", "--no-render", "--quiet",
                "--set", "loop.learning_laps=0.2", "--set", "loop.shaping_iterations=5", "--set", "loop.settle_periods=0")
    assert (elsewhere / "kin" / "summary.json").is_file(), flown.stderr
    assert '"status": "completed"' in (elsewhere / "kin" / "summary.json").read_text()
    assert run(python, "-c", "import controllers", check=False).returncode != 0
