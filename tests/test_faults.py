"""Fault injection: whatever stops a run, summary.json tells the truth and every file left reads back.

Full disks (a real 512 kB tmpfs where this machine lets a test mount one, else an OSError(ENOSPC)
injected at the writer), signals sent to a real `mjtestbed run` process at several moments, a killed
process, truncated and garbage files, broken runs (health checks), absurd settings, nasty names.
Runs are the paper's kinematic scenario cut short (a few seconds).
"""

from __future__ import annotations

import errno
import json
import os
import signal
import stat
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import tomllib
from hypothesis import given, settings
from hypothesis import strategies as st

from mjtestbed import rundir as rundir_module
from mjtestbed import scenario as scenarios
from mjtestbed import toml_writer
from mjtestbed.cli import main
from mjtestbed.flight.fleet import KinematicFleet
from mjtestbed.output.recording_read import read_recording
from mjtestbed.rundir import RESERVE, read_metrics, slug
from mjtestbed.runtime import stops

SHORT = ["--mode", "kinematic", "--set", "loop.shaping_iterations=5", "--set", "loop.settle_periods=0", "--quiet"]
FIGURES = 8  # Figs. 4-11


# -- helpers -----------------------------------------------------------------------------------------
def assert_readable(out: Path, *, recording: str = "complete") -> dict:
    """Every file of the run directory reads back; returns the summary.

    recording: "complete" (closed normally), "partial" (read with allow_partial) or "none".
    """
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] in ("completed", "interrupted", "failed")
    metrics = read_metrics(out)
    scenario = scenarios.load(out / "scenario.toml")
    n, w = scenario.robots.count, scenario.robots.waypoints
    paths = np.load(out / "paths.npz")
    assert paths["waypoints"].shape[1:] == (n, w, 2) and paths["waypoints"].ndim == 4
    assert len(paths["iteration"]) == len(paths["waypoints"]) == len(paths["accumulation"])
    trajectory = np.load(out / "trajectory.npz")
    assert trajectory["position"].shape[1:] == (n, 3) and len(trajectory["time"]) == len(trajectory["position"])
    if recording != "none":
        contents = read_recording(out / "recording.rrd", allow_partial=recording == "partial")
        assert contents.complete == (recording == "complete")
    leftovers = [p.name for p in out.rglob("*") if p.name.endswith(".tmp") or p.name == RESERVE]
    if summary["status"] != "running":
        assert not leftovers, leftovers
    assert len(metrics["iteration"]) >= summary["iterations"]["learning"] + summary["iterations"]["shaping"] - 1
    return summary


def launch(out: Path, *extra: str, render: bool = False) -> subprocess.Popen:
    """`mjtestbed run` in its own session (so a signal reaches it alone, and SIGINT is not ignored)."""
    command = [sys.executable, "-m", "mjtestbed.cli", "run", *SHORT, "--out", str(out), *extra]
    if not render:
        command.append("--no-render")
    return subprocess.Popen(command, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, env={**os.environ, "PYTHONUNBUFFERED": "1"})


def wait_for(condition, process: subprocess.Popen, timeout: float = 120.0) -> None:
    deadline = time.monotonic() + timeout
    while not condition():
        assert process.poll() is None, f"the run ended first: {process.communicate()}"
        assert time.monotonic() < deadline, "timed out"
        time.sleep(0.02)


def rows(out: Path) -> list[str]:
    path = out / "metrics.csv"
    return path.read_text().splitlines()[1:] if path.exists() else []


def one_error_line(err: str) -> str:
    lines = [line for line in err.strip().splitlines() if line.strip()]
    assert len(lines) == 1 and "Traceback" not in err, err
    return lines[0]


