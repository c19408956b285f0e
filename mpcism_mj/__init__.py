"""mpcism-mj: a MuJoCo testbed for hierarchical MPC / Integral Sliding Mode control."""

from mpcism_mj.api import run
from mpcism_mj.errors import ConfigError, SolverError

__all__ = ["ConfigError", "SolverError", "run"]
__version__ = "0.1.0"
