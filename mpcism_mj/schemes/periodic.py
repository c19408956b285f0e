"""The hierarchical controller of Sec. 3-4: periodic MPC on top, ISM below, u = u_MPC + u_ISM (9).

Stepped once per physics step: the MPC runs every ``mpc_every`` steps, the ISM every
``ism_every`` steps. Trace fields it writes: ``u_mpc`` (rows, m) held over each MPC period,
``u_ism`` and ``sigma`` (rows, m) when the ISM is on, ``update`` (1 at an MPC instant) and
``x_nom``, the nominal trajectory the ISM enforces: the nominal model (2) driven by u_MPC
from x(t0) (never reset in the nominal design; see below). ``monitor`` compares, at each
MPC instant, the measured state with the one-period nominal prediction from the previous
instant (the residual the
tightening's gamma is meant to bound). With the robust design's realignment (phi <- G x at
every MPC instant) ``x_nom`` restarts from the measured x there as well: the nominal the
ISM enforces over each period.
"""

from __future__ import annotations

import numpy as np

from mpcism_mj.control.base import (
    Controller,
    MPCSupervisor,
    NominalPropagator,
)
from mpcism_mj.control.ism import ContinuousISM
from mpcism_mj.control.monitor import PeriodMonitor
from mpcism_mj.control.mpc import LinearMPC
from mpcism_mj.rates import Schedule
from mpcism_mj.registry import SCHEMES
from mpcism_mj.schemes.common import (
    Parts,
    attach_guarantee,
    band_metrics,
    design_metrics_with_guarantee,
    mpc_and_ism,
    reference_window,
    warn_if_not_dominating,
)


