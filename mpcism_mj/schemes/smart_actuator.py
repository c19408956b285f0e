"""The smart actuator of the event-triggered scheme: plays the plans, then the auxiliary law.

On the plant side, beside the sensor (Sec. 6, ``docs/event_triggered.md``, step 3): a plan
u_0..u_{N-1} for the state sent at t_j is played u_0 on [t_j, t_kj), u_m on
[t_kj + (m-1) T, t_kj + m T) for m = 1..N-1, then the auxiliary law u = -K x_hat(t_k) (33),
clipped to u_bar_MPC, evaluated on the sensor's confirmed copy at each sampling instant
t_k and held over the period, until the next plan arrives. A late plan is entered at the
element that covers the arrival step; if its horizon is already over the auxiliary law is
evaluated at once and held to the next sampling instant.

The auxiliary law is a kernel chosen once, at construction: ``_FloatLaw`` (one input, no
reference, two states: Python floats, the cart's hot path) or ``_GeneralLaw`` (NumPy, any n
and m, with the reference u_ref - K (x_hat - x_ref) when there is one).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from mpcism_mj.schemes.network import NEVER

if TYPE_CHECKING:
    from mpcism_mj.control.parts import Parts

AUX = -1  # ``mpc_source`` value while the auxiliary law acts (plan elements are 0..N-1)


class _FloatLaw:
    """u = -(k1 x_hat_1 + k2 x_hat_2) clipped to [lo, hi], in Python floats: the paper's two
    states and one input with no reference (the two-state sensor's floats, Table 1's path).

    ``K`` (1, 2) and ``u_bounds`` (1, 2) [input unit] of the MPC design.
    """

    floats = True

    def __init__(self, K: np.ndarray, u_bounds: np.ndarray) -> None:
        (self.k1, self.k2), (self.lo, self.hi) = K.tolist()[0], u_bounds.tolist()[0]

    def __call__(self, i: int, x_hat: np.ndarray) -> float:
        """The input [input unit] at step i for the copy x_hat (2,)."""
        hat1, hat2 = x_hat.tolist()
        u = -(self.k1 * hat1 + self.k2 * hat2)
        return self.hi if u > self.hi else (self.lo if u < self.lo else u)


class _GeneralLaw:
    """u = u_ref - K (x_hat - x_ref) (or -K x_hat), clipped by the design, in NumPy (m,)."""

    floats = False

    def __init__(self, design: Any, parts: Parts | None) -> None:
        self.design = design
        self.reference = parts.reference if parts is not None else None
        self.parts = parts
        self.dt = parts.schedule.dt if parts is not None else 0.0

    def __call__(self, i: int, x_hat: np.ndarray) -> np.ndarray:
        ref = self.reference
        if ref is not None and not ref.is_zero:
            t = np.array([i * self.dt])
            x_ref = ref.states(t)[0]
            u_ref = ref.inputs(t, self.parts.nominal.A, self.parts.nominal.B0)[0]
            u = u_ref - self.design.K @ (x_hat - x_ref)
        else:
            u = -self.design.K @ x_hat
        return self.design.clip_input(u)


class SmartActuator:
    """Plays the plan as ``docs/event_triggered.md`` decides, then the auxiliary law (33).

    ``design``: the MPC design (K (m, n), the MPC's input bounds u_bounds (m, 2), N);
    ``mpc_every`` = T in physics steps; ``parts``: the run's parts (the reference and the
    physics step), None for a zero reference. ``u_mpc`` is what it applies now (a float
    for the float law, (m,) otherwise); ``next_switch`` the step of its next change.
    ``events`` lists (step, source) at every change, source = element index or ``AUX``.
    The auxiliary law reads the sensor's confirmed copy (one storage with the sensor's).
    """

    def __init__(self, design: Any, mpc_every: int, parts: Parts | None = None) -> None:
        two_states = design.K.shape == (1, 2) and (parts is None or parts.reference.is_zero)
        self.law = (
            _FloatLaw(design.K, design.u_bounds) if two_states else _GeneralLaw(design, parts)
        )
        self.horizon = design.horizon
        self.mpc_every = mpc_every
        self.plan = ()
        self.first = 0  # t_kj of the current plan [steps]
        self.element = AUX
        self.u_mpc = 0.0
        self.next_switch = NEVER
        self.aux_evaluations = 0
        self.events: list[tuple[int, int]] = []

    def _aux(self, i: int, sensor) -> None:
        self.u_mpc = self.law(i, sensor.confirmed)
        self.element = AUX
        self.next_switch = (i // self.mpc_every + 1) * self.mpc_every
        self.aux_evaluations += 1
        self.events.append((i, AUX))

    def start(self, sensor) -> None:
        """No plan yet: the auxiliary law on the copy x_hat(0)."""
        self.plan, self.events, self.aux_evaluations = (), [], 0
        self._aux(0, sensor)

    def deliver(self, i: int, first: int, plan, sensor) -> None:
        """A plan whose first sampling instant is step ``first`` arrives at step i."""
        self.plan, self.first = plan, first
        m = 0 if i < first else 1 + (i - first) // self.mpc_every
        if m >= self.horizon:
            self._aux(i, sensor)
            return
        self.element = m
        self.u_mpc = plan[m]
        self.next_switch = first + m * self.mpc_every
        self.events.append((i, m))

    def advance(self, i: int, sensor) -> None:
        """Step i is ``next_switch``: the next plan element, or the auxiliary law."""
        m = self.element + 1 if self.element != AUX else self.horizon
        if m >= self.horizon:
            self._aux(i, sensor)
            return
        self.element = m
        self.u_mpc = self.plan[m]
        self.next_switch = i + self.mpc_every
        self.events.append((i, m))
