"""Load an MJCF file into MuJoCo and read what the testbed takes from it.

Every failure is a one-line ``ConfigError`` naming the file: a missing or broken file, a
physics step that is not positive, a joint that is not a hinge or a slide (free and ball
joints have quaternion positions, nq != nv), an actuator that is not a plain joint motor.
From the model come the actuation matrix S (generalized force per unit control), the
default limits (``actuator_ctrlrange`` for the inputs, ``jnt_range`` for the positions:
mink's and Gymnasium's convention) and the names and units of states and inputs.

``actuation = "torque"`` (``plant.actuation``) reads a robot as users have it (MuJoCo
Menagerie's arms drive their joints with position servos, ``<position>`` or ``<general>``
with an affine bias, and give the torque limits as ``forcerange``): MuJoCo's model editing
(``MjSpec``) turns every joint servo into a torque motor on the same joint and gear (gain 1,
no bias, no activation dynamics: ``set_to_motor``), with the torque limit as its
``ctrlrange``: ``forcerange``, else the joint's ``actuatorfrcrange`` divided by the gear,
the tighter of the two when both are given. The spec is read from the file and compiled in
memory; the file is never written.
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


ACTUATIONS = ("as_is", "torque")


def load_mujoco(path: Path, actuation: str = "as_is") -> mujoco.MjModel:
    """Compile the MJCF at ``path`` and check that the testbed can run it.

    ``actuation``: ``"as_is"`` (the file's actuators) or ``"torque"`` (its servos turned into
    torque motors, ``to_torque_motors``; the file itself is left untouched).
    """
    if not path.is_file():
        raise ConfigError(f"MJCF model file not found: {path}")
    if actuation not in ACTUATIONS:
        raise ConfigError(f"plant.actuation must be one of {list(ACTUATIONS)}, got '{actuation}'")
    try:
        if actuation == "torque":
            model = to_torque_motors(mujoco.MjSpec.from_file(str(path)), path)
        else:
            model = mujoco.MjModel.from_xml_path(str(path))
    except ConfigError:
        raise
    except ValueError as exc:
        reason = " ".join(str(exc).split())
        raise ConfigError(f"{path}: broken MJCF: {reason}") from None
    for a in range(model.nu):
        if model.actuator_biastype[a] != mujoco.mjtBias.mjBIAS_NONE:  # a servo, not a motor
            raise ConfigError(
                f"{path}: actuator '{_actuator_name(model, a)}' is a servo (biastype "
                f"{mujoco.mjtBias(model.actuator_biastype[a]).name}), not a plain <motor>; set "
                f"plant.actuation = 'torque' to drive its joint with a torque motor"
            )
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


# Activation dynamics a servo may have (a setpoint filter); a torque motor has none.
_SERVO_DYNAMICS = tuple(
    int(d)
    for d in (
        mujoco.mjtDyn.mjDYN_NONE,
        mujoco.mjtDyn.mjDYN_INTEGRATOR,
        mujoco.mjtDyn.mjDYN_FILTER,
        mujoco.mjtDyn.mjDYN_FILTEREXACT,
    )
)


def _actuator_name(model: mujoco.MjModel, a: int) -> str:
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_ACTUATOR, a) or f"#{a}"


def _is_motor(model: mujoco.MjModel, a: int) -> bool:
    """A fixed gain and no bias: a torque motor (its activation dynamics, a lag, are kept)."""
    return int(model.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED) and int(
        model.actuator_biastype[a]
    ) == int(mujoco.mjtBias.mjBIAS_NONE)


def torque_limit(model: mujoco.MjModel, a: int, path: Path) -> np.ndarray:
    """The torque limit [lo, hi] of joint actuator ``a`` in its force units (before the gear):
    its ``forcerange``, the joint's ``actuatorfrcrange`` / gear, or both intersected."""
    lo, hi = -np.inf, np.inf
    if model.actuator_forcelimited[a]:
        lo, hi = model.actuator_forcerange[a]
    joint = int(model.actuator_trnid[a, 0])
    gear = float(model.actuator_gear[a, 0])
    if model.jnt_actfrclimited[joint] and gear != 0:
        j_lo, j_hi = sorted(model.jnt_actfrcrange[joint] / gear)
        lo, hi = max(lo, j_lo), min(hi, j_hi)
    if not (np.isfinite(lo) and np.isfinite(hi)):
        jname = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, joint) or f"#{joint}"
        raise ConfigError(
            f"plant.actuation = 'torque': {path.name}: actuator '{_actuator_name(model, a)}' "
            f"has no forcerange and its joint '{jname}' no actuatorfrcrange: no torque limit "
            f"to become the motor's ctrlrange; give one of them in the MJCF"
        )
    if not lo < hi:
        raise ConfigError(
            f"plant.actuation = 'torque': {path.name}: actuator '{_actuator_name(model, a)}' "
            f"has an empty torque range [{lo:g}, {hi:g}]"
        )
    return np.array([lo, hi])


def to_torque_motors(spec: mujoco.MjSpec, path: Path) -> mujoco.MjModel:
    """Compile ``spec`` with every joint servo turned into a torque motor (module docstring).

    Converted: joint actuators with a fixed gain and an affine bias (``<position>``,
    ``<velocity>``, ``<intvelocity>``, affine ``<general>``) and activation dynamics none,
    integrator or filter (a servo's setpoint filter: the torque motor has none). A motor
    (fixed gain, no bias) stays as it is, its own activation dynamics (a lag) included; a
    ctrlrange is added from its torque limit when it has none. Anything else (a muscle, a
    damper, a cylinder, a tendon or site transmission) is a ConfigError naming the actuator.
    """
    model = spec.compile()  # the file's own actuators: their kinds and limits
    for a, actuator in enumerate(spec.actuators):
        name = _actuator_name(model, a)
        if model.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
            raise ConfigError(
                f"plant.actuation = 'torque': {path.name}: actuator '{name}' does not act on a "
                f"joint; only joint actuators can become torque motors"
            )
        if _is_motor(model, a):
            if not model.actuator_ctrllimited[a] and model.actuator_gainprm[a, 0] > 0:
                actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
                actuator.ctrlrange = torque_limit(model, a, path) / model.actuator_gainprm[a, 0]
            continue
        servo = (
            int(model.actuator_gaintype[a]) == int(mujoco.mjtGain.mjGAIN_FIXED)
            and int(model.actuator_biastype[a]) == int(mujoco.mjtBias.mjBIAS_AFFINE)
            and int(model.actuator_dyntype[a]) in _SERVO_DYNAMICS
        )
        if not servo:
            raise ConfigError(
                f"plant.actuation = 'torque': {path.name}: actuator '{name}' (gaintype "
                f"{mujoco.mjtGain(model.actuator_gaintype[a]).name}, biastype "
                f"{mujoco.mjtBias(model.actuator_biastype[a]).name}, dyntype "
                f"{mujoco.mjtDyn(model.actuator_dyntype[a]).name}) is not a position or "
                f"velocity servo; only those and plain motors become torque motors"
            )
        limit = torque_limit(model, a, path)
        actuator.set_to_motor()
        actuator.ctrllimited = mujoco.mjtLimited.mjLIMITED_TRUE
        actuator.ctrlrange = limit
    return spec.compile()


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
        path=path,
        nq=model.nq,
        nv=model.nv,
        nu=model.nu,
        dt=float(model.opt.timestep),
        S=S,
        u_range=u_range,
        q_range=q_range,
        state_names=state_names,
        state_units=state_units,
        input_names=tuple(input_names),
        input_units=tuple(input_units),
    )
