"""Rewrite the figures the README and BENCHMARKS.md quote from the commands that make them.

Every quoted figure sits between markers, `<!-- figure:NAME -->VALUE<!-- /figure -->`. README.md's come
from the default kinematic and physics runs (or run directories given with --kinematic and
--physics), computed from their summary.json; BENCHMARKS.md's "Current figures" from `mjtestbed bench`
(with --benchmarks: planner, cli, run-full, ~1 min). tests/test_readme_figures.py holds the README to
the suite's own fresh runs of the same scenarios (benchmarks are noisy: they are quoted, not tested): to
the README's rounding on a machine of the class the figures were made on (the `figures-machine` marker),
within the measured spread across CPUs elsewhere.

    python3 tools/readme_figures.py                      # runs both default runs (~40 s), rewrites README.md
    python3 tools/readme_figures.py --benchmarks         # also runs the benchmarks, rewrites BENCHMARKS.md
    python3 tools/readme_figures.py --check              # only says which figures differ (exit 1 if any)
"""

from __future__ import annotations

import argparse
import json
import re
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parent.parent
MARKER = re.compile(r"<!-- figure:(?P<name>[a-z0-9_]+) -->(?P<value>.*?)<!-- /figure -->")


def _signed(value: float, digits: int = 1) -> str:
    return f"{value:+.{digits}f}"


# name -> (run, how it is computed from that run's summary.json, how it is written)
FIGURES = {
    "kinematic_final_margin": ("kinematic", lambda s: s["final"]["stability_margin"], _signed),
    "physics_final_margin": ("physics", lambda s: s["final"]["stability_margin"], _signed),
    "physics_flown_margin": ("physics", lambda s: s["final"]["flown_margin"], _signed),
    "physics_tracking_rms_cm": ("physics", lambda s: 100 * s["final"]["tracking_error"], lambda v: f"{v:.1f}"),
    "physics_flight_s": ("physics", lambda s: s["sim_time"], lambda v: f"{v:.0f}"),
}


# BENCHMARKS.md "Current figures": name -> (benchmark, figure, how it is written)
BENCHMARK_FIGURES = {
    "bench_planner_step_ms": ("planner", "paper_planner_step_ms", lambda v: f"{v:.2f}"),
    "bench_cli_help_s": ("cli", "help_s", lambda v: f"{v:.2f}"),
    "bench_cli_bad_input_s": ("cli", "bad_input_s", lambda v: f"{v:.2f}"),
    "bench_run_full_real_time_factor": ("run-full", "real_time_factor", lambda v: f"{v:.1f}"),
}


MACHINE_MARKER = re.compile(r"<!-- figures-machine -->(?P<machine>.*?)<!-- /figures-machine -->")


def machine_class() -> str:
    """What decides the runs' last bits on this machine: the architecture, the CPU vendor and the vector
    instructions that OpenBLAS (numpy's matmul) and numba pick their kernels by. Two machines of one
    class give the same numbers bit for bit; machines of two classes round differently in the last bits,
    and the gated path shaping amplifies that (README "Choices the paper leaves open")."""
    import platform

    vendor, flags = "", set()
    try:
        with open("/proc/cpuinfo") as f:
            for line in f:
                key, _, value = line.partition(":")
                if key.strip() == "vendor_id" and not vendor:
                    vendor = value.strip()
                elif key.strip() == "flags" and not flags:
                    flags = set(value.split())
    except OSError:  # not Linux: the architecture alone
        pass
    vector = [f for f in ("fma", "avx2", "avx512f", "avx512_bf16", "amx_tile") if f in flags]
    return " ".join([platform.machine(), vendor or platform.processor() or "unknown", *vector])


def benchmark_figures() -> dict[str, str]:
    """Each BENCHMARK_FIGURES value from one `mjtestbed bench NAME --json` process per benchmark."""
    import subprocess

    results, values = {}, {}
    for name, (bench, figure, write) in BENCHMARK_FIGURES.items():
        if bench not in results:
            out = subprocess.run([sys.executable, "-m", "mjtestbed.cli", "bench", bench, "--json"], check=True,
                                 capture_output=True, text=True).stdout
            results[bench] = json.loads(out)["figures"]
        values[name] = write(results[bench][figure])
    return values


def figures_from(summaries: dict[str, dict]) -> dict[str, str]:
    """Each figure's text from the runs' summaries."""
    return {name: write(compute(summaries[run])) for name, (run, compute, write) in FIGURES.items()}


def quoted(text: str) -> dict[str, list[str]]:
    """The README's quoted values by name (a name may be quoted more than once)."""
    found: dict[str, list[str]] = {}
    for match in MARKER.finditer(text):
        found.setdefault(match["name"], []).append(match["value"])
    return found


def rewrite(text: str, values: dict[str, str]) -> str:
    unknown = sorted(set(quoted(text)) - set(values))
    if unknown:
        raise SystemExit(f"readme_figures: README quotes figures no run makes: {', '.join(unknown)}")
    return MARKER.sub(lambda m: f"<!-- figure:{m['name']} -->{values[m['name']]}<!-- /figure -->", text)


def _default_runs(out: Path) -> dict[str, dict]:
    from mjtestbed import scenario as scenarios
    from mjtestbed.runtime.assembly import run_scenario

    summaries = {}
    for run, overrides in (("kinematic", ["mode=kinematic"]), ("physics", [])):
        scenario = scenarios.load(scenarios.default_path(), overrides=overrides)
        summaries[run] = run_scenario(scenario, out / run, progress=False, render=False, record=False)
    return summaries


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--kinematic", type=Path, help="a finished kinematic run directory to read instead")
    parser.add_argument("--physics", type=Path, help="a finished physics run directory to read instead")
    parser.add_argument("--check", action="store_true", help="change nothing; exit 1 if a figure differs")
    parser.add_argument("--benchmarks", action="store_true", help="also run the benchmarks, rewrite BENCHMARKS.md")
    args = parser.parse_args(argv)
    readme = ROOT / "README.md"
    with tempfile.TemporaryDirectory() as tmp:
        summaries = _default_runs(Path(tmp)) if not (args.kinematic and args.physics) else {}
    for run in ("kinematic", "physics"):
        given = getattr(args, run)
        if given is not None:
            summaries[run] = json.loads((given / "summary.json").read_text())
    values = figures_from(summaries)
    text = readme.read_text()
    new = MACHINE_MARKER.sub(f"<!-- figures-machine -->{machine_class()}<!-- /figures-machine -->", rewrite(text, values))
    if args.check:
        stale = {name: (was, values[name]) for name, quotes in quoted(text).items() for was in quotes
                 if was != values[name]}
        for name, (was, now) in stale.items():
            print(f"{name}: README says {was}, the runs give {now}")
        return 1 if stale else 0
    readme.write_text(new)
    if args.benchmarks:
        bench_values = benchmark_figures()
        benchmarks = ROOT / "BENCHMARKS.md"
        benchmarks.write_text(rewrite(benchmarks.read_text(), bench_values))
        values |= bench_values
    print(json.dumps(values))
    return 0


if __name__ == "__main__":
    sys.exit(main())
