"""The design's belief about the uncertainty, from ``[assume]`` and the model's structure only.

The truth (the sections that make the plant: ``[plant]``, ``[disturbance]``) never reaches
the design: ``design_bounds`` turns the declared bounds into the per-channel ``Bounds``
every scheme is designed with, the way the plant's disturbances report theirs, so that the
design sees the same kind of object whichever side it came from:

    w_m bound (m,) = W  +  friction / |gain|  +  damping |v|max / |gain|       [input units]
    w_u bound (nq,) = the declared unmatched bound                           [m/s, rad/s]

(the friction and damping of a joint act through the input that drives it; on a manipulator
with the inverse-dynamics inner loop they enter eta's bound instead, in
``mpcism_mj.control.inner_loop``, which takes them from ``Belief`` too). What is known of
w_m's change between two ISM steps (``assume.matched_kind``) travels with the bounds for
the multirate design (``assume.matched_change``, a change bound given directly, is read
there).

A bound the design needs and nobody declared is a ``ConfigError`` naming the ``assume.*``
key: an undeclared bound is not zero.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpcism_mj.config import AssumeConfig
from mpcism_mj.config.fields import per_channel
from mpcism_mj.errors import ConfigError, DesignWarning, warn
from mpcism_mj.plant.disturbances import Bounds, zero_bounds
from mpcism_mj.plant.mjcf import ModelInfo

# assume.matched_kind -> the kind name the multirate design derives the change bound from
_KIND = {"any": "any", "paper": "paper", "constant": "constant", "switching": "switching"}


@dataclass(frozen=True)
class Belief:
    """The declared bounds, per channel, as the design reads them.

    ``frictionloss`` and ``damping`` (nv,) per joint; ``payload_mass`` [kg] (None when not
    declared); ``noise`` (n,) and ``delay`` [s]: the sensing the design assumes.
    """

    assume: AssumeConfig
    matched_amplitude: np.ndarray | None  # (m,)
    unmatched: np.ndarray | None  # (nq,)
    frictionloss: np.ndarray | None  # (nv,)
    damping: np.ndarray | None  # (nv,)
    payload_mass: float | None
    noise: np.ndarray  # (n,)
    delay: float

    def need(self, *keys: str, why: str) -> None:
        """Refuse, naming the first undeclared ``assume.*`` key among ``keys``."""
        for key in keys:
            if getattr(self, "unmatched" if key == "unmatched_bound" else key) is None:
                raise ConfigError(
                    f"assume.{key}: not declared, and the design needs it ({why}); declare "
                    f"the bound the design may assume in [assume] (0 for none)"
                )


def belief(assume: AssumeConfig, info: ModelInfo) -> Belief:
    """The ``[assume]`` section read against the model's channels (shapes checked)."""

    def channels(key: str, size: int, what: str) -> np.ndarray | None:
        values = getattr(assume, key)
        return per_channel(f"assume.{key}", values, size, what) if values else None

    return Belief(
        assume=assume,
        matched_amplitude=channels("matched_amplitude", info.nu, "input"),
        unmatched=channels("unmatched_bound", info.nq, "position"),
        frictionloss=channels("frictionloss", info.nv, "joint"),
        damping=channels("damping", info.nv, "joint"),
        payload_mass=assume.payload_mass if assume.payload_mass >= 0 else None,
        noise=per_channel("assume.noise", assume.noise, info.n, "state"),
        delay=assume.delay,
    )


def warn_if_outside_guarantee(b: Belief) -> None:
    """Say once, when the run starts, that a declared ``assume.noise`` or ``assume.delay`` > 0
    lies outside what the design accounts for: the guarantee of ``docs/guarantees.md`` is
    derived for the exact, undelayed state (not at build: as the ISM's dominance warning)."""
    declared = []
    if np.any(b.noise > 0):
        declared.append(f"assume.noise = {np.round(b.noise, 12).tolist()}")
    if b.delay > 0:
        declared.append(f"assume.delay = {b.delay:g} s")
    if declared:
        warn(
            f"{' and '.join(declared)} declared, but the design does not account for "
            f"measurement noise or delay: the guarantee (docs/guarantees.md) is for the exact, "
            f"undelayed state and does not cover them (docs/realism.md)",
            DesignWarning,
        )


def driven_dofs(S: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(dof each input drives (m,), its gain |S[dof, j]| (m,)): a motor drives one joint."""
    dofs = np.array([int(np.flatnonzero(S[:, j])[0]) for j in range(S.shape[1])])
    return dofs, np.abs(S[dofs, np.arange(S.shape[1])])


def joint_forces_as_inputs(forces: np.ndarray, info: ModelInfo, key: str) -> np.ndarray:
    """A bound per joint (nv,) [generalized force] as a bound per input (m,) [input units]:
    what the input of each driven joint must cancel; a force on an unactuated joint is not
    matched and is refused naming ``key``."""
    dofs, gains = driven_dofs(info.S)
    unactuated = np.setdiff1d(np.arange(info.nv), dofs)
    if np.any(forces[unactuated] > 0):
        names = [info.state_names[info.nq + j] for j in unactuated if forces[j] > 0]
        raise ConfigError(
            f"{key}: a force on an unactuated joint ({names}) is not matched; give 0 there"
        )
    return forces[dofs] / gains


def design_bounds(b: Belief, info: ModelInfo, x_bounds: np.ndarray, inner_loop: bool) -> Bounds:
    """The ``Bounds`` the scheme is designed with (see the module docstring).

    ``x_bounds`` (n, 2): the true state box, for the damping's largest force; with
    ``inner_loop`` the damping is left to eta's bound (the friction stays here: eta's bound
    takes it as the matched torque bound).
    """
    m, nq = info.nu, info.nq
    why = "the residual bound gamma, the ISM's U_max check"
    b.need("matched_amplitude", "unmatched_bound", "frictionloss", "damping", why=why)
    a = b.assume
    W = b.matched_amplitude
    kind = _KIND[a.matched_kind]
    if kind == "paper":
        change = None  # derived from the dynamics by the multirate design
    elif kind == "constant":
        change = np.zeros(m)
    else:
        change = 2.0 * W
    interval = a.reversal_interval if kind == "switching" else None
    total = zero_bounds(m, nq)
    total = total + Bounds(W, np.zeros(nq), change, kind=kind, reversal_interval=interval)
    friction = joint_forces_as_inputs(b.frictionloss, info, "assume.frictionloss")
    total = total + Bounds(friction, np.zeros(nq), 2.0 * friction, kind="friction")
    if not inner_loop:
        v_max = np.max(np.abs(x_bounds[nq:]), axis=1)
        viscous = joint_forces_as_inputs(b.damping * v_max, info, "assume.damping")
        total = total + Bounds(viscous, np.zeros(nq), None if viscous.any() else np.zeros(m))
    return total + Bounds(np.zeros(m), b.unmatched, np.zeros(m), kind="none")


__all__ = [
    "Belief",
    "belief",
    "design_bounds",
    "driven_dofs",
    "joint_forces_as_inputs",
    "warn_if_outside_guarantee",
]
