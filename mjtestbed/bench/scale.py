"""`mjtestbed bench scale`: how the testbed's costs grow with the number of robots N.

For N = 1, 2, 4, 8, 16, 32 (the swarm scenario with `robots.count = N`: swarm16 up to 16, swarm32 above):
- the whole run's real-time factor per CPU second: a shortened physics run (the learning lap and a
  few shaping iterations) in its own `mjtestbed run` process, CPU = user + sys of that process
  (start-up included, as `/usr/bin/time` counts it);
- the flight cost per robot per control period (CPU us) next to its floors: MuJoCo stepping the
  same arena alone, and the controllers' HPIPM solves alone (`bench.flight`);
- the planner's step (`bench.planning.planner_step_ms`);
each also as a ratio to N = 2, the paper's team. Then the targets of the swarm issue: the whole
swarm16 scenario per CPU second, and the SE(3) baseline against the NMPC at N = 16.

CPU seconds rather than wall seconds: the machine this runs on is shared, and CPU time is the
steadier of the two (BENCHMARKS.md).
"""

from __future__ import annotations

import json
import os
import resource
import subprocess
import sys
import tempfile

COUNTS = (1, 2, 4, 8, 16, 32)
SHORT = ["loop.shaping_iterations=60", "loop.settle_periods=0"]


def run_cpu(scenario: str, overrides: list[str]) -> dict:
    """CPU seconds (user + sys) of one `mjtestbed run` process and the flight it simulated.

    The run goes to a temporary directory, without pictures (`--no-render`): the recording and the
    metrics are part of the run, the figures are not.
    """
    with tempfile.TemporaryDirectory() as tmp:
        out = os.path.join(tmp, "run")
        command = [sys.executable, "-m", "mjtestbed.cli", "run", scenario, "--out", out, "--no-render", "--quiet"]
        for override in overrides:
            command += ["--set", override]
        before = resource.getrusage(resource.RUSAGE_CHILDREN)
        subprocess.run(command, check=True, stdout=subprocess.DEVNULL)
        after = resource.getrusage(resource.RUSAGE_CHILDREN)
        with open(os.path.join(out, "summary.json")) as f:
            summary = json.loads(f.read().replace("NaN", "null"))
    cpu = (after.ru_utime - before.ru_utime) + (after.ru_stime - before.ru_stime)
    return {"cpu_s": cpu, "sim_s": float(summary["sim_time"]), "status": summary.get("status"),
            "real_time_per_cpu_s": float(summary["sim_time"]) / cpu}


def bench_scale(*, counts=COUNTS, scenario: str = "swarm16") -> dict:
    from mjtestbed.bench.flight import flight_cost_per_robot, swarm_of
    from mjtestbed.bench.planning import planner_step_ms

    figures: dict[str, float] = {}
    for n in counts:
        name, sized = swarm_of(n)
        run = run_cpu(name, [*sized, *SHORT])
        figures[f"N{n}_run_real_time_per_cpu_s"] = run["real_time_per_cpu_s"]
        cost = flight_cost_per_robot(n)
        figures[f"N{n}_flight_us_per_robot_period"] = cost["flight_us"]
        figures[f"N{n}_mujoco_floor_us_per_robot_period"] = cost["mujoco_us"]
        figures[f"N{n}_solve_floor_us_per_robot_period"] = cost["solve_us"]
        figures[f"N{n}_flight_over_floor"] = cost["flight_us"] / (cost["mujoco_us"] + cost["solve_us"])
        figures[f"N{n}_planner_step_ms"] = planner_step_ms(n)
    if 2 in counts:
        for n in counts:
            for what in ("run_real_time_per_cpu_s", "flight_us_per_robot_period", "planner_step_ms"):
                figures[f"N{n}_{what}_over_N2"] = figures[f"N{n}_{what}"] / figures[f"N2_{what}"]
    whole = run_cpu(scenario, [])
    figures[f"{scenario}_sim_s"] = whole["sim_s"]
    figures[f"{scenario}_cpu_s"] = whole["cpu_s"]
    figures[f"{scenario}_real_time_per_cpu_s"] = whole["real_time_per_cpu_s"]
    se3 = flight_cost_per_robot(16, kind="se3")
    figures["N16_se3_flight_us_per_robot_period"] = se3["flight_us"]
    nmpc = figures.get("N16_flight_us_per_robot_period")
    if nmpc is None:  # 16 not among the counts: fly the NMPC fleet for the comparison too
        nmpc = flight_cost_per_robot(16)["flight_us"]
    figures["N16_se3_over_nmpc"] = se3["flight_us"] / nmpc
    return figures