@pytest.fixture
def tmpfs(tmp_path):
    """A mount factory: a real tmpfs of the given size (and options), unmounted afterwards; skips
    where mounting is not allowed (the injected-ENOSPC tests cover those machines)."""
    mounted = []

    def mount(size: str = "512k", options: str = "") -> Path:
        where = tmp_path / f"mnt{len(mounted)}"
        where.mkdir()
        opts = f"size={size}" + (f",{options}" if options else "")
        result = subprocess.run(["mount", "-t", "tmpfs", "-o", opts, "tmpfs", str(where)], capture_output=True)
        if result.returncode != 0:
            pytest.skip(f"cannot mount a tmpfs here: {result.stderr.decode().strip()}")
        mounted.append(where)
        return where

    yield mount
    for where in mounted:
        subprocess.run(["umount", "-l", str(where)], capture_output=True)


class FullDisk:
    """An injected full disk at rundir.atomic_write and the metrics writer: once ``full``, every write
    fails with ENOSPC, except after the run directory's reserve was freed (as on a real disk, where
    freeing it makes room) unless ``hard``."""

    def __init__(self, monkeypatch, *, after_rows: int | None = None, hard: bool = False):
        self.full = after_rows == 0
        self.hard = hard
        self.rows = 0
        self.after_rows = after_rows
        atomic_write, write_row = rundir_module.atomic_write, rundir_module.RunDirectory._write_row
        disk = self

        def refusing_atomic_write(path, write):
            path = Path(path)
            if disk.refuses(path.parent):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC), str(path))
            return atomic_write(path, write)

        def refusing_write_row(self, row):
            disk.rows += 1
            if disk.after_rows is not None and disk.rows > disk.after_rows:
                disk.full = True
            if disk.refuses(self.path):
                raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))
            return write_row(self, row)

        monkeypatch.setattr(rundir_module, "atomic_write", refusing_atomic_write)
        monkeypatch.setattr(rundir_module.RunDirectory, "_write_row", refusing_write_row)

    def refuses(self, folder: Path) -> bool:
        reserve_freed = (folder / "summary.json").exists() and not (folder / RESERVE).exists()
        return self.full and (self.hard or not reserve_freed)


# -- a full disk -------------------------------------------------------------------------------------
def test_disk_full_mid_run_fails_with_the_error_and_every_file_reads_back(tmp_path, monkeypatch, capsys):
    FullDisk(monkeypatch, after_rows=40)
    out = tmp_path / "run"
    assert main(["run", *SHORT, "--no-render", "--out", str(out)]) == 1
    summary = assert_readable(out)
    assert summary["status"] == "failed" and "No space left on device" in summary["error"]
    assert summary["iterations"]["learning"] == 39  # the 40th row was refused
    assert len(read_metrics(out)["iteration"]) == 39  # whole lines only
    assert "failed" in capsys.readouterr().err


def test_disk_refusing_even_the_summary_says_so_on_stderr(tmp_path, monkeypatch, capsys):
    FullDisk(monkeypatch, after_rows=40, hard=True)
    out = tmp_path / "run"
    assert main(["run", *SHORT, "--no-render", "--out", str(out)]) == 1
    err = capsys.readouterr().err
    assert f"summary.json of {out} could not be written" in err and '"status": "failed"' in err
    assert "No space left on device" in err


def test_disk_full_at_start_is_one_line_exit_1_and_leaves_no_folder(tmp_path, monkeypatch, capsys):
    disk = FullDisk(monkeypatch, after_rows=0)
    out = tmp_path / "run"
    assert main(["run", *SHORT, "--no-render", "--out", str(out)]) == 1
    assert "No space left on device" in one_error_line(capsys.readouterr().err)
    assert not out.exists()
    monkeypatch.chdir(tmp_path)  # the default --out too: no empty runs/<name>-<time> left behind
    assert main(["run", *SHORT, "--no-render"]) == 1
    assert list((tmp_path / "runs").iterdir()) == []
    disk.full, disk.after_rows = False, None  # room again: the same --out is accepted
    capsys.readouterr()
    assert main(["run", *SHORT, "--no-render", "--out", str(out)]) == 0
    assert_readable(out, recording="complete")


