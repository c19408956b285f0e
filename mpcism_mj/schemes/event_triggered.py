"""Model-based event-triggered MPC/ISM over a network: Sec. 6 of the paper, SPEC 4.4.

Blocks (the paper's Fig. 2), all stepped once per physics step by ``EventTriggeredController``:

* ``SmartSensor`` (plant side): a copy x_hat of the nominal model (2), checked against the
  measured x with the triggering condition (29) |x_hat - x| <= max(eps1 |x|, eps2) every
  check period (Euclidean norms). When it is violated the sensor transmits x over the state
  link. Trigger off: it transmits at every MPC instant t_k = k T. It always transmits at
  t = 0 (n_up counts it).
* ``ModelBasedController`` (across the network): on each received state x(t_j) it solves
  the asynchronous FHOCP, whose first prediction step spans t_j .. t_kj, t_kj the first
  sampling instant strictly after t_j, and sends the whole plan u_0..u_{N-1} over the plan
  link, time-stamped with t_j. Solving takes no simulated time.
* ``SmartActuator`` (plant side): plays u_0 on [t_j, t_kj), u_m on
  [t_kj + (m-1) T, t_kj + m T) for m = 1..N-1 (SPEC 4.4 decision), then the auxiliary law
  u = -K x_hat(t_k), clipped to u_bar_MPC, evaluated on its nominal copy at each sampling
  instant t_k and held over the period, until the next plan arrives. A plan that arrives
  late (network delay) is entered at the element that covers the arrival step; if its
  horizon is already over, the auxiliary law is evaluated at once and held to the next
  sampling instant. Before the first plan arrives the actuator runs the auxiliary law from
  x_hat(0) = x(0) (the paper's x(0) = x_hat(0), known a priori).
* The ISM runs on the plant side on the measured x at every ISM period, its phi driven by
  the u_MPC the actuator currently applies (plan element or auxiliary law).

The copies are driven by ``trigger.nominal_input``: 'total' = sat(u_MPC + u_ISM) as applied,
'mpc' = u_MPC only. They are exact zero-order-hold steps of the nominal model at dt.

Consistency under packet loss (the decision the paper does not need, having no network):
sensor and actuator sit in the same plant-side node, so the actuator's nominal copy *is*
the sensor's *confirmed* copy (one storage, they cannot differ). A transmission does not
reset it. Instead the sensor starts a *candidate* copy from the transmitted x(t_j) and,
while that packet is in flight, checks (29) against the candidate (the controller will
plan from x(t_j)) and sends nothing else: at most one state is in flight. When the plan
stamped t_j reaches the actuator, the candidate becomes the confirmed copy (sensor and
actuator switch together, in the same step). If it has not arrived by
t_j + max state delay + max plan delay it can never arrive, so it was lost: the candidate
is dropped (a timeout) and the next check is made against the confirmed copy, the one the
actuator really uses, so a violated condition is sent again. The controller keeps no copy:
it plans from each state it receives and forgets it. A lost state therefore means no new
plan, a lost plan means the actuator keeps playing what it has, and neither can leave the
sensor checking against a model the actuator does not hold. With trigger off, an MPC
instant that finds a packet still in flight is skipped (counted), never queued.

Any number of states and inputs. The paper's example (two states, one input) is the hot
path of Table 1: for it the per-step sensor and actuator arithmetic is written out in
Python floats (``SmartSensor2``), bit for bit the same law as the general NumPy version.
"""

from __future__ import annotations

import numpy as np

from mpcism_mj.config import Config, NetworkConfig, TriggerConfig
from mpcism_mj.control.base import Controller, MPCSupervisor
from mpcism_mj.control.ism import ContinuousISM
from mpcism_mj.control.monitor import PeriodMonitor
from mpcism_mj.control.mpc import LinearMPC
from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal.linear import zoh
from mpcism_mj.rates import Schedule, ratio
from mpcism_mj.registry import SCHEMES
from mpcism_mj.schemes.common import (
    Parts,
    attach_guarantee,
    design_metrics_with_guarantee,
    mpc_and_ism,
    reference_window,
    warn_if_not_dominating,
)
from mpcism_mj.schemes.network import NEVER, Channel, delay_steps

