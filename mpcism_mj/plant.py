"""The "real" plant: a MuJoCo model plus what the controller does not know, eq. (3).

x' = h(x) + B u + w with w = B w_m + B_perp w_u (14). The matched part is a generalized
force written to ``qfrc_applied`` before each step (a constant one once at reset, or MuJoCo's
own Coulomb friction, ``frictionloss``); the unmatched part is a velocity |w_u| <= bound added
to the position derivative, uniform random per physics step, drawn up front from the run's seed.

Single-input plants (nu = 1); the step is on the hot path, so MjData views are cached.
"""

from __future__ import annotations

import math
from pathlib import Path

import mujoco
import numpy as np

from mpcism_mj.config import DisturbanceConfig
from mpcism_mj.errors import ConfigError
from mpcism_mj.mjcf import load_mujoco


class Plant:
    """MuJoCo plant with injected disturbances; one ``step`` is one physics step."""

    def __init__(self, path: Path, disturbance: DisturbanceConfig, n_steps: int, seed: int):
        self.model = load_mujoco(path)
        self.data = mujoco.MjData(self.model)
        self.nq, self.nv, self.nu = self.model.nq, self.model.nv, self.model.nu
        if self.nu != 1:
            raise ConfigError(f"plant.model: {path.name} has {self.nu} actuators; one is supported")
        self.n = self.nq + self.nv
        self.dt = float(self.model.opt.timestep)
        self.kind = disturbance.kind
        self.matched_amplitude = disturbance.matched_amplitude if self.kind == "paper" else 0.0
        self.constant_force = disturbance.matched_amplitude if self.kind == "constant" else 0.0
        if self.kind == "friction":
            self.model.dof_frictionloss[:] = disturbance.frictionloss
        rng = np.random.default_rng(seed)
        bound = disturbance.unmatched
        # Position increments dt * w_u, one row per physics step.
        self.unmatched_steps = self.dt * rng.uniform(-bound, bound, size=(n_steps + 1, self.nq))
        self._scalar_steps = self.unmatched_steps[:, 0].tolist() if self.nq == 1 else None
        d = self.data
        self._qpos, self._qvel, self._ctrl = d.qpos, d.qvel, d.ctrl
        self._qfrc_applied, self._qfrc_constraint = d.qfrc_applied, d.qfrc_constraint
        self._friction_trace = np.zeros(n_steps + 1) if self.kind == "friction" else None
        # Live NumPy view of MuJoCo's warning counters (it resets the state on a bad one).
        self.warning_counts = d.warning.number
        self._step_index = 0

    def reset(self, x0: np.ndarray) -> None:
        """Set the state x0: (n,) [q, v] and clear the step counter."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = x0[: self.nq]
        self.data.qvel[:] = x0[self.nq :]
        if self.constant_force:
            self.data.qfrc_applied[:] = self.constant_force
        mujoco.mj_forward(self.model, self.data)
        self._step_index = 0

    def read(self, out: np.ndarray) -> None:
        """Write the measured state x = [q, v] into ``out`` (n,)."""
        out[: self.nq] = self._qpos
        out[self.nq :] = self._qvel

    def step(self, u: float) -> None:
        """Apply the force u [N] for one physics step with the scenario's disturbances."""
        if self.matched_amplitude:
            if self.nv == 1:
                self._qfrc_applied[0] = self.matched_amplitude * math.sin(self._qvel[0])
            else:
                self._qfrc_applied[:] = self.matched_amplitude * np.sin(self._qvel)
        self._ctrl[0] = u
        mujoco.mj_step(self.model, self.data)
        if self._scalar_steps is not None:
            self._qpos[0] += self._scalar_steps[self._step_index]
        else:
            self._qpos[:] += self.unmatched_steps[self._step_index]
        if self._friction_trace is not None:
            self._friction_trace[self._step_index] = self._qfrc_constraint[0]
        self._step_index += 1

    def matched_trace(self, x: np.ndarray) -> np.ndarray:
        """w_m felt over each physics step [N] (first dof), given the state trace x (rows, n).

        'paper': W_m sin(x2) at the start of the step, i.e. from the recorded state;
        'friction': MuJoCo's friction force, recorded during the steps; 'constant': the force.
        """
        if self._friction_trace is not None:
            return self._friction_trace[: len(x)].copy()
        if self.constant_force:
            return np.full(len(x), self.constant_force)
        return self.matched_amplitude * np.sin(x[:, self.nq])

    def unstable(self) -> bool:
        """True once MuJoCo has flagged a bad state (NaN or huge qacc; it then resets itself)."""
        return bool(self.warning_counts[list(BAD_STATE_WARNINGS)].any())


BAD_QACC = int(mujoco.mjtWarning.mjWARN_BADQACC)
BAD_STATE_WARNINGS = tuple(
    int(w)
    for w in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL,
              mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADCTRL)
)  # fmt: skip
