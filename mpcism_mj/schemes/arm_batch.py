"""The manipulator's periodic MPC/ISM behind the inverse dynamics, stepped for a batch of runs.

``InverseDynamicsLoop.step`` around the periodic ``HierarchicalController`` with the
decoupled continuous ISM (``arm_tracking``, ``arm_3link_tracking``, ``panda_tracking``,
``arm_sinusoid``) does, at a physics step i that is not an MPC instant: the ISM's channel
by channel float law (``ContinuousISM.update_floats``, every ``ism_every`` steps), v =
v_MPC + v_ISM, the record of v, then the torques tau = rnea(q, qdot, v) + d qdot
(``InverseDynamics.command``'s float path). For B runs of one schedule this module does the
ISM and the sums as NumPy expressions over (B, m) arrays, and each run's own Pinocchio
``rnea`` on its row (Pinocchio has no batched call, and its spatial algebra in Eigen is not
reproduced here: per run it is the very call of the single path). At an MPC instant each
run's own ``InverseDynamicsLoop.step`` runs, unchanged (the MPC solve and its fallbacks,
the monitor, the nominal block, the realignment and that step's ISM update, the torques):
the batch's phi, v_ISM and Sigma are written back into the run's ISM and controller first
and read back after.

Exactness (bit for bit, tested against the single path): (G x, period G A x) is
``np.matmul`` of the stacked (B, 2m, n) rows with x as an (n, 1) column, the same BLAS gemv
per run as the single path's ``_rows.dot(x)`` (elementwise sums would differ in the last
bit: fused multiply-adds, ``periodic_batch``); every other operation is the float law's,
elementwise and in its order: Sigma = G x - phi, z = Sigma (G B)^-1_jj, the sign as two
``np.where`` (0 for a NaN as there), the boundary's clip, the filter's u + alpha (s - u),
phi += (period G A x + period (G B)_jj u_MPC), v = u_MPC + u_ISM, tau_j = d_j qdot_j + rnea_j
(two rounded operations each, as the Python floats do them).

This module knows the private state of ``periodic.HierarchicalController``,
``ism.ContinuousISM`` (the decoupled float path's lists), ``inner_loop.InverseDynamicsLoop``
and ``inverse_dynamics.InverseDynamics``; ``batchable`` says for which controllers that
knowledge holds.
"""

from __future__ import annotations

import numpy as np
import pinocchio as pin

from mpcism_mj.control.inner_loop import InverseDynamicsLoop
from mpcism_mj.control.ism import ContinuousISM
from mpcism_mj.schemes.periodic import HierarchicalController
from mpcism_mj.schemes.periodic_batch import instants, ism_law

VARIANTS = ("sign", "boundary", "filtered")


def batchable(controller: object) -> bool:
    """Whether ``ArmISMBatch`` steps this controller exactly: the inverse-dynamics loop's own
    class around the periodic scheme's own class with the continuous ISM on decoupled
    channels (G B diagonal: the float path), and the inverse dynamics' float path (one motor
    per joint, unit gear, joint damping, no spring). Refused: an inner multirate or
    event-triggered controller, the PD baseline, no ISM, a coupled ISM (its NumPy path's
    ``_scale @ sigma`` products), an inverse dynamics with springs, gears or no damping
    (its NumPy path's other sums)."""
    if type(controller) is not InverseDynamicsLoop:
        return False
    inner, law = controller.inner, controller.law
    if type(inner) is not HierarchicalController:
        return False
    ism = inner.ism
    return (
        type(ism) is ContinuousISM
        and ism.decoupled
        and inner._decoupled
        and ism.variant in VARIANTS
        and ism.m == inner.m == controller.m
        and law._float_terms is not None
        and [j for j, _, _ in law._float_terms] == list(range(controller.m))
        and law.nq == controller.m
    )


def group_key(controller: InverseDynamicsLoop) -> tuple:
    """What runs of one batch share besides their schedule: the ISM variant and the sizes."""
    ism = controller.inner.ism
    return (ism.variant, ism.m, ism._rows.shape[1])


def make(controllers: list[InverseDynamicsLoop], rows: int) -> ArmISMBatch:
    """The ``running.batch.ControllerBatch`` of B ``batchable`` controllers, already reset."""
    return ArmISMBatch(controllers, rows)


