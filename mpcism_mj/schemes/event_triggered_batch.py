"""The event-triggered scheme's one-input cart stepped for a batch of runs at once (issue 19).

``EventTriggeredController.step`` does, per physics step i and run: the smart sensor's check
(``SmartSensor.check``: the confirmed copy, and the candidate while a state is in flight,
advanced by one ZOH step, the copy checked recorded, |e|^2 against max(eps1^2 |x|^2,
eps2^2) (29)); on a transmission the state's packet onto the state link; the events due
(``_events``: packets arriving, the MPC solve, the actuator's switches, the sensor's
timeout) when i reaches the run's next event step; the realignment; then the inputs
(``_FloatInputs.step``: the continuous ISM every ``ism_every`` steps, u = u_MPC + u_ISM and
the input that drives the copies). For B runs of one schedule this module does the sensor's
copies and trigger test, the ISM and the inputs as NumPy expressions over the batch, on (B,)
arrays, every step; a run's transmission (its own MPC instant) and its events run per run,
with the run's own objects: the transmission's bookkeeping as ``SmartSensor.check`` and
``step`` do it, then the run's own ``EventTriggeredController._events`` (network, MPC, the
actuator and its auxiliary law: unchanged), with the batch's copies written into the run's
kernel first and read back after. The network therefore costs nothing per step in the
batch, as in the single path (one comparison with the next event), and every network is
batched: ideal, delayed, random delay, lossy (each link's random draws are its run's own, in
the single path's order).

Exactness (bit for bit, tested against the single path): the copies, |e|^2, |x|^2 and the
threshold are the two-state kernel's Python float sums, done elementwise in the same order
(a11 x1 + a12 x2 + b1 u, e1 e1 + e2 e2: each product and sum rounded once, no fused
multiply-add, as the scalar ``*`` and ``+`` are); the comparisons (``thr < eps2^2``,
``err > thr``, the input's clip ``hi if u > hi else (lo if u < lo else u)``) as ``np.where``
in their order, NaN falling through as there; the ISM as ``periodic_batch`` does it (G x and
period G A x by ``np.matmul`` over the stacked (B, 2, 2) rows: the same BLAS gemv per run as
``ContinuousISM.update_float``'s ``_rows.dot(x)``), with the realignment's
phi = (G x + period G A x) + period G B u_MPC at the ISM update after an MPC instant. Every
value the batch hands a run's objects is a Python float of the same float64.

This module knows the private state of ``event_triggered.EventTriggeredController``,
``_FloatInputs``, ``smart_sensor.SmartSensor`` / ``_TwoStateKernel`` and
``ism.ContinuousISM``; ``batchable`` says for which controllers that knowledge holds.
Refused (they run alone): more states or inputs than the cart's two and one (the general
NumPy kernels: two carts, the arm), a tracking reference (the actuator's general law, hence
``_ArrayInputs``), an ISM other than the one-input continuous one, and subclasses.
"""

from __future__ import annotations

import numpy as np

from mpcism_mj.control.base import check_command
from mpcism_mj.control.ism import ContinuousISM
from mpcism_mj.schemes.event_triggered import EventTriggeredController, _FloatInputs
from mpcism_mj.schemes.network import NEVER
from mpcism_mj.schemes.periodic_batch import ScalarISMs
from mpcism_mj.schemes.smart_sensor import SmartSensor, _TwoStateKernel

VARIANTS = ("sign", "boundary", "filtered")


def batchable(controller: object) -> bool:
    """Whether ``EventTriggeredBatch`` steps this controller exactly: the event-triggered
    scheme's own class on two states and one input in floats (the cart's sensor kernel and
    ``_FloatInputs``), with the one-input continuous ISM or none; any network."""
    if type(controller) is not EventTriggeredController:
        return False
    sensor, ism = controller.sensor, controller.ism
    if not (
        controller.m == 1
        and type(sensor) is SmartSensor
        and type(sensor.kernel) is _TwoStateKernel
        and type(controller.inputs) is _FloatInputs
    ):
        return False
    return ism is None or (
        type(ism) is ContinuousISM
        and ism.m == 1
        and ism.variant in VARIANTS
        and ism._rows.shape == (2, 2)
    )


