"""Loading MJCF files, with every failure turned into one `ModelError` naming the file."""

from __future__ import annotations

import os
import pathlib

import mujoco
from dm_control import mjcf

from mjtestbed.errors import ModelError


def _check_exists(path: pathlib.Path) -> None:
    if not path.is_file():
        raise ModelError(f"{path}: MJCF file not found")


def compile_xml(path: str | os.PathLike) -> mujoco.MjModel:
    """Compiles an MJCF file with MuJoCo; raises `ModelError` naming `path` and MuJoCo's message."""
    path = pathlib.Path(path)
    _check_exists(path)
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as e:  # MuJoCo's parser and compiler errors are ValueErrors.
        raise ModelError(f"{path}: MuJoCo could not load the model: {e}") from e


def load_mjcf(path: str | os.PathLike) -> mjcf.RootElement:
    """Parses an MJCF file into a PyMJCF tree; raises `ModelError` naming `path` and the cause."""
    path = pathlib.Path(path)
    _check_exists(path)
    try:
        return mjcf.from_path(str(path))
    except Exception as e:  # lxml syntax errors, unknown elements/attributes, bad values.
        raise ModelError(f"{path}: could not parse the MJCF: {e}") from e


def compile_mjcf(root: mjcf.RootElement, *, origin: str) -> mujoco.MjModel:
    """Compiles a PyMJCF tree; `origin` names where it came from in the error message."""
    try:
        return mujoco.MjModel.from_xml_string(root.to_xml_string(), assets=root.get_assets())
    except ValueError as e:
        raise ModelError(f"{origin}: MuJoCo could not compile the composed model: {e}") from e
