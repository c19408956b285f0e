"""The hierarchical controller of Sec. 3-4: periodic MPC on top, ISM below, u = u_MPC + u_ISM (9).

A controller is stepped once per physics step (``step(i, x)``) and decides from the step
count what runs: the MPC every ``mpc_every`` steps, the ISM every ``ism_every`` steps. After
a step it exposes ``u_mpc``, ``u_ism`` [N], ``sigma`` and ``update`` (1 when a state reached
the MPC at this step); it writes the trace fields it owns (``x_nom``) itself, a hold
interval at a time, and reports its own counters through ``counters()``.
"""

from __future__ import annotations

import warnings

import numpy as np

from mpcism_mj.errors import SolverError
from mpcism_mj.ism import ContinuousISM
from mpcism_mj.monitor import PeriodMonitor
from mpcism_mj.mpc import LinearMPC
from mpcism_mj.nominal import zoh
from mpcism_mj.rates import Schedule


class Controller:
    """The controller protocol of ``mpcism_mj.loop``, with the outputs' initial values.

    A controller implements ``reset(x0, trace)``, ``step(i, x)`` and ``counters()`` and has
    a ``supervisor`` (``MPCSupervisor``); after each ``step`` the loop reads the outputs
    below: u_MPC and u_ISM [N], the sliding variable, and ``update`` (1 when a state
    reached the MPC at this step); ``n_up`` counts those updates.
    """

    u_mpc: float = 0.0
    u_ism: float = 0.0
    sigma: float = 0.0
    update: int = 0
    n_up: int = 0


class MPCSupervisor:
    """Calls the MPC and falls back when it fails: the previous plan shifted, then -K x.

    The shift is one period per failed call, which is right only when calls are one MPC
    period apart; ``shift_plans = False`` (the asynchronous MPC, called at trigger times)
    falls back to the auxiliary law -K x at once. Counts solves, fallbacks (by reason) and
    solve times; warns once per run.
    """

    def __init__(self, mpc: LinearMPC, shift_plans: bool = True) -> None:
        self.mpc = mpc
        self.shift_plans = shift_plans
        self.n_solves = 0
        self.fallbacks = 0
        self.fallback_reasons: dict[str, int] = {}
        self.solve_us: list[float] = []
        self._plan: np.ndarray | None = None
        self._age = 0

    def plan(self, x: np.ndarray, first_period: float | None = None) -> np.ndarray:
        """A plan (N, m) for the state x (n,): the FHOCP's, or the fallback's."""
        self.n_solves += 1
        try:
            solution = self.mpc.solve(x, first_period)
        except SolverError as exc:
            return self._fallback(x, str(exc))
        self.solve_us.append(solution.solve_us)
        self._plan, self._age = solution.plan, 0
        return solution.plan

    def _fallback(self, x: np.ndarray, reason: str) -> np.ndarray:
        if self.fallbacks == 0:
            warnings.warn(
                f"MPC solve failed ({reason}); falling back", RuntimeWarning, stacklevel=3
            )
        self.fallbacks += 1
        self.fallback_reasons[reason] = self.fallback_reasons.get(reason, 0) + 1
        d = self.mpc.design
        self._age += 1
        if self.shift_plans and self._plan is not None and self._age < d.horizon:
            shifted = self._plan[self._age :]
            return np.vstack([shifted, np.repeat(shifted[-1:], self._age, axis=0)])
        u_aux = np.clip(-d.K @ x, -d.u_bar, d.u_bar)
        return np.repeat(u_aux[None, :], d.horizon, axis=0)

    def counters(self) -> dict:
        return {
            "n_mpc_solves": self.n_solves,
            "mpc_fallbacks": self.fallbacks,
            "mpc_fallback_reasons": dict(self.fallback_reasons),
        }


class NominalPropagator:
    """The nominal model (2) under a held input, over up to ``max_steps`` physics steps.

    x(j) = A_dt^j x_start + (sum_{l<j} A_dt^l) B_dt u for j = 0..max_steps, precomputed so
    that a whole hold interval costs one vectorised product instead of one per step.
    """

    def __init__(self, A_c: np.ndarray, B_c: np.ndarray, dt: float, max_steps: int) -> None:
        A_dt, B_dt = zoh(A_c, B_c, dt)
        n = A_c.shape[0]
        self.powers = np.empty((max_steps + 1, n, n))
        self.inputs = np.empty((max_steps + 1, n))
        self.powers[0], self.inputs[0] = np.eye(n), 0.0
        for j in range(1, max_steps + 1):
            self.powers[j] = A_dt @ self.powers[j - 1]
            self.inputs[j] = A_dt @ self.inputs[j - 1] + B_dt[:, 0]

    def block(self, x_start: np.ndarray, u: float, steps: int) -> np.ndarray:
        """States x(0..steps) (steps + 1, n) from x_start (n,) under the held input u."""
        return self.powers[: steps + 1] @ x_start + self.inputs[: steps + 1] * u


class HierarchicalController(Controller):
    """Periodic MPC (28) + continuous-time ISM (10)-(13), stepped per physics step.

    ``x_nom`` is the nominal trajectory the ISM enforces: the nominal model (2) driven by
    u_MPC from x(t0), never reset. ``monitor`` compares, at each MPC instant, the measured
    state with the one-period nominal prediction from the previous instant (the residual
    the tightening's gamma is meant to bound).
    """

    def __init__(
        self, mpc: LinearMPC, ism: ContinuousISM | None, schedule: Schedule, n: int
    ) -> None:
        self.supervisor = MPCSupervisor(mpc)
        self.ism = ism
        self.schedule = schedule
        self.nominal = NominalPropagator(
            mpc.design.A_c, mpc.design.B_c, schedule.dt, schedule.mpc_every
        )
        self._x_nom = np.zeros(n)
        self._trace_nom: np.ndarray | None = None
        self.monitor = PeriodMonitor()
        self._x_pred = np.zeros(n)  # nominal x(t_{k+1}) predicted at t_k

    def reset(self, x0: np.ndarray, trace: dict[str, np.ndarray]) -> None:
        """Start from x0 (n,); ``trace`` holds the run's preallocated per-sample arrays."""
        self._x_nom[:] = x0
        self._trace_nom = trace["x_nom"]
        if self.ism is not None:
            self.ism.reset(x0)

    def step(self, i: int, x: np.ndarray) -> None:
        """Run what is due at physics step i for the measured x (n,)."""
        every = self.schedule.mpc_every
        if i % every == 0:
            d = self.supervisor.mpc.design
            if i:
                gap = x - self._x_pred
                self.monitor.observe(float(np.sqrt(gap.dot(gap))), d.gamma)
            self.update = 1
            self.n_up += 1
            self.u_mpc = float(self.supervisor.plan(x)[0, 0])
            self._x_pred = d.A_d @ x + d.B_d[:, 0] * self.u_mpc
            block = self.nominal.block(self._x_nom, self.u_mpc, every)
            rows = self._trace_nom[i : i + every]
            rows[:] = block[: len(rows)]
            self._x_nom = block[every]
        else:
            self.update = 0
        if self.ism is not None and i % self.schedule.ism_every == 0:
            self.u_ism = self.ism.update(x, self.u_mpc)
            self.sigma = self.ism.sigma

    def counters(self) -> dict:
        return {"n_up": self.n_up, **self.supervisor.counters(), **self.monitor.counters()}
