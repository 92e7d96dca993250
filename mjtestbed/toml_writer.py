"""A TOML writer for the tables mjtestbed writes (scenario.toml): strings always escaped.

tomllib reads TOML but does not write it, and no writer is a dependency, so this is the one writer:
nested tables of str, int, float, bool and lists of them. Every string (keys included, when not bare)
is a basic string with every character TOML forbids there escaped: ``"``, ``\\``, the control
characters (newline, tab, NUL, DEL, ...); other unicode is written as it is (TOML is UTF-8). What it
writes reads back equal with tomllib (tests/test_faults.py checks that over arbitrary strings).
"""

from __future__ import annotations

import math
import re
from collections.abc import Mapping
from typing import Any

__all__ = ["dumps", "key", "string"]

_ESCAPES = {'"': '\\"', "\\": "\\\\", "\b": "\\b", "\t": "\\t", "\n": "\\n", "\f": "\\f", "\r": "\\r"}
_BARE_KEY = re.compile(r"^[A-Za-z0-9_-]+$")


def string(text: str) -> str:
    """``text`` as a TOML basic string."""
    out = []
    for char in text:
        if char in _ESCAPES:
            out.append(_ESCAPES[char])
        elif ord(char) < 0x20 or ord(char) == 0x7F:
            out.append(f"\\u{ord(char):04X}")
        elif 0xD800 <= ord(char) <= 0xDFFF:
            raise ValueError(f"cannot write a lone surrogate (U+{ord(char):04X}) as TOML")
        else:
            out.append(char)
    return '"' + "".join(out) + '"'


def key(name: str) -> str:
    """A table key: bare when it can be, else quoted like a string."""
    if not isinstance(name, str):
        raise TypeError(f"TOML keys are strings, got {name!r}")
    return name if _BARE_KEY.match(name) else string(name)


def value(item: Any) -> str:
    """One TOML value (inline: lists and tables on one line)."""
    if isinstance(item, bool):
        return "true" if item else "false"
    if isinstance(item, int):
        return str(item)
    if isinstance(item, float):
        if math.isnan(item):
            return "nan"
        if math.isinf(item):
            return "inf" if item > 0 else "-inf"
        return repr(item)  # shortest round-trip repr: reads back the same float
    if isinstance(item, str):
        return string(item)
    if isinstance(item, (list, tuple)):
        return "[" + ", ".join(value(v) for v in item) + "]"
    if isinstance(item, Mapping):
        return "{" + ", ".join(f"{key(k)} = {value(v)}" for k, v in item.items()) + "}"
    raise TypeError(f"cannot write {item!r} as TOML")


def dumps(table: Mapping[str, Any]) -> str:
    """A document: top-level values first, then one ``[section]`` per table (nested ones as
    ``[section.sub]``), so that sections read like a hand-written file."""
    lines: list[str] = []
    _emit(table, (), lines)
    return "\n".join(lines).lstrip("\n") + "\n"


def _emit(table: Mapping[str, Any], path: tuple[str, ...], lines: list[str]) -> None:
    tables = {k: v for k, v in table.items() if isinstance(v, Mapping)}
    if path:
        lines.append("\n[" + ".".join(key(p) for p in path) + "]")
    lines += [f"{key(k)} = {value(v)}" for k, v in table.items() if k not in tables]
    for name, sub in tables.items():
        _emit(sub, path + (name,), lines)
