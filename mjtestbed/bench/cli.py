"""Start-up of the `mjtestbed` command: what a user waits for before anything runs.

Each figure is the median wall time of a fresh `python -m mjtestbed.cli ...` process (interpreter
start-up included), so that an import that creeps onto the CLI's start-up path shows here.
"""

from __future__ import annotations

import subprocess
import sys
import time
from statistics import median

COMMANDS = {
    "help_s": ["--help"],
    "scenarios_s": ["scenarios"],
    "bad_input_s": ["run", "--set", "no_such_section.key=1"],  # one line, exit 2
    "bench_list_s": ["bench", "list"],
}


def bench_cli(*, repeats: int = 7) -> dict:
    """Median seconds per command of COMMANDS, each in a new process."""
    figures = {}
    for name, arguments in COMMANDS.items():
        times = []
        for _ in range(repeats):
            t0 = time.perf_counter()
            subprocess.run([sys.executable, "-m", "mjtestbed.cli", *arguments], capture_output=True, check=False)
            times.append(time.perf_counter() - t0)
        figures[name] = median(times)
    return figures
