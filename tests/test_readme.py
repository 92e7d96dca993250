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
    status, margin, flown = out.stdout.split()
    assert status == "completed" and float(margin) > 0 and float(flown) > 0
    assert (tmp_path / "runs" / "kin-from-python" / "summary.json").is_file()
