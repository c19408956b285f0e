"""Separable FHOCPs (issue 15: the arm of seven joints), and ``make_mpc``, which picks the
solver for a design: one ``LinearMPC``, or one per independent part (``SeparableMPC``).
"""

from __future__ import annotations

import time

import casadi as ca
import numpy as np

from mpcism_mj.control.mpc_design import MPCDesign
from mpcism_mj.control.mpc_solver import LinearMPC, MPCSolution, buffered_function
from mpcism_mj.errors import SolverError
from mpcism_mj.nominal.linear import zoh

SEPARATE_ABOVE = 40  # decision variables N m beyond which a separable FHOCP is split


def blocks(design: MPCDesign) -> list[tuple[np.ndarray, np.ndarray]]:
    """The FHOCP's independent parts: (state indices, input indices) per block, in order of
    their first state. States and inputs are coupled by a non-zero entry of A_d, B_d, Q, R,
    P or of a terminal row; the state and input boxes bound one component each. One block
    when nothing separates."""
    n, m = design.B_d.shape
    parent = list(range(n + m))  # union-find over states 0..n-1 and inputs n..n+m-1

    def find(i: int) -> int:
        while parent[i] != i:
            parent[i] = parent[parent[i]]
            i = parent[i]
        return i

    def join(i: int, j: int) -> None:
        parent[find(i)] = find(j)

    couplings = [(design.A_d, 0, 0), (design.Q, 0, 0), (design.P, 0, 0)]
    couplings += [(design.B_d, 0, n), (design.R, n, n)]
    for M, row_off, col_off in couplings:
        for i, j in zip(*np.nonzero(M), strict=True):
            join(int(i) + row_off, int(j) + col_off)
    for row in design.terminal_H:
        touched = np.flatnonzero(row)
        for j in touched[1:]:
            join(int(touched[0]), int(j))
    groups: dict[int, list[int]] = {}
    for i in range(n + m):
        groups.setdefault(find(i), []).append(i)
    out = []
    for members in groups.values():
        states = np.array([i for i in members if i < n], dtype=int)
        inputs = np.array([i - n for i in members if i >= n], dtype=int)
        if states.size and inputs.size:
            out.append((states, inputs))
        elif states.size or inputs.size:  # a state no input reaches, or an idle input
            return [(np.arange(n), np.arange(m))]
    return sorted(out, key=lambda b: int(b[0][0]))


def sub_design(design: MPCDesign, states: np.ndarray, inputs: np.ndarray) -> MPCDesign:
    """The part of ``design`` on ``states`` (k,) and ``inputs`` (l,) of one block."""
    ix, iu = np.ix_(states, states), np.ix_(states, inputs)
    box = design.box
    rows = np.flatnonzero(np.any(design.terminal_H[:, states] != 0, axis=1))
    return MPCDesign(
        A_d=design.A_d[ix],
        B_d=design.B_d[iu],
        A_c=design.A_c[ix],
        B_c=design.B_c[iu],
        period=design.period,
        Q=design.Q[ix],
        R=design.R[np.ix_(inputs, inputs)],
        P=design.P[ix],
        K=design.K[np.ix_(inputs, states)],
        horizon=design.horizon,
        u_bounds=design.u_bounds[inputs],
        x_bounds=design.x_bounds[states],
        gamma=np.asarray(design.gamma)[states] if box else design.gamma,
        lipschitz=design.lipschitz,
        radii=design.radii[:, states] if box else design.radii,
        terminal_H=design.terminal_H[np.ix_(rows, states)],
        terminal_h=design.terminal_h[rows],
        rho_f=design.rho_f,
        terminal=design.terminal,
        terminal_margin=(
            np.asarray(design.terminal_margin)[states]
            if np.ndim(design.terminal_margin)
            else design.terminal_margin
        ),
        aux_radii=design.aux_radii,
        x_margin=design.x_margin[states] if design.x_margin.size else design.x_margin,
    )


