"""Running a study: the case cache, the local process pool and the Ray backend.

A study directory holds ``study.toml`` (the spec as run), ``cases/<key>/`` (one run directory per case,
named by the hash of its resolved scenario, with ``code.txt``: the code fingerprint that flew it), the
report (results.csv/.md, recommendations.csv, study.json, plots) and ``.lock``.

A cached case is trusted only when (`cached_state`) its summary.json says ``completed``, its
scenario.toml is the case's own, every file the analysis reads reads back (metrics.csv with its
columns, paths.npz and trajectory.npz with their keys, read in full) and it was flown by this code
(provenance.code_fingerprint: package version + hash of the installed source). A case flown by other
code is flown again, unless ``reuse_stale`` keeps it on purpose (and the report says so); every other
case directory is a leftover and is flown again from the start. So rerunning a study resumes it,
extending a sweep flies only the new cases, and updating the package re-flies what it changed.

Faults: one study per directory at a time (an flock on ``.lock``, released by the kernel when the
driver dies); pool workers die with their driver (PR_SET_PDEATHSIG, and a watchdog on the parent's
pid where prctl is missing), so a killed driver leaves no worker flying; a Ray address is checked
before anything is written.
"""

from __future__ import annotations

import contextlib
import json
import multiprocessing
import os
import shutil
import socket
import sys
from concurrent.futures import ProcessPoolExecutor, as_completed
from dataclasses import dataclass
from pathlib import Path
from typing import Callable, Sequence

import tomllib

from mjtestbed import provenance
from mjtestbed.errors import RunDirectoryError
from mjtestbed.study.analysis import CaseResult, Recommendation, measure_run, recommend
from mjtestbed.study.spec import Case, StudyError, StudySpec, expand_cases, spec_to_toml

CODE_FILE = "code.txt"  # in a case directory: the code fingerprint that flew it
LOCK_FILE = ".lock"

BACKENDS = ("local", "ray")
# Nothing renders in a study; one BLAS thread per worker since each worker already has a core.
WORKER_ENV = {"MUJOCO_GL": "egl", "PYOPENGL_PLATFORM": "egl", "OMP_NUM_THREADS": "1", "OPENBLAS_NUM_THREADS": "1",
              "MKL_NUM_THREADS": "1"}


@dataclass(frozen=True)
class StudyResult:
    """A study's cases in sweep order, with what each measured, and the inflation each flight needs."""

    spec: StudySpec
    out: Path
    backend: str
    results: tuple[CaseResult, ...]
    recommendations: tuple[Recommendation, ...]

    @property
    def ran(self) -> tuple[str, ...]:
        """Keys of the cases this invocation flew (the others came from the cache)."""
        return tuple(r.case.key for r in self.results if r.ran)

    @property
    def completed(self) -> bool:
        return all(r.completed for r in self.results)


def case_dir(out: Path, case: Case) -> Path:
    return Path(out) / "cases" / case.key


def cached_state(run_dir: Path, case: Case) -> str:
    """"current": a completed, readable run of exactly this case by this code; "stale": the same, by
    other code; "missing": anything else (absent, unfinished, failed, damaged), to be flown again."""
    from mjtestbed.runtime.replay import FlightRecord

    run_dir = Path(run_dir)
    try:
        status = json.loads((run_dir / "summary.json").read_text()).get("status")
        toml = (run_dir / "scenario.toml").read_text()
    except (OSError, ValueError, AttributeError):
        return "missing"
    if status != "completed" or toml != case.toml:
        return "missing"
    try:
        FlightRecord.load(run_dir)  # metrics.csv's columns, paths.npz's and trajectory.npz's keys, read whole
    except RunDirectoryError:
        return "missing"
    try:
        code = (run_dir / CODE_FILE).read_text().strip()
    except OSError:
        code = None
    return "current" if code == provenance.code_fingerprint() else "stale"


def is_finished(run_dir: Path, case: Case, *, reuse_stale: bool = False) -> bool:
    """The case's run directory holds a completed, readable run of exactly this case (by this code,
    unless ``reuse_stale``)."""
    state = cached_state(run_dir, case)
    return state == "current" or (reuse_stale and state == "stale")


def run_case(toml: str, run_dir: str) -> str | None:
    """Fly one case (a resolved scenario's TOML) into ``run_dir``; returns the error, None when completed."""
    try:
        from mjtestbed import scenario as scenarios
        from mjtestbed.runtime.assembly import run_scenario

        summary = run_scenario(scenarios.from_dict(tomllib.loads(toml)), run_dir, progress=False, render=False,
                               record=False)
        return None if summary["status"] == "completed" else (summary.get("error") or summary["status"])
    except Exception as exc:  # reported in the study's table; the other cases go on
        return f"{type(exc).__name__}: {exc}"


def _check_study_dir(out: Path) -> None:
    if out.exists() and not out.is_dir():
        raise StudyError(f"--out {str(out)!r} exists and is not a directory")
    if out.is_dir() and any(p.name != LOCK_FILE for p in out.iterdir()) and not (out / "study.toml").is_file():
        raise StudyError(f"--out {str(out)!r} is not empty and holds no study (no study.toml); choose another directory")


