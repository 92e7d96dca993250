"""Studies that tell the truth and survive faults: a code change re-flies the cache (or --reuse-stale
keeps it, said so), no verdict without settling, one study per directory, workers die with a killed
driver, a dead Ray address writes nothing. Every study here is real MuJoCo runs of a second or two.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest

from mjtestbed import provenance
from mjtestbed.cli import main
from mjtestbed.study import StudySpec, Sweep, Wind, cached_state, case_dir, expand_cases, run_study, spec_to_toml
from mjtestbed.study.analysis import measure_run
from mjtestbed.study.execute import study_lock

REPO = Path(__file__).resolve().parent.parent
TINY = StudySpec(name="tiny", overrides=("loop.learning_laps=0.1", "loop.shaping_iterations=1", "loop.settle_periods=0"),
                 sweep=Sweep(speed_scale=(1.0, 2.0), wind=(Wind(),), controller=("nmpc",), horizon=(10,), inflation=(0.0,)))


def test_code_fingerprint_is_the_version_and_a_hash_of_the_source():
    fingerprint = provenance.code_fingerprint()
    version, _, digest = fingerprint.partition("+")
    from mjtestbed import __version__

    assert version == __version__ and len(digest) == 16 and int(digest, 16) >= 0
    assert provenance.code_fingerprint() is fingerprint  # once per process


@pytest.mark.slow
def test_a_code_change_reflies_every_case_unless_reuse_stale(tmp_path, monkeypatch, capsys):
    out = tmp_path / "study"
    first = run_study(TINY, out, workers=1, progress=False)
    assert first.completed and len(first.ran) == 2
    cases = expand_cases(TINY)
    assert {(case_dir(out, c) / "code.txt").read_text().strip() for c in cases} == {provenance.code_fingerprint()}
    assert run_study(TINY, out, workers=1, progress=False).ran == ()  # same code: all cached

    monkeypatch.setattr(provenance, "code_fingerprint", lambda: "0.1.0+0123456789abcdef")  # the package changed
    assert {cached_state(case_dir(out, c), c) for c in cases} == {"stale"}
    spec_file = tmp_path / "tiny.toml"
    spec_file.write_text(spec_to_toml(TINY))
    # kept on purpose: nothing flown, every case marked stale in the summary and the report
    assert main(["study", "tracking", str(spec_file), "--out", str(out), "--quiet", "--reuse-stale", "--json"]) == 0
    captured = capsys.readouterr()
    summary = json.loads(captured.out)
    assert summary["ran"] == 0 and summary["stale"] == 2 and all(f["stale"] for f in summary["flights"])
    assert "2 stale, kept with --reuse-stale" in captured.err
    report = (out / "results.md").read_text()
    assert "**Stale cases**: 2 case(s)" in report and all(c.key in report for c in cases)
    assert all(c["stale"] for c in json.loads((out / "study.json").read_text())["cases"])
    # without it: every case flown again by the new code
    again = run_study(TINY, out, workers=1, progress=False)
    assert set(again.ran) == {c.key for c in cases} and not any(r.stale for r in again.results)
    assert {(case_dir(out, c) / "code.txt").read_text().strip() for c in cases} == {"0.1.0+0123456789abcdef"}
    assert "Stale cases" not in (out / "results.md").read_text()


@pytest.mark.slow
def test_the_quick_study_is_a_smoke_test_with_no_recommendation(tmp_path, capsys):
    out = tmp_path / "quick"
    assert main(["study", "tracking", "--quick", "--out", str(out), "--quiet", "--workers", "1"]) == 0
    printed = capsys.readouterr().out.splitlines()
    assert len(printed) == 3 and printed[-1] == f"full table: {out / 'results.md'}"  # short; the table is in the file
    report = (out / "results.md").read_text()
    settled = [measure_run(d, warmup=0.5, phases=("learning", "settling")).settling_time > 0
               for d in sorted((out / "cases").iterdir())]
    assert settled == [False, False]  # the quick budget never reaches settling ...
    assert "**No verdict**" in report and "smoke test" in report  # ... so it says it is a smoke test
    assert "reaches the LP margin" not in report and "is enough" not in report and "not enough" not in report
    assert all(line.endswith("never reached settling (raise loop.shaping_iterations / loop.settle_periods)")
               for line in printed[:2])


@pytest.mark.slow
def test_a_settled_run_gives_a_verdict(kinematic_paper_run):
    """The converse: a run that reached settling with S > 0 and a settled flown margin recommends."""
    run_dir, summary = kinematic_paper_run
    m = measure_run(run_dir, warmup=0.5, phases=("learning", "settling"), inflations=(0.0, 0.05))
    assert m.insufficient is None, m.insufficient
    assert m.settling_time > m.slowest_period > 0 and m.final_margin > 0
    assert 0 <= m.inflation_to_lp <= 1 and 0 <= m.inflation_to_positive <= m.inflation_to_lp


def test_a_second_study_into_the_same_directory_is_refused(tmp_path, capsys):
    out = tmp_path / "study"
    out.mkdir()
    with study_lock(out):
        before = sorted(p.name for p in out.iterdir())
        assert main(["study", "tracking", "--quick", "--out", str(out), "--quiet"]) == 2
        assert sorted(p.name for p in out.iterdir()) == before  # nothing written
    message = capsys.readouterr().err.strip()
    assert message.startswith("mjtestbed: error: --out ") and "in use by another study (pid " in message
    assert "\n" not in message


def test_a_dead_ray_address_is_one_line_and_writes_nothing(tmp_path, capsys):
    out = tmp_path / "study"
    assert main(["study", "tracking", "--quick", "--out", str(out), "--backend", "ray", "--address", "127.0.0.1:1"]) == 2
    message = capsys.readouterr().err.strip()
    assert message.startswith("mjtestbed: error: address '127.0.0.1:1': no Ray cluster answers there")
    assert "\n" not in message and not out.exists()


def _session(sid: int) -> list[int]:
    """Live (not zombie) processes of session ``sid``."""
    members = []
    for entry in Path("/proc").iterdir():
        if not entry.name.isdigit():
            continue
        try:
            fields = (entry / "stat").read_text().rpartition(")")[2].split()
        except OSError:
            continue
        if int(fields[3]) == sid and fields[0] != "Z":  # fields: state ppid pgrp session ...
            members.append(int(entry.name))
    return members


@pytest.mark.slow
def test_workers_die_with_a_killed_driver_and_the_study_resumes(tmp_path, capsys):
    spec = StudySpec(name="killed", overrides=("loop.learning_laps=0.5", "loop.shaping_iterations=1",
                                               "loop.settle_periods=0"),
                     sweep=Sweep(speed_scale=(1.0, 1.5), wind=(Wind(),), controller=("nmpc",), horizon=(10,),
                                 inflation=(0.0,)))
    spec_file = tmp_path / "killed.toml"
    spec_file.write_text(spec_to_toml(spec))
    out = tmp_path / "study"
    env = {**os.environ, "PYTHONPATH": str(REPO) + os.pathsep + os.environ.get("PYTHONPATH", "")}
    driver = subprocess.Popen([sys.executable, "-m", "mjtestbed.cli", "study", "tracking", str(spec_file), "--out",
                               str(out), "--quiet", "--workers", "1"], env=env, start_new_session=True,
                              stdout=subprocess.DEVNULL, stderr=subprocess.PIPE)
    try:
        deadline = time.monotonic() + 120
        while not list(out.glob("cases/*/summary.json")):  # a worker is flying a case
            assert driver.poll() is None, driver.stderr.read().decode()
            assert time.monotonic() < deadline, "no case started"
            time.sleep(0.2)
        workers = [pid for pid in _session(driver.pid) if pid != driver.pid]
        assert workers  # the pool worker (and multiprocessing's resource tracker)
        # the directory is taken while the driver lives
        assert main(["study", "tracking", str(spec_file), "--out", str(out), "--quiet"]) == 2
        assert "in use by another study" in capsys.readouterr().err
        os.kill(driver.pid, signal.SIGKILL)
        driver.wait(timeout=10)
        deadline = time.monotonic() + 10
        while _session(driver.pid) and time.monotonic() < deadline:
            time.sleep(0.1)
        assert _session(driver.pid) == [], "a worker outlived its driver"
    finally:
        if driver.poll() is None:
            os.killpg(driver.pid, signal.SIGKILL)
            driver.wait()
        for pid in _session(driver.pid):
            os.kill(pid, signal.SIGKILL)
    # the lock died with the driver; the resume flies what the killed run left unfinished
    resumed = run_study(spec, out, workers=1, progress=False)
    assert resumed.completed and len(resumed.ran) >= 1


def test_bench_list_json_is_one_object_naming_every_benchmark(capsys):
    from mjtestbed.bench import BENCHMARKS

    assert main(["bench", "list", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert listed == {name: text for name, (_, text) in BENCHMARKS.items()} and listed


def test_scenarios_json_lists_the_shipped_scenarios(capsys):
    from mjtestbed import scenario

    assert main(["scenarios", "--json"]) == 0
    listed = json.loads(capsys.readouterr().out)
    assert sorted(listed) == sorted(p.stem for p in scenario.shipped()) and "paper" in listed