# Periods the auxiliary law is guaranteed for without a new plan ((30)): the radii converge
# geometrically (||A_K||_P < 1), so this many periods give their supremum.
AUX_PERIODS = 200

AUX = -1  # ``mpc_source`` value while the auxiliary law acts (plan elements are 0..N-1)


class SmartSensor2:
    """Nominal copies and the triggering condition (29), for a 2-state, 1-input model.

    A_c (2, 2), B_c (2, 1): continuous nominal model; dt [s] physics step; eps1, eps2 of (29).
    ``check_every``: physics steps between checks; ``periodic_every``: MPC period in steps
    when the trigger is off (0 when it is on); ``round_trip``: worst-case steps from a
    transmission to the delivery of its plan (the timeout).
    """

    def __init__(
        self,
        A_c: np.ndarray,
        B_c: np.ndarray,
        dt: float,
        eps1: float,
        eps2: float,
        check_every: int,
        periodic_every: int,
        round_trip: int,
    ) -> None:
        A_dt, B_dt = zoh(A_c, B_c, dt)
        # (a11, a12, a21, a22, b1, b2): one exact ZOH step of the nominal model at dt.
        self.coef = (*A_dt.ravel().tolist(), *B_dt[:, 0].tolist())
        self.eps1_sq, self.eps2_sq = eps1 * eps1, eps2 * eps2
        self.check_every = check_every
        self.periodic_every = periodic_every
        self.round_trip = round_trip
        self.c1 = self.c2 = 0.0  # confirmed copy = the actuator's copy
        self.p1 = self.p2 = 0.0  # candidate copy of the state in flight
        self.pending = -1  # stamp (step) of the state in flight, -1: none
        self.deadline = NEVER
        self.u = 0.0  # input [N] driving the copies over the current physics step
        self.timeouts = 0
        self.suppressed = 0  # transmissions due while a state was in flight
        # > 0: also transmit this many steps after the last transmission (before the plan runs
        # out, for a design without a terminal set); ``refreshes`` counts those
        self.refresh_every = 0
        self.last_sent = self.refreshes = 0
        self.error_sq: list[float] = []  # |e|^2 per sample
        self.threshold_sq: list[float] = []  # max(eps1 |x|, eps2)^2 per sample
        self.nom1: list[float] = []
        self.nom2: list[float] = []

    def reset(self, x0: np.ndarray, n_rows: int) -> None:
        """x_hat(0) = x(0); per-sample records for ``n_rows`` samples."""
        self.c1, self.c2 = (float(v) for v in x0)
        self.p1, self.p2 = self.c1, self.c2
        self.pending, self.deadline = -1, NEVER
        self.timeouts = self.suppressed = 0
        self.last_sent = self.refreshes = 0
        self.u = 0.0
        self.error_sq = [0.0] * n_rows
        self.threshold_sq = [0.0] * n_rows
        self.nom1 = [0.0] * n_rows
        self.nom2 = [0.0] * n_rows

    @property
    def c(self) -> np.ndarray:
        """The confirmed copy (n,) (the actuator's)."""
        return np.array([self.c1, self.c2])

    @property
    def p(self) -> np.ndarray:
        """The candidate copy (n,)."""
        return np.array([self.p1, self.p2])

    def check(self, i: int, x: np.ndarray) -> bool:
        """Step i with measured x (2,): True when x must be transmitted now.

        First advances the copies from step i - 1 under the input ``u`` held over it.
        """
        x1, x2 = x.tolist()
        if i:
            a11, a12, a21, a22, b1, b2 = self.coef
            u = self.u
            c1, c2 = self.c1, self.c2
            self.c1 = h1 = a11 * c1 + a12 * c2 + b1 * u
            self.c2 = h2 = a21 * c1 + a22 * c2 + b2 * u
            if self.pending >= 0:
                p1, p2 = self.p1, self.p2
                self.p1 = h1 = a11 * p1 + a12 * p2 + b1 * u
                self.p2 = h2 = a21 * p1 + a22 * p2 + b2 * u
        elif self.pending >= 0:
            h1, h2 = self.p1, self.p2
        else:
            h1, h2 = self.c1, self.c2
        # (29) on squares: |e|^2 > max(eps1^2 |x|^2, eps2^2); the roots are taken in bulk.
        e1, e2 = h1 - x1, h2 - x2
        err = e1 * e1 + e2 * e2
        thr = self.eps1_sq * (x1 * x1 + x2 * x2)
        if thr < self.eps2_sq:
            thr = self.eps2_sq
        self.error_sq[i] = err
        self.threshold_sq[i] = thr
        if self.periodic_every:
            due = i % self.periodic_every == 0
        else:
            due = i == 0 or (i % self.check_every == 0 and err > thr)
        refresh = not due and self.refresh_every and i - self.last_sent >= self.refresh_every
        if refresh:
            due = True
        if due and self.pending >= 0:
            self.suppressed += 1
            due = False
        if due:
            self.p1, self.p2 = h1, h2 = x1, x2
            self.pending = self.last_sent = i
            self.deadline = i + self.round_trip
            if refresh:
                self.refreshes += 1
        self.nom1[i] = h1
        self.nom2[i] = h2
        return due

    def acknowledge(self, stamp: int) -> bool:
        """The plan for the state sent at step ``stamp`` reached the actuator: confirm it.

        False (nothing changes) when that state is not the one in flight.
        """
        if stamp != self.pending:
            return False
        self.c1, self.c2 = self.p1, self.p2
        self.pending, self.deadline = -1, NEVER
        return True

    def expire(self) -> None:
        """The state in flight can no longer be answered: fall back to the confirmed copy."""
        self.pending, self.deadline = -1, NEVER
        self.timeouts += 1