@pytest.mark.slow
def test_a_real_full_disk_mid_run_and_at_start(tmpfs):
    disk = tmpfs("512k")
    out = disk / "run"
    process = launch(out, render=False)  # with its recording: the largest file
    _, err = process.communicate(timeout=180)
    assert process.returncode == 1, err
    summary = assert_readable(out, recording="partial")
    assert summary["status"] == "failed" and "Errno 28" in summary["error"], summary["error"]
    recorded = read_recording(out / "recording.rrd", allow_partial=True)
    # readable up to its last whole chunk: which entities that holds depends on when rerun's batcher
    # flushed (a start-up pause, e.g. numba loading its cache, reorders the first chunks)
    assert "metrics/stability_margin" in recorded.entity_paths or "world/poi" in recorded.entity_paths
    assert "Traceback" not in err
    # a disk full before the run starts: one line, exit 1, and the same --out works afterwards
    filler = disk / "filler"
    with open(filler, "wb", buffering=0) as stream:
        try:
            while True:
                stream.write(bytes(4096))
        except OSError:
            pass
    other = disk / "second"
    result = subprocess.run([sys.executable, "-m", "mjtestbed.cli", "run", *SHORT, "--no-render", "--out", str(other)],
                            capture_output=True, text=True, timeout=180)
    assert result.returncode == 1 and "No space left on device" in one_error_line(result.stderr)
    assert not other.exists()


def test_out_under_a_file_or_on_a_read_only_disk_is_one_line_exit_2(tmp_path, tmpfs, capsys):
    plain = tmp_path / "file"
    plain.write_text("x")
    assert main(["run", *SHORT, "--out", str(plain / "run")]) == 2
    assert "cannot hold a run: Not a directory" in one_error_line(capsys.readouterr().err)
    read_only = tmpfs("64k", "ro")
    assert main(["run", *SHORT, "--out", str(read_only / "run")]) == 2
    assert "Read-only file system" in one_error_line(capsys.readouterr().err)


# -- signals -----------------------------------------------------------------------------------------
MOMENTS = {
    "start": lambda out: (out / "summary.json").exists(),
    "learning": lambda out: len(rows(out)) >= 40,
    "shaping": lambda out: any(",shaping," in row for row in rows(out)),
}


@pytest.mark.slow
@pytest.mark.parametrize("signum, moment", [(signal.SIGTERM, "start"), (signal.SIGTERM, "learning"),
                                            (signal.SIGHUP, "learning"), (signal.SIGINT, "learning"),
                                            (signal.SIGTERM, "shaping")])
def test_a_stop_signal_ends_the_run_interrupted_with_fresh_files(tmp_path, signum, moment):
    out = tmp_path / "run"
    process = launch(out, "--set", "loop.learning_laps=3", "--set", "loop.shaping_iterations=300", render=False)
    wait_for(lambda: MOMENTS[moment](out), process)
    process.send_signal(signum)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 128 + signum, err
    summary = assert_readable(out)
    assert summary["status"] == "interrupted" and summary["signal"] == signal.Signals(signum).name
    assert summary["error"] is None and "Traceback" not in err
    done = summary["iterations"]
    assert len(read_metrics(out)["iteration"]) == done["learning"] + done["shaping"]
    # flushed with the summary: nothing stale (paths.npz used to lag up to 200 iterations)
    assert len(np.load(out / "paths.npz")["iteration"]) == done["shaping"]
    assert len(np.load(out / "trajectory.npz")["time"]) == 5 * (done["learning"] + done["shaping"])
    if moment == "shaping":
        assert done["shaping"] >= 1


@pytest.mark.slow
def test_a_second_signal_stops_at_once_and_still_ends_interrupted(tmp_path):
    out = tmp_path / "run"
    process = launch(out, "--set", "loop.learning_laps=3", render=False)
    wait_for(lambda: len(rows(out)) >= 20, process)
    process.send_signal(signal.SIGTERM)
    process.send_signal(signal.SIGTERM)
    _, err = process.communicate(timeout=120)
    assert process.returncode == 143, err
    assert assert_readable(out)["status"] == "interrupted"


