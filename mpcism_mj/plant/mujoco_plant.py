"""The "real" plant: a MuJoCo model plus what the controller does not know, eq. (3).

x' = h(x) + B u + w with w = B w_m + B_perp w_u (14), the disturbances of
``mpcism_mj.plant.disturbances`` acting through their hooks around each physics step. The
state is x = [q, v] (n = nq + nv); the input u (m,) goes to ``MjData.ctrl``. The applied
input is saturated at the run's true input bounds by MuJoCo itself: the plant sets
``actuator_ctrlrange`` to them (the controller file may tighten the MJCF's range, never
loosen it), so ctrl outside the range is clamped exactly as the actuator would.

The step is on the hot path: MjData views are cached and the single-input case writes a
scalar.
"""

from __future__ import annotations

from pathlib import Path

import mujoco
import numpy as np

from mpcism_mj.plant.disturbances import Disturbance, DisturbanceSet, overridden
from mpcism_mj.plant.mjcf import actuation_matrix, load_mujoco


class Plant:
    """MuJoCo plant with injected disturbances; one ``step`` is one physics step.

    ``u_bounds``: (m, 2) true input bounds [lo, hi] the actuators saturate at; ``n_steps``:
    physics steps of the run; ``seed``: the disturbances' random stream.
    """

    def __init__(
        self,
        path: Path,
        disturbances: DisturbanceSet,
        u_bounds: np.ndarray,
        n_steps: int,
        seed: int,
        model: mujoco.MjModel | None = None,
    ) -> None:
        self.path = path
        self.model = model if model is not None else load_mujoco(path)
        self.data = mujoco.MjData(self.model)
        self.nq, self.nv, self.nu = self.model.nq, self.model.nv, self.model.nu
        self.n = self.nq + self.nv
        self.dt = float(self.model.opt.timestep)
        self.S = actuation_matrix(self.model, path)
        self.n_steps = n_steps
        self.model.actuator_ctrllimited[:] = 1
        self.model.actuator_ctrlrange[:] = u_bounds
        self.rng = np.random.default_rng(seed)
        self.disturbances = disturbances
        for item in disturbances.items:
            item.bind(self)
        self._before = [d.before_step for d in disturbances.items if overridden(d, "before_step")]
        self._after = [d.after_step for d in disturbances.items if overridden(d, "after_step")]
        d = self.data
        self._qpos, self._qvel, self._ctrl = d.qpos, d.qvel, d.ctrl
        self._scalar_input = self.nu == 1
        self._step_index = 0

    def reset(self, x0: np.ndarray) -> None:
        """Set the state x0: (n,) [q, v] and clear the step counter."""
        mujoco.mj_resetData(self.model, self.data)
        self.data.qpos[:] = x0[: self.nq]
        self.data.qvel[:] = x0[self.nq :]
        for item in self.disturbances.items:
            item.reset()
        mujoco.mj_forward(self.model, self.data)
        self._step_index = 0

    def read(self, out: np.ndarray) -> None:
        """Write the measured state x = [q, v] into ``out`` (n,)."""
        out[: self.nq] = self._qpos
        out[self.nq :] = self._qvel

    def step(self, u: np.ndarray) -> None:
        """Apply u (m,) [N, N m] for one physics step with the scenario's disturbances."""
        i = self._step_index
        for hook in self._before:
            hook(i)
        if self._scalar_input:
            self._ctrl[0] = u[0]
        else:
            self._ctrl[:] = u
        mujoco.mj_step(self.model, self.data)
        for hook in self._after:
            hook(i)
        self._step_index = i + 1

    def matched_trace(self, x: np.ndarray) -> np.ndarray:
        """w_m (rows, m) felt over each physics step, summed over the disturbances."""
        total = np.zeros((len(x), self.nu))
        for item in self.disturbances.items:
            part = item.matched_trace(x)
            if part is not None:
                total += part
        return total


BAD_STATE_WARNINGS = tuple(
    int(w)
    for w in (mujoco.mjtWarning.mjWARN_BADQACC, mujoco.mjtWarning.mjWARN_BADQVEL,
              mujoco.mjtWarning.mjWARN_BADQPOS, mujoco.mjtWarning.mjWARN_BADCTRL)
)  # fmt: skip

__all__ = ["BAD_STATE_WARNINGS", "Disturbance", "Plant"]
