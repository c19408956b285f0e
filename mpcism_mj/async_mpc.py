"""The asynchronous FHOCP of Sec. 6.2: a first prediction step of any length, one QP build.

An event-triggered state arrives at any physics step t_j, and the FHOCP's first step must
span t_j .. t_kj, the next sampling instant: up to T / dt different lengths. ``LinearMPC``
builds one CasADi Function per distinct first step (about a millisecond each, inside the
loop). ``AsyncLinearMPC`` instead builds, once, a Function whose inputs include the first
step's map (A_0, B_0): the condensing (X = Phi x0 + Gamma U) is done symbolically, so a
solve for a new first step costs one zero-order hold (cached per length) and one QP. A
first step of exactly T goes to the wrapped ``LinearMPC`` unchanged, so the periodic
transmissions of the trigger-off mode solve exactly the periodic scheme's problem.
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from mpcism_mj.errors import SolverError
from mpcism_mj.mpc import LinearMPC, MPCSolution, _solver_options
from mpcism_mj.nominal import zoh


class AsyncLinearMPC:
    """``LinearMPC.solve(x0, first_period)`` with the first-step map as a QP parameter.

    Same problem, constraints, solver and ``SolverError`` contract as ``LinearMPC``.
    """

    def __init__(self, mpc: LinearMPC) -> None:
        self.periodic = mpc
        self.design = d = mpc.design
        self.solver_name = mpc.solver_name
        n, m, N = mpc.n, mpc.m, d.horizon
        self.n, self.m = n, m
        x0 = ca.MX.sym("x0", n)
        A0 = ca.MX.sym("A0", n, n)
        B0 = ca.MX.sym("B0", n, m)
        warm = ca.MX.sym("warm", N * m)
        Ad, Bd = ca.DM(d.A_d), ca.DM(d.B_d)
        phi_rows, gamma_rows = [], []
        x_map, u_map = A0, ca.horzcat(B0, ca.DM.zeros(n, (N - 1) * m))
        for k in range(N):
            if k:
                x_map = ca.mtimes(Ad, x_map)
                u_map = ca.mtimes(Ad, u_map)
                u_map[:, k * m : (k + 1) * m] += Bd
            phi_rows.append(x_map)
            gamma_rows.append(u_map)
        Phi, Gamma = ca.vertcat(*phi_rows), ca.vertcat(*gamma_rows)
        q_bar, r_bar = ca.DM(mpc._q_bar), ca.DM(mpc._r_bar)
        H = 2.0 * (ca.mtimes([Gamma.T, q_bar, Gamma]) + r_bar)
        g = 2.0 * ca.mtimes([Gamma.T, q_bar, Phi, x0])
        Hf = ca.DM(d.terminal_H)
        A = ca.vertcat(Gamma, ca.mtimes(Hf, Gamma[-n:, :]))
        free = ca.mtimes(Phi, x0)
        x_lim = ca.DM(mpc._x_lim)
        upper = ca.vertcat(x_lim - free, ca.DM(d.terminal_h) - ca.mtimes(Hf, free[-n:]))
        lower = ca.vertcat(-x_lim - free, ca.DM.ones(d.terminal_h.size) * -ca.inf)
        n_con = N * n + d.terminal_H.shape[0]
        qp = ca.conic(
            "fhocp_async",
            mpc.solver_name,
            {"h": ca.Sparsity.dense(N * m, N * m), "a": ca.Sparsity.dense(n_con, N * m)},
            _solver_options(mpc.solver_name),
        )
        bound = ca.DM.ones(N * m) * d.u_bar
        res = qp(h=H, g=g, a=A, lba=lower, uba=upper, lbx=-bound, ubx=bound, x0=warm)
        U = res["x"]
        slack = ca.vertcat(ca.mtimes(A, U) - upper, lower - ca.mtimes(A, U))
        states = ca.mtimes(Phi, x0) + ca.mtimes(Gamma, U)
        self._function = ca.Function(
            "fhocp_async_step", [x0, A0, B0, warm], [U, ca.mmax(slack), states]
        )
        self._maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._warm = np.zeros(N * m)
        self._function(np.zeros(n), d.A_d, d.B_d, self._warm)  # allocate before the loop

    def solve(self, x0: np.ndarray, first_period: float | None = None) -> MPCSolution:
        """Solve the FHOCP from x0 (n,) with the first step spanning ``first_period`` [s]
        (default T). Raises SolverError when the solver fails or the problem is infeasible.
        """
        d = self.design
        if first_period is None or abs(first_period - d.period) < 1e-12:
            return self.periodic.solve(x0)
        key = round(first_period * 1e12)
        if key not in self._maps:
            self._maps[key] = zoh(d.A_c, d.B_c, first_period)
        A0, B0 = self._maps[key]
        start = time.perf_counter()
        try:
            U_dm, violation, states_dm = self._function(x0, A0, B0, self._warm)
        except RuntimeError as exc:  # some backends (qpOASES) raise instead of flagging
            raise SolverError(f"{self.solver_name}: {str(exc).splitlines()[-1]}") from None
        solve_us = (time.perf_counter() - start) * 1e6
        stats = self._function.stats()
        U = np.asarray(U_dm).ravel()
        if not stats.get("success", False) or not np.all(np.isfinite(U)):
            raise SolverError(f"{self.solver_name}: {stats.get('return_status', 'failed')}")
        if float(violation) > 1e-6:
            raise SolverError(
                f"{self.solver_name}: infeasible (constraint excess {float(violation):.2e})"
            )
        m = self.m
        self._warm = np.concatenate([U[m:], U[-m:]])
        X = np.vstack([x0, np.asarray(states_dm).reshape(d.horizon, self.n)])
        cost = sum(X[k] @ d.Q @ X[k] for k in range(d.horizon)) + X[-1] @ d.P @ X[-1]
        cost += U @ self.periodic._r_bar @ U
        return MPCSolution(plan=U.reshape(d.horizon, m), cost=float(cost), solve_us=solve_us,
                           predicted=X)  # fmt: skip