def group_key(controller: EventTriggeredController) -> tuple:
    """What runs of one batch share besides their schedule: the ISM variant (None without
    one), the realignment, what drives the copies and the sensor's periods."""
    ism, sensor = controller.ism, controller.sensor
    return (
        None if ism is None else ism.variant,
        bool(controller.realign and ism is not None),
        controller.inputs.drive_total,
        sensor.periodic_every,
        sensor.check_every,
    )


def make(controllers: list[EventTriggeredController], rows: int) -> EventTriggeredBatch:
    """The ``running.batch.ControllerBatch`` of B ``batchable`` controllers, already reset."""
    return EventTriggeredBatch(controllers, rows)


class EventTriggeredBatch:
    """The sensors, ISMs and inputs of B ``batchable`` controllers of one schedule, stepped
    together; each run's transmissions and events through its own objects.

    ``controllers``: B controllers already ``reset``; ``rows``: physics samples of the run
    (n_steps + 1). Per run: the copies ``conf`` and ``cand`` (2, B), ``in_flight``
    (a state sent and not yet answered), ``u_drive`` (the input driving the copies), ``u_mpc``
    (what the actuator applies), ``next_event`` (the run's ``_next_event``), the ISM's
    ``phi``, ``u_ism``, ``sigma``. Per sample (rows, B): the records ``finish`` hands to
    each run's own ``finish``.
    """

    def __init__(self, controllers: list[EventTriggeredController], rows: int) -> None:
        self.controllers = controllers
        B = len(controllers)
        first = controllers[0]
        self.sensors = [c.sensor for c in controllers]
        self.kernels = [s.kernel for s in self.sensors]
        # (a11, a12, a21, a22, b1, b2) per run as three (2, B) columns: a copy's two
        # components a_j1 x1 + a_j2 x2 + b_j u in one expression, each element the kernel's
        k = np.array([kern.coefficients for kern in self.kernels]).T  # (6, B)
        self._a1, self._a2, self._b = k[[0, 2]].copy(), k[[1, 3]].copy(), k[[4, 5]].copy()
        self.conf = np.array([[kern.confirmed_1, kern.confirmed_2] for kern in self.kernels]).T
        self.cand = np.array([[kern.candidate_1, kern.candidate_2] for kern in self.kernels]).T
        self.conf, self.cand = self.conf.copy(), self.cand.copy()  # (2, B), C-contiguous
        self.in_flight = np.array([s.pending >= 0 for s in self.sensors])
        self.n_flying = int(self.in_flight.sum())
        self.u_drive = np.array([float(s.u) for s in self.sensors])
        self.eps1_sq = np.array([s.eps1_sq for s in self.sensors])
        self.eps2_sq = np.array([s.eps2_sq for s in self.sensors])
        self.refresh_every = np.array([s.refresh_every for s in self.sensors], dtype=np.int64)
        self.refreshing = bool(np.any(self.refresh_every > 0))
        self.last_sent = np.array([s.last_sent for s in self.sensors], dtype=np.int64)
        self.periodic_every = self.sensors[0].periodic_every
        self.check_every = self.sensors[0].check_every
        self.next_event = np.array([c._next_event for c in controllers], dtype=np.int64)
        self.soonest = int(self.next_event.min())
        self.u_mpc = np.array([float(c._u_mpc_now) for c in controllers])
        inputs = [c.inputs for c in controllers]
        self.lo = np.array([p.lo for p in inputs])
        self.hi = np.array([p.hi for p in inputs])
        # lo < 0 < hi: min(max(u, lo), hi) is the clip's ``hi if u > hi else (lo if u < lo
        # else u)`` to the bit (NaN through; a signed zero meets no bound); else np.where
        self._clip_fast = bool(np.all(self.lo < 0.0) and np.all(self.hi > 0.0))
        self.drive_total = inputs[0].drive_total
        self.ism_every = first.schedule.ism_every
        self.mpc_every = first.schedule.mpc_every
        self.has_ism = first.ism is not None
        self.realign = bool(first.realign and self.has_ism)
        self._realign_next = False
        if self.has_ism:
            isms = [c.ism for c in controllers]
            self.isms = ScalarISMs.of(isms)
            self.phi = np.array([ism._s_phi for ism in isms])
            self.u_ism = np.array([p.u_ism for p in inputs])
            self.sigma = np.array([p.sigma for p in inputs])
            self.rec_u_ism = np.zeros((rows, B))
            self.rec_sigma = np.zeros((rows, B))
        self.rec_u_mpc = np.zeros((rows, B))  # one row per sample, written at once
        self.rec_checked = np.zeros((rows, 2, B))  # the copy checked, per component
        self.rec_err = np.zeros((rows, B))
        self.rec_thr = np.zeros((rows, B))
        self._live = np.ones(B, dtype=bool)
        self._n_live = B
        self._name = f"{type(first).__name__}.step(i, x)"

    def step(self, i: int, X: np.ndarray, active: list[int]) -> np.ndarray:
        """The ``ControllerBatch`` step at physics sample i for the states X (B, 2): the
        sensors' check of all runs, each active run's transmission and events, the inputs
        of all runs; the commands (B, 1)."""
        if len(active) != self._n_live:  # a run left the batch: no more of its events
            self._live[:] = False
            self._live[active] = True
            self._n_live = len(active)
            self.next_event[~self._live] = NEVER
            self.soonest = int(self.next_event.min())
        due, refresh = self.check(i, X)
        if due is not None:
            for b in due:
                self.transmit(i, b, X[b], refresh is not None and bool(refresh[b]))
        if i >= self.soonest:
            for b in np.flatnonzero(self.next_event <= i).tolist():
                self.events(i, b)
            self.soonest = int(self.next_event.min())
        U = self.inputs(i, X)[:, None]
        if i == 0:
            for b in active:
                check_command(U[b], 1, self._name)
        return U

    def check(self, i: int, X: np.ndarray) -> tuple[list[int] | None, np.ndarray | None]:
        """``SmartSensor.check``'s copies and test (29) for every run at step i, recorded:
        (the live runs due to transmit or None, the (B,) mask of those due to a refresh or
        None)."""
        XT = X.T  # (2, B)
        if i:
            u, a1, a2, bu = self.u_drive, self._a1, self._a2, self._b
            p = self.conf
            self.conf = h = a1 * p[0] + a2 * p[1] + bu * u
            if self.n_flying:
                flying = self.in_flight
                p = self.cand
                c = a1 * p[0] + a2 * p[1] + bu * u
                self.cand = np.where(flying, c, p)
                h = np.where(flying, c, h)
        else:
            h = np.where(self.in_flight, self.cand, self.conf)
        self.rec_checked[i] = h
        e = h - XT
        e *= e
        err = e[0] + e[1]
        xx = XT * XT
        thr = self.eps1_sq * (xx[0] + xx[1])
        np.maximum(thr, self.eps2_sq, out=thr)  # thr < eps2^2: eps2^2 (NaN kept, as there)
        self.rec_err[i] = err
        self.rec_thr[i] = thr
        due = None
        if self.periodic_every:
            if i % self.periodic_every == 0:
                due = self._live
        elif i == 0:
            due = self._live
        elif i % self.check_every == 0:
            hits = np.flatnonzero(err > thr)
            if hits.size:
                due = np.zeros_like(self._live)
                due[hits] = True
                due &= self._live
        refresh = None
        if self.refreshing:
            refresh = (self.refresh_every > 0) & (i - self.last_sent >= self.refresh_every)
            refresh &= self._live
            if due is not None:
                refresh &= ~due
                due = due | refresh
            else:
                due = refresh
        if due is None:
            return None, None
        runs = np.flatnonzero(due).tolist()
        return (runs or None), refresh

    def transmit(self, i: int, b: int, x: np.ndarray, refresh: bool) -> None:
        """Run b is due to transmit x (2,) at step i: the rest of ``SmartSensor.check`` (a
        state in flight suppresses it) and of ``EventTriggeredController.step``."""
        sensor = self.sensors[b]
        if self.in_flight[b]:
            sensor.suppressed += 1
            return
        self.cand[:, b] = x  # the kernel's start_candidate
        self.rec_checked[i, :, b] = x
        sensor.pending = sensor.last_sent = i
        self.last_sent[b] = i
        sensor.deadline = i + sensor.round_trip
        if refresh:
            sensor.refreshes += 1
        self.in_flight[b] = True
        self.n_flying += 1
        ctrl = self.controllers[b]
        ctrl._update_flags[i] = 1
        ctrl.n_up += 1
        ctrl.update_steps.append(i)
        ctrl.state_link.send(i, (i, x.copy()))
        ctrl._next_event = i
        self.next_event[b] = i
        self.soonest = i

    def _to_kernel(self, b: int) -> None:
        kernel = self.kernels[b]
        kernel.confirmed_1, kernel.confirmed_2 = self.conf[:, b].tolist()
        kernel.candidate_1, kernel.candidate_2 = self.cand[:, b].tolist()

    def events(self, i: int, b: int) -> None:
        """Run b's own ``_events(i)`` on its copies (written into its kernel and read back)."""
        ctrl, kernel = self.controllers[b], self.kernels[b]
        self._to_kernel(b)
        ctrl._events(i)
        self.conf[0, b], self.conf[1, b] = kernel.confirmed_1, kernel.confirmed_2
        self.cand[0, b], self.cand[1, b] = kernel.candidate_1, kernel.candidate_2
        flying = ctrl.sensor.pending >= 0
        self.n_flying += int(flying) - int(self.in_flight[b])
        self.in_flight[b] = flying
        self.u_mpc[b] = ctrl._u_mpc_now
        self.next_event[b] = ctrl._next_event

    def inputs(self, i: int, X: np.ndarray) -> np.ndarray:
        """``_FloatInputs.step`` for every run at step i (after the realignment due at an
        MPC instant): u = u_MPC + u_ISM (B,); sets the input driving the copies."""
        u_mpc = self.u_mpc
        self.rec_u_mpc[i] = u_mpc
        if self.has_ism:
            if self.realign and i % self.mpc_every == 0:
                self._realign_next = True
            if i % self.ism_every == 0:
                self.ism_update(X, u_mpc)
            self.rec_u_ism[i] = self.u_ism
            self.rec_sigma[i] = self.sigma
            u = u_mpc + self.u_ism
        else:
            u = u_mpc + 0.0  # the single path's u_mpc + u_ism, u_ism = 0.0
        if self.drive_total:
            hi, lo = self.hi, self.lo
            if self._clip_fast:
                self.u_drive = np.minimum(np.maximum(u, lo), hi)
            else:
                self.u_drive = np.where(u > hi, hi, np.where(u < lo, lo, u))
        else:
            self.u_drive = u_mpc.copy()
        return u

    def ism_update(self, X: np.ndarray, u_mpc: np.ndarray) -> None:
        """``ContinuousISM.update_float`` for every run at the states X (B, 2), the held
        u_MPC (B,): sets ``u_ism``, ``sigma`` and ``phi``."""
        gx, phi_rate, self.sigma, self.u_ism = self.isms.update(X, self.phi, self.u_ism)
        if self._realign_next:
            self._realign_next = False
            self.phi = gx + phi_rate + self.isms.phi_input * u_mpc
        else:
            self.phi = self.phi + (phi_rate + self.isms.phi_input * u_mpc)

    def finish(self, b: int, samples: int) -> None:
        """Run b's own ``finish(samples)`` on the batch's records of it (handed to its inputs
        and sensor), its copies, ISM and input written back."""
        ctrl = self.controllers[b]
        sensor, kernel, inputs = ctrl.sensor, self.kernels[b], ctrl.inputs
        self._to_kernel(b)
        kernel.checked_1 = self.rec_checked[:samples, 0, b]
        kernel.checked_2 = self.rec_checked[:samples, 1, b]
        sensor.error_sq = self.rec_err[:samples, b]
        sensor.threshold_sq = self.rec_thr[:samples, b]
        sensor.u = float(self.u_drive[b])
        inputs.u_mpc_record = self.rec_u_mpc[:samples, b]
        if self.has_ism:
            inputs.u_ism_record = self.rec_u_ism[:samples, b]
            inputs.sigma_record = self.rec_sigma[:samples, b]
            inputs.u_ism, inputs.sigma = float(self.u_ism[b]), float(self.sigma[b])
            ctrl.ism._s_phi, ctrl.ism._s_u = float(self.phi[b]), float(self.u_ism[b])
            ctrl.ism.last_sigma = float(self.sigma[b])
        ctrl.finish(samples)


__all__ = ["EventTriggeredBatch", "batchable", "group_key", "make"]
