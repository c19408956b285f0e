"""A built run: everything ``simulate`` needs, checked (no scheme is imported here)."""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING

import numpy as np

from mpcism_mj.config import Config
from mpcism_mj.control.base import Controller
from mpcism_mj.control.belief import Belief
from mpcism_mj.control.inner_loop_design import InnerLoopDesign
from mpcism_mj.control.reference import Reference
from mpcism_mj.plant.actuation import Actuator
from mpcism_mj.plant.disturbances import Bounds
from mpcism_mj.plant.mjcf import ModelInfo
from mpcism_mj.plant.mujoco_plant import Plant
from mpcism_mj.plant.sensing import Sensor
from mpcism_mj.running.rates import Schedule

if TYPE_CHECKING:
    from mpcism_mj.control.mpc import MPCDesign


@dataclass
class Stack:
    """Everything one run needs, built and checked; a stack runs once."""

    config: Config
    plant: Plant
    controller: Controller
    schedule: Schedule
    x0: np.ndarray  # (n,) initial state
    x_bounds: np.ndarray  # (n, 2) true state bounds [lo, hi]
    u_bounds: np.ndarray  # (m, 2) true input bounds [lo, hi]
    info: ModelInfo  # names, units, limits from the MJCF
    reference: Reference
    nominal: object | None = None  # the NominalModel the controller was designed on
    model_path: Path | None = None  # the MJCF file the plant was built from
    belief: Belief | None = None  # the declared [assume] bounds, per channel
    design_bounds: Bounds | None = None  # what the scheme was designed with (eta's on an arm)
    inner: InnerLoopDesign | None = None  # the manipulator's inner-loop design
    sensing: Sensor | None = None  # the sensors' non-idealities (None: the exact state)
    actuation: Actuator | None = None  # the actuators' delay and lag (None: ideal)
    ran: bool = False  # set by loop.simulate: a stack runs once

    @property
    def design(self) -> MPCDesign | None:
        """The MPC design of an MPC-based controller (None for a controller without one):
        ``Controller.mpc_design``."""
        return self.controller.mpc_design()
