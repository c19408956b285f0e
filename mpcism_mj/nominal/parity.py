"""Pinocchio against MuJoCo: the nominal model must be the plant's rigid-body model.

The nominal model (Pinocchio, built from the MJCF) and the plant (MuJoCo, compiled from the
same file) are two readings of one file. Where they disagree, the design is made on a model
that is not the plant's, silently: a body without ``<inertial>`` has the mass MuJoCo infers
from its geoms in the plant and none (or another one) in Pinocchio, and such an arm was
found linear, run without an inner loop and reported ``ok`` at 2 rad of tracking error.
So every plant is checked at build, at ``SAMPLES`` random states of its state box
(q in the joint box, qdot in the velocity box; x = [q, qdot], (n,)):

* M(q) (nv, nv) [kg, kg m^2]: Pinocchio's ``crba`` against MuJoCo's ``mj_fullM``;
* the bias forces b(q, qdot) = C(q, qdot) qdot + g(q) (nv,) [N, N m]: Pinocchio's
  ``rnea(q, qdot, 0)`` against MuJoCo's ``qfrc_bias``;
* the passive forces (nv,): the nominal's modelled springs and dampers against MuJoCo's
  ``qfrc_passive`` (which also holds gravity compensation, fluid forces and actuator
  damping, none of which the nominal model has).

Each gap is the largest entry of the difference, held to ``ATOL`` times the quantity's own
scale (at least 1): both sides are exact rigid-body algorithms, the gap is round-off
(1e-15 on the shipped arms). A gap is a one-line ``ConfigError`` that names the cause where
it can be found: a body without ``<inertial>`` that MuJoCo gives a mass, the compiler's
``inertiafromgeom = "true"``, a body whose mass Pinocchio reads otherwise, a body with
``gravcomp``, a joint whose damping differs.
"""

from __future__ import annotations

import hashlib
from dataclasses import dataclass
from pathlib import Path

import numpy as np
import pinocchio as pin

from mpcism_mj._memo import design_memo
from mpcism_mj._mujoco import mujoco
from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal.pinocchio_model import NominalModel

ATOL = 1e-8  # relative to the quantity's scale (>= 1): round-off only on both sides
SAMPLES = 8


@dataclass(frozen=True)
class ParityGaps:
    """The largest differences found: mass matrix, bias forces, passive forces (floats)."""

    mass: float
    bias: float
    passive: float
    mass_scale: float
    bias_scale: float
    passive_scale: float

    def failed(self) -> list[str]:
        """The names of the quantities whose gap exceeds ``ATOL`` times their scale."""
        out = []
        for name in ("mass", "bias", "passive"):
            gap, scale = getattr(self, name), getattr(self, f"{name}_scale")
            if gap > ATOL * max(1.0, scale):
                out.append(name)
        return out


def _states(x_bounds: np.ndarray, nq: int, samples: int, seed: int) -> np.ndarray:
    rng = np.random.default_rng(seed)
    lo, hi = x_bounds[:, 0].copy(), x_bounds[:, 1].copy()
    # An unbounded state is sampled over a unit box: parity does not depend on the range.
    lo[~np.isfinite(lo)], hi[~np.isfinite(hi)] = -1.0, 1.0
    return rng.uniform(lo, hi, size=(samples, lo.size))


def gaps(
    nominal, model: mujoco.MjModel, x_bounds: np.ndarray, samples: int = SAMPLES, seed: int = 0
) -> ParityGaps:
    """The largest Pinocchio/MuJoCo differences at ``samples`` random states of the box
    ``x_bounds`` (n, 2); ``nominal``: a ``NominalModel``, ``model``: the MuJoCo model the
    plant is made from, before the run's own changes (payload, extra damping)."""
    data = mujoco.MjData(model)
    pin_model = nominal.pin_model
    pin_data = pin_model.createData()
    nq, nv = model.nq, model.nv
    M_mj = np.zeros((nv, nv))
    worst = dict.fromkeys(("mass", "bias", "passive", "mass_s", "bias_s", "passive_s"), 0.0)
    for x in _states(x_bounds, nq, samples, seed):
        q, v = x[:nq], x[nq:]
        data.qpos[:], data.qvel[:] = q, v
        data.ctrl[:] = 0.0
        mujoco.mj_forward(model, data)
        mujoco.mj_fullM(model, data, M_mj)
        M_pin = pin.crba(pin_model, pin_data, q)
        M_pin = np.triu(M_pin) + np.triu(M_pin, 1).T
        b_pin = pin.rnea(pin_model, pin_data, q, v, np.zeros(nv))
        p_pin = nominal.passive(q, v)
        for key, mine, theirs in (
            ("mass", M_pin, M_mj),
            ("bias", b_pin, data.qfrc_bias),
            ("passive", p_pin, data.qfrc_passive),
        ):
            worst[key] = max(worst[key], float(np.max(np.abs(mine - theirs), initial=0.0)))
            worst[f"{key}_s"] = max(worst[f"{key}_s"], float(np.max(np.abs(theirs), initial=0.0)))
    return ParityGaps(
        mass=worst["mass"],
        bias=worst["bias"],
        passive=worst["passive"],
        mass_scale=worst["mass_s"],
        bias_scale=worst["bias_s"],
        passive_scale=worst["passive_s"],
    )


