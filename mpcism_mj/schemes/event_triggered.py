"""Model-based event-triggered MPC/ISM over a network: Sec. 6 of the paper.

Blocks (the paper's Fig. 2), all stepped once per physics step by ``EventTriggeredController``
(``docs/event_triggered.md`` gives the decisions in full):

* ``SmartSensor`` (plant side, ``schemes/smart_sensor.py``): a copy x_hat of the nominal
  model (2), checked against the measured x with the triggering condition (29)
  |x_hat - x| <= max(eps1 |x|, eps2) every check period (Euclidean norms). When it is
  violated the sensor transmits x over the state link. Trigger off: it transmits at every
  MPC instant t_k = k T. It always transmits at t = 0 (n_up counts it).
* ``ModelBasedController`` (across the network, here): on each received state x(t_j) it
  solves the asynchronous FHOCP, whose first prediction step spans t_j .. t_kj, t_kj the
  first sampling instant strictly after t_j, and sends the whole plan u_0..u_{N-1} over the
  plan link, time-stamped with t_j. Solving takes no simulated time.
* ``SmartActuator`` (plant side, ``schemes/smart_actuator.py``): plays u_0 on [t_j, t_kj),
  u_m on [t_kj + (m-1) T, t_kj + m T) for m = 1..N-1, then the auxiliary law
  u = -K x_hat(t_k), clipped to u_bar_MPC, evaluated on its nominal copy at each sampling
  instant t_k and held over the period, until the next plan arrives. A plan that arrives
  late (network delay) is entered at the element that covers the arrival step; if its
  horizon is already over, the auxiliary law is evaluated at once and held to the next
  sampling instant. Before the first plan arrives the actuator runs the auxiliary law from
  x_hat(0) = x(0) (the paper's x(0) = x_hat(0), known a priori).
* The network's two links (``schemes/network.py``), each delaying and losing packets.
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

Any number of states and inputs. Each block chooses its arithmetic once, at construction:
for the paper's example (two states, one input: the hot path of Table 1) the sensor's
copies, the actuator's auxiliary law and the combination of u_MPC and u_ISM here run in
Python floats (``_FloatInputs``), bit for bit the same law as the general NumPy kernels
(``_ArrayInputs``), which any other size takes.
"""

from __future__ import annotations

import numpy as np

from mpcism_mj.config import Config, NetworkConfig, TriggerConfig
from mpcism_mj.control.base import Controller, MPCSupervisor
from mpcism_mj.control.ism import ContinuousISM
from mpcism_mj.control.monitor import PeriodMonitor
from mpcism_mj.control.mpc import LinearMPC
from mpcism_mj.control.parts import Parts
from mpcism_mj.rates import Schedule, whole_steps
from mpcism_mj.registry import SCHEMES
from mpcism_mj.schemes.common import (
    attach_guarantee,
    band_metrics,
    design_metrics_with_guarantee,
    mpc_and_ism,
    reference_window,
    warn_if_not_dominating,
)
from mpcism_mj.schemes.network import Links, links
from mpcism_mj.schemes.smart_actuator import AUX, SmartActuator
from mpcism_mj.schemes.smart_sensor import SmartSensor

__all__ = [
    "AUX",
    "AUX_PERIODS",
    "EventTriggeredController",
    "ModelBasedController",
    "SmartActuator",
    "SmartSensor",
    "build_event_triggered",
]

# Periods the auxiliary law is guaranteed for without a new plan ((30)): the radii converge
# geometrically (||A_K||_P < 1), so this many periods give their supremum.
AUX_PERIODS = 200


class ModelBasedController:
    """The asynchronous MPC (Sec. 6.2): one FHOCP per received state, the whole plan out."""

    def __init__(
        self, supervisor: MPCSupervisor, mpc_every: int, dt: float, parts: Parts | None = None
    ) -> None:
        self.supervisor = supervisor
        self.mpc_every = mpc_every
        self.dt = dt
        self.parts = parts
        # one input: the plan as a tuple of floats, which the float kernels play
        self._export = _floats if supervisor.mpc.m == 1 else np.copy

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
        return self._export(plan)


