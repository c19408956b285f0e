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

import copy
import math
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpcism_mj._memo import design_memo
from mpcism_mj._mujoco import mujoco
from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal.inverse_dynamics import sample_box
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
        self._one_joint = self.nq == 1 and self.nv == 1
        self._qfrc_applied = d.qfrc_applied
        self._fused = _fused_cart(disturbances.items, self)
        self._fused_arm = _fused_friction_noise(disturbances.items)
        # beyond 3 joints one NumPy sum costs less than a Python loop over them (7: a third)
        self._noise_steps = disturbances.items[1].steps if self._fused_arm and self.nq > 3 else None
        self._qfrc_constraint = d.qfrc_constraint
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
        if self._one_joint:  # two scalar copies cost a third of two slice copies
            out[0] = self._qpos[0]
            out[1] = self._qvel[0]
            return
        out[: self.nq] = self._qpos
        out[self.nq :] = self._qvel

    def recorder(self, x: np.ndarray) -> Callable[[int], None]:
        """The loop's ``read``: a function that writes the measured state into row i of x
        (rows, n) (C-contiguous), without making a view of the row for the one-joint plant
        (the loop's hot path: the controller gets its own read-only view of the row)."""
        qpos, qvel, nq = self._qpos, self._qvel, self.nq
        if self._one_joint:
            flat = x.reshape(-1)
            if not np.shares_memory(flat, x):
                raise ValueError("recorder: x must be C-contiguous")

            def record(i: int) -> None:
                flat[2 * i] = qpos[0]
                flat[2 * i + 1] = qvel[0]

            return record

        def record_row(i: int) -> None:
            row = x[i]
            row[:nq] = qpos
            row[nq:] = qvel

        return record_row

    def step(self, u: np.ndarray) -> None:
        """Apply u (m,) [N, N m] for one physics step with the scenario's disturbances."""
        i = self._step_index
        if self._fused is not None:  # the paper's cart: its two hooks, inlined
            w0, noise = self._fused
            self._qfrc_applied[0] = w0 * math.sin(self._qvel[0])
            self._ctrl[0] = u[0]
            mujoco.mj_step(self.model, self.data)
            self._qpos[0] += noise[i]
            self._step_index = i + 1
            return
        if self._fused_arm is not None:  # the manipulator's two after-step hooks, inlined
            record, rows = self._fused_arm
            self._ctrl[:] = u
            mujoco.mj_step(self.model, self.data)
            record[i] = self._qfrc_constraint
            qpos = self._qpos
            if self._noise_steps is not None:  # many joints: one array sum, the same sums
                np.add(qpos, self._noise_steps[i], out=qpos)
            else:
                for j, step in enumerate(rows[i]):
                    qpos[j] += step
            self._step_index = i + 1
            return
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


# --- manipulator payload (issue 9, docs/manipulator.md) ----------------------------------------
PAYLOAD_SITE = "tip"


def add_payload(
    model: mujoco.MjModel, mass: float, path: Path, site_name: str = PAYLOAD_SITE
) -> None:
    """Attach a point mass ``mass`` [kg] at the site ``site_name`` (``plant.payload_site``,
    default ``tip``) to the body that carries it.

    Changes that body's inertial in ``model`` only (the plant's copy; the nominal model never
    sees it): body_mass, body_ipos (the new centre of mass) and body_inertia / body_iquat (the
    principal axes of the combined inertia about it, parallel-axis theorem), then
    ``mj_setConst`` recomputes the derived constants (subtree masses, inverse weights).
    """
    if mass == 0.0:
        return
    site = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, site_name)
    if site < 0:
        names = [mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_SITE, i) for i in range(model.nsite)]
        raise ConfigError(
            f"plant.payload_mass: {path.name} has no site '{site_name}' to carry the payload "
            f"(plant.payload_site); its sites: {[n for n in names if n]}"
        )
    if model.site_bodyid[site] == 0:
        raise ConfigError(
            f"plant.payload_site: site '{site_name}' of {path.name} is on the world body; the "
            f"payload must ride on a moving body"
        )
    b = int(model.site_bodyid[site])
    m0, c0, p = float(model.body_mass[b]), model.body_ipos[b].copy(), model.site_pos[site].copy()
    R0 = np.zeros(9)
    mujoco.mju_quat2Mat(R0, model.body_iquat[b])
    R0 = R0.reshape(3, 3)
    inertia = R0 @ np.diag(model.body_inertia[b]) @ R0.T  # about c0, in the body frame
    total = m0 + mass
    com = (m0 * c0 + mass * p) / total

    def shift(d: np.ndarray) -> np.ndarray:
        return d.dot(d) * np.eye(3) - np.outer(d, d)

    inertia = inertia + m0 * shift(c0 - com) + mass * shift(p - com)
    principal, axes = np.linalg.eigh(inertia)
    if np.linalg.det(axes) < 0:
        axes[:, 0] = -axes[:, 0]
    quat = np.zeros(4)
    mujoco.mju_mat2Quat(quat, axes.ravel())
    model.body_mass[b] = total
    model.body_ipos[b] = com
    model.body_inertia[b] = np.maximum(principal, 0.0)
    model.body_iquat[b] = quat
    mujoco.mj_setConst(model, mujoco.MjData(model))