class SeparableMPC:
    """The FHOCP (28) of a separable problem solved as its independent parts.

    The arm's joints behind the inverse dynamics are decoupled double integrators; with Q, R
    block-diagonal per joint and the state and input boxes, the FHOCP is a sum of one
    problem per joint with nothing in common (``blocks``): the same minimiser, found by
    seven QPs of 10 variables instead of one of 70. That matters for the speed only: DAQP
    factorises the Hessian and the constraint rows of a dense QP at every call, O((N m)^3)
    of work for N m = 70 on the seven-joint arm against 7 x 10^3.

    One ``LinearMPC`` per part; at the periodic first step T one CasADi function calls the
    parts' QPs (their ``fixed_function``) in one evaluation, so the per-call overhead of
    Python and CasADi is paid once, not per part. That function gives no solver status: a
    part's solve counts as failed when its plan is not finite or breaks its constraints by
    more than 1e-6 (DAQP, a dual active-set method, is primal infeasible until it
    terminates). Another first step (the asynchronous MPC) solves the parts one by one with
    their own statuses. ``solve`` returns the plans, costs and predictions put together and
    the time of the whole.
    """

    def __init__(
        self,
        design: MPCDesign,
        parts: list[tuple[np.ndarray, np.ndarray]],
        solver: str = "daqp",
        reference: bool = False,
    ) -> None:
        self.design = d = design
        self.solver_name = solver
        self.tracking = reference
        self.n, self.m = n, m = design.B_d.shape
        N = d.horizon
        self.parts = [
            (states, inputs, LinearMPC(sub_design(design, states, inputs), solver, reference))
            for states, inputs in parts
        ]
        self._first_maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._pinv: dict[int, np.ndarray] = {}
        self._period_key = round(d.period * 1e12)
        # The whole problem's vectors; each part reads and writes its entries of them.
        self._x0, self._warm = np.zeros(n), np.zeros(N * m)
        self.x_ref, self.u_ref = np.zeros((N + 1) * n), np.zeros(N * m)
        self._U, self._states = np.zeros(N * m), np.zeros(N * n)
        self._excess, self._cost = np.zeros(len(parts)), np.zeros(1)
        x0, warm = ca.MX.sym("x0", n), ca.MX.sym("warm", N * m)
        x_ref, u_ref = ca.MX.sym("x_ref", (N + 1) * n), ca.MX.sym("u_ref", N * m)
        U, X = ca.MX.zeros(N * m), ca.MX.zeros(N * n)
        excess, cost = [], 0
        for states, inputs, mpc in self.parts:
            u_at = _entries(inputs, m, N)
            args = [x0[states.tolist()], warm[u_at]]
            if reference:
                args += [x_ref[_entries(states, n, N + 1)], u_ref[u_at]]
            U_p, excess_p, X_p, cost_p = mpc.fixed_function(*args)
            U[u_at] = U_p
            X[_entries(states, n, N)] = X_p
            excess.append(excess_p)
            cost += cost_p
        inputs = [x0, warm, x_ref, u_ref] if reference else [x0, warm]
        args = (
            [self._x0, self._warm, self.x_ref, self.u_ref] if reference else [self._x0, self._warm]
        )
        function = ca.Function("fhocp_parts_T", inputs, [U, ca.vertcat(*excess), X, cost])
        results = (self._U, self._excess, self._states, self._cost)
        self._buffer, self._evaluate = buffered_function(function, args, results)
        # x0 in X' (the intersample margin, as ``LinearMPC.solve`` checks it per part)
        self._x0_box = None
        if d.x_margin.size:
            lo, hi = d.x_box(0)
            self._x0_box = (lo - 1e-9, hi + 1e-9)

    def first_step_map(self, first_period: float) -> tuple[np.ndarray, np.ndarray]:
        """(A_0 (n, n), B_0 (n, m)) over the first interval, cached, read-only."""
        key = round(first_period * 1e12)
        if key not in self._first_maps:
            d = self.design
            if abs(first_period - d.period) < 1e-12:
                A0, B0 = d.A_d.copy(), d.B_d.copy()
            else:
                A0, B0 = zoh(d.A_c, d.B_c, first_period)
            A0.flags.writeable = B0.flags.writeable = False
            self._first_maps[key] = (A0, B0)
        return self._first_maps[key]

    def input_inverse(self, first_period: float | None = None) -> np.ndarray:
        """B^+ (m, n) of the map over ``first_period`` (default: T), cached."""
        period = self.design.period if first_period is None else first_period
        key = round(period * 1e12)
        if key not in self._pinv:
            self._pinv[key] = np.linalg.pinv(self.first_step_map(period)[1])
        return self._pinv[key]

    def set_reference(self, x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        """The window for the next solve: x_ref (N + 1, n) at k = 0..N, u_ref (N, m)."""
        self.x_ref[:] = x_ref.ravel()
        self.u_ref[:] = u_ref.ravel()

    def solve(self, x0: np.ndarray, first_period: float | None = None) -> MPCSolution:
        """Every part from its states of x0 (n,); SolverError if any part fails."""
        d, n, m, N = self.design, self.n, self.m, self.design.horizon
        period = d.period if first_period is None else first_period
        start = time.perf_counter()
        if self._x0_box is not None and (
            np.any(x0 < self._x0_box[0]) or np.any(x0 > self._x0_box[1])
        ):
            raise SolverError(
                f"{self.solver_name}: infeasible (x0 outside X less the intersample margin "
                f"{d.x_margin.max():.3g})"
            )
        if round(period * 1e12) == self._period_key:
            self._x0[:] = x0
            self._evaluate()
            U = self._U.copy()
            finite = U.dot(U) < np.inf or bool(np.all(np.isfinite(U)))
            worst = float(self._excess.max())
            if not finite or not worst <= 1e-6:
                raise SolverError(
                    f"{self.solver_name}: a part failed (plan finite: {finite}, constraint "
                    f"excess {worst:.2e})"
                )
            cost, predicted = float(self._cost[0]), np.concatenate((x0, self._states))
        else:  # one by one, each with its own status; the parts take the shared warm start
            U, predicted, cost = np.empty(N * m), np.empty((N + 1) * n), 0.0
            plan, states_all = U.reshape(N, m), predicted.reshape(N + 1, n)
            ref, u_ref = self.x_ref.reshape(N + 1, n), self.u_ref.reshape(N, m)
            warm = self._warm.reshape(N, m)
            for states, inputs, mpc in self.parts:
                mpc._warm[:] = warm[:, inputs].ravel()
                if self.tracking:
                    mpc.set_reference(ref[:, states], u_ref[:, inputs])
                part = mpc.solve(x0[states], first_period)
                plan[:, inputs] = part.plan
                states_all[:, states] = part.predicted
                cost += part.cost
        solve_us = (time.perf_counter() - start) * 1e6
        self._warm[:-m], self._warm[-m:] = U[m:], U[-m:]
        return MPCSolution(
            plan=U.reshape(N, m),
            cost=cost,
            solve_us=solve_us,
            predicted=predicted.reshape(N + 1, n),
        )


def _entries(index: np.ndarray, width: int, rows: int) -> list[int]:
    """Positions of the columns ``index`` in a (rows, width) array stored row by row."""
    return [k * width + int(i) for k in range(rows) for i in index]


def make_mpc(
    design: MPCDesign, solver: str = "daqp", reference: bool = False
) -> LinearMPC | SeparableMPC:
    """The FHOCP's solver: ``SeparableMPC`` for a separable problem of more than
    ``SEPARATE_ABOVE`` decision variables on the QP path, else one ``LinearMPC`` (the
    shipped carts and two- and three-joint arms: 3 to 30 variables)."""
    parts = blocks(design) if design.terminal != "ellipsoid" else []
    if len(parts) > 1 and design.horizon * design.B_d.shape[1] > SEPARATE_ABOVE:
        return SeparableMPC(design, parts, solver, reference)
    return LinearMPC(design, solver, reference)
