"""Load an MJCF file into MuJoCo and read what the testbed takes from it.

Every failure is a one-line ``ConfigError`` naming the file: a missing or broken file, a
physics step that is not positive, a joint that is not a hinge or a slide (free and ball
joints have quaternion positions, nq != nv), an actuator that is not a plain joint motor.
From the model come the actuation matrix S (generalized force per unit control), the
default limits (``actuator_ctrlrange`` for the inputs, ``jnt_range`` for the positions:
mink's and Gymnasium's convention) and the names and units of states and inputs.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpcism_mj._mujoco import mujoco
from mpcism_mj.errors import ConfigError

# A motor's own first-order filter is actuation lag the nominal model does not know
# (truth-side, ``mpcism_mj.plant.actuation``): accepted beside no dynamics.
_MOTOR_DYNAMICS = (
    int(mujoco.mjtDyn.mjDYN_NONE),
    int(mujoco.mjtDyn.mjDYN_FILTER),
    int(mujoco.mjtDyn.mjDYN_FILTEREXACT),
)
_JOINT_TYPES = {
    int(mujoco.mjtJoint.mjJNT_HINGE): "hinge",
    int(mujoco.mjtJoint.mjJNT_SLIDE): "slide",
}


def load_mujoco(path: Path) -> mujoco.MjModel:
    """Compile the MJCF at ``path`` and check that the testbed can run it."""
    if not path.is_file():
        raise ConfigError(f"MJCF model file not found: {path}")
    try:
        model = mujoco.MjModel.from_xml_path(str(path))
    except ValueError as exc:
        reason = " ".join(str(exc).split())
        raise ConfigError(f"{path}: broken MJCF: {reason}") from None
    if not model.opt.timestep > 0:
        raise ConfigError(f"{path}: option timestep must be > 0, got {model.opt.timestep:g}")
    for j in range(model.njnt):
        if int(model.jnt_type[j]) not in _JOINT_TYPES:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}"
            raise ConfigError(
                f"{path}: joint '{name}' is a free or ball joint; only hinge and slide joints "
                f"are supported (the state is [q, v] with nq = nv)"
            )
    return model


def actuation_matrix(model: mujoco.MjModel, path: Path) -> np.ndarray:
    """S (nv, nu): generalized force per unit control, for plain joint motors."""
    if model.nu == 0:
        raise ConfigError(f"{path}: the model has no actuator")
    S = np.zeros((model.nv, model.nu))
    for a in range(model.nu):
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            raise ConfigError(f"{path}: actuator {a} must act on a joint")
        if model.actuator_dyntype[a] not in _MOTOR_DYNAMICS or model.actuator_biastype[a]:
            raise ConfigError(f"{path}: actuator {a} must be a plain <motor>")
        gain = model.actuator_gear[a, 0] * model.actuator_gainprm[a, 0]
        if gain == 0:
            name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"
            raise ConfigError(
                f"{path}: actuator '{name}' has zero gain (gear x gainprm = 0): it cannot move "
                f"its joint"
            )
        joint = model.actuator_trnid[a, 0]
        S[model.jnt_dofadr[joint], a] = gain
    return S


@dataclass(frozen=True)
class ModelInfo:
    """What the controller side reads from the MJCF: limits, names, units."""

    path: Path
    nq: int
    nv: int
    nu: int
    dt: float  # physics step [s]
    S: np.ndarray  # (nv, nu) actuation matrix
    u_range: np.ndarray  # (nu, 2) actuator_ctrlrange, [-inf, inf] where not limited
    q_range: np.ndarray  # (nq, 2) jnt_range, [-inf, inf] where not limited
    state_names: tuple[str, ...]  # (n,)
    state_units: tuple[str, ...]
    input_names: tuple[str, ...]  # (nu,)
    input_units: tuple[str, ...]

    @property
    def n(self) -> int:
        return self.nq + self.nv


def model_info(model: mujoco.MjModel, path: Path) -> ModelInfo:
    """Limits, names and units of a checked model (see ``load_mujoco``)."""
    S = actuation_matrix(model, path)
    u_range = np.tile([-np.inf, np.inf], (model.nu, 1))
    for a in range(model.nu):
        if model.actuator_ctrllimited[a]:
            u_range[a] = model.actuator_ctrlrange[a]
    q_range = np.tile([-np.inf, np.inf], (model.nq, 1))
    joint_names, joint_types = [], []
    for j in range(model.njnt):
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"joint{j}"
        joint_names.append(name)
        joint_types.append(_JOINT_TYPES[int(model.jnt_type[j])])
        if model.jnt_limited[j]:
            q_range[model.jnt_qposadr[j]] = model.jnt_range[j]
    pos_unit = {"hinge": "rad", "slide": "m"}
    vel_unit = {"hinge": "rad/s", "slide": "m/s"}
    state_names = tuple(f"{n} position" for n in joint_names) + tuple(
        f"{n} velocity" for n in joint_names
    )
    state_units = tuple(pos_unit[t] for t in joint_types) + tuple(vel_unit[t] for t in joint_types)
    input_names, input_units = [], []
    for a in range(model.nu):
        input_names.append(mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"u{a}")
        dof = int(np.flatnonzero(S[:, a])[0])
        kind = joint_types[int(model.dof_jntid[dof])]
        input_units.append("N" if kind == "slide" else "N m")
    return ModelInfo(
        path=path, nq=model.nq, nv=model.nv, nu=model.nu, dt=float(model.opt.timestep), S=S,
        u_range=u_range, q_range=q_range, state_names=state_names, state_units=state_units,
        input_names=tuple(input_names), input_units=tuple(input_units),
    )  # fmt: skip
