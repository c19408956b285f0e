"""What the controller does not know: disturbances injected into the MuJoCo plant, eq. (14).

w = B w_m + B_perp w_u. The **matched** part w_m (m,) acts through the actuation, as a
generalized force S w_m (S the MJCF's actuation matrix), so it never reaches an unactuated
joint; its unit is the input's [N or N m]. The **unmatched** part w_u (nq,) is declared as
such: a rate added to the position derivatives, qpos += dt w_u after each physics step
[m/s or rad/s]. Every disturbance reports per-channel bounds (``Bounds``) to the design:
the tightening's gamma, the multirate residual bound and the ISM's U_max check use them.

The interface is small, so a user can write their own outside the package::

    class Pulse(MatchedForce):
        def force(self, t, x):          # (m,) [N], called before every physics step
            return np.array([1.0]) if 5.0 <= t < 5.5 else np.zeros(1)
        def bounds(self):
            return Bounds(matched=np.array([1.0]), unmatched=np.zeros(self.plant.nq))

and pass ``extra_disturbances=[Pulse()]`` to ``mpcism_mj.build``, or register a kind with
``@DISTURBANCES.add("pulse")`` (its constructor takes the ``[disturbance]`` section) and name
it in a controller file. Shipped kinds (``disturbance.kind``): ``paper`` (w_m_j = W_j sin(v_j),
v_j the velocity of the joint input j drives: W_m sin(x2) on the cart, eq. (31)), ``constant``
(w_m = W), ``friction`` (MuJoCo's Coulomb ``frictionloss`` [N or N m] on the joints), ``none``;
each but ``none`` comes with the random unmatched w_u, uniform in [-bound, bound] per physics
step from the run's seed (drawn up front, so a run is a function of its config).
"""

from __future__ import annotations

import math
from typing import Any

import numpy as np

from mpcism_mj.config.fields import per_channel
from mpcism_mj.errors import ConfigError
from mpcism_mj.plant.disturbance_base import (
    BoundPlant,
    Bounds,
    Disturbance,
    DisturbanceSet,
    MatchedForce,
    overridden,
    zero_bounds,
)
from mpcism_mj.registry import DISTURBANCES


class UnmatchedNoise(Disturbance):
    """w_u uniform in [-bound, bound] on every position derivative, per physics step."""

    name = "unmatched"

    def __init__(self, bound: tuple[float, ...], key: str = "disturbance.unmatched_bound") -> None:
        self._given, self._key = tuple(bound), key

    def bind(self, plant: BoundPlant) -> None:
        super().bind(plant)
        self.bound = b = per_channel(self._key, self._given, plant.nq, "position")
        high = float(b[0]) if np.all(b == b[0]) else b  # a scalar draws as before arrays did
        # Position increments dt * w_u, one row per physics step.
        try:
            draws = plant.rng.uniform(-high, high, size=(plant.n_steps + 1, plant.nq))
        except OverflowError:  # the range 2 x bound is beyond a float
            raise ConfigError(
                f"{self._key} = {float(np.max(b)):g} is too large: the range of its uniform draw "
                f"(twice the bound) overflows a float"
            ) from None
        self.steps = plant.dt * draws
        self._scalar = self.steps[:, 0].tolist() if plant.nq == 1 else None
        # More positions: the rows in floats, added entry by entry (a third less than the row
        # view and the in-place array add it replaces; the same additions).
        self._rows = self.steps.tolist() if plant.nq > 1 else None
        self._qpos = plant.data.qpos

    def bounds(self) -> Bounds:
        p = self.plant
        return Bounds(np.zeros(p.nu), self.bound.copy(), np.zeros(p.nu), kind="none")

    def after_step(self, i: int) -> None:
        if self._scalar is not None:
            self._qpos[0] += self._scalar[i]
            return
        qpos = self._qpos
        for j, step in enumerate(self._rows[i]):
            qpos[j] += step


class _FromSection(Disturbance):
    """A shipped kind: built from the ``[disturbance]`` section, W read per input on bind."""

    def __init__(self, section: Any) -> None:
        self.section = section

    def _amplitude(self, plant: BoundPlant) -> np.ndarray:
        """``disturbance.matched_amplitude`` (m,): one value for every input or one per input."""
        return per_channel(
            "disturbance.matched_amplitude", self.section.matched_amplitude, plant.nu, "input"
        )


def _driven_dofs(S: np.ndarray) -> np.ndarray:
    """The dof each input drives (a plain motor drives one joint)."""
    return np.array([int(np.flatnonzero(S[:, j])[0]) for j in range(S.shape[1])])