class SmartSensor:
    """Nominal copies and the triggering condition (29), for any n states and m inputs.

    The same law as ``SmartSensor2``, in NumPy: A_c (n, n), B_c (n, m); ``u`` (m,) is the
    input driving the copies over the current physics step; ``c`` the confirmed copy (the
    actuator's), ``p`` the candidate copy of the state in flight.
    """

    def __init__(
        self,
        A_c: np.ndarray,
        B_c: np.ndarray,
        dt: float,
        eps1: float,
        eps2: float,
        check_every: int,
        periodic_every: int,
        round_trip: int,
    ) -> None:
        self.A_dt, self.B_dt = zoh(A_c, B_c, dt)
        n, m = B_c.shape
        self.eps1_sq, self.eps2_sq = eps1 * eps1, eps2 * eps2
        self.check_every = check_every
        self.periodic_every = periodic_every
        self.round_trip = round_trip
        self.c, self.p = np.zeros(n), np.zeros(n)
        self.pending = -1
        self.deadline = NEVER
        self.u = np.zeros(m)
        self.timeouts = self.suppressed = 0
        self.refresh_every = 0  # as SmartSensor2
        self.last_sent = self.refreshes = 0

    def reset(self, x0: np.ndarray, n_rows: int) -> None:
        self.c = np.array(x0, dtype=float)
        self.p = self.c.copy()
        self.pending, self.deadline = -1, NEVER
        self.timeouts = self.suppressed = 0
        self.last_sent = self.refreshes = 0
        self.u[:] = 0.0
        self.error_sq = np.zeros(n_rows)
        self.threshold_sq = np.zeros(n_rows)
        self.nominal = np.zeros((n_rows, self.c.size))

    def check(self, i: int, x: np.ndarray) -> bool:
        """Step i with measured x (n,): True when x must be transmitted now."""
        if i:
            drive = self.B_dt @ self.u
            self.c = self.A_dt @ self.c + drive
            h = self.c
            if self.pending >= 0:
                self.p = self.A_dt @ self.p + drive
                h = self.p
        else:
            h = self.p if self.pending >= 0 else self.c
        e = h - x
        err = float(e @ e)
        thr = max(self.eps1_sq * float(x @ x), self.eps2_sq)
        self.error_sq[i] = err
        self.threshold_sq[i] = thr
        if self.periodic_every:
            due = i % self.periodic_every == 0
        else:
            due = i == 0 or (i % self.check_every == 0 and err > thr)
        refresh = not due and self.refresh_every and i - self.last_sent >= self.refresh_every
        if refresh:
            due = True
        if due and self.pending >= 0:
            self.suppressed += 1
            due = False
        if due:
            self.p = h = x.copy()
            self.pending = self.last_sent = i
            self.deadline = i + self.round_trip
            if refresh:
                self.refreshes += 1
        self.nominal[i] = h
        return due

    def acknowledge(self, stamp: int) -> bool:
        if stamp != self.pending:
            return False
        self.c = self.p.copy()
        self.pending, self.deadline = -1, NEVER
        return True

    def expire(self) -> None:
        self.pending, self.deadline = -1, NEVER
        self.timeouts += 1


