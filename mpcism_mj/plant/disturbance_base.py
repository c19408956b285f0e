"""The disturbance interface: ``Bounds``, the ``Disturbance`` hooks and ``MatchedForce``.

w = B w_m + B_perp w_u, eq. (14) (``mpcism_mj.plant.disturbances`` describes the split and
the shipped kinds). This module holds what a disturbance of any kind, shipped or a user's,
is built on: the per-channel bounds it promises (``Bounds``), the hooks the plant calls
(``Disturbance``), a matched force w_m(t, x) (``MatchedForce``), the set a run holds
(``DisturbanceSet``). A one-or-per-channel setting is read by ``config.fields.per_channel``.
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any, Protocol

import numpy as np

from mpcism_mj.errors import ConfigError


class BoundPlant(Protocol):
    """What a disturbance reads from the plant it is bound to (``mujoco_plant.Plant`` is one),
    declared here so that this module does not import the plant module, which imports it."""

    model: Any  # mujoco.MjModel
    data: Any  # mujoco.MjData
    S: np.ndarray  # (nv, m) actuation matrix
    dt: float  # physics step [s]
    n_steps: int
    n: int
    nq: int
    nv: int
    nu: int
    rng: np.random.Generator

    def read(self, out: np.ndarray) -> None:
        """Write the state x = [q, v] into ``out`` (n,)."""


@dataclass(frozen=True)
class Bounds:
    """Per-channel bounds a disturbance promises to stay within (what the design assumes).

    matched: (m,) bound of |w_m_j| [input units]; unmatched: (nq,) bound of |w_u_i| on the
    position derivatives [m/s, rad/s]; matched_change: (m,) bound of the change of w_m_j
    between two ISM steps [input units], None when not known (the multirate design then
    derives it from the kind, ``control.allocation``).
    """

    matched: np.ndarray
    unmatched: np.ndarray
    matched_change: np.ndarray | None = None
    kind: str = "custom"  # for the multirate design's derived change bound
    reversal_interval: float | None = None  # w_m is constant between reversals this far apart [s]

    def __post_init__(self) -> None:
        for name in ("matched", "unmatched", "matched_change"):
            value = getattr(self, name)
            if value is not None:
                object.__setattr__(self, name, np.atleast_1d(np.asarray(value, dtype=float)))

    def check(self, m: int, nq: int, owner: str) -> Bounds:
        """Self, after checking the shapes against the plant (m inputs, nq positions)."""
        shapes = {"matched": m, "unmatched": nq, "matched_change": m}
        for name, size in shapes.items():
            value = getattr(self, name)
            if value is not None and value.shape != (size,):
                raise ConfigError(
                    f"{owner}.bounds(): {name} must have shape ({size},), got {value.shape}"
                )
            if value is not None and (np.any(value < 0) or not np.all(np.isfinite(value))):
                raise ConfigError(f"{owner}.bounds(): {name} must be finite and >= 0, got {value}")
        return self

    def __add__(self, other: Bounds) -> Bounds:
        change = None
        if self.matched_change is not None and other.matched_change is not None:
            change = self.matched_change + other.matched_change
        kind = self.kind if not other.matched.any() else other.kind
        interval = self.reversal_interval if not other.matched.any() else other.reversal_interval
        if self.matched.any() and other.matched.any():
            kind, interval = "custom", None
        return Bounds(
            self.matched + other.matched,
            self.unmatched + other.unmatched,
            matched_change=change,
            kind=kind,
            reversal_interval=interval,
        )


def zero_bounds(m: int, nq: int) -> Bounds:
    """No disturbance: zero bounds for m inputs and nq positions."""
    return Bounds(np.zeros(m), np.zeros(nq), np.zeros(m), kind="none")


class Disturbance:
    """Base class: a disturbance bound to one plant for one run.

    Hooks, called by ``Plant``: ``bind(plant)`` once when the plant is built (the plant has
    ``model``, ``data``, ``S`` (nv, m), ``dt``, ``n_steps``, ``nq``, ``nv``, ``nu``, ``rng``),
    ``reset()`` after the state is set, ``before_step(i)`` and ``after_step(i)`` around
    physics step i (override only those you need: the plant calls only overridden hooks),
    and ``matched_trace(x)`` after the run: the w_m (rows, m) felt over each step, or None.
    """

    name = "custom"
    plant: BoundPlant
    #: whether the kind reads ``disturbance.sign`` (a kind that does not refuses sign = -1)
    uses_sign = False

    def bind(self, plant: BoundPlant) -> None:
        self.plant = plant

    def bounds(self) -> Bounds:
        raise NotImplementedError(f"{type(self).__name__} must report its bounds()")

    def reset(self) -> None:
        """Called after the plant's state is set (t = 0)."""

    def before_step(self, i: int) -> None:
        """Called before physics step i (write forces to ``self.plant.data``)."""

    def after_step(self, i: int) -> None:
        """Called after physics step i."""

    def matched_trace(self, x: np.ndarray) -> np.ndarray | None:
        """w_m felt over each physics step (rows, m), given the state trace x (rows, n)."""
        return None


class MatchedForce(Disturbance):
    """A matched force w_m(t, x) (m,) [input units] applied through S before every step.

    Subclass and implement ``force`` and ``bounds``. The force is recorded for the trace.
    """

    def bind(self, plant: BoundPlant) -> None:
        super().bind(plant)
        self._record = np.zeros((plant.n_steps + 1, plant.nu))
        self._x = np.zeros(plant.n)

    def force(self, t: float, x: np.ndarray) -> np.ndarray:
        raise NotImplementedError

    def before_step(self, i: int) -> None:
        p = self.plant
        p.read(self._x)
        w = np.atleast_1d(np.asarray(self.force(i * p.dt, self._x), dtype=float))
        if w.shape != (p.nu,):
            raise ConfigError(
                f"{type(self).__name__}.force() must return ({p.nu},) [one per input], got "
                f"shape {w.shape}"
            )
        self._record[i] = w
        p.data.qfrc_applied[:] += p.S @ w

    def after_step(self, i: int) -> None:
        # qfrc_applied is an input MuJoCo keeps: take this step's force back out.
        self.plant.data.qfrc_applied[:] -= self.plant.S @ self._record[i]

    def matched_trace(self, x: np.ndarray) -> np.ndarray:
        return self._record[: len(x)].copy()


@dataclass
class DisturbanceSet:
    """The run's disturbances: the file's kind, its unmatched noise, and any extra ones."""

    items: list[Disturbance] = field(default_factory=list)

    def bounds(self, m: int, nq: int) -> Bounds:
        total = zero_bounds(m, nq)
        for d in self.items:
            total = total + d.bounds().check(m, nq, type(d).__name__)
        return total


def overridden(disturbance: Disturbance, hook: str) -> bool:
    """True when ``disturbance`` implements ``hook`` itself (the plant calls only those)."""
    return getattr(type(disturbance), hook) is not getattr(Disturbance, hook)
