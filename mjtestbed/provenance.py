"""Where a result came from: the package versions and the machine, for summary.json and benchmarks."""

from __future__ import annotations

import os
import platform

from mjtestbed import __version__


def versions() -> dict[str, str]:
    import importlib.metadata as metadata

    found = {"mjtestbed": __version__, "python": platform.python_version()}
    for package in ("mujoco", "casadi", "rerun-sdk", "numpy", "highspy"):
        try:
            version = metadata.version(package)
        except metadata.PackageNotFoundError:
            version = "absent"
        found[package.removesuffix("-sdk")] = version
    return found


def machine() -> dict:
    """The machine a run or benchmark ran on."""
    return {"platform": platform.platform(), "processor": platform.machine(), "cpus": os.cpu_count(),
            "python": platform.python_version()}
