"""The periodic scheme's one-input continuous ISM stepped for a batch of runs at once (issue 19).

``HierarchicalController.step`` at a physics step i that is not an MPC instant only runs the
scalar ISM law of ``ContinuousISM.update_float`` (every ``ism_every`` steps) and returns
u = u_MPC + u_ISM. For B runs of one schedule this module does those steps as NumPy
expressions over the batch, on (B,) arrays: Sigma = G x - phi (10)-(11), u_ISM from
z = (G B)^-1 Sigma by the run's variant (13), phi += period (G A x + G B u_MPC) (12). At an
MPC instant each run's own ``step`` runs, unchanged (the MPC solve and its fallbacks, the
monitor, the nominal block, the realignment and that step's ISM update): the batch's phi
and u_ISM are written back into the run's ISM first and read back after.

Exactness (bit for bit, tested against the single path): (G x, period G A x) is
``np.matmul`` of the stacked (B, 2, n) rows with x as an (n, 1) column, which calls the same
BLAS gemv per run as the single path's ``_rows.dot(x)`` (that kernel uses fused multiply-adds:
an elementwise r0 x0 + r1 x1 differs in the last bit in about a third of the samples); every
other operation is the scalar law's, elementwise and in its order (the sign law's
``-U if z > 0 else (U if z < 0 else 0)`` as two ``np.where``, 0 for a NaN as there).

This module knows the private state of ``periodic.HierarchicalController`` and
``ism.ContinuousISM`` (the scalar fast path's floats); ``batchable`` says for which
controllers that knowledge holds.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpcism_mj.control.base import check_command
from mpcism_mj.control.ism import ContinuousISM
from mpcism_mj.schemes.periodic import HierarchicalController

VARIANTS = ("sign", "boundary", "filtered")


def batchable(controller: object) -> bool:
    """Whether ``PeriodicISMBatch`` steps this controller exactly: the periodic scheme's own
    class with the continuous ISM on one input (the cart's ``ism_mpc``)."""
    if type(controller) is not HierarchicalController:
        return False
    ism = controller.ism
    return (
        type(ism) is ContinuousISM
        and controller.m == 1
        and ism.m == 1
        and ism.variant in VARIANTS
        and ism._rows.shape[0] == 2
    )


def group_key(controller: HierarchicalController) -> tuple:
    """What runs of one batch share besides their schedule: the ISM variant and state size."""
    return (controller.ism.variant, controller.ism._rows.shape[1])


def ism_law(
    variant: str,
    z: np.ndarray,
    u_prev: np.ndarray,
    umax: np.ndarray,
    neg_umax: np.ndarray,
    alpha: np.ndarray,
) -> np.ndarray:
    """u_ISM of the continuous ISM's ``variant`` (13) over a batch, from z = (G B)^-1 Sigma:
    ``sign`` -U_max sign(z) (0 for z = 0 or NaN, as the float law), ``boundary``
    -U_max clip(z, -1, 1), ``filtered`` u_prev + alpha (-U_max sign(z) - u_prev); ``umax``,
    ``neg_umax`` = -umax and ``alpha`` per run (and channel), the float law's operations."""
    if variant == "sign":
        return np.where(z > 0.0, neg_umax, np.where(z < 0.0, umax, 0.0))
    if variant == "boundary":
        return neg_umax * np.clip(z, -1.0, 1.0)
    switching = np.where(z > 0.0, neg_umax, np.where(z < 0.0, umax, 0.0))
    return u_prev + alpha * (switching - u_prev)


def instants(instant, i: int, X: np.ndarray, active: list[int], U: np.ndarray, name: str) -> None:
    """Each active run's own step at its MPC instant i, ``instant(b, i, X[b])``, its command
    into row b of U (B, m); at i = 0 each command checked as the single loop checks it
    (``check_command``, ``name`` the controller's class)."""
    m = U.shape[1]
    for b in active:
        u = instant(b, i, X[b])
        if i == 0:
            check_command(u, m, f"{name}.step(i, x)")
        U[b] = u


@dataclass(frozen=True)
class ScalarISMs:
    """The one-input continuous ISMs of a batch (B runs), stacked from their scalar fast
    path (``ContinuousISM.update_float``): ``rows`` (B, 2, n) [G; period G A], ``scale``
    (G B)^-1, ``umax``, ``neg_umax`` = -umax, ``phi_input`` period G B and ``alpha`` (B,)."""

    variant: str
    rows: np.ndarray
    scale: np.ndarray
    umax: np.ndarray
    neg_umax: np.ndarray
    phi_input: np.ndarray
    alpha: np.ndarray

    @classmethod
    def of(cls, isms: list[ContinuousISM]) -> ScalarISMs:
        umax = np.array([ism._s_umax for ism in isms])
        return cls(
            variant=isms[0].variant,
            rows=np.stack([ism._rows for ism in isms]),
            scale=np.array([ism._s_scale for ism in isms]),
            umax=umax,
            neg_umax=-umax,
            phi_input=np.array([ism._s_phi_input for ism in isms]),
            alpha=np.array([ism.alpha for ism in isms]),
        )

    def update(
        self, x: np.ndarray, phi: np.ndarray, u_prev: np.ndarray
    ) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(G x, period G A x, Sigma = G x - phi, u_ISM) (B,) each at the states x (B, n),
        from phi and the last u_ISM (B,); the caller moves phi on (plain or realigned)."""
        rows = np.matmul(self.rows, x[:, :, None])  # (B, 2, 1): one gemv per run
        gx, phi_rate = rows[:, 0, 0], rows[:, 1, 0]
        sigma = gx - phi
        u = ism_law(self.variant, sigma * self.scale, u_prev, self.umax, self.neg_umax, self.alpha)
        return gx, phi_rate, sigma, u


def make(controllers: list[HierarchicalController], rows: int) -> PeriodicISMBatch:
    """The ``running.batch.ControllerBatch`` of B ``batchable`` controllers, already reset."""
    return PeriodicISMBatch(controllers, rows)


class PeriodicISMBatch:
    """The ISM of B ``batchable`` controllers of one schedule, stepped together.

    ``controllers``: B controllers already ``reset``; ``rows``: physics samples of the run
    (n_steps + 1). ``u_ism`` / ``sigma`` (B,) hold the last ISM values, recorded per sample
    in ``rec_u`` / ``rec_s`` (rows, B) and moved into each run's trace by ``finish``.
    """

    def __init__(self, controllers: list[HierarchicalController], rows: int) -> None:
        self.controllers = controllers
        isms = [c.ism for c in controllers]
        self.isms = ScalarISMs.of(isms)
        self.ism_every = controllers[0].schedule.ism_every
        self.phi = np.array([ism._s_phi for ism in isms])
        self.u_ism = np.array([ism._s_u for ism in isms])
        self.sigma = np.zeros(len(isms))
        self.u_mpc = np.zeros(len(isms))
        self.rec_u = np.zeros((rows, len(isms)))  # one row per sample, written at once
        self.rec_s = np.zeros((rows, len(isms)))
        self.mpc_every = controllers[0].schedule.mpc_every
        self._name = type(controllers[0]).__name__
        self._U = np.zeros((len(isms), 1))  # the commands of the MPC instants

    def step(self, i: int, X: np.ndarray, active: list[int]) -> np.ndarray:
        """The ``ControllerBatch`` step: each active run's own ``step`` at an MPC instant
        (``instant``), else the ISM of all runs at once (``between``); the commands (B, 1)."""
        if i % self.mpc_every:
            return self.between(i, X)[:, None]
        instants(self.instant, i, X, active, self._U, self._name)
        return self._U

    def instant(self, b: int, i: int, x: np.ndarray) -> np.ndarray:
        """Run b's own ``step`` at its MPC instant i on x (n,); its command u (1,)."""
        ctrl = self.controllers[b]
        ism = ctrl.ism
        ism._s_phi = float(self.phi[b])
        ism._s_u = float(self.u_ism[b])
        ctrl._u_ism0 = float(self.u_ism[b])
        ctrl._sigma0 = float(self.sigma[b])
        u = ctrl.step(i, x)
        self.phi[b] = ism._s_phi
        self.u_ism[b] = ctrl._u_ism0
        self.sigma[b] = ctrl._sigma0
        self.u_mpc[b] = ctrl._u_mpc0
        self.rec_u[i, b] = ctrl._u_ism0
        self.rec_s[i, b] = ctrl._sigma0
        return u

    def between(self, i: int, x: np.ndarray) -> np.ndarray:
        """Physics step i, not an MPC instant, at the states x (B, n) (C-contiguous): the
        commands u (B,) of every run."""
        if i % self.ism_every == 0:
            _, phi_rate, self.sigma, self.u_ism = self.isms.update(x, self.phi, self.u_ism)
            self.phi += phi_rate + self.isms.phi_input * self.u_mpc
        self.rec_u[i] = self.u_ism
        self.rec_s[i] = self.sigma
        return self.u_mpc + self.u_ism

    def finish(self, b: int, samples: int) -> None:
        """Run b's ``finish``, its ISM records from the batch's (its own per-step lists then
        hold only its MPC instants' entries, dropped here)."""
        ctrl = self.controllers[b]
        ctrl._ui_list.clear()
        ctrl._s_list.clear()
        ctrl.finish(samples)
        ctrl.trace["u_ism"][:samples, 0] = self.rec_u[:samples, b]
        ctrl.trace["sigma"][:samples, 0] = self.rec_s[:samples, b]


__all__ = [
    "PeriodicISMBatch",
    "ScalarISMs",
    "batchable",
    "group_key",
    "instants",
    "ism_law",
    "make",
]
