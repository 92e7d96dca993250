"""`mjtestbed bench NAME`: the benchmarks, each a function returning {figure name: value}.

Figures are medians over repeats (this machine is noisy); BENCHMARKS.md lists each figure's meaning
and unit, with the command and the machine that produced it.
"""

from __future__ import annotations

import numpy as np

from mjtestbed import provenance

# name -> ("module:function", what it measures); imported only when run, so `bench list` stays light
BENCHMARKS: dict[str, tuple[str, str]] = {
    "planner": ("planning:bench_planner", "one outer-loop iteration (ms) for the paper scenario and its scaling"),
    "kinematic": ("runs:bench_kinematic", "the whole kinematic paper run (s)"),
    "lp": ("planning:bench_lp", "the speed LP: cold, warm and gradient times (ms)"),
    "physics": ("flight:bench_physics", "MuJoCo physics steps per second for N = 2 and 8"),
    "steps": ("flight:bench_steps", "the fleet's per-physics-step loop per control period (ms), compiled vs Python, N = 2, 8"),
    "recording": ("output:bench_recording", "rerun logging throughput and file size"),
    "nmpc": ("flight:bench_nmpc", "NMPC solve time per call (ms) and iterations for rti, sqpmethod, fatrop, ipopt"),
    "render": ("output:bench_render", "offscreen EGL snapshot time (ms) at 640x480 and 1280x960"),
    "run": ("runs:bench_run", "physics run of the paper scenario, shortened: real-time factor and wall-time split"),
    "figure8": ("flight:bench_figure8", "Crazyswarm figure-8 tracking error (mm) on the ideal, lab and outdoor profiles"),
    "cli": ("cli:bench_cli", "start-up of the mjtestbed command: --help, scenarios, a bad input, bench list (s)"),
    "run-full": ("runs:bench_run_full", "the whole default physics run: real-time factor and wall-time split"),
    "scale": ("scale:bench_scale", "N = 1..32: run per CPU second, flight cost per robot against its floors, planner step"),
    "swarm": ("runs:bench_swarm", "swarm16 and swarm32 in physics, shortened: real-time factor, planner, separation"),
    "mujoco-stages": ("flight:bench_mujoco_stages", "N = 1..32: MuJoCo's step per robot (CPU us), its transmission and collision parts, the rotors' forces kernel"),
    "update-cost": ("flight:bench_update_cost", "CPU us per robot and control period: update side, HPIPM alone"),
}


def run_benchmark(name: str, *, command: str) -> dict:
    import importlib

    target, _ = BENCHMARKS[name]
    module, function = target.split(":")
    figures = getattr(importlib.import_module(f"mjtestbed.bench.{module}"), function)()
    return {"figures": {k: float(v) if isinstance(v, (int, float, np.number)) else v for k, v in figures.items()},
            "machine": provenance.machine(), "command": command}


def format_table(result: dict) -> str:
    width = max(len(k) for k in result["figures"])
    lines = [f"{'figure':<{width}}  value", f"{'-' * width}  -----"]
    for key, value in result["figures"].items():
        lines.append(f"{key:<{width}}  {value:.4g}" if isinstance(value, float) else f"{key:<{width}}  {value}")
    lines.append(f"\nmachine: {result['machine']}\ncommand: {result['command']}")
    return "\n".join(lines)