@pytest.mark.slow
def test_sigint_while_the_figures_are_drawn_never_leaves_completed_with_missing_figures(tmp_path):
    out = tmp_path / "run"
    process = launch(out, "--set", "render.snapshot_iterations=[]", render=True)
    wait_for(lambda: any((out / "figures").glob("*.png")), process)
    process.send_signal(signal.SIGINT)
    _, err = process.communicate(timeout=120)
    summary = assert_readable(out)
    figures = len(list((out / "figures").glob("fig*.png")))
    if summary["status"] == "completed":  # the signal came after the last summary
        assert process.returncode == 0 and figures == FIGURES
    else:
        assert (summary["status"], process.returncode) == ("interrupted", 130), err


@pytest.mark.slow
def test_a_killed_run_keeps_a_recording_readable_to_its_last_flush(tmp_path):
    out = tmp_path / "run"
    # 50 laps: the run cannot end before the kill (a 5-lap run can end within the wait after its 10th row)
    process = launch(out, "--set", "loop.learning_laps=50", render=False)
    wait_for(lambda: len(rows(out)) >= 10, process)
    time.sleep(2.5)  # past the recording's time-based flush (1 s)
    process.kill()
    process.communicate(timeout=60)
    recorded = read_recording(out / "recording.rrd", allow_partial=True)
    assert not recorded.complete
    iterations, _ = recorded.scalars("coef_error")
    assert len(iterations) >= 10  # before, 5000 buffered rows (~100 iterations) were lost
    assert json.loads((out / "summary.json").read_text())["status"] == "running"  # SIGKILL: nothing can say more
    read_metrics(out)
    np.load(out / "paths.npz")
    np.load(out / "trajectory.npz")


@pytest.mark.slow
def test_ctrl_c_during_start_up_is_one_line_exit_130(tmp_path):
    early = before_ours = 0
    for k, delay in enumerate((0.05, 0.1, 0.2, 0.3, 0.45)):
        out = tmp_path / f"run{k}"
        process = launch(out, render=False)
        time.sleep(delay)
        before_the_run = not out.exists()  # still importing (or parsing): nothing written yet
        process.send_signal(signal.SIGINT)
        _, err = process.communicate(timeout=120)
        if "init_import_site" in err or ("Traceback" in err and "mjtestbed" not in err):
            before_ours += 1  # the signal beat Python's own start-up (site, runpy): no line of ours had run yet
            continue
        assert "Traceback" not in err, err
        if before_the_run:
            early += 1
            last = err.strip().splitlines()[-1]
            # the signal may land just after the run directory appeared: then the run itself says so
            # 130, or killed by the SIGINT itself (-2), which a shell reports as 130 too
            assert process.returncode in (130, -signal.SIGINT), err
            assert last == "mjtestbed: interrupted" or (out.exists() and last.startswith("interrupted: ")), err
    assert early >= 1 and early + before_ours >= 2  # the moments did fall into the start-up