class ArmISMBatch:
    """The ISM and the inverse dynamics of B ``batchable`` controllers of one schedule.

    ``controllers``: B controllers already ``reset``; ``rows``: physics samples of the run
    (n_steps + 1). ``phi``, ``u_ism``, ``sigma``, ``u_mpc`` (B, m) hold the ISM's state and
    the held v_MPC; ``rec_u``, ``rec_s``, ``rec_v`` (rows, B, m) the per-sample v_ISM,
    Sigma and v, moved into each run's trace by ``finish``.
    """

    def __init__(self, controllers: list[InverseDynamicsLoop], rows: int) -> None:
        self.controllers = controllers
        inners = [c.inner for c in controllers]
        isms = [c.ism for c in inners]
        B, m = len(controllers), isms[0].m
        self.m, self.nq = m, controllers[0].nq
        self.variant = isms[0].variant
        self.ism_every = inners[0].schedule.ism_every
        self.mpc_every = inners[0].schedule.mpc_every
        self._rows = np.stack([ism._rows for ism in isms])  # (B, 2m, n)
        channels = np.array([ism._channels for ism in isms])  # (B, m, 3)
        self._scale = np.ascontiguousarray(channels[:, :, 0])
        self._umax = np.ascontiguousarray(channels[:, :, 1])
        self._neg_umax = -self._umax
        self._phi_input = np.ascontiguousarray(channels[:, :, 2])
        self._alpha = np.array([[ism.alpha] for ism in isms])  # (B, 1)
        self._damping = np.array([[d for _, d, _ in c.law._float_terms] for c in controllers])
        self._models = [c.law._model for c in controllers]
        self._datas = [c.law._data for c in controllers]
        self.phi = np.array([ism._d_phi for ism in isms], dtype=float).reshape(B, m)
        self.u_ism = np.array([ism._d_u for ism in isms], dtype=float).reshape(B, m)
        self.sigma = np.array([c._si for c in inners], dtype=float).reshape(B, m)
        self.u_mpc = np.array([c._u_mpc_list for c in inners], dtype=float).reshape(B, m)
        self.rec_u = np.zeros((rows, B, m))  # one row per sample, written at once
        self.rec_s = np.zeros((rows, B, m))
        self.rec_v = np.zeros((rows, B, m))
        self._tau = np.zeros((B, m))
        self._U = np.zeros((B, m))  # the torques of the MPC instants
        self._name = type(inners[0]).__name__

    def step(self, i: int, X: np.ndarray, active: list[int]) -> np.ndarray:
        """The ``ControllerBatch`` step: each active run's own ``step`` at an MPC instant
        (``instant``), else the ISM and the inverse dynamics of all runs (``between``); the
        torques (B, m)."""
        if i % self.mpc_every:
            return self.between(i, X, active)
        instants(self.instant, i, X, active, self._U, type(self.controllers[0]).__name__)
        return self._U

    def instant(self, b: int, i: int, x: np.ndarray) -> np.ndarray:
        """Run b's own ``step`` at its MPC instant i on x (n,); its torques (m,)."""
        loop = self.controllers[b]
        ctrl = loop.inner
        ism = ctrl.ism
        ism._d_phi = self.phi[b].tolist()
        ism._d_u = ctrl._ui = self.u_ism[b].tolist()
        ctrl._si = self.sigma[b].tolist()
        u = loop.step(i, x)
        self.phi[b] = ism._d_phi
        self.u_ism[b] = ctrl._ui
        self.sigma[b] = ctrl._si
        self.u_mpc[b] = ctrl._u_mpc_list
        self.rec_u[i, b] = ctrl._ui
        self.rec_s[i, b] = ctrl._si
        self.rec_v[i, b] = loop._tv[i]
        return u

    def between(self, i: int, x: np.ndarray, active: list[int]) -> np.ndarray:
        """Physics step i, not an MPC instant, at the states x (B, n) (C-contiguous): the
        torques (B, m) of every run (the rows of ``active`` computed by Pinocchio)."""
        m = self.m
        if i % self.ism_every == 0:
            rows = np.matmul(self._rows, x[:, :, None])[:, :, 0]  # (B, 2m): one gemv per run
            sigma = rows[:, :m] - self.phi
            z = sigma * self._scale
            u = ism_law(self.variant, z, self.u_ism, self._umax, self._neg_umax, self._alpha)
            self.sigma = sigma
            self.u_ism = u
            self.phi += rows[:, m:] + self._phi_input * self.u_mpc
        v = self.u_mpc + self.u_ism
        self.rec_u[i] = self.u_ism
        self.rec_s[i] = self.sigma
        self.rec_v[i] = v
        nq, rnea = self.nq, pin.rnea
        q, qd = x[:, :nq], x[:, nq:]
        # each run's own Pinocchio call on its row, as InverseDynamics.command makes it
        if len(active) == len(v):
            tau = np.array(list(map(rnea, self._models, self._datas, q, qd, v)))
        else:
            tau = self._tau
            for b in active:
                tau[b] = rnea(self._models[b], self._datas[b], q[b], qd[b], v[b])
        return self._damping * qd + tau

    def finish(self, b: int, samples: int) -> None:
        """Run b's ``finish``, its ISM and v records from the batch's (its own per-step lists
        then hold only its MPC instants' entries, replaced here)."""
        loop = self.controllers[b]
        ctrl = loop.inner
        ctrl._ui_list = self.rec_u[:samples, b].reshape(-1).tolist()
        ctrl._s_list = self.rec_s[:samples, b].reshape(-1).tolist()
        loop._tv[:samples] = self.rec_v[:samples, b]
        loop.finish(samples)


__all__ = ["ArmISMBatch", "batchable", "group_key", "make"]
