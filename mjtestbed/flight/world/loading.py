"""Loading MJCF files, with every failure turned into one `ModelError` naming the file."""

from __future__ import annotations

import os
import pathlib

import mujoco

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


def load_spec(path: str | os.PathLike, *, xml: str | None = None) -> mujoco.MjSpec:
    """Parses an MJCF file (or the text `xml` made from it) into an MjSpec; raises `ModelError` naming
    `path` and MuJoCo's message. The files the model names (textures, meshes) are relative to `path`."""
    path = pathlib.Path(path)
    _check_exists(path)
    try:
        if xml is None:
            return mujoco.MjSpec.from_file(str(path))
        spec = mujoco.MjSpec.from_string(xml)
    except ValueError as e:  # MuJoCo's parser: XML syntax, unknown elements, attributes or values.
        raise ModelError(f"{path}: could not parse the MJCF: {e}") from e
    spec.modelfiledir = str(path.parent)
    return spec


def compile_mjcf(spec: mujoco.MjSpec, *, origin: str) -> mujoco.MjModel:
    """Compiles a composed model (compose.compose); `origin` names where it came from in the error message."""
    try:
        return spec.compile()
    except ValueError as e:
        raise ModelError(f"{origin}: MuJoCo could not compile the composed model: {e}") from e
