"""Every `mjtestbed ...` command of the README's "Using it" block runs and ends as the README says.

The commands run in order in one scratch directory (``render`` and ``export`` read the run ``run
--mode kinematic --out runs/kin`` made), through this checkout's ``python -m mjtestbed.cli``. Shortened
so the block runs in about a minute: every ``run`` and ``study`` gets ``--set loop.learning_laps=0.1
--set loop.shaping_iterations=3 --set loop.settle_periods=0``, and ``render --iterations`` keeps
iteration 0 (a 3-iteration run holds no 20 or 1130); a study of a spec file in tools/ flies one of
its cases (``--speed-scale 1 --wind 0:0``). Skipped: ``rerun`` (an interactive viewer, not
ours) and the set-up commands of "The two commands" (tools/setup.sh installs packages; CI runs it).
The README says what each ends with: exit status 0, and a run directory whose status is completed.
"""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
SHORT = ["--set", "loop.learning_laps=0.1", "--set", "loop.shaping_iterations=3", "--set", "loop.settle_periods=0"]
SKIPPED = ("rerun",)


def readme_commands() -> list[list[str]]:
    """The command lines of the ```bash blocks under "## Using it", comments stripped."""
    readme = (ROOT / "README.md").read_text()
    section = readme.split("## Using it", 1)[1].split("\n## ", 1)[0]
    lines = [line for block in re.findall(r"```bash\n(.*?)```", section, re.S) for line in block.splitlines()]
    return [shlex.split(line, comments=True) for line in lines if line.strip()]


def shortened(words: list[str]) -> list[str]:
    command = words[1] if len(words) > 1 else ""
    if command in ("run", "study"):
        words = words + SHORT
    if command == "study" and len(words) > 3 and words[3].startswith("tools/"):
        # a spec file of the checkout (the commands run in a scratch directory), cut to one case
        words = words[:3] + [str(ROOT / words[3])] + words[4:] + ["--speed-scale", "1", "--wind", "0:0"]
    if command == "render" and "--iterations" in words:
        words = words[:words.index("--iterations")] + ["--iterations", "0"]
    return words


def test_the_block_holds_the_commands_we_expect():
    commands = readme_commands()
    assert [c[0] for c in commands if c[0] not in SKIPPED] == ["mjtestbed"] * (len(commands) - 1)
    assert {c[1] for c in commands if c[0] == "mjtestbed"} >= {"scenarios", "run", "render", "study", "bench",
                                                               "export", "compare"}


@pytest.mark.slow
def test_every_readme_command_ends_as_the_readme_says(tmp_path):
    for words in readme_commands():
        if words[0] in SKIPPED:
            continue
        words = shortened(words)
        result = subprocess.run([sys.executable, "-m", "mjtestbed.cli", *words[1:]], cwd=tmp_path,
                                capture_output=True, text=True, timeout=600)
        assert result.returncode == 0, f"{shlex.join(words)}: exit {result.returncode}\n{result.stderr[-2000:]}"
        if words[1] == "run":
            out = Path(words[words.index("--out") + 1]) if "--out" in words else max(
                (tmp_path / "runs").glob("paper-*"), key=lambda p: p.stat().st_mtime)
            summary = json.loads((tmp_path / out / "summary.json").read_text())
            assert summary["status"] == "completed", (shlex.join(words), summary["error"])
            assert (tmp_path / out / "figures" / "fig10_stability_margin.png").is_file()
    assert (tmp_path / "runs" / "kin-cs2" / "robot_0.csv").is_file()
    assert (tmp_path / "runs" / "four" / "compare_with_kin.png").is_file()
