"""What every controller design shares, built once per run from the common sections.

``Parts`` is built by ``mpcism_mj.running.build`` before the controller: a scheme's builder
(registered in ``mpcism_mj.registry.SCHEMES``) turns it into a controller. On a manipulator
with the inverse-dynamics inner loop it holds the double integrators qddot = v, the v box
and eta's bounds (``mpcism_mj.control.inner_loop_design``), not the torque-level model.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpcism_mj.control.reference import Reference
from mpcism_mj.nominal import NominalModel
from mpcism_mj.plant.disturbances import Bounds
from mpcism_mj.plant.mjcf import ModelInfo
from mpcism_mj.running.rates import Schedule


@dataclass(frozen=True)
class Parts:
    """What every scheme shares, built from the common sections before the controller.

    Shapes: n states, m inputs (the design's: v [rad/s^2] under the inner loop).
    """

    path: Path  # the MJCF file
    info: ModelInfo  # limits, names and units from the MJCF
    schedule: Schedule  # physics, ISM and MPC periods [s]
    nominal: NominalModel  # the model the scheme is designed on
    Q: np.ndarray  # (n, n) MPC state weight
    R: np.ndarray  # (m, m) MPC input weight
    x_bounds: np.ndarray  # (n, 2) true state bounds [lo, hi]
    u_bounds: np.ndarray  # (m, 2) the design's input bounds [lo, hi]
    disturbance: Bounds  # what the disturbances promise, per channel
    reference: Reference

    @property
    def x_max(self) -> np.ndarray:
        """(n,) largest |x_j| inside the box."""
        return np.max(np.abs(self.x_bounds), axis=1)

    @property
    def u_bar(self) -> np.ndarray:
        """(m,) largest |u_j| inside the box."""
        return np.max(np.abs(self.u_bounds), axis=1)


__all__ = ["Parts"]