@contextlib.contextmanager
def study_lock(out: Path):
    """Hold the study directory's lock: a second study into it raises StudyError at once.

    flock, not a pid file: the kernel drops it when the holder dies, however it dies, so a killed
    driver never leaves the directory locked.
    """
    import fcntl

    handle = open(out / LOCK_FILE, "a+")
    try:
        try:
            fcntl.flock(handle, fcntl.LOCK_EX | fcntl.LOCK_NB)
        except BlockingIOError:
            handle.seek(0)
            holder = handle.read().strip() or "another process"
            raise StudyError(f"--out {str(out)!r} is in use by another study ({holder}); wait for it or choose "
                             "another directory") from None
        handle.seek(0)
        handle.truncate()
        handle.write(f"pid {os.getpid()}\n")
        handle.flush()
        yield
    finally:
        handle.close()  # releases the lock


def run_study(spec: StudySpec, out: os.PathLike, *, backend: str = "local", workers: int | None = None,
              address: str | None = None, progress: bool = True, reuse_stale: bool = False) -> StudyResult:
    """Fly the spec's unfinished cases on ``backend``, then measure every case and write the report.

    Args:
      workers: local backend: processes (default: all cores).
      address: ray backend: the cluster to connect to (default: a new local instance, or RAY_ADDRESS).
      reuse_stale: keep cached cases flown by other code (marked stale in the report) instead of re-flying.
    """
    if backend not in BACKENDS:
        raise StudyError(f"backend must be one of {', '.join(map(repr, BACKENDS))}, got {backend!r}")
    if workers is not None and not (isinstance(workers, int) and workers >= 1):
        raise StudyError(f"workers must be an integer >= 1, got {workers!r}")
    if backend == "local" and address is not None:
        raise StudyError("address applies to the ray backend only (--backend ray --address ...)")
    if backend == "ray" and workers is not None:
        raise StudyError("workers applies to the local backend; Ray runs one case per cluster CPU")
    cases = expand_cases(spec)  # every case validated before anything is written or flown
    out = Path(out)
    _check_study_dir(out)
    if backend == "ray":
        _check_ray(address)  # Ray present and its address answering, before anything is written
    try:
        out.mkdir(parents=True, exist_ok=True)
    except OSError as error:
        raise StudyError(f"--out {str(out)!r}: cannot create it ({error.strerror})") from None
    with study_lock(out):
        return _run_locked(spec, out, cases, backend=backend, workers=workers, address=address, progress=progress,
                           reuse_stale=reuse_stale)


def _run_locked(spec: StudySpec, out: Path, cases, *, backend, workers, address, progress, reuse_stale) -> StudyResult:
    (out / "cases").mkdir(exist_ok=True)
    (out / "study.toml").write_text(spec_to_toml(spec))
    states = {case.key: cached_state(case_dir(out, case), case) for case in cases}
    kept = {"current", "stale"} if reuse_stale else {"current"}
    pending = [case for case in cases if states[case.key] not in kept]
    for case in pending:
        shutil.rmtree(case_dir(out, case), ignore_errors=True)  # a leftover or stale: flown again from the start
    errors: dict[str, str | None] = {}
    labels = {case.key: case.label for case in cases}
    from tqdm import tqdm

    # disable=None: no bar when stderr is not a terminal
    bar = tqdm(total=len(cases), initial=len(cases) - len(pending), desc=f"study {spec.name}", unit="case",
               file=sys.stderr, dynamic_ncols=True, disable=None if progress else True)

    fingerprint = provenance.code_fingerprint()

    def done(key: str, error: str | None) -> None:
        errors[key] = error
        run_dir = out / "cases" / key
        if error is None and run_dir.is_dir():
            (run_dir / CODE_FILE).write_text(fingerprint + "\n")  # the code that flew it: the cache's second key
        bar.set_postfix_str(f"{labels[key]}: {'failed' if error else 'done'}", refresh=False)
        bar.update(1)

    try:
        if pending:
            runner = _run_local if backend == "local" else _run_ray
            runner(pending, out, done, workers=workers, address=address)
    finally:
        bar.close()
    results = tuple(
        CaseResult(case, measure_run(case_dir(out, case), warmup=spec.warmup, phases=spec.phases,
                                     error=errors.get(case.key), inflations=spec.sweep.inflation),
                   ran=case.key in errors, stale=case.key not in errors and states[case.key] == "stale")
        for case in cases)
    study = StudyResult(spec, out, backend, results, recommend(results))
    from mjtestbed.study.report import write_report

    write_report(study)
    return study


# -- local: a process pool -----------------------------------------------------------------------------

@contextlib.contextmanager
def _environment(variables: dict[str, str]):
    """os.environ with ``variables`` set, for the processes spawned inside; restored afterwards."""
    saved = {name: os.environ.get(name) for name in variables}
    os.environ.update(variables)
    try:
        yield
    finally:
        for name, value in saved.items():
            if value is None:
                os.environ.pop(name, None)
            else:
                os.environ[name] = value