class ModelBasedController:
    """The asynchronous MPC (Sec. 6.2): one FHOCP per received state, the whole plan out."""

    def __init__(
        self, supervisor: MPCSupervisor, mpc_every: int, dt: float, parts: Parts | None = None
    ) -> None:
        self.supervisor = supervisor
        self.mpc_every = mpc_every
        self.dt = dt
        self.parts = parts
        self.scalar = supervisor.mpc.m == 1

    def first_sample(self, stamp: int) -> int:
        """t_kj: the first sampling instant strictly after the step ``stamp``, in steps."""
        return (stamp // self.mpc_every + 1) * self.mpc_every

    def on_state(self, stamp: int, x: np.ndarray) -> tuple[float, ...] | np.ndarray:
        """The plan u_0..u_{N-1} for x(t_j) (n,), t_j = step ``stamp``: a tuple of floats for
        one input, an (N, m) array otherwise."""
        first_period = (self.first_sample(stamp) - stamp) * self.dt
        mpc = self.supervisor.mpc
        if mpc.tracking:
            mpc.set_reference(*reference_window(self.parts, mpc, stamp * self.dt, first_period))
        plan = self.supervisor.plan(np.asarray(x, dtype=float), first_period)
        return tuple(plan[:, 0].tolist()) if self.scalar else plan.copy()


class SmartActuator:
    """Plays the plan as SPEC 4.4 decides, then the auxiliary law u = -K x_hat(t_k) (33).

    ``design``: the MPC design (K (m, n), the MPC's input bounds, N); ``mpc_every`` = T in
    physics steps. ``u_mpc`` is what it applies now (a float for one input, (m,) otherwise);
    ``next_switch`` the step of its next change. ``events`` lists (step, source) at every
    change, source = element index or ``AUX``. The auxiliary law reads the sensor's
    confirmed copy (one storage, see the module docstring); with a reference it is
    u_ref - K (x_hat - x_ref) at the sampling instant.
    """

    def __init__(self, design, mpc_every: int, parts: Parts | None = None) -> None:
        self.K = design.K
        self.design = design
        self.scalar = design.K.shape[0] == 1 and (parts is None or parts.reference.is_zero)
        if self.scalar:
            self.k = tuple(float(v) for v in design.K[0])
            self.lo, self.hi = (float(v) for v in design.u_bounds[0])
        self.horizon = design.horizon
        self.mpc_every = mpc_every
        self.parts = parts
        self.dt = parts.schedule.dt if parts is not None else 0.0
        self.plan = ()
        self.first = 0  # t_kj of the current plan [steps]
        self.element = AUX
        self.u_mpc = 0.0
        self.next_switch = NEVER
        self.aux_evaluations = 0
        self.events: list[tuple[int, int]] = []

    def _aux(self, i: int, sensor) -> None:
        if self.scalar:
            if len(self.k) == 2:
                u = -(self.k[0] * sensor.c1 + self.k[1] * sensor.c2)
            else:
                u = -float(np.dot(self.k, sensor.c))
            self.u_mpc = self.hi if u > self.hi else (self.lo if u < self.lo else u)
        else:
            c = sensor.c
            ref = self.parts.reference if self.parts is not None else None
            if ref is not None and not ref.is_zero:
                t = np.array([i * self.dt])
                x_ref = ref.states(t)[0]
                u_ref = ref.inputs(t, self.parts.nominal.A, self.parts.nominal.B0)[0]
                u = u_ref - self.K @ (c - x_ref)
            else:
                u = -self.K @ c
            self.u_mpc = self.design.clip_input(u)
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


class EventTriggeredController(Controller):
    """Smart sensor + network + model-based controller + smart actuator + ISM (Sec. 6).

    Trace fields it writes: ``u_mpc`` (rows, m), ``u_ism``/``sigma`` (rows, m) when the ISM is
    on, ``update``, ``x_nom`` (the sensor's copy that (29) is checked against),
    ``trigger_error`` |e|, ``threshold`` max(eps1 |x|, eps2), ``mpc_source`` (plan element
    0..N-1 or -1 for the auxiliary law); the sensor's per-step records are moved into the
    trace in ``finish``.
    """

    def __init__(
        self,
        mpc: LinearMPC,
        ism: ContinuousISM | None,
        schedule: Schedule,
        sensor: SmartSensor | SmartSensor2,
        state_link: Channel,
        plan_link: Channel,
        u_bounds: np.ndarray,
        nominal_input: str,
        parts: Parts | None = None,
    ) -> None:
        d = mpc.design
        self.m = d.B_d.shape[1]
        self.supervisor = MPCSupervisor(mpc, shift_plans=False)  # calls are asynchronous
        self.ism = ism
        self.schedule = schedule
        self.sensor = sensor
        self.controller = ModelBasedController(self.supervisor, schedule.mpc_every, schedule.dt,
                                               parts)  # fmt: skip
        self.actuator = SmartActuator(d, schedule.mpc_every, parts)
        self.state_link = state_link
        self.plan_link = plan_link
        self.u_bounds = np.asarray(u_bounds, dtype=float)
        self._lo, self._hi = float(self.u_bounds[0, 0]), float(self.u_bounds[0, 1])
        self.drive_total = nominal_input == "total"
        self.fast = isinstance(sensor, SmartSensor2) and self.actuator.scalar
        self._float_sensor = isinstance(sensor, SmartSensor2)  # its copies are floats
        self.stale_plans = 0
        self.n_up = 0
        self.update_steps: list[int] = []
        self._ism_every = schedule.ism_every
        self._next_event = 0
        self.u_mpc = np.zeros(self.m)
        self._u = np.zeros(self.m)
        self.monitor = PeriodMonitor()
        self.guarantee = None
        self.parts = parts
        self.realign = False
        self._mpc_every = schedule.mpc_every

    def reset(self, x0: np.ndarray, trace: dict[str, np.ndarray]) -> None:
        """Start from x0 (n,); adds this scheme's arrays to the preallocated ``trace``."""
        n_rows, m = len(trace["t"]), self.m
        trace["u_mpc"] = np.zeros((n_rows, m))
        trace["x_nom"] = np.zeros_like(trace["x"])
        trace["update"] = np.zeros(n_rows, dtype=np.int8)
        for key in ("trigger_error", "threshold"):
            trace[key] = np.zeros(n_rows)
        trace["mpc_source"] = np.zeros(n_rows, dtype=np.int8)
        if self.ism is not None:
            trace["u_ism"] = np.zeros((n_rows, m))
            trace["sigma"] = np.zeros((n_rows, m))
            self.ism.reset(x0)
        self.trace = trace
        if self.guarantee is not None and self.parts is not None:
            warn_if_not_dominating(self.guarantee, self.parts.info.input_names)
        self._tum, self._tui, self._ts = trace["u_mpc"], trace.get("u_ism"), trace.get("sigma")
        self._tup = trace["update"]
        self.sensor.reset(x0, n_rows)
        self.actuator.start(self.sensor)
        self._u_mpc_now = self.actuator.u_mpc
        self._u_ism0 = self._sigma0 = 0.0
        self._um_list: list[float] = []  # the fast path's per-step records (finish)
        self._ui_list: list[float] = []
        self._s_list: list[float] = []
        self.n_up, self.stale_plans, self.update_steps = 0, 0, []
        self._next_event = 0

    def step(self, i: int, x: np.ndarray) -> np.ndarray:
        """Run what is due at physics step i for the measured x (n,); the command u (m,)."""
        sensor = self.sensor
        if sensor.check(i, x):
            self._tup[i] = 1
            self.n_up += 1
            self.update_steps.append(i)
            self.state_link.send(i, (i, x.copy()))
            self._next_event = i
        if i >= self._next_event:
            self._events(i)
        ism = self.ism
        if self.realign and ism is not None and i % self._mpc_every == 0:
            ism.realign(x)  # every sampling instant: the periods the residual is bounded over
        if self.fast:  # the paper's cart: floats
            u_mpc = self._u_mpc_now
            self._um_list.append(u_mpc)
            if ism is not None:
                if i % self._ism_every == 0:
                    self._u_ism0 = ism.update_float(x, u_mpc)
                    self._sigma0 = ism.last_sigma
                self._ui_list.append(self._u_ism0)
                self._s_list.append(self._sigma0)
            u = u_mpc + self._u_ism0
            if self.drive_total:
                sensor.u = self._hi if u > self._hi else (self._lo if u < self._lo else u)
            else:
                sensor.u = u_mpc
            self._u[0] = u
            return self._u
        self.u_mpc[:] = self._u_mpc_now
        self._tum[i] = self.u_mpc
        if ism is not None:
            if i % self._ism_every == 0:
                ism.update(x, self.u_mpc)
            self._tui[i] = ism.u_ism
            self._ts[i] = ism.sigma
            np.add(self.u_mpc, ism.u_ism, out=self._u)
        else:
            self._u[:] = self.u_mpc
        drive = self._u if self.drive_total else self.u_mpc
        drive = np.clip(drive, self.u_bounds[:, 0], self.u_bounds[:, 1])
        sensor.u = float(drive[0]) if self._float_sensor else drive
        return self._u

    def _events(self, i: int) -> None:
        """Packets arriving, the actuator's switches and the sensor's timeout at step i."""
        sensor, actuator = self.sensor, self.actuator
        if self.state_link.next_arrival <= i:
            for stamp, xs in self.state_link.receive(i):
                self.plan_link.send(i, (stamp, self.controller.on_state(stamp, xs)))
        delivered = False
        if self.plan_link.next_arrival <= i:
            for stamp, plan in self.plan_link.receive(i):
                if sensor.acknowledge(stamp):
                    first = self.controller.first_sample(stamp)
                    actuator.deliver(i, first, plan, sensor)
                    delivered = True
                else:
                    self.stale_plans += 1
        if not delivered and i >= actuator.next_switch:
            actuator.advance(i, sensor)
        if i >= sensor.deadline:
            sensor.expire()
        self._u_mpc_now = actuator.u_mpc
        # One comparison per step in ``step``: the earliest of everything that can happen.
        self._next_event = min(
            self.state_link.next_arrival,
            self.plan_link.next_arrival,
            actuator.next_switch,
            sensor.deadline,
        )

    def finish(self, samples: int) -> None:
        """After the loop: move the per-step records into the trace's arrays, and measure
        the one-period residual over every sampling period whose u_MPC was held constant."""
        if self.fast:
            self._tum[: len(self._um_list), 0] = self._um_list
            if self.ism is not None:
                self._tui[: len(self._ui_list), 0] = self._ui_list
                self._ts[: len(self._s_list), 0] = self._s_list
        self._measure_residual(samples)
        s, tr = self.sensor, self.trace
        if isinstance(s, SmartSensor2):
            tr["x_nom"][:samples, 0] = s.nom1[:samples]
            tr["x_nom"][:samples, 1] = s.nom2[:samples]
        else:
            tr["x_nom"][:samples] = s.nominal[:samples]
        tr["trigger_error"][:samples] = np.sqrt(s.error_sq[:samples])
        tr["threshold"][:samples] = np.sqrt(s.threshold_sq[:samples])
        source = tr["mpc_source"]
        for step, value in self.actuator.events:
            source[step:] = value

    def _measure_residual(self, samples: int) -> None:
        d = self.supervisor.mpc.design
        every, tr = self.schedule.mpc_every, self.trace
        x, u = tr.get("x_meas", tr["x"]), tr["u_mpc"]  # the measured state, as the monitors
        for start in range(0, samples - every, every):
            held = u[start : start + every]
            if np.any(held != held[0]):  # a plan arrived inside the period: not one hold
                continue
            gap = x[start + every] - (d.A_d @ x[start] + d.B_d @ held[0])
            if d.box:
                self.monitor.observe_box(gap, d.gamma)
            else:
                self.monitor.observe(float(np.sqrt(gap @ gap)), d.gamma)

    def counters(self) -> dict:
        dt = self.schedule.dt
        return {
            "n_up": self.n_up,
            **self.supervisor.counters(),
            **self.monitor.counters(),
            **self.state_link.counters(),
            **self.plan_link.counters(),
            "stale_plans": self.stale_plans,
            "sensor_timeouts": self.sensor.timeouts,
            "sensor_suppressed": self.sensor.suppressed,
            "sensor_refreshes": self.sensor.refreshes,
            "aux_law_evaluations": self.actuator.aux_evaluations,
            "update_times": [round(i * dt, 9) for i in self.update_steps],
        }

    def design_metrics(self) -> dict:
        return design_metrics_with_guarantee(self)

    @property
    def solve_us(self) -> list[float]:
        return self.supervisor.solve_us


@SCHEMES.add("event_triggered", sections={"trigger": TriggerConfig, "network": NetworkConfig})
def build_event_triggered(config: Config, parts: Parts) -> EventTriggeredController:
    """Sec. 6 from the ``[trigger]`` and ``[network]`` sections.

    Their periods are checked against the physics step first, then the MPC and the ISM are
    built (the slow part), so bad input fails fast.
    """
    schedule = parts.schedule
    trig, net, dt = config.trigger, config.network, schedule.dt
    check_every = 1
    if trig.check_period:
        check_every = ratio("trigger.check_period", trig.check_period, dt, "physics step")
    bounds = {}
    for link in ("state", "plan"):
        low = delay_steps(f"network.{link}_delay", getattr(net, f"{link}_delay"), dt)
        high = low
        if net.delay == "uniform":
            high = delay_steps(f"network.{link}_delay_max", getattr(net, f"{link}_delay_max"), dt)
        elif getattr(net, f"{link}_delay_max"):
            raise ConfigError(
                f"network.{link}_delay_max applies to network.delay = 'uniform' only, not "
                f"'{net.delay}'"
            )
        bounds[link] = (low, high)
    mpc, ism = mpc_and_ism(config, parts, aux_steps=AUX_PERIODS)
    links = [
        # Each link's own stream: switching the network on leaves the plant's draws alone.
        Channel(link, *bounds[link], getattr(net, f"{link}_loss"),
                np.random.default_rng([config.sim.seed, 1, k]))
        for k, link in enumerate(("state", "plan"))
    ]  # fmt: skip
    d = mpc.design
    n, m = d.B_d.shape
    sensor_cls = SmartSensor2 if (n, m) == (2, 1) else SmartSensor
    sensor = sensor_cls(
        d.A_c, d.B_c, dt, trig.eps1, trig.eps2, check_every,
        0 if trig.enabled else schedule.mpc_every, bounds["state"][1] + bounds["plan"][1],
    )  # fmt: skip
    if trig.enabled and d.terminal == "none":
        # No terminal set: the auxiliary law after the horizon has no guarantee (a tracking
        # MPC), so the sensor transmits before the plan runs out: a new plan then reaches the
        # actuator before its first sampling instant passes the old plan's last element.
        round_trip = bounds["state"][1] + bounds["plan"][1]
        sensor.refresh_every = max(1, (d.horizon - 2) * schedule.mpc_every - round_trip)
    controller = EventTriggeredController(
        mpc, ism, schedule, sensor, links[0], links[1], parts.u_bounds, trig.nominal_input,
        parts,
    )  # fmt: skip
    return attach_guarantee(controller, config, parts)
