"""The hierarchical controller of Sec. 3-4: periodic MPC on top, ISM below, u = u_MPC + u_ISM (9).

The controller is stepped once per physics step and decides from the step count what runs:
the MPC every ``mpc_every`` steps, the ISM every ``ism_every`` steps. It also carries the
nominal trajectory the ISM is meant to enforce (the nominal model (2) driven by u_MPC from
x(t0)), recorded as ``x_nom``.
"""

from __future__ import annotations

import warnings

import numpy as np

from mpcism_mj.errors import SolverError
from mpcism_mj.ism import ContinuousISM
from mpcism_mj.mpc import LinearMPC
from mpcism_mj.nominal import zoh
from mpcism_mj.rates import Schedule


class MPCSupervisor:
    """Calls the MPC and falls back when it fails: the previous plan shifted, then -K x.

    Counts solves, fallbacks (by reason) and solve times; warns once per run.
    """

    def __init__(self, mpc: LinearMPC) -> None:
        self.mpc = mpc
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
        if self._plan is not None and self._age < d.horizon:
            shifted = self._plan[self._age :]
            return np.vstack([shifted, np.repeat(shifted[-1:], self._age, axis=0)])
        u_aux = np.clip(-d.K @ x, -d.u_bar, d.u_bar)
        return np.repeat(u_aux[None, :], d.horizon, axis=0)


class HierarchicalController:
    """Periodic MPC (28) + continuous-time ISM (10)-(13), stepped per physics step."""

    def __init__(
        self, mpc: LinearMPC, ism: ContinuousISM | None, schedule: Schedule, n: int
    ) -> None:
        self.supervisor = MPCSupervisor(mpc)
        self.ism = ism
        self.schedule = schedule
        d = mpc.design
        self._A_dt, self._B_dt = zoh(d.A_c, d.B_c, schedule.dt)
        self.x_nom = np.zeros(n)
        self.u_mpc = 0.0
        self.u_ism = 0.0
        self.sigma = 0.0
        self.update = 0
        self.n_up = 0

    def reset(self, x0: np.ndarray) -> None:
        self.x_nom[:] = x0
        if self.ism is not None:
            self.ism.reset(x0)

    def step(self, i: int, x: np.ndarray) -> None:
        """Run what is due at physics step i for the measured x (n,)."""
        if i:
            self.x_nom[:] = self._A_dt @ self.x_nom + self._B_dt[:, 0] * self.u_mpc
        self.update = 0
        if i % self.schedule.mpc_every == 0:
            self.update = 1
            self.n_up += 1
            self.u_mpc = float(self.supervisor.plan(x)[0, 0])
        if self.ism is not None and i % self.schedule.ism_every == 0:
            self.u_ism = self.ism.update(x, self.u_mpc)
            self.sigma = self.ism.sigma
