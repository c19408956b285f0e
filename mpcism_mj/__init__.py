"""mpcism-mj: a MuJoCo testbed for hierarchical MPC / Integral Sliding Mode control.

The library API (``docs/api.md``): ``run``, ``build``, ``simulate``, ``simulate_batch``,
``load_config``, ``load``; the extension points ``Controller``/``SimpleController`` (a
user's controller), ``Disturbance``/``MatchedForce`` (a user's disturbance) and the
registries ``SCHEMES``, ``DISTURBANCES``, ``SCENARIOS``.

The names are imported when first used (PEP 562): ``import mpcism_mj.cli`` (the console
script) then imports no numerical library, so the command line can catch a Ctrl-C while
they load and ``--help`` does not wait for them.
"""

from __future__ import annotations

import importlib
from typing import TYPE_CHECKING, Any

from mpcism_mj._version import __version__ as __version__

if TYPE_CHECKING:
    from mpcism_mj.api import build, load, load_config, run, simulate, simulate_batch
    from mpcism_mj.config import Config
    from mpcism_mj.control.base import Controller, SimpleController
    from mpcism_mj.errors import ConfigError, ControllerError, DesignWarning, SolverError
    from mpcism_mj.plant.disturbances import Bounds, Disturbance, MatchedForce
    from mpcism_mj.registry import DISTURBANCES, SCENARIOS, SCHEMES
    from mpcism_mj.running.loop import Result

_MODULES = {  # where each public name lives
    "mpcism_mj.api": ("build", "load", "load_config", "run", "simulate", "simulate_batch"),
    "mpcism_mj.config": ("Config",),
    "mpcism_mj.control.base": ("Controller", "SimpleController"),
    "mpcism_mj.errors": ("ConfigError", "ControllerError", "DesignWarning", "SolverError"),
    "mpcism_mj.plant.disturbances": ("Bounds", "Disturbance", "MatchedForce"),
    "mpcism_mj.registry": ("DISTURBANCES", "SCENARIOS", "SCHEMES"),
    "mpcism_mj.running.loop": ("Result",),
}
_EXPORTS = {name: module for module, names in _MODULES.items() for name in names}


def __getattr__(name: str) -> Any:
    if name in _EXPORTS:
        value = getattr(importlib.import_module(_EXPORTS[name]), name)
        globals()[name] = value  # once: later lookups do not come here
        return value
    if not name.startswith("_"):  # a subpackage or module, as ``mpcism_mj.schemes``
        try:
            return importlib.import_module(f"{__name__}.{name}")
        except ModuleNotFoundError as exc:
            if exc.name != f"{__name__}.{name}":
                raise  # the module exists and one of its imports is missing
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


def __dir__() -> list[str]:
    return sorted({*globals(), *_EXPORTS})


__all__ = [
    "DISTURBANCES",
    "SCENARIOS",
    "SCHEMES",
    "Bounds",
    "Config",
    "ConfigError",
    "Controller",
    "ControllerError",
    "DesignWarning",
    "Disturbance",
    "MatchedForce",
    "Result",
    "SimpleController",
    "SolverError",
    "build",
    "load",
    "load_config",
    "run",
    "simulate",
    "simulate_batch",
]