def test_ctrl_c_inside_an_extensions_import_is_one_line_exit_130(monkeypatch, capsys):
    """Ctrl-C while a C extension initialises (highspy's) surfaces as "ImportError: initialization
    failed" caused by the KeyboardInterrupt: still the one line and exit 130; any other ImportError is
    not taken for an interrupt."""
    from mjtestbed import cli

    def interrupted_import(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as interrupt:
            raise ImportError("initialization failed") from interrupt

    monkeypatch.setattr(cli, "_cmd_run", interrupted_import)
    assert cli.main(["run", "--out", "unused"]) == 130
    assert capsys.readouterr().err.strip().splitlines() == ["mjtestbed: interrupted"]

    def missing(args):
        raise ImportError("No module named 'highspy'")

    monkeypatch.setattr(cli, "_cmd_run", missing)
    with pytest.raises(ImportError, match="highspy"):
        cli.main(["run", "--out", "unused"])


def test_a_ctrl_c_lost_at_start_up_still_stops_the_command(monkeypatch, capsys):
    """A real SIGINT that Python loses: an extension turns it into an ImportError that does not chain it
    (numpy's "PyCapsule_Import could not import module datetime" was seen), or an import's weakref callback
    only prints it. The command's note of the signal still makes the first one line and exit 130, and a
    run that takes SIGINT over after the lost Ctrl-C stops at its first check, once."""
    from mjtestbed import cli

    def unchained(args):
        try:
            os.kill(os.getpid(), signal.SIGINT)  # through the handler main installed
            time.sleep(1.0)  # (the interpreter runs the handler before the next bytecode)
        except KeyboardInterrupt:
            raise ImportError('PyCapsule_Import could not import module "datetime"') from None
        raise AssertionError("the SIGINT was not delivered")

    monkeypatch.setattr(cli, "_cmd_run", unchained)
    assert cli.main(["run", "--out", "unused"]) == 130
    assert capsys.readouterr().err.strip().splitlines() == ["mjtestbed: interrupted"]
    assert signal.getsignal(signal.SIGINT) is signal.default_int_handler  # main put Python's own back

    from mjtestbed.runtime.clock import DeferredInterrupt, NotedSigint

    noted = NotedSigint()
    previous = signal.signal(signal.SIGINT, noted)
    try:
        try:
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)
        except KeyboardInterrupt:
            pass  # swallowed, as the weakref callback did
        with DeferredInterrupt() as interrupt:
            assert interrupt.requested and interrupt.signal_number == signal.SIGINT
            with pytest.raises(KeyboardInterrupt):
                interrupt.check()
        with DeferredInterrupt() as interrupt:
            assert not interrupt.requested  # taken once: it stops one run
    finally:
        signal.signal(signal.SIGINT, previous)


def test_a_ctrl_c_python_cannot_raise_is_neither_printed_nor_lost(monkeypatch, capsys):
    """A real SIGINT inside a destructor (as inside llvmlite's ctypes callback or an import's weakref
    callback): Python cannot raise its KeyboardInterrupt there and hands it to sys.unraisablehook, which
    printed "Exception ignored ... Traceback". The command's hook keeps quiet about it, the note keeps
    it (a run takes it over), and any other unraisable error is still printed."""
    from mjtestbed import cli
    from mjtestbed.runtime.clock import DeferredInterrupt

    class Interrupting:
        def __del__(self):
            os.kill(os.getpid(), signal.SIGINT)
            time.sleep(1.0)

    class Failing:
        def __del__(self):
            raise ValueError("a destructor's own error")

    def lost_in_a_destructor(args):
        Interrupting()  # dropped at once: its KeyboardInterrupt is unraisable
        Failing()
        with DeferredInterrupt() as interrupt:
            return 130 if interrupt.requested else 0

    handed_on = []
    monkeypatch.setattr(sys, "unraisablehook", lambda unraisable: handed_on.append(unraisable.exc_type))
    before = sys.unraisablehook
    monkeypatch.setattr(cli, "_cmd_run", lost_in_a_destructor)
    assert cli.main(["run", "--out", "unused"]) == 130
    assert handed_on == [ValueError]  # the interrupt kept quiet, the destructor's error handed on
    assert "KeyboardInterrupt" not in capsys.readouterr().err
    assert sys.unraisablehook is before  # main put the hook back


# -- damaged files -----------------------------------------------------------------------------------
@pytest.fixture(scope="module")
def finished_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("finished") / "run"
    assert main(["run", *SHORT, "--no-render", "--out", str(out)]) == 0
    return out


@pytest.mark.parametrize("share", [0.5, 0.8, 0.97])
def test_a_truncated_recording_reads_back_to_its_last_whole_chunk(finished_run, tmp_path, share):
    data = (finished_run / "recording.rrd").read_bytes()
    cut = tmp_path / "cut.rrd"
    cut.write_bytes(data[: int(len(data) * share)])
    contents = read_recording(cut, allow_partial=True)
    assert not contents.complete and "world/poi" in contents.entity_paths
    full = read_recording(finished_run / "recording.rrd")
    assert 0 < len(contents.scalars("coef_error")[0]) <= len(full.scalars("coef_error")[0])