@DISTURBANCES.add("paper")
class SineOfVelocity(_FromSection):
    """w_m_j = W_j sin(v_j): the paper's W_m sin(x2) of (31), per input channel."""

    name = "paper"

    def bind(self, plant: BoundPlant) -> None:
        super().bind(plant)
        self.W = self._amplitude(plant)
        self.dofs = _driven_dofs(plant.S)
        self.gain = plant.S[self.dofs, np.arange(plant.nu)]
        d = plant.data
        self._qfrc, self._qvel = d.qfrc_applied, d.qvel
        # The cart: one dof, one input, unit gain: scalar arithmetic on the hot path.
        self._scalar = plant.nv == 1 and plant.nu == 1 and self.gain[0] == 1.0
        self._w0 = float(self.W[0])

    def bounds(self) -> Bounds:
        return Bounds(self.W.copy(), np.zeros(self.plant.nq), None, kind="paper")

    def before_step(self, i: int) -> None:
        if self._scalar:
            self._qfrc[0] = self._w0 * math.sin(self._qvel[0])
        else:
            self._qfrc[self.dofs] = self.gain * self.W * np.sin(self._qvel[self.dofs])

    def matched_trace(self, x: np.ndarray) -> np.ndarray:
        v = x[:, self.plant.nq + self.dofs]
        return self.W * np.sin(v)


@DISTURBANCES.add("constant")
class ConstantForce(_FromSection):
    """w_m = W, constant over the run."""

    name = "constant"

    def bind(self, plant: BoundPlant) -> None:
        super().bind(plant)
        self.W = self._amplitude(plant)

    def bounds(self) -> Bounds:
        p = self.plant
        return Bounds(np.abs(self.W), np.zeros(p.nq), np.zeros(p.nu), kind="constant")

    def reset(self) -> None:
        if self.W.any():
            p = self.plant
            if p.nv == 1 and p.nu == 1 and p.S[0, 0] == 1.0:
                p.data.qfrc_applied[:] = float(self.W[0])
            else:
                p.data.qfrc_applied[:] = p.S @ self.W

    def matched_trace(self, x: np.ndarray) -> np.ndarray:
        return np.tile(self.W, (len(x), 1))


@DISTURBANCES.add("friction")
class CoulombFriction(_FromSection):
    """MuJoCo's own Coulomb friction (``frictionloss``) on the joints the inputs drive."""

    name = "friction"

    def bind(self, plant: BoundPlant) -> None:
        super().bind(plant)
        self.loss = per_channel(
            "disturbance.frictionloss", self.section.frictionloss, plant.nv, "joint"
        )
        plant.model.dof_frictionloss[:] = self.loss
        self._record = np.zeros((plant.n_steps + 1, plant.nv))
        self._qfrc = plant.data.qfrc_constraint
        self._scalar = plant.nv == 1
        self.dofs = _driven_dofs(plant.S)

    def bounds(self) -> Bounds:
        p = self.plant
        matched = self.loss[self.dofs] / np.abs(p.S[self.dofs, np.arange(p.nu)])
        unactuated = np.setdiff1d(np.arange(p.nv), self.dofs)
        if np.any(self.loss[unactuated] > 0):
            raise ConfigError(
                "disturbance.frictionloss: friction on an unactuated joint is not matched; "
                "give 0 for those joints"
            )
        return Bounds(matched, np.zeros(p.nq), 2.0 * matched, kind="friction")

    def after_step(self, i: int) -> None:
        if self._scalar:
            self._record[i, 0] = self._qfrc[0]
        else:
            self._record[i] = self._qfrc

    def matched_trace(self, x: np.ndarray) -> np.ndarray:
        forces = self._record[: len(x)]
        p = self.plant
        return forces[:, self.dofs] / p.S[self.dofs, np.arange(p.nu)]


