"""mpcism-mj: a MuJoCo testbed for hierarchical MPC / Integral Sliding Mode control.

The library API (``docs/api.md``): ``run``, ``build``, ``simulate``, ``load_config``; the
extension points ``Controller``/``SimpleController`` (a user's controller),
``Disturbance``/``MatchedForce`` (a user's disturbance) and the registries ``SCHEMES``,
``DISTURBANCES``, ``SCENARIOS``.
"""

from mpcism_mj.api import build, load_config, run, simulate
from mpcism_mj.config import Config
from mpcism_mj.control.base import Controller, SimpleController
from mpcism_mj.errors import ConfigError, SolverError
from mpcism_mj.plant.disturbances import Bounds, Disturbance, MatchedForce
from mpcism_mj.registry import DISTURBANCES, SCENARIOS, SCHEMES
from mpcism_mj.running.loop import Result

__all__ = [
    "DISTURBANCES", "SCENARIOS", "SCHEMES", "Bounds", "Config", "ConfigError", "Controller",
    "Disturbance", "MatchedForce", "Result", "SimpleController", "SolverError", "build",
    "load_config", "run", "simulate",
]  # fmt: skip
__version__ = "0.2.0"