def check(nominal, model: mujoco.MjModel, path: Path, x_bounds: np.ndarray) -> ParityGaps:
    """``gaps`` held to ``ATOL``; a one-line ConfigError naming the cause when one is off."""
    found = gaps(nominal, model, x_bounds)
    failed = found.failed()
    if not failed:
        return found
    names = {"mass": "M(q)", "bias": "bias forces", "passive": "passive forces"}
    first, *others = failed
    also = "".join(f" (and its {names[k]} by {getattr(found, k):.3g})" for k in others)
    cause = (
        _rigid_body_cause(nominal, model, path)
        if first in ("mass", "bias")
        else _passive_cause(nominal, model)
    )
    raise ConfigError(
        f"{path}: Pinocchio's {names[first]} {'differs' if first == 'mass' else 'differ'} from "
        f"MuJoCo's by {getattr(found, first):.3g} at sampled states{also}; {cause}"
    )


def checked_nominal(path: Path, model: mujoco.MjModel, x_bounds: np.ndarray) -> NominalModel:
    """``NominalModel(path, model)`` once ``check`` has accepted it on the box ``x_bounds``;
    remembered within the process (``mpcism_mj._memo``: a campaign's runs build the same
    nominal model) by the file's path and bytes, the compiled model and the box, each
    caller its own copy. ConfigErrors as ``NominalModel`` and ``check`` raise them."""
    digest = hashlib.blake2b(Path(path).read_bytes(), digest_size=20).hexdigest()
    return _checked_nominal(str(path), digest, model, np.asarray(x_bounds, dtype=float))


@design_memo
def _checked_nominal(
    path: str, file_digest: str, model: mujoco.MjModel, x_bounds: np.ndarray
) -> NominalModel:
    nominal = NominalModel(Path(path), model)
    check(nominal, model, Path(path), x_bounds)  # every plant: the nominal must be the plant's
    return nominal


def _body_name(model: mujoco.MjModel, b: int) -> str:
    return mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_BODY, b) or f"#{b}"


def _rigid_body_cause(nominal, model: mujoco.MjModel, path: Path) -> str:
    """Which body makes M(q) or the bias forces differ, as a sentence."""
    spec = mujoco.MjSpec.from_file(str(path))
    if spec.compiler.inertiafromgeom == mujoco.mjtInertiaFromGeom.mjINERTIAFROMGEOM_TRUE:
        return (
            "the compiler's inertiafromgeom = 'true' makes MuJoCo compute every body's "
            "inertia from its geoms, which Pinocchio does not; remove it and give every body "
            "an explicit <inertial>"
        )
    for b, body in enumerate(spec.bodies):
        if b == 0 or body.explicitinertial or b >= model.nbody:
            continue
        if model.body_mass[b] > 0:
            return (
                f"body '{_body_name(model, b)}' has no explicit <inertial>: MuJoCo infers "
                f"{model.body_mass[b]:.4g} kg from its geoms, Pinocchio ignores mass inferred "
                f"from geoms; give it an explicit <inertial>"
            )
    pin_model = nominal.pin_model
    for b in range(1, model.nbody):
        if model.body_jntnum[b] == 0:
            continue
        joint = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, model.body_jntadr[b])
        if not joint or not pin_model.existJointName(joint):
            continue
        welded = np.flatnonzero(model.body_weldid == b)  # b and the bodies fixed to it
        mj_mass = float(model.body_mass[welded].sum())
        pin_mass = float(pin_model.inertias[pin_model.getJointId(joint)].mass)
        if abs(mj_mass - pin_mass) > ATOL * max(1.0, mj_mass):
            return (
                f"body '{_body_name(model, b)}' (joint '{joint}') weighs {mj_mass:.6g} kg in "
                f"MuJoCo and {pin_mass:.6g} kg in Pinocchio; give it and the bodies fixed to "
                f"it explicit <inertial> elements"
            )
    return (
        "check that every body has an explicit <inertial> and that the model uses no element "
        "Pinocchio's MJCF parser does not read"
    )


def _passive_cause(nominal, model: mujoco.MjModel) -> str:
    """What makes the passive forces differ, as a sentence."""
    for b in range(1, model.nbody):
        if model.body_gravcomp[b]:
            return (
                f"body '{_body_name(model, b)}' has gravcomp = {model.body_gravcomp[b]:g}: "
                f"MuJoCo cancels its gravity with a passive force the nominal model does not "
                f"have; remove it (the inverse dynamics compensates gravity)"
            )
    damping = np.asarray(model.dof_damping, dtype=float)
    for a in range(model.nu):
        if model.actuator_trntype[a] == mujoco.mjtTrn.mjTRN_JOINT:
            dof = int(model.jnt_dofadr[model.actuator_trnid[a, 0]])
            damping[dof] += float(model.actuator_gear[a, 0]) ** 2 * model.actuator_damping[a]
    off = np.flatnonzero(np.abs(damping - nominal.damping) > ATOL * np.maximum(1.0, damping))
    if off.size:
        j = int(model.dof_jntid[off[0]])
        name = mujoco.mj_id2name(model, mujoco.mjtObj.mjOBJ_JOINT, j) or f"#{j}"
        return (
            f"joint '{name}' has damping {damping[off[0]]:g} in MuJoCo and "
            f"{nominal.damping[off[0]]:g} in Pinocchio"
        )
    return (
        "MuJoCo has passive forces the nominal model does not (fluid forces, polynomial "
        "springs or dampers, a spring-damper); remove them from the MJCF"
    )


__all__ = ["ATOL", "SAMPLES", "ParityGaps", "check", "checked_nominal", "gaps"]
