"""The one set of input checks: each raises one line naming the value, what it allows and what it got.

`error` is the exception class to raise (ValueError by default; the scenario passes ScenarioError so
the CLI prints the line and exits 2). Imports numpy only, so every layer can use it.
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

__all__ = ["byte_size", "finite_array", "in_range", "integer_in", "non_negative", "positive", "require"]


def require(condition: bool, name: str, message: str, value: Any, *, error: type[Exception] = ValueError) -> None:
    """Raise ``error("<name> <message>, got <value>")`` unless ``condition``."""
    if not condition:
        raise error(f"{name} {message}, got {value!r}")


def _number(name: str, value: Any, what: str, error: type[Exception]) -> float:
    if isinstance(value, bool):
        raise error(f"{name} must be {what}, got {value!r}")
    try:
        return float(value)
    except (TypeError, ValueError):
        raise error(f"{name} must be {what}, got {value!r}") from None


def positive(name: str, value: Any, *, error: type[Exception] = ValueError) -> float:
    """``value`` as a float that is finite and > 0."""
    v = _number(name, value, "a positive number", error)
    require(math.isfinite(v) and v > 0, name, "must be a positive number", value, error=error)
    return v


def non_negative(name: str, value: Any, *, error: type[Exception] = ValueError) -> float:
    """``value`` as a float that is finite and >= 0."""
    v = _number(name, value, "a number >= 0", error)
    require(math.isfinite(v) and v >= 0, name, "must be a number >= 0", value, error=error)
    return v


def finite_array(name: str, value: Any, shape: tuple, *, finite: bool = True, copy: bool = False,
                 error: type[Exception] = ValueError) -> np.ndarray:
    """``value`` as a float array of ``shape`` (None in ``shape``: any length), finite unless told not.

    ``copy``: always a new array (for callers that keep it while the caller's buffer is overwritten).
    """
    try:
        a = np.array(value, dtype=float) if copy else np.asarray(value, dtype=float)
    except (TypeError, ValueError) as exc:
        raise error(f"{name} must be a numeric array: {exc}") from None
    if a.ndim != len(shape) or any(want is not None and got != want for got, want in zip(a.shape, shape)):
        want = "(" + ", ".join("*" if s is None else str(s) for s in shape) + ")"
        raise error(f"{name} must have shape {want}, got {a.shape}")
    if finite and not np.isfinite(a).all():
        raise error(f"{name} must be finite (no NaN or inf)")
    return a


def in_range(name: str, value: Any, low: float, high: float, *, low_open: bool = False, why: str = "",
             error: type[Exception] = ValueError) -> float:
    """``value`` as a float in [low, high] ((low, high] with ``low_open``); ``why`` says where the
    bounds come from, in the message (the bounds are what the machine and the physics can hold)."""
    left = "(" if low_open else "["
    what = f"a number in {left}{low:g}, {high:g}]" + (f" ({why})" if why else "")
    v = _number(name, value, what, error)
    ok = math.isfinite(v) and (v > low if low_open else v >= low) and v <= high
    require(ok, name, f"must be {what}", value, error=error)
    return v


def integer_in(name: str, value: Any, low: int, high: int, *, why: str = "",
               error: type[Exception] = ValueError) -> int:
    """``value`` as an int in low..high (bools refused)."""
    what = f"an integer in {low}..{high}" + (f" ({why})" if why else "")
    ok = isinstance(value, (int, np.integer)) and not isinstance(value, bool) and low <= value <= high
    require(ok, name, f"must be {what}", value, error=error)
    return int(value)


def byte_size(n_bytes: float) -> str:
    """A memory size for a message: '4.0 MB', '80 GB'."""
    for unit, size in (("TB", 1e12), ("GB", 1e9), ("MB", 1e6), ("kB", 1e3)):
        if n_bytes >= size:
            return f"{n_bytes / size:.2g} {unit}"
    return f"{n_bytes:.0f} B"