class _Adversary(_FromSection):
    """Shared by the adversarial kinds: w_m and w_u at their declared bounds, a direction
    chosen per step by ``_directions`` (m,) and (nq,) in {-1, +1}, applied as a matched
    generalized force S w_m before the step and as a position rate after it."""

    def bind(self, plant: BoundPlant) -> None:
        super().bind(plant)
        self.W = self._amplitude(plant)
        self.w_u = per_channel(
            "disturbance.unmatched_bound", self.section.unmatched_bound, plant.nq, "position"
        )
        self.dofs = _driven_dofs(plant.S)
        self._record = np.zeros((plant.n_steps + 1, plant.nu))
        self._x = np.zeros(plant.n)
        self._unmatched = np.zeros(plant.nq)
        self.sign = float(getattr(self.section, "sign", 1.0))
        self.switch_steps = max(1, round(self.section.switch_period / plant.dt))

    def bounds(self) -> Bounds:
        return Bounds(self.W.copy(), self.w_u.copy(), 2.0 * self.W, kind="switching")

    def _directions(self, i: int, x: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        raise NotImplementedError

    def before_step(self, i: int) -> None:
        p = self.plant
        p.read(self._x)
        matched, unmatched = self._directions(i, self._x)
        w = self.W * matched
        self._record[i] = w
        p.data.qfrc_applied[:] = p.S @ w
        self._unmatched = self.w_u * unmatched

    def after_step(self, i: int) -> None:
        self.plant.data.qpos[:] += self.plant.dt * self._unmatched

    def matched_trace(self, x: np.ndarray) -> np.ndarray:
        return self._record[: len(x)].copy()


def _sign(values: np.ndarray) -> np.ndarray:
    """sign with sign(0) = +1 (a bound is always applied in full)."""
    return np.where(values < 0, -1.0, 1.0)


@DISTURBANCES.add("constant_sign")
class ConstantSign(_Adversary):
    """w_m = sign W and w_u = sign w_bar_u, constant (``disturbance.sign`` = +1 or -1)."""

    name = "constant_sign"
    uses_sign = True

    def bounds(self) -> Bounds:
        return Bounds(self.W.copy(), self.w_u.copy(), np.zeros_like(self.W), kind="constant")

    def _directions(self, i, x):
        return np.full(self.plant.nu, self.sign), np.full(self.plant.nq, self.sign)


@DISTURBANCES.add("aligned")
class Aligned(_Adversary):
    """w_m_j = W_j sign(v_j) (with the velocity of the joint input j drives: it feeds the
    motion), w_u_i = w_bar_u_i sign(q_i) (outward from the origin)."""

    name = "aligned"

    def _directions(self, i, x):
        nq = self.plant.nq
        return _sign(x[nq + self.dofs]), _sign(x[:nq])


@DISTURBANCES.add("switching")
class Switching(_Adversary):
    """Bang-bang: w_m = +-W and w_u = +-w_bar_u, the sign flipping every
    ``disturbance.switch_period`` [s] (starting with ``disturbance.sign``)."""

    name = "switching"
    uses_sign = True

    def bounds(self) -> Bounds:
        # constant between reversals, which are switch_period apart
        return Bounds(
            self.W.copy(),
            self.w_u.copy(),
            matched_change=2.0 * self.W,
            kind="switching",
            reversal_interval=self.switch_steps * self.plant.dt,
        )

    def _directions(self, i, x):
        k = -1.0 if (i // self.switch_steps) % 2 else 1.0
        d = self.sign * k
        return np.full(self.plant.nu, d), np.full(self.plant.nq, d)


@DISTURBANCES.add("worst_margin")
class WorstMargin(_Adversary):
    """The pattern of this package: push the state whose constraint margin is smallest
    further out. With j* = argmin_j (x_max_j - |x_j|) / x_max_j over the state box given by
    ``bounds_hint`` (the run's x_max, set by build), w_u_i = w_bar_u_i sign(x_j*) on the
    positions and w_m = W sign(B' e_j* sign(x_j*)) through the actuation: both accelerate
    the most critical state towards its bound."""

    name = "worst_margin"
    x_max: np.ndarray | None = None

    def _directions(self, i, x):
        p = self.plant
        scale = self.x_max if self.x_max is not None else np.ones(p.n)
        j = int(np.argmin((scale - np.abs(x)) / scale))
        out = 1.0 if x[j] >= 0 else -1.0
        unmatched = _sign(x[: p.nq])
        dof = j if j < p.nq else j - p.nq  # the joint whose position or velocity it is
        if j < p.nq:
            unmatched[j] = out
        push = p.S[dof, :]  # the inputs that accelerate that joint
        matched = _sign(out * push) if np.any(push) else _sign(x[p.nq + self.dofs])
        return matched, unmatched


@DISTURBANCES.add("none")
class NoDisturbance(Disturbance):
    """The plant is the nominal model (up to MuJoCo's integrator)."""

    name = "none"

    def __init__(self, section: Any = None) -> None:
        self.section = section

    def bounds(self) -> Bounds:
        return zero_bounds(self.plant.nu, self.plant.nq)


def from_section(section: Any, extra: list[Disturbance] | None = None) -> DisturbanceSet:
    """The disturbances a ``[disturbance]`` section describes, plus ``extra`` (a user's)."""
    cls = DISTURBANCES.get(section.kind)
    if getattr(section, "sign", 1.0) != 1.0 and not getattr(cls, "uses_sign", False):
        signed = [k for k in DISTURBANCES.names() if getattr(DISTURBANCES.get(k), "uses_sign", 0)]
        raise ConfigError(
            f"disturbance.sign = {section.sign:g} has no effect on disturbance.kind = "
            f"'{section.kind}' (its directions are its own); it applies to {signed}"
        )
    items: list[Disturbance] = [cls(section)]
    if section.kind != "none" and not issubclass(cls, _Adversary):  # adversaries set w_u
        items.append(UnmatchedNoise(section.unmatched_bound))
    return DisturbanceSet([*items, *(extra or [])])


__all__ = [
    "Bounds",
    "ConstantForce",
    "CoulombFriction",
    "Disturbance",
    "DisturbanceSet",
    "MatchedForce",
    "NoDisturbance",
    "SineOfVelocity",
    "UnmatchedNoise",
    "from_section",
    # from plant/disturbance_base.py, imported from here too
    "overridden",
    "per_channel",
    "zero_bounds",
]