@pytest.mark.parametrize("name, damage", [("metrics.csv", b"iteration,time\n1,\x00\xff"),
                                          ("paths.npz", None)])
def test_render_of_a_damaged_run_is_one_line(finished_run, tmp_path, capsys, name, damage):
    import shutil

    copy = tmp_path / "copy"
    shutil.copytree(finished_run, copy)
    target = copy / name
    target.write_bytes(damage if damage is not None else target.read_bytes()[:200])
    status = main(["render", str(copy)])
    assert status in (1, 2)
    one_error_line(capsys.readouterr().err)


# -- broken runs: the health checks ------------------------------------------------------------------
class DriftingFleet(KinematicFleet):
    """Robots that leave their references at 100 m/s (what an absurd wind did to the physics fleet)."""

    def advance(self, dt):
        super().advance(dt)
        self.drift = getattr(self, "drift", 0.0) + 100.0 * dt

    def positions(self):
        return super().positions() + np.array([getattr(self, "drift", 0.0), 0.0, 0.0])


def fallback_fleet(share: float):
    class FallbackFleet(KinematicFleet):
        """A fleet whose controllers report that a share of their updates were fallbacks."""

        updates = 0

        def advance(self, dt):
            super().advance(dt)
            FallbackFleet.updates += 1

        def report(self):
            u = FallbackFleet.updates
            fallbacks = int(round(share * u))
            return {f"robot_{r}": {"updates": u, "solves": u, "failures": fallbacks, "fallback_plan": 0,
                                   "fallback_se3": fallbacks} for r in range(len(self.followers))}

        def counts(self):  # what the per-iteration health check reads: the same counters
            return self.report()

    return FallbackFleet


def run_with(monkeypatch, tmp_path, fleet, *extra):
    from mjtestbed.runtime import assembly

    monkeypatch.setattr(assembly, "fleet_factory", lambda scenario: fleet)
    out = tmp_path / "run"
    return main(["run", *SHORT, "--no-render", "--out", str(out), *extra]), out


def test_a_robot_far_from_its_reference_fails_the_run(tmp_path, monkeypatch, capsys):
    status, out = run_with(monkeypatch, tmp_path, DriftingFleet)
    assert status == 1
    summary = assert_readable(out)
    assert summary["status"] == "failed" and "HealthFault" in summary["error"]
    assert "from its reference, beyond the bound of 3 m" in summary["error"]
    assert summary["iterations"]["learning"] < 5  # stopped at once, not flown to the end
    assert "beyond the bound" in capsys.readouterr().err


def test_a_nan_metric_fails_the_run(tmp_path, monkeypatch):
    from mjtestbed.runtime.metrics import MetricsTracker

    row, seen = MetricsTracker.row, []

    def nan_margin(self, *args, **kwargs):  # what an absurd consumption rate did to the margin
        metrics = row(self, *args, **kwargs)
        seen.append(1)
        return {**metrics, "stability_margin": float("nan")} if len(seen) > 30 else metrics

    monkeypatch.setattr(MetricsTracker, "row", nan_margin)
    status, out = run_with(monkeypatch, tmp_path, KinematicFleet)
    assert status == 1
    summary = assert_readable(out)
    assert summary["status"] == "failed" and "metric stability_margin is NaN" in summary["error"]
    assert summary["iterations"]["learning"] == 31  # the 31st iteration's row holds the NaN


