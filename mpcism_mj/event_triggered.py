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

Only two-state plants (one slide joint: position, velocity), the paper's example: the
per-step sensor arithmetic is written out in Python floats to keep the hot loop cheap.
"""

from __future__ import annotations

from collections.abc import Callable

import numpy as np

from mpcism_mj.config import Config
from mpcism_mj.controller import Controller, MPCSupervisor
from mpcism_mj.errors import ConfigError
from mpcism_mj.ism import ContinuousISM
from mpcism_mj.mpc import LinearMPC
from mpcism_mj.network import NEVER, Channel, delay_steps
from mpcism_mj.nominal import zoh
from mpcism_mj.rates import Schedule, ratio

AUX = -1  # ``mpc_source`` value while the auxiliary law acts (plan elements are 0..N-1)


class SmartSensor:
    """Nominal copies and the triggering condition (29), for a 2-state nominal model.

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
        if A_c.shape != (2, 2):
            raise ConfigError(
                f"scheme 'event_triggered' needs a 2-state plant (one slide joint), "
                f"got {A_c.shape[0]} states"
            )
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
        self.u = 0.0
        self.error_sq = [0.0] * n_rows
        self.threshold_sq = [0.0] * n_rows
        self.nom1 = [0.0] * n_rows
        self.nom2 = [0.0] * n_rows

    def check(self, i: int, x1: float, x2: float) -> bool:
        """Step i with measured x = (x1, x2): True when x must be transmitted now.

        First advances the copies from step i - 1 under the input ``u`` held over it.
        """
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
        if due and self.pending >= 0:
            self.suppressed += 1
            due = False
        if due:
            self.p1, self.p2 = h1, h2 = x1, x2
            self.pending = i
            self.deadline = i + self.round_trip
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