def _floats(plan: np.ndarray) -> tuple[float, ...]:
    """A one-input plan (N, 1) as N floats."""
    return tuple(plan[:, 0].tolist())


class _FloatInputs:
    """u = u_MPC + u_ISM for one input in Python floats (the cart's hot path).

    ``ism``: the continuous ISM or None, updated every ``ism_every`` steps; ``u_bounds``
    (1, 2) the true input bounds [input unit] that clip the copies' input when
    ``drive_total``. u_MPC, u_ISM and sigma are kept in lists and moved into the trace's
    (rows, 1) arrays by ``finish``.
    """

    def __init__(
        self, ism: ContinuousISM | None, ism_every: int, u_bounds: np.ndarray, drive_total: bool
    ) -> None:
        self.ism, self.ism_every, self.drive_total = ism, ism_every, drive_total
        self.lo, self.hi = u_bounds.tolist()[0]
        self._u = np.zeros(1)

    def reset(self, trace: dict[str, np.ndarray]) -> None:
        self.trace = trace
        self.u_ism = self.sigma = 0.0
        self.u_mpc_record: list[float] = []
        self.u_ism_record: list[float] = []
        self.sigma_record: list[float] = []

    def step(self, i: int, x: np.ndarray, u_mpc: float, sensor: SmartSensor) -> np.ndarray:
        """The command u (1,) at step i for the measured x (n,); drives the sensor's copies."""
        self.u_mpc_record.append(u_mpc)
        ism = self.ism
        if ism is not None:
            if i % self.ism_every == 0:
                self.u_ism = ism.update_float(x, u_mpc)
                self.sigma = ism.last_sigma
            self.u_ism_record.append(self.u_ism)
            self.sigma_record.append(self.sigma)
        u = u_mpc + self.u_ism
        if self.drive_total:
            sensor.u = self.hi if u > self.hi else (self.lo if u < self.lo else u)
        else:
            sensor.u = u_mpc
        self._u[0] = u
        return self._u

    def finish(self) -> None:
        trace = self.trace
        trace["u_mpc"][: len(self.u_mpc_record), 0] = self.u_mpc_record
        if self.ism is not None:
            trace["u_ism"][: len(self.u_ism_record), 0] = self.u_ism_record
            trace["sigma"][: len(self.sigma_record), 0] = self.sigma_record


class _ArrayInputs:
    """u = u_MPC + u_ISM for m inputs in NumPy, written into the trace at every step.

    As ``_FloatInputs``, with u_bounds (m, 2) and u_MPC a float or (m,).
    """

    def __init__(
        self, ism: ContinuousISM | None, ism_every: int, u_bounds: np.ndarray, drive_total: bool
    ) -> None:
        self.ism, self.ism_every, self.drive_total = ism, ism_every, drive_total
        self.u_bounds = u_bounds
        m = u_bounds.shape[0]
        self.u_mpc, self._u = np.zeros(m), np.zeros(m)

    def reset(self, trace: dict[str, np.ndarray]) -> None:
        self.u_mpc_trace = trace["u_mpc"]
        self.u_ism_trace, self.sigma_trace = trace.get("u_ism"), trace.get("sigma")

    def step(self, i: int, x: np.ndarray, u_mpc, sensor: SmartSensor) -> np.ndarray:
        """The command u (m,) at step i for the measured x (n,); drives the sensor's copies."""
        self.u_mpc[:] = u_mpc
        self.u_mpc_trace[i] = self.u_mpc
        ism = self.ism
        if ism is not None:
            if i % self.ism_every == 0:
                ism.update(x, self.u_mpc)
            self.u_ism_trace[i] = ism.u_ism
            self.sigma_trace[i] = ism.sigma
            np.add(self.u_mpc, ism.u_ism, out=self._u)
        else:
            self._u[:] = self.u_mpc
        drive = self._u if self.drive_total else self.u_mpc
        sensor.set_input(np.clip(drive, self.u_bounds[:, 0], self.u_bounds[:, 1]))
        return self._u

    def finish(self) -> None:
        """Nothing to move: the trace was written at every step."""


