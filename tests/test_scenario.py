"""Scenario files: the paper's numbers, round trip, and one clear line for every kind of bad input."""

import subprocess
import sys

import pytest
import tomllib

from mjtestbed import scenario as scenarios
from mjtestbed.cli import main


def test_paper_scenario_holds_section_iv():
    s = scenarios.load(scenarios.default_path())
    assert (s.robots.count, s.robots.waypoints) == (2, 44)
    assert (s.field.sigma, s.field.rho_trunc, s.field.value) == (0.4, 0.2, 60.0)
    assert s.field.active == (3, 4, 5, 10, 15, 20, 23, 24, 25)
    assert (s.planner.gain, s.planner.neighbour_weight, s.planner.sensing_weight) == (90.0, 6.0, 150.0)
    assert (s.adaptation.gamma, s.adaptation.adaptation_gain, s.adaptation.learning_weight) == (3000.0, 1.0, 3.0)
    assert s.adaptation.consensus == 20.0 and s.planner.dwell == 0.009 and s.planner.dt == 0.01
    assert s.sensor.rho == 0.12 and s.sensor.consume_radius == pytest.approx(0.126)
    assert s.planner.poi_grid == 10 and s.mode == "physics"


def test_written_scenario_reads_back_identical():
    s = scenarios.load(scenarios.default_path(), overrides=["robots.count=3", "sensor.rho=0.1"])
    assert scenarios.from_dict(tomllib.loads(scenarios.to_toml(s))) == s


def test_every_shipped_scenario_is_valid():
    assert scenarios.shipped()
    for path in scenarios.shipped():
        scenarios.load(path)


BAD = {
    "unknown key": ("[planner]\ngains = 3\n", "planner.gains is not a known setting"),
    "wrong type": ("[planner]\ngain = 'fast'\n", "planner.gain must be a number"),
    "negative gain": ("[planner]\ngain = -90\n", "planner.gain must be a number in (0, 1e+06]"),
    "no robots": ("[robots]\ncount = 0\n", "robots.count must be an integer in 1..64 (at most 64"),
    "outside Q": (
        "[robots]\ncount = 1\nwaypoints = 3\ninitial_paths = [[[0.1, 0.1], [0.5, 1.5], [0.9, 0.1]]]\n",
        "robots.initial_paths[0] waypoints must be [x, y] inside Q",
    ),
    "bad TOML": ("[planner\n", "is not valid TOML"),
    "rates": ("[loop]\ncontrol_hz = 55\n", "loop.control_hz must be an integer multiple of loop.outer_hz"),
    "top margin": ("[render]\ntop_margin = 1.5\n", "render.top_margin must be a number in [0, 1]"),
    "label": ("[render]\nlabel = 1\n", "render.label must be true or false"),
    "no acceleration": ("[speeds]\naccel_max = 0.0\n", "speeds.accel_max must be a positive number"),
    "acceleration flag": ("[speeds]\naccel_max = true\n", "speeds.accel_max must be"),
    "truncation guard": ("[adaptation]\ntruncation_guard = -1\n",
                         "adaptation.truncation_guard must be a number in [0, 10] (position-fix stds)"),
}


@pytest.mark.parametrize("case", sorted(BAD))
def test_bad_scenario_file_gives_one_line_exit_2_and_no_files(case, tmp_path, capsys):
    text, message = BAD[case]
    path = tmp_path / "bad.toml"
    path.write_text(text)
    out = tmp_path / "run"
    assert main(["run", str(path), "--out", str(out), "--quiet"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and message in err[0], err
    assert not out.exists()


def test_missing_file_and_bad_override(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.toml"), "--out", str(tmp_path / "a")]) == 2
    assert "neither a file nor a shipped scenario" in capsys.readouterr().err
    assert main(["run", "--set", "speeds.v_min=2", "--out", str(tmp_path / "b")]) == 2
    assert "speeds.v_min must be below speeds.v_max" in capsys.readouterr().err
    assert main(["run", "--set", "nonsense", "--out", str(tmp_path / "c")]) == 2
    assert "must look like section.key=value" in capsys.readouterr().err
    assert not any(tmp_path.iterdir())


def test_an_earlier_run_is_never_overwritten(tmp_path, capsys):
    out = tmp_path / "run"
    out.mkdir()
    (out / "summary.json").write_text("{}")
    assert main(["run", "--mode", "kinematic", "--out", str(out), "--quiet"]) == 2
    assert "not empty" in capsys.readouterr().err
    assert (out / "summary.json").read_text() == "{}"


def test_console_script_exit_status_and_no_traceback(tmp_path):
    bad = tmp_path / "bad.toml"
    bad.write_text("mode = 'flying'\n")
    result = subprocess.run([sys.executable, "-m", "mjtestbed.cli", "run", str(bad), "--out", str(tmp_path / "x")],
                            capture_output=True, text=True, timeout=120)
    assert result.returncode == 2
    assert "Traceback" not in result.stderr
    assert result.stderr.strip() == "mjtestbed: error: mode must be one of 'physics', 'kinematic', got 'flying'"
