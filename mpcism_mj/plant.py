"""The "real" plant: a MuJoCo model plus what the controller does not know, eq. (3).

x' = h(x) + B u + w with w = B w_m + B_perp w_u (14). The matched part is a generalized
force written to ``qfrc_applied`` before each step (or MuJoCo's own Coulomb friction,
``frictionloss``); the unmatched part is a velocity |w_u| <= bound added to the position
derivative, uniform random per physics step, drawn up front from the run's seed.
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np

from mpcism_mj.config import DisturbanceConfig
from mpcism_mj.mjcf import load_mujoco


class Plant:
    """MuJoCo plant with injected disturbances; one ``step`` is one physics step."""

    def __init__(self, path: Path, disturbance: DisturbanceConfig, n_steps: int, seed: int):
        self.model = load_mujoco(path)
        self.data = mujoco.MjData(self.model)
        self.nq, self.nv, self.nu = self.model.nq, self.model.nv, self.model.nu
        self.n = self.nq + self.nv
        self.dt = float(self.model.opt.timestep)
        self.kind = disturbance.kind
        self.matched_amplitude = disturbance.matched_amplitude if self.kind == "paper" else 0.0
        if self.kind == "friction":
            self.model.dof_frictionloss[:] = disturbance.frictionloss
        rng = np.random.default_rng(seed)
        bound = disturbance.unmatched
        # Position increments dt * w_u, one row per physics step.
        self.unmatched_steps = self.dt * rng.uniform(-bound, bound, size=(n_steps + 1, self.nq))
        self.w_m = np.zeros(self.nv)
        self._step_index = 0

    def reset(self, x0: np.ndarray) -> None:
        """Set the state x0: (n,) [q, v] and clear the step counter."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = x0[: self.nq]
        self.data.qvel[:] = x0[self.nq :]
        mujoco.mj_forward(self.model, self.data)
        self._step_index = 0

    def read(self, out: np.ndarray) -> None:
        """Write the measured state x = [q, v] into ``out`` (n,)."""
        out[: self.nq] = self.data.qpos
        out[self.nq :] = self.data.qvel

    def step(self, u: np.ndarray) -> None:
        """Apply u (nu,) for one physics step with the scenario's disturbances."""
        d = self.data
        if self.matched_amplitude:
            if self.nv == 1:
                d.qfrc_applied[0] = self.matched_amplitude * math.sin(d.qvel[0])
            else:
                d.qfrc_applied[:] = self.matched_amplitude * np.sin(d.qvel)
        d.ctrl[:] = u
        mujoco.mj_step(self.model, d)
        d.qpos[:] += self.unmatched_steps[self._step_index]
        self._step_index += 1
        # Matched disturbance actually felt in this step: injected force plus friction.
        if self.kind == "friction":
            self.w_m[:] = d.qfrc_constraint
        else:
            self.w_m[:] = d.qfrc_applied
