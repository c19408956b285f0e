"""The multirate scheme's one-input discrete ISM stepped for a batch of runs at once (issue 19).

``MultirateController.step`` at a physics step i that is not an MPC instant runs, at an ISM
instant (every ``ism_every`` steps), the one-input discrete ISM (24)-(26) of
``DiscreteISM._update_single`` and the residual monitor's ``ism_step``, and otherwise only
holds u = u_MPC + u_ISM. For B runs of one schedule this module does the ISM instants as
NumPy expressions over the batch, on (B, n) and (B,) arrays: h_d(x) = A_d x, the residual
d = x - h_d(x_prev) - B_d u_prev and its estimate error |d - d_hat|, h_d(x_hat),
s = C (x - x_hat), u* = -(C B_d)^-1 C (h_d(x) - h_d(x_hat) + d_hat), u_ISM = clip(u*, U_ism),
the applied input sat(u_MPC + u_ISM) and x_hat = h_d(x_hat) + B_d u_MPC. The monitor stays
each run's own (``ResidualMonitor.ism_step`` per run with a Python float, once per ISM
instant: its max and ratios are Python's). Between ISM instants the batch returns the held
commands. At an MPC instant each run's own ``step`` runs, unchanged (the allocation, the MPC
solve and its fallbacks, the period monitor, the nominal block, the prediction reset and
that step's ISM update): the batch's ISM state (h_d(x_prev), d_hat, u_prev) is written into
the run's ``DiscreteISM`` first and read back after, with x_hat, u_MPC, U_ism and u_ISM.
Without ISM (``ism.enabled = false``) the command between MPC instants is u_MPC, held.

Exactness (bit for bit, tested against the single path): every product of a matrix or a row
with a vector is ``np.matmul`` over stacked rows, which runs per run the kernel the single
path runs: h_d (``A_d @ x``: BLAS gemv, with A_d stacked in a buffer of the single path's
row stride, a view of the zero-order hold's block) and the three row products
(``C1.dot(v)``, ``gain.dot(v)``, ``miss.dot(miss)``: NumPy's ``DOUBLE_dot``, the BLAS ddot,
which ``matmul`` calls for a (1, n) @ (n, 1) item); those kernels fuse multiply-adds, so an
elementwise sum would differ in the last bit. Every other operation is the scalar law's,
elementwise and in its order ((x - h_prev) - B_d u_prev, (h_x - h_hat) + d_hat), the
clips as ``np.where`` of the scalar comparisons (``max(lo, total)`` is ``total`` if
``total > lo`` else ``lo``), math.sqrt as np.sqrt (both IEEE's correctly rounded root).

Refused (run alone by ``simulate_batch``): more than one input (the matrix law of
``DiscreteISM.update``, whose ``np.clip`` and matrix products are another path), a nominal
map other than ``LinearNominalMap`` (its h_d is the user's code), a subclass or a wrapper
(the arm's ``InverseDynamicsLoop``): the batch would not know their arithmetic.

After the run, each run's ``DiscreteISM`` holds the state of its last MPC instant (nothing
reads it after the run: the monitor, the trace and the counters are complete).

This module knows the private state of ``multirate.MultirateController`` and
``discrete_ism.DiscreteISM``; ``batchable`` says for which controllers that knowledge holds.
"""

from __future__ import annotations

import numpy as np

from mpcism_mj.control.discrete_ism import DiscreteISM, LinearNominalMap
from mpcism_mj.schemes.multirate import MultirateController
from mpcism_mj.schemes.periodic_batch import instants


def _layout(ism: DiscreteISM) -> int | None:
    """The row stride of A_d in floats (its zero-order hold's block is wider), or None when
    A_d is not rows of contiguous floats (the batch could not run the single path's gemv)."""
    A = ism.map.A_d
    if A.dtype != np.float64 or A.ndim != 2 or A.strides[1] != 8 or A.strides[0] % 8:
        return None
    lead = A.strides[0] // 8
    return lead if lead >= A.shape[1] else None