class ModelBasedController:
    """The asynchronous MPC (Sec. 6.2): one FHOCP per received state, the whole plan out."""

    def __init__(self, supervisor: MPCSupervisor, mpc_every: int, dt: float) -> None:
        self.supervisor = supervisor
        self.mpc_every = mpc_every
        self.dt = dt

    def first_sample(self, stamp: int) -> int:
        """t_kj: the first sampling instant strictly after the step ``stamp``, in steps."""
        return (stamp // self.mpc_every + 1) * self.mpc_every

    def on_state(self, stamp: int, x: tuple[float, float]) -> tuple[float, ...]:
        """The plan (u_0..u_{N-1}) [N] for x(t_j) (n,), t_j = step ``stamp``."""
        first_period = (self.first_sample(stamp) - stamp) * self.dt
        plan = self.supervisor.plan(np.array(x), first_period)
        return tuple(plan[:, 0].tolist())


class SmartActuator:
    """Plays the plan as SPEC 4.4 decides, then the auxiliary law u = -K x_hat(t_k) (33).

    K (1, 2); u_bar = u_bar_MPC [N]; N = horizon; ``mpc_every`` = T in physics steps.
    ``u_mpc`` is what it applies now; ``next_switch`` the step of its next change.
    ``events`` lists (step, source) at every change, source = element index or ``AUX``.
    """

    def __init__(self, K: np.ndarray, u_bar: float, horizon: int, mpc_every: int) -> None:
        self.k1, self.k2 = (float(v) for v in K[0])
        self.u_bar = u_bar
        self.horizon = horizon
        self.mpc_every = mpc_every
        self.plan: tuple[float, ...] = ()
        self.first = 0  # t_kj of the current plan [steps]
        self.element = AUX
        self.u_mpc = 0.0
        self.next_switch = NEVER
        self.aux_evaluations = 0
        self.events: list[tuple[int, int]] = []

    def _aux(self, i: int, c1: float, c2: float) -> None:
        u = -(self.k1 * c1 + self.k2 * c2)
        self.u_mpc = self.u_bar if u > self.u_bar else (-self.u_bar if u < -self.u_bar else u)
        self.element = AUX
        self.next_switch = (i // self.mpc_every + 1) * self.mpc_every
        self.aux_evaluations += 1
        self.events.append((i, AUX))

    def start(self, c1: float, c2: float) -> None:
        """No plan yet: the auxiliary law on the copy x_hat(0)."""
        self.plan, self.events, self.aux_evaluations = (), [], 0
        self._aux(0, c1, c2)

    def deliver(self, i: int, first: int, plan: tuple[float, ...], c1: float, c2: float) -> None:
        """A plan whose first sampling instant is step ``first`` arrives at step i."""
        self.plan, self.first = plan, first
        m = 0 if i < first else 1 + (i - first) // self.mpc_every
        if m >= self.horizon:
            self._aux(i, c1, c2)
            return
        self.element = m
        self.u_mpc = plan[m]
        self.next_switch = first + m * self.mpc_every
        self.events.append((i, m))

    def advance(self, i: int, c1: float, c2: float) -> None:
        """Step i is ``next_switch``: the next plan element, or the auxiliary law."""
        m = self.element + 1 if self.element != AUX else self.horizon
        if m >= self.horizon:
            self._aux(i, c1, c2)
            return
        self.element = m
        self.u_mpc = self.plan[m]
        self.next_switch = i + self.mpc_every
        self.events.append((i, m))


class EventTriggeredController(Controller):
    """Smart sensor + network + model-based controller + smart actuator + ISM (Sec. 6).

    Follows the controller protocol of ``mpcism_mj.loop``. Trace arrays it owns:
    ``x_nom`` (the sensor's copy that (29) is checked against), ``trigger_error`` |e|,
    ``threshold`` max(eps1 |x|, eps2), ``mpc_source`` (plan element 0..N-1 or -1 for the
    auxiliary law), all filled from the per-step records in ``finish``.
    """

    def __init__(
        self,
        mpc: LinearMPC,
        ism: ContinuousISM | None,
        schedule: Schedule,
        sensor: SmartSensor,
        state_link: Channel,
        plan_link: Channel,
        u_max: float,
        nominal_input: str,
    ) -> None:
        d = mpc.design
        self.supervisor = MPCSupervisor(mpc, shift_plans=False)  # calls are asynchronous
        self.ism = ism
        self.schedule = schedule
        self.sensor = sensor
        self.controller = ModelBasedController(self.supervisor, schedule.mpc_every, schedule.dt)
        self.actuator = SmartActuator(d.K, d.u_bar, d.horizon, schedule.mpc_every)
        self.state_link = state_link
        self.plan_link = plan_link
        self.u_max = u_max
        self.drive_total = nominal_input == "total"
        self.stale_plans = 0
        self.update_steps: list[int] = []
        self._trace: dict[str, np.ndarray] = {}
        self._ism_every = schedule.ism_every
        self._next_event = 0

    def reset(self, x0: np.ndarray, trace: dict[str, np.ndarray]) -> None:
        """Start from x0 (n,); adds this scheme's arrays to the preallocated ``trace``."""
        n_rows = len(trace["t"])
        for key in ("trigger_error", "threshold"):
            trace[key] = np.zeros(n_rows)
        trace["mpc_source"] = np.zeros(n_rows, dtype=np.int8)
        self._trace = trace
        self.sensor.reset(x0, n_rows)
        self.actuator.start(self.sensor.c1, self.sensor.c2)
        self.u_mpc, self.u_ism, self.sigma = self.actuator.u_mpc, 0.0, 0.0
        self.n_up, self.stale_plans, self.update_steps = 0, 0, []
        self._next_event = 0
        if self.ism is not None:
            self.ism.reset(x0)

    def step(self, i: int, x: np.ndarray) -> None:
        """Run what is due at physics step i for the measured x (2,)."""
        sensor = self.sensor
        x1, x2 = x.tolist()
        if sensor.check(i, x1, x2):
            self.update = 1
            self.n_up += 1
            self.update_steps.append(i)
            self.state_link.send(i, (i, (x1, x2)))
            self._next_event = i
        else:
            self.update = 0
        if i >= self._next_event:
            self._events(i)
        u_mpc = self.u_mpc
        if self.ism is not None and i % self._ism_every == 0:
            self.u_ism = self.ism.update(x, u_mpc)
            self.sigma = self.ism.sigma
        if self.drive_total:
            u = u_mpc + self.u_ism
            sensor.u = self.u_max if u > self.u_max else (-self.u_max if u < -self.u_max else u)
        else:
            sensor.u = u_mpc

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
                    actuator.deliver(i, first, plan, sensor.c1, sensor.c2)
                    delivered = True
                else:
                    self.stale_plans += 1
        if not delivered and i >= actuator.next_switch:
            actuator.advance(i, sensor.c1, sensor.c2)
        if i >= sensor.deadline:
            sensor.expire()
        self.u_mpc = actuator.u_mpc
        # One comparison per step in ``step``: the earliest of everything that can happen.
        self._next_event = min(
            self.state_link.next_arrival,
            self.plan_link.next_arrival,
            actuator.next_switch,
            sensor.deadline,
        )

    def finish(self, samples: int) -> None:
        """After the loop: move the per-step records into the trace's arrays."""
        s, tr = self.sensor, self._trace
        tr["x_nom"][:samples, 0] = s.nom1[:samples]
        tr["x_nom"][:samples, 1] = s.nom2[:samples]
        tr["trigger_error"][:samples] = np.sqrt(s.error_sq[:samples])
        tr["threshold"][:samples] = np.sqrt(s.threshold_sq[:samples])
        source = tr["mpc_source"]
        for step, value in self.actuator.events:
            source[step:] = value

    def counters(self) -> dict:
        dt = self.schedule.dt
        return {
            "n_up": self.n_up,
            **self.supervisor.counters(),
            **self.state_link.counters(),
            **self.plan_link.counters(),
            "stale_plans": self.stale_plans,
            "sensor_timeouts": self.sensor.timeouts,
            "sensor_suppressed": self.sensor.suppressed,
            "aux_law_evaluations": self.actuator.aux_evaluations,
            "update_times": [round(i * dt, 9) for i in self.update_steps],
        }


def build_event_triggered(
    config: Config,
    schedule: Schedule,
    make_mpc: Callable[[], tuple[LinearMPC, ContinuousISM | None]],
) -> EventTriggeredController:
    """The scheme from the ``[trigger]`` and ``[network]`` sections.

    Their periods are checked against the physics step first, then ``make_mpc`` builds the
    MPC and the ISM (the slow part), so bad input fails fast.
    """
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
        bounds[link] = (low, high)
    mpc, ism = make_mpc()
    links = [
        # Each link's own stream: switching the network on leaves the plant's draws alone.
        Channel(link, *bounds[link], getattr(net, f"{link}_loss"),
                np.random.default_rng([config.sim.seed, 1, k]))
        for k, link in enumerate(("state", "plan"))
    ]  # fmt: skip
    sensor = SmartSensor(
        mpc.design.A_c, mpc.design.B_c, dt, trig.eps1, trig.eps2, check_every,
        0 if trig.enabled else schedule.mpc_every, bounds["state"][1] + bounds["plan"][1],
    )  # fmt: skip
    return EventTriggeredController(
        mpc, ism, schedule, sensor, links[0], links[1], config.constraints.u_max,
        trig.nominal_input,
    )  # fmt: skip
