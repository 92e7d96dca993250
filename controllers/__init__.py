"""Flight controllers behind one interface (mjtestbed.controllers.base.FlightController), installed as
mjtestbed.controllers from the top-level controllers/ folder.

`make(kind, params, config=None)` builds one by its registry name: "nmpc" (the casadi NMPC, the
default) or "se3" (the Lee-Leok-McClamroch geometric baseline). `config_class(kind)` gives the
frozen config dataclass whose fields a scenario's [controller] section maps onto 1:1.
"""

from __future__ import annotations

from mjtestbed.controllers.base import (
    ControllerStats,
    FlightController,
    SolverStatus,
    TrackingReference,
)
from mjtestbed.controllers.geometric import SE3Config, SE3Controller
from mjtestbed.controllers.mixer import Mixer
from mjtestbed.controllers.nmpc import NMPCConfig, NMPCController

__all__ = [
    "CONTROLLERS", "ControllerStats", "FlightController", "Mixer", "NMPCConfig", "NMPCController",
    "SE3Config", "SE3Controller", "SolverStatus", "TrackingReference", "config_class",
    "make",
]

# kind -> (controller class, config class)
CONTROLLERS = {
    "nmpc": (NMPCController, NMPCConfig),
    "se3": (SE3Controller, SE3Config),
}


def config_class(kind: str):
    """The config dataclass of controller `kind`."""
    if kind not in CONTROLLERS:
        raise ValueError(f"controller.kind must be one of {', '.join(sorted(CONTROLLERS))}, got {kind!r}")
    return CONTROLLERS[kind][1]


def make(kind: str, params, config=None) -> FlightController:
    """A controller of `kind` for `params`; config: its config dataclass, a dict of its fields, or None."""
    config_cls = config_class(kind)
    cls = CONTROLLERS[kind][0]
    if isinstance(config, dict):
        unknown = sorted(set(config) - set(config_cls.__dataclass_fields__))
        if unknown:
            raise ValueError(f"controller: unknown field(s) {', '.join(unknown)} for kind {kind!r}; allowed: "
                             f"{', '.join(config_cls.__dataclass_fields__)}")
        config = config_cls(**config)
    elif config is not None and not isinstance(config, config_cls):
        raise ValueError(f"controller: config for kind {kind!r} must be a {config_cls.__name__} or a dict, "
                         f"got {type(config).__name__}")
    return cls(params, config)