class EventTriggeredController(Controller):
    """Smart sensor + network + model-based controller + smart actuator + ISM (Sec. 6).

    ``mpc``: the asynchronous MPC; ``ism``: the continuous ISM or None; ``schedule``: the
    run's rates; ``sensor``: the smart sensor; ``network``: its two links; ``u_bounds``
    (m, 2): the true input bounds [input units]; ``nominal_input``: 'total' or 'mpc' (what
    drives the copies); ``parts``: the run's parts (reference, names), None in unit tests.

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
        sensor: SmartSensor,
        network: Links,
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
        self.controller = ModelBasedController(
            self.supervisor, schedule.mpc_every, schedule.dt, parts=parts
        )
        self.actuator = SmartActuator(d, schedule.mpc_every, parts)
        self.state_link, self.plan_link = network.state, network.plan
        self.u_bounds = np.asarray(u_bounds, dtype=float)
        floats = sensor.kernel.floats and self.actuator.law.floats
        self.inputs = (_FloatInputs if floats else _ArrayInputs)(
            ism, schedule.ism_every, self.u_bounds, nominal_input == "total"
        )
        self.stale_plans = 0
        self.n_up = 0
        self.update_steps: list[int] = []
        self._next_event = 0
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
        self._update_flags = trace["update"]
        self.sensor.reset(x0, n_rows)
        self.actuator.start(self.sensor)
        self.inputs.reset(trace)
        self._u_mpc_now = self.actuator.u_mpc
        self.n_up, self.stale_plans, self.update_steps = 0, 0, []
        self._next_event = 0

    def step(self, i: int, x: np.ndarray) -> np.ndarray:
        """Run what is due at physics step i for the measured x (n,); the command u (m,)."""
        if self.sensor.check(i, x):
            self._update_flags[i] = 1
            self.n_up += 1
            self.update_steps.append(i)
            self.state_link.send(i, (i, x.copy()))
            self._next_event = i
        if i >= self._next_event:
            self._events(i)
        if self.realign and self.ism is not None and i % self._mpc_every == 0:
            self.ism.realign(x)  # every sampling instant: the periods the residual is bounded over
        return self.inputs.step(i, x, self._u_mpc_now, self.sensor)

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
        self.inputs.finish()
        self._measure_residual(samples)
        self.sensor.write_records(self.trace, samples)
        source = self.trace["mpc_source"]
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

    def run_metrics(self, trace: dict[str, np.ndarray]) -> dict:
        return band_metrics(self, trace)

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
    trig, dt = config.trigger, schedule.dt
    check_every = 1
    if trig.check_period:
        check_every = whole_steps("trigger.check_period", trig.check_period, dt, "physics step")
    network = links(config.network, dt, config.sim.seed)
    mpc, ism = mpc_and_ism(config, parts, aux_steps=AUX_PERIODS)
    d = mpc.design
    refresh_every = 0
    if trig.enabled and d.terminal == "none":
        # No terminal set: the auxiliary law after the horizon has no guarantee (a tracking
        # MPC), so the sensor transmits before the plan runs out: a new plan then reaches the
        # actuator before its first sampling instant passes the old plan's last element.
        refresh_every = max(1, (d.horizon - 2) * schedule.mpc_every - network.round_trip)
    sensor = SmartSensor(
        d.A_c,
        d.B_c,
        dt,
        eps1=trig.eps1,
        eps2=trig.eps2,
        check_every=check_every,
        periodic_every=0 if trig.enabled else schedule.mpc_every,
        round_trip=network.round_trip,
        refresh_every=refresh_every,
    )
    controller = EventTriggeredController(
        mpc,
        ism,
        schedule,
        sensor,
        network,
        u_bounds=parts.u_bounds,
        nominal_input=trig.nominal_input,
        parts=parts,
    )
    return attach_guarantee(controller, config, parts)