def test_a_fallback_that_flew_the_run_fails_it_and_one_above_the_warning_share_warns(tmp_path, monkeypatch, capsys):
    status, out = run_with(monkeypatch, tmp_path, fallback_fleet(1.0))
    assert status == 1
    summary = json.loads((out / "summary.json").read_text())
    assert "fell back on 100% of its" in summary["error"]
    assert summary["warning_count"] > 0 and any("solves failed" in w for w in summary["warnings"])
    capsys.readouterr()
    (tmp_path / "run2").mkdir()
    status, out = run_with(monkeypatch, tmp_path / "run2", fallback_fleet(0.2))
    assert status == 0
    summary = json.loads((out / "summary.json").read_text())
    assert summary["status"] == "completed"
    assert any("fallback_warn_share" in w for w in summary["warnings"]) and summary["warning_count"] >= 2
    assert "fallback flew more than" in capsys.readouterr().err


@pytest.mark.slow
def test_an_nmpc_run_whose_every_solve_fails_is_failed_and_warned_about(tmp_path, capsys):
    out = tmp_path / "run"  # ipopt stopped after one iteration never returns a solution: the SE(3) fallback flies
    assert main(["run", "--set", 'controller.options.solver="ipopt"', "--set", "controller.options.max_iter=1",
                 "--set", "loop.learning_laps=0.3", "--set", "loop.shaping_iterations=3", "--no-render", "--quiet",
                 "--out", str(out)]) == 1
    summary = assert_readable(out)
    assert summary["status"] == "failed" and "fell back on 100% of its 50 updates" in summary["error"]
    assert summary["warning_count"] >= 2
    for stats in summary["fleet"].values():  # the counters agree with what happened
        assert stats["solves"] == stats["failures"] == stats["fallback_se3"] == stats["updates"] == 50
    err = capsys.readouterr().err
    assert "mjtestbed: warning: controller solves failed" in err and "fallback flew more than" in err


def test_the_health_predicates():
    positions = np.zeros((2, 3))
    assert stops.far_from_reference(positions, positions, 1.0) is None
    assert "robot_1" in stops.far_from_reference(positions, np.array([[0, 0, 0], [0, 0, 2.0]]), 1.0)
    assert "robot_0" in stops.far_from_reference(np.full((2, 3), np.nan), positions, 1.0)
    assert stops.non_finite_metric({"z_peak_growth": float("nan"), "stability_margin": float("inf")}) is None
    assert stops.non_finite_metric({"flown_margin": float("nan")}) == "metric flown_margin is NaN"
    assert stops.non_finite_metric({"lyapunov": float("inf")}) == "metric lyapunov is inf"
    report = {"robot_0": {"updates": 10, "fallback_plan": 3, "fallback_se3": 3}}
    assert stops.fallback_flew(report, 0.5, min_updates=100) is None  # too early to call
    assert "60%" in stops.fallback_flew(report, 0.5, min_updates=10)
    assert stops.reference_bound(2.0, 1.0) == pytest.approx(3.0)


# -- absurd settings ---------------------------------------------------------------------------------
LIMITS = {
    "planner.quadrature=100000": "would need 4.3 TB",
    "planner.poi_grid=100000": "planner.poi_grid must be an integer in 1..100",
    "field.basis_grid=1000": "field.basis_grid must be an integer in 1..30",
    "planner.gain=1e308": "planner.gain must be a number in (0, 1e+06]",
    "field.sigma=1e-300": "field.sigma must be a number in [0.001, 10]",
    "world.wind_speed=1e6": "world.wind_speed must be a number in [0, 30] (m/s)",
    "loop.control_hz=1e12": "loop.control_hz must be a number in (0, 1000] (Hz)",
    "loop.outer_hz=1e12": "loop.outer_hz must be a number in (0, 100] (Hz)",
    "world.physics_dt=1e-12": "world.physics_dt must be a number in [1e-05, 0.01]",
    "adaptation.gamma=1e308": "adaptation.gamma must be a number in (0, 1e+09]",
    "loop.shaping_iterations=10000000000": "loop.shaping_iterations must be an integer in 0..1000000",
    "health.fallback_warn_share=0.9": "at most health.fallback_fail_share",
}