class HierarchicalController(Controller):
    """Periodic MPC (28) + continuous-time ISM (10)-(13), stepped per physics step."""

    def __init__(
        self,
        mpc: LinearMPC,
        ism: ContinuousISM | None,
        schedule: Schedule,
        n: int,
        parts: Parts | None = None,
    ) -> None:
        d = mpc.design
        self.m = d.B_d.shape[1]
        self.supervisor = MPCSupervisor(mpc)
        self.ism = ism
        self.schedule = schedule
        self.parts = parts
        self.nominal = NominalPropagator(d.A_c, d.B_c, schedule.dt, schedule.mpc_every)
        self.monitor = PeriodMonitor()
        self.n_up = 0
        self.u_mpc = np.zeros(self.m)
        self._u = np.zeros(self.m)
        self._x_nom = np.zeros(n)
        self._x_pred = np.zeros(n)  # nominal x(t_{k+1}) predicted at t_k
        self._scalar = self.m == 1
        self._decoupled = ism is not None and ism.decoupled  # more inputs, in floats
        self._u_mpc_list = [0.0] * self.m
        self._channels = range(self.m)
        self.guarantee = None  # the robust design's residual bound and its parts
        self.realign = False  # phi <- G x at every MPC instant (the robust design)

    def reset(self, x0: np.ndarray, trace: dict[str, np.ndarray]) -> None:
        """Start from x0 (n,); adds this scheme's fields to the preallocated ``trace``."""
        rows, m = len(trace["t"]), self.m
        trace["u_mpc"] = np.zeros((rows, m))
        trace["x_nom"] = np.zeros_like(trace["x"])
        trace["update"] = np.zeros(rows, dtype=np.int8)
        if self.ism is not None:
            trace["u_ism"] = np.zeros((rows, m))
            trace["sigma"] = np.zeros((rows, m))
            self.ism.reset(x0)
        self.trace = trace
        if self.guarantee is not None and self.parts is not None:
            warn_if_not_dominating(self.guarantee, self.parts.info.input_names)
        self._x_nom[:] = x0
        self._tui, self._ts = trace.get("u_ism"), trace.get("sigma")
        self._u[:] = 0.0
        self._u_ism0 = self._sigma0 = 0.0
        # Per-step records in floats, moved into the trace by ``finish``: one a step (one
        # input) or m a step, flat (decoupled; floats, not lists, keep the collector idle).
        self._ui_list: list[float] = []
        self._s_list: list[float] = []
        self._ui = self._si = [0.0] * self.m

    def step(self, i: int, x: np.ndarray) -> np.ndarray:
        """Run what is due at physics step i for the measured x (n,); the command u (m,)."""
        sched = self.schedule
        every = sched.mpc_every
        if i % every == 0:
            self._mpc_instant(i, x)
            if self.realign and self.ism is not None:
                self.ism.realign(x)
        ism = self.ism
        if ism is None:
            self._u[:] = self.u_mpc
            return self._u
        if self._scalar:  # floats: the cart's hot path
            if i % sched.ism_every == 0:
                self._u_ism0 = ism.update_float(x, self._u_mpc0)
                self._sigma0 = ism.last_sigma
            self._ui_list.append(self._u_ism0)
            self._s_list.append(self._sigma0)
            self._u[0] = self._u_mpc0 + self._u_ism0
            return self._u
        if self._decoupled:  # floats per channel: the arm's hot path
            if i % sched.ism_every == 0:
                self._ui = ism.update_floats(x, self._u_mpc_list)
                self._si = ism.last_sigmas
            u_ism, u_mpc, u = self._ui, self._u_mpc_list, self._u
            self._ui_list += u_ism
            self._s_list += self._si
            for j in self._channels:  # a range: a third of what a strict zip costs here
                u[j] = u_mpc[j] + u_ism[j]
            return u
        if i % sched.ism_every == 0:
            ism.update(x, self.u_mpc)
        self._tui[i] = ism.u_ism
        self._ts[i] = ism.sigma
        np.add(self.u_mpc, ism.u_ism, out=self._u)
        return self._u

    def finish(self, samples: int) -> None:
        """One input or decoupled channels: move the per-step float records into the trace."""
        if self.ism is not None and self._scalar:
            self._tui[: len(self._ui_list), 0] = self._ui_list
            self._ts[: len(self._s_list), 0] = self._s_list
        elif self._decoupled:
            rows = len(self._ui_list) // self.m
            self._tui[:rows] = np.reshape(self._ui_list, (rows, self.m))
            self._ts[:rows] = np.reshape(self._s_list, (rows, self.m))

    def _mpc_instant(self, i: int, x: np.ndarray) -> None:
        every = self.schedule.mpc_every
        sup = self.supervisor
        d = sup.mpc.design
        if i:
            gap = x - self._x_pred
            if d.box:
                self.monitor.observe_box(gap, d.gamma)
            else:
                self.monitor.observe(float(np.sqrt(gap.dot(gap))), d.gamma)
        self.trace["update"][i] = 1
        self.n_up += 1
        if sup.mpc.tracking:
            sup.mpc.set_reference(
                *reference_window(self.parts, sup.mpc, i * self.schedule.dt, d.period)
            )
        self.u_mpc[:] = sup.plan(x)[0]
        if self._scalar:
            self._u_mpc0 = float(self.u_mpc[0])
            self._x_pred = d.A_d @ x + d.B_d[:, 0] * self._u_mpc0
        else:
            self._u_mpc_list = self.u_mpc.tolist()
            self._x_pred = d.A_d @ x + d.B_d @ self.u_mpc
        if self.realign and self.ism is not None:
            # Sigma restarts from x at this instant: so does the nominal it enforces
            self._x_nom = x.copy()
        block = self.nominal.block(self._x_nom, self.u_mpc, every)
        rows = self.trace["x_nom"][i : i + every]
        rows[:] = block[: len(rows)]
        self.trace["u_mpc"][i : i + every] = self.u_mpc
        self._x_nom = block[every]

    def counters(self) -> dict:
        return {"n_up": self.n_up, **self.supervisor.counters(), **self.monitor.counters()}

    def design_metrics(self) -> dict:
        return design_metrics_with_guarantee(self)

    def run_metrics(self, trace: dict[str, np.ndarray]) -> dict:
        return band_metrics(self, trace)

    @property
    def solve_us(self) -> list[float]:
        return self.supervisor.solve_us


@SCHEMES.add("ism_mpc")
def build_ism_mpc(config, parts: Parts) -> HierarchicalController:
    """Sec. 4: periodic robust MPC + continuous ISM."""
    mpc, ism = mpc_and_ism(config, parts)
    controller = HierarchicalController(mpc, ism, parts.schedule, parts.nominal.n, parts)
    return attach_guarantee(controller, config, parts)
