"""Where a result came from: the package versions and the machine, for summary.json and benchmarks."""

from __future__ import annotations

import functools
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


@functools.cache
def code_fingerprint() -> str:
    """The code that flies a run: the package version and a hash of the installed source of mjtestbed/
    and controllers/ (every .py file, by path relative to its package, and its bytes).

    A study keys its cached cases by it, so a change of the code re-flies them. Hashed rather than
    taken from git, so it holds for an installed copy without a repository and for uncommitted edits;
    computed once per process (some 100 small files: milliseconds).
    """
    import hashlib
    import importlib.util
    from pathlib import Path

    digest = hashlib.sha256()
    for package in ("mjtestbed", "controllers"):
        spec = importlib.util.find_spec(package)
        for root in (spec.submodule_search_locations if spec else None) or ():
            root = Path(root)
            for path in sorted(root.rglob("*.py")):
                digest.update(f"{package}/{path.relative_to(root).as_posix()}\0".encode())
                digest.update(path.read_bytes())
                digest.update(b"\0")
    return f"{__version__}+{digest.hexdigest()[:16]}"