@pytest.mark.parametrize("setting", sorted(LIMITS))
def test_absurd_settings_are_refused_with_their_bound(setting, tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", *SHORT, "--set", setting, "--out", str(out)]) == 2
    assert LIMITS[setting] in one_error_line(capsys.readouterr().err)
    assert not out.exists()


def test_a_big_grid_within_the_bounds_is_refused_by_its_memory(capsys, tmp_path):
    assert main(["run", *SHORT, "--set", "planner.quadrature=2000", "--set", "field.basis_grid=30",
                 "--out", str(tmp_path / "run")]) == 2
    line = one_error_line(capsys.readouterr().err)
    assert "planner.quadrature needs 58 GB" in line and "more than the 2 GB allowed" in line


def test_deeply_nested_toml_is_one_line(tmp_path, capsys):
    path = tmp_path / "deep.toml"
    path.write_text("x = " + "[" * 20000 + "]" * 20000 + "\n")
    assert main(["run", str(path), "--out", str(tmp_path / "run")]) == 2
    assert "nested too deeply" in one_error_line(capsys.readouterr().err)
    assert main(["run", *SHORT, "--set", "render.snapshot_iterations=" + "[" * 20000 + "]" * 20000,
                 "--out", str(tmp_path / "run")]) == 2
    one_error_line(capsys.readouterr().err)


# -- names, paths, the TOML writer, file modes -------------------------------------------------------
@pytest.mark.parametrize("name, expected", [("../../x", "x"), ("a/b", "a-b"), ("new\nline", "new-line"),
                                            ("", "run"), ("é😀", "run"), ("ok_name-1", "ok_name-1")])
def test_a_name_becomes_a_safe_path_part(name, expected):
    assert slug(name) == expected


def test_two_runs_in_the_same_second_get_their_own_default_folder(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    monkeypatch.setattr(rundir_module.wallclock, "strftime", lambda fmt: "20260101-120000")  # one second
    nasty = ['--set', 'name="../../escape/a\\nb"']
    assert main(["run", *SHORT, "--no-render", *nasty]) == 0
    assert main(["run", *SHORT, "--no-render", *nasty]) == 0
    made = sorted(p.name for p in (tmp_path / "runs").iterdir())
    assert made == ["escape-a-b-20260101-120000", "escape-a-b-20260101-120000-2"], made
    assert not (tmp_path / "escape").exists() and set(os.listdir(tmp_path)) == {"runs"}
    for folder in made:
        summary = assert_readable(tmp_path / "runs" / folder)
        assert summary["scenario"] == "../../escape/a\nb"


NASTY = st.text(alphabet=st.characters(blacklist_categories=("Cs",)), max_size=60)


@settings(max_examples=150, deadline=None)
@given(name=NASTY, description=NASTY)
def test_scenario_toml_reads_back_equal_whatever_the_strings(name, description):
    scenario = scenarios.load(scenarios.default_path()).replace(name=name, description=description)
    assert scenarios.from_dict(tomllib.loads(scenarios.to_toml(scenario))) == scenario


@settings(max_examples=150, deadline=None)
@given(table=st.dictionaries(NASTY, st.one_of(NASTY, st.integers(), st.floats(allow_nan=False), st.booleans(),
                                              st.lists(NASTY, max_size=3),
                                              st.dictionaries(NASTY, NASTY, max_size=3)), max_size=5))
def test_the_toml_writer_round_trips_any_table(table):
    assert tomllib.loads(toml_writer.dumps(table)) == table


def test_every_file_of_a_run_follows_the_umask(tmp_path):
    previous = os.umask(0o027)
    try:
        out = tmp_path / "run"
        assert main(["run", *SHORT, "--set", "render.snapshot_iterations=[]", "--out", str(out)]) == 0
    finally:
        os.umask(previous)
    modes = {p.relative_to(out).as_posix(): stat.S_IMODE(p.stat().st_mode) for p in out.rglob("*") if p.is_file()}
    assert {"summary.json", "scenario.toml", "paths.npz", "trajectory.npz", "recording.rrd", "metrics.csv"} <= set(modes)
    assert {name: mode for name, mode in modes.items() if mode != 0o640} == {}