def _cores() -> int:
    return len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else (os.cpu_count() or 1)


def _die_with_parent(parent: int) -> None:
    """Pool worker initializer: end this worker when the driver ``parent`` dies, however it dies.

    PR_SET_PDEATHSIG makes the kernel send SIGKILL when the parent goes (Linux); a daemon thread polling
    the parent's pid covers the rest (and a parent that died before the prctl took effect).
    """
    import threading
    import time

    try:
        import ctypes
        import signal

        ctypes.CDLL(None, use_errno=True).prctl(1, int(signal.SIGKILL), 0, 0, 0)  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass

    def watch() -> None:
        while True:
            if os.getppid() != parent:
                os._exit(1)
            time.sleep(0.5)

    threading.Thread(target=watch, name="die-with-driver", daemon=True).start()


def _run_local(cases: Sequence[Case], out: Path, done: Callable, *, workers: int | None, address: str | None) -> None:
    # spawn: a fresh interpreter per worker (no forked MuJoCo/casadi state); the workers are started by
    # the submits below, inside WORKER_ENV, and die with this process (_die_with_parent)
    context = multiprocessing.get_context("spawn")
    with _environment(WORKER_ENV):
        executor = ProcessPoolExecutor(max_workers=min(workers or _cores(), len(cases)), mp_context=context,
                                       initializer=_die_with_parent, initargs=(os.getpid(),))
        futures = {executor.submit(run_case, case.toml, str(case_dir(out, case))): case for case in cases}
    try:
        for future in as_completed(futures):
            try:
                error = future.result()
            except Exception as exc:  # a worker that died (segfault, out of memory): the pool is broken
                error = f"{type(exc).__name__}: {exc}"
            done(futures[future].key, error)
    finally:
        # on an interrupt the queued cases are dropped; the running ones got the SIGINT too and end
        # "interrupted", so they are flown again when the study resumes
        executor.shutdown(wait=True, cancel_futures=True)


# -- Ray -------------------------------------------------------------------------------------------------

def _ray_job(toml: str) -> tuple[dict[str, bytes], str | None]:
    """Fly one case on a Ray worker, in a node-local folder, and return its run directory's files.

    The driver writes them into the study directory, so the cluster's nodes need no shared filesystem.
    """
    import tempfile

    with tempfile.TemporaryDirectory(prefix="mjtestbed-case-") as folder:
        run_dir = Path(folder) / "run"
        error = run_case(toml, str(run_dir))
        files = {str(p.relative_to(run_dir)): p.read_bytes() for p in run_dir.rglob("*") if p.is_file()} \
            if run_dir.is_dir() else {}
    return files, error


def _unpack(files: dict[str, bytes], run_dir: Path) -> None:
    partial = run_dir.with_name(f".{run_dir.name}.partial")
    shutil.rmtree(partial, ignore_errors=True)
    for name, content in files.items():
        path = partial / name
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_bytes(content)
    if files:
        partial.rename(run_dir)  # a case directory appears whole or not at all


def _check_reachable(address: str, *, timeout: float = 5.0) -> None:
    host, sep, port = address.removeprefix("ray://").rpartition(":")
    if not (sep and host and port.isdigit()):
        return  # "auto", "local", ...: Ray's own lookup
    try:
        socket.create_connection((host, int(port)), timeout=timeout).close()
    except OSError as error:
        raise StudyError(f"address {address!r}: no Ray cluster answers there ({error})") from None


def _check_ray(address: str | None) -> None:
    """Ray importable and, for an address, something answering there (ray.init waits minutes otherwise)."""
    try:
        import ray  # noqa: F401
    except ImportError:
        raise StudyError("backend 'ray' needs Ray, an optional extra: pip install 'mjtestbed[ray]'") from None
    if address:
        _check_reachable(address)


def _run_ray(cases: Sequence[Case], out: Path, done: Callable, *, workers: int | None, address: str | None) -> None:
    import ray

    started = not ray.is_initialized()
    if started:
        try:
            ray.init(address=address, runtime_env={"env_vars": WORKER_ENV}, include_dashboard=False,
                     log_to_driver=False)
        except Exception as error:  # a wrong --address, a cluster of another Ray version, ...
            where = f" at address {address!r}" if address else ""
            raise StudyError(f"backend 'ray': cannot start or reach Ray{where}: {error}") from None
    task = ray.remote(num_cpus=1, max_retries=0)(_ray_job)
    refs = {task.remote(case.toml): case for case in cases}
    waiting = list(refs)
    try:
        while waiting:
            ready, waiting = ray.wait(waiting, num_returns=1)
            case = refs[ready[0]]
            try:
                files, error = ray.get(ready[0])
                _unpack(files, case_dir(out, case))
            except ray.exceptions.RayError as exc:  # the worker died: the case stays unfinished
                error = f"{type(exc).__name__}: {exc}"
            done(case.key, error)
    except BaseException:
        for ref in waiting:
            ray.cancel(ref, force=True)
        raise
    finally:
        if started:
            ray.shutdown()