# --- end manipulator payload --------------------------------------------------------------------


def _fused_cart(items: list[Disturbance], plant: Plant) -> tuple[float, list[float]] | None:
    """(W, unmatched increments) when the run's disturbances are exactly the cart's hot
    pair, the scalar W sin(v) force then the scalar unmatched noise; None otherwise. The
    fused step does their arithmetic in the same order as their hooks."""
    from mpcism_mj.plant.disturbances import SineOfVelocity, UnmatchedNoise

    if len(items) != 2 or type(items[0]) is not SineOfVelocity:
        return None
    sine, noise = items
    if type(noise) is not UnmatchedNoise or not sine._scalar or noise._scalar is None:
        return None
    return sine._w0, noise._scalar


def _fused_friction_noise(items: list[Disturbance]) -> tuple[np.ndarray, list] | None:
    """(friction record, unmatched increments per row) when the run's disturbances are exactly
    the manipulator's pair, Coulomb friction on more than one joint then the unmatched noise
    on more than one position (neither has a before-step hook); None otherwise. The fused
    step does what their ``after_step`` hooks do, in the same order."""
    from mpcism_mj.plant.disturbances import CoulombFriction, UnmatchedNoise

    if len(items) != 2 or type(items[0]) is not CoulombFriction:
        return None
    friction, noise = items
    if type(noise) is not UnmatchedNoise or friction._scalar or noise._rows is None:
        return None
    return friction._record, noise._rows


BAD_STATE_WARNINGS = tuple(
    int(w)
    for w in (
        mujoco.mjtWarning.mjWARN_BADQACC,
        mujoco.mjtWarning.mjWARN_BADQVEL,
        mujoco.mjtWarning.mjWARN_BADQPOS,
        mujoco.mjtWarning.mjWARN_BADCTRL,
    )
)


@dataclass(frozen=True)
class PlantModel:
    """The plant's MuJoCo model as the design reads it: the MJCF at ``path`` with
    ``plant.actuation`` applied, and a payload [kg] at ``plant.payload_site`` when asked."""

    path: Path
    actuation: str = "as_is"
    payload_site: str = "tip"

    def load(self, payload: float = 0.0) -> mujoco.MjModel:
        model = load_mujoco(self.path, self.actuation)
        add_payload(model, payload, self.path, self.payload_site)
        return model

    def samples(self, payload: float, grid: np.ndarray, base: mujoco.MjModel):
        """``sample_box(self.load(payload), grid)`` from ``base = self.load()`` (compiled once
        by the caller for all its payloads), remembered within the process by the compiled
        model (its saved bytes: included files too), the payload site, the payload and the
        grid (``mpcism_mj._memo``): a seen design neither adds the payload nor samples the
        grid again."""
        return _samples(base, str(self.path), self.payload_site, payload, grid)


@design_memo
def _samples(base: mujoco.MjModel, path: str, site: str, payload: float, grid: np.ndarray):
    model = copy.deepcopy(base)  # what ``load`` compiles, before its payload
    add_payload(model, payload, Path(path), site)
    return sample_box(model, grid)


__all__ = ["BAD_STATE_WARNINGS", "Disturbance", "Plant", "PlantModel", "add_payload"]
