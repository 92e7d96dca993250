"""The README's Python example runs as printed (in a scratch directory) and ends as it says."""

import re
import subprocess
import sys
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent


@pytest.mark.slow
def test_python_api_example_runs(tmp_path):
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"From Python:\n\n```python\n(.*?)```", readme, re.S).group(1)
    out = subprocess.run([sys.executable, "-c", block], cwd=tmp_path, capture_output=True, text=True, timeout=300)
    assert out.returncode == 0, out.stderr
    first, second = out.stdout.strip().splitlines()
    status, margin, flown = first.split()
    assert status == "completed" and float(margin) > 0 and float(flown) > 0
    assert second.startswith("S from -114.0 to ") and second.endswith("files in runs/kin-from-python")
    run = tmp_path / "runs" / "kin-from-python"
    assert (run / "summary.json").is_file()
    assert (run / "snapshots" / "shaping_iter_0020_top.png").is_file()