def batchable(controller: object) -> bool:
    """Whether ``MultirateISMBatch`` steps this controller exactly: the multirate scheme's
    own class on one input, without ISM or with the one-input discrete ISM on a linear
    nominal map (the cart's ``multirate``)."""
    if type(controller) is not MultirateController or controller.m != 1:
        return False
    ism = controller.ism
    if ism is None:
        return True
    return (
        type(ism) is DiscreteISM
        and ism._single
        and type(ism.map) is LinearNominalMap
        and _layout(ism) is not None
        and all(
            a.ndim == 1 and a.flags.c_contiguous and a.dtype == np.float64
            for a in (ism.C1, ism._gain, ism.B_d)
        )
    )


def group_key(controller: MultirateController) -> tuple:
    """What runs of one batch share besides their schedule: ISM on, its estimate, state size
    and A_d's row stride."""
    ism = controller.ism
    if ism is None:
        return (False,)
    return (True, bool(ism.estimate), ism.B_d.shape[0], _layout(ism))


def make(controllers: list[MultirateController], rows: int) -> MultirateISMBatch:
    """The ``running.batch.ControllerBatch`` of B ``batchable`` controllers, already reset."""
    return MultirateISMBatch(controllers, rows)


class MultirateISMBatch:
    """The discrete ISM of B ``batchable`` controllers of one schedule, stepped together.

    ``controllers``: B controllers already ``reset``; ``rows``: physics samples of the run
    (n_steps + 1). Per run (rows of (B, n), entries of (B,)): ``x_hat``, ``h_prev``
    (h_d of the last ISM instant's x), ``d_hat``, ``u_prev`` (the input applied over the
    last ISM period), ``u_ism``, ``sigma``, ``u_mpc``, ``U_ism``; the u_ISM, s and residual
    records ``rec_u`` / ``rec_s`` / ``rec_r`` (rows, B), moved into each run's trace by
    ``finish``.
    """

    def __init__(self, controllers: list[MultirateController], rows: int) -> None:
        self.controllers = controllers
        first = controllers[0]
        B = len(controllers)
        self.ism_every = first.schedule.ism_every
        self.mpc_every = first.schedule.mpc_every
        self._name = type(first).__name__
        self.on = first.ism is not None
        self.u_mpc = np.zeros(B)
        self.u_ism = np.zeros(B)
        self._U = np.zeros((B, 1))  # the commands, held between ISM instants
        if not self.on:
            return
        isms = [c.ism for c in controllers]
        n = isms[0].B_d.shape[0]
        lead = _layout(isms[0])
        block = np.zeros((B, n, lead))  # A_d with the single path's row stride (its gemv)
        self._A = block[:, :, :n]
        self._A[:] = [ism.map.A_d for ism in isms]
        self._Bd = np.stack([ism.B_d for ism in isms])  # (B, n)
        self._C = np.stack([ism.C1 for ism in isms])[:, None, :]  # (B, 1, n)
        self._gain = np.stack([ism._gain for ism in isms])[:, None, :]  # (B, 1, n)
        self._lo = np.array([ism._lo for ism in isms])
        self._hi = np.array([ism._hi for ism in isms])
        self.estimate = bool(isms[0].estimate)
        self.monitors = [c.monitor for c in controllers]
        self.x_hat = np.zeros((B, n))
        self.h_prev = np.zeros((B, n))
        self.d_hat = np.zeros((B, n))
        self.u_prev = np.zeros(B)
        self.sigma = np.zeros(B)
        self.U_ism = np.zeros(B)
        self.rec_u = np.zeros((rows, B))
        self.rec_s = np.zeros((rows, B))
        self.rec_r = np.zeros((rows, B))  # the single path's trace["residual"]: 0 until observed

    def step(self, i: int, X: np.ndarray, active: list[int]) -> np.ndarray:
        """The ``ControllerBatch`` step: each active run's own ``step`` at an MPC instant
        (``instant``), else at an ISM instant the ISM of all runs at once (``ism_instant``);
        the commands (B, 1)."""
        if i % self.mpc_every:
            if self.on and i % self.ism_every == 0:
                self.ism_instant(i, X, active)
            return self._U
        U = self._U
        instants(self.instant, i, X, active, U, self._name)
        if self.on:
            end = i + self.ism_every
            self.rec_u[i:end] = self.u_ism
            self.rec_s[i:end] = self.sigma
        return U

    def instant(self, b: int, i: int, x: np.ndarray) -> np.ndarray:
        """Run b's own ``step`` at its MPC instant i on x (n,); its command u (1,)."""
        ctrl = self.controllers[b]
        ism = ctrl.ism
        if ism is None:
            return ctrl.step(i, x)
        if i > 0:  # at i = 0 the run's ISM is as its reset left it (nothing observed yet)
            ism._h_prev = self.h_prev[b].copy()
            ism._d_hat = self.d_hat[b].copy()
            ism._s_u_prev = float(self.u_prev[b])
        u = ctrl.step(i, x)
        self.x_hat[b] = ism.x_hat
        self.h_prev[b] = ism._h_prev
        self.d_hat[b] = ism._d_hat
        self.u_prev[b] = ism._s_u_prev
        self.u_ism[b] = ctrl._u_ism0
        self.sigma[b] = ctrl._sigma0
        self.u_mpc[b] = ctrl._u_mpc0
        self.U_ism[b] = float(ctrl.U_ism[0])
        error = ism.estimate_error
        if error == error:  # as the run's step wrote its trace["residual"]
            self.rec_r[i : i + self.ism_every, b] = error
        return u

    def ism_instant(self, i: int, X: np.ndarray, active: list[int]) -> None:
        """ISM instant i, not an MPC instant, at the states X (B, n) (C-contiguous): every
        run's ``DiscreteISM._update_single``, then each active run's residual monitor; the
        held commands ``_U`` u_MPC + u_ISM."""
        h_x = np.matmul(self._A, X[:, :, None])[:, :, 0]  # one gemv per run
        d = X - self.h_prev - self._Bd * self.u_prev[:, None]
        miss = d - self.d_hat
        error = np.sqrt(np.matmul(miss[:, None, :], miss[:, :, None])[:, 0, 0])  # one ddot
        if self.estimate:
            self.d_hat = d
        h_hat = np.matmul(self._A, self.x_hat[:, :, None])[:, :, 0]
        self.sigma = np.matmul(self._C, (X - self.x_hat)[:, :, None])[:, 0, 0]
        u_star = -np.matmul(self._gain, (h_x - h_hat + self.d_hat)[:, :, None])[:, 0, 0]
        U = self.U_ism
        u = np.where(u_star > U, U, np.where(u_star < -U, -U, u_star))
        total = self.u_mpc + u
        lo, hi = self._lo, self._hi
        self.u_prev = np.where(total > hi, hi, np.where(total > lo, total, lo))
        self.h_prev = h_x
        self.x_hat = h_hat + self._Bd * self.u_mpc[:, None]
        self.u_ism = u
        self._U[:, 0] = total
        end = i + self.ism_every
        self.rec_u[i:end] = u
        self.rec_s[i:end] = self.sigma
        values = error.tolist()  # Python floats, as the single path's math.sqrt
        seen = error == error
        if seen.all():
            self.rec_r[i:end] = error
        else:
            self.rec_r[i:end, seen] = error[seen]
        monitors = self.monitors
        for b in active:
            value = values[b]
            if value == value:
                monitors[b].ism_step(value)

    def finish(self, b: int, samples: int) -> None:
        """Run b's ``finish``, its ISM records from the batch's (its own per-step lists then
        hold only its MPC instants' entries, dropped here)."""
        ctrl = self.controllers[b]
        if not self.on:
            ctrl.finish(samples)
            return
        ctrl._ui_list.clear()
        ctrl._s_list.clear()
        ctrl.finish(samples)
        trace = ctrl.trace
        trace["u_ism"][:samples, 0] = self.rec_u[:samples, b]
        trace["sigma"][:samples, 0] = self.rec_s[:samples, b]
        trace["residual"][:samples] = self.rec_r[:samples, b]


__all__ = ["MultirateISMBatch", "batchable", "group_key", "make"]
