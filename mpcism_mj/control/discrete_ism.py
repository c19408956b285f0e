"""Discrete-time Integral Sliding Mode of the multirate scheme, Sec. 5 of the paper, (24)-(26).

Over one ISM period T_ism the plant is x_{t+1} = h_d(x_t) + B_d u_t + d_t (4), the nominal
x_hat_{t+1} = h_d(x_hat_t) + B_d u_MPC (5), reset to the measured x at every MPC instant.
The sliding variable is s_t = C (x_t - x_hat_t) (24), so that

    s_{t+1} = C (h_d(x_t) + B_d u_ISM + d_t - h_d(x_hat_t))

(the paper's (25) misplaces B_d u_ISM inside h_d). Asking s_{t+1} = 0 with d_t replaced by
its estimate d_hat_t gives (26) with B_d in place of the paper's B:

    u_ISM = -(C B_d)^-1 C (h_d(x_t) - h_d(x_hat_t) + d_hat_t),  d_hat_t = d_{t-1},

d_{t-1} = x_t - h_d(x_{t-1}) - B_d u_{t-1} the one-step residual observed over the previous
ISM period, u_{t-1} the total input actually applied (after saturation). Then
s_{t+1} = C (d_t - d_hat_t): the sliding variable is left at the level of the one-step
estimate error. The bounded ISM clips u_ISM to [-U_ism, U_ism] (U_ism set by the allocation
at each MPC instant, ``mpcism_mj.allocation``).
"""

from __future__ import annotations

import math

import numpy as np

from mpcism_mj.control.ism import invertibility_problem
from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal.linear import zoh


def sliding_projection(
    A_c: np.ndarray, B_c: np.ndarray, C: np.ndarray, ism_period: float
) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(A_d, B_d, P_B) over one ISM period tau [s]: the zero-order-hold maps of (A_c (n, n),
    B_c (n, m)) and P_B = B_d (C B_d)^-1 C (n, n), the part of a one-step residual the sliding
    rows C (m, n) see (Pi = I - P_B leaves it: the residual bounds of ``control.allocation``
    and ``control.discrete_ism_box``)."""
    A_d, B_d = zoh(A_c, B_c, ism_period)
    if B_d.shape[1] == 1:
        P_B = np.outer(B_d[:, 0], C[0]) / float(C[0] @ B_d[:, 0])
    else:
        P_B = B_d @ np.linalg.solve(C @ B_d, C)
    return A_d, B_d, P_B


class LinearNominalMap:
    """The nominal map over one ISM period for a linear nominal: h_d(x) = A_d x, B_d.

    The discrete ISM needs only ``h_d(x)`` (n,) -> (n,) and ``B_d`` (n, m); a nonlinear
    nominal would provide the same two (e.g. RK4 on ``NominalModel.f`` with u = 0 and the
    input column of the integrated map).
    """

    def __init__(self, A_c: np.ndarray, B_c: np.ndarray, period: float) -> None:
        self.A_d, self.B_d = zoh(A_c, B_c, period)
        self.period = period

    def h_d(self, x: np.ndarray) -> np.ndarray:
        """Drift of the nominal map over T_ism: (n,)."""
        return self.A_d @ x


class DiscreteISM:
    """Bounded discrete ISM (24)-(26) with the one-step disturbance estimate d_hat = d_{t-1}.

    ``nominal_map``: h_d and B_d (n, m) over the ISM period; ``C`` (m, n) sliding rows (one
    flat row for one input); ``estimate`` False sets d_hat = 0; ``u_bounds`` (m, 2) the true
    input bounds (the applied input is sat(u_MPC + u_ISM), and the residual is computed
    with the input actually applied). After ``update`` the attributes ``s`` (m,) (sliding
    variable (24) at this step), ``u_ism`` (m,) and, from the second step on, ``d_prev``
    (n,) and ``estimate_error`` = |d_{t-1} - d_hat_{t-1}| (the observed one-step residual
    left by the ISM, Euclidean) are set. One input runs the scalar arithmetic of the
    single-input law.
    """

    def __init__(self, nominal_map, C: np.ndarray, estimate: bool, u_bounds: np.ndarray) -> None:
        B_d = np.asarray(nominal_map.B_d, dtype=float)
        n, m = B_d.shape
        C = np.asarray(C, dtype=float)
        if C.ndim == 1:
            C = C[None, :]
        if C.shape != (m, n):
            got = C.shape[1] if C.shape[0] == 1 else list(C.shape)
            raise ConfigError(
                f"discrete_ism.C must have {n} entries (one per state) in each of {m} row(s), "
                f"got {got}"
            )
        CB = C @ B_d
        problem = invertibility_problem(C, B_d, "C", "B_d", "is singular", "discrete_ism.C")
        if problem:
            raise ConfigError(f"discrete_ism.C: {problem}")
        self.map = nominal_map
        self.m = m
        self._single = m == 1
        self.C = C
        self.B_d_matrix = B_d
        self.u_bounds = np.asarray(u_bounds, dtype=float)
        if self._single:
            self.C1 = C[0].copy()
            self.B_d = B_d[:, 0].copy()
            self.CB = float(CB[0, 0])
            self._gain = self.C1 / self.CB  # (C B_d)^-1 C
            self._lo, self._hi = float(self.u_bounds[0, 0]), float(self.u_bounds[0, 1])
        else:
            self.CB = CB
            self._gain = np.linalg.solve(CB, C)
        self.estimate = estimate
        self.x_hat = np.zeros(n)
        self._h_prev = np.zeros(n)
        self._d_hat = np.zeros(n)
        self.d_prev = np.zeros(n)
        self._u_prev = np.zeros(m)
        self.s = np.zeros(m)
        self.u_ism = np.zeros(m)
        self.reset(np.zeros(n))

    def reset(self, x0: np.ndarray) -> None:
        """Start of a run: no residual observed yet, so d_hat_0 = 0."""
        self.x_hat[:] = x0
        self._d_hat[:] = 0.0
        self.d_prev[:] = 0.0
        self._started = False
        self.s[:] = 0.0
        self.u_ism[:] = 0.0
        self._s_u_prev = 0.0
        self.estimate_error = math.nan

    def reset_prediction(self, x: np.ndarray) -> None:
        """MPC instant: the nominal prediction restarts from the measured x (n,)."""
        self.x_hat[:] = x

    def update(self, x: np.ndarray, u_mpc: np.ndarray, U_ism: np.ndarray) -> np.ndarray:
        """One ISM period at the measured x (n,) with the held u_MPC (m,) and bound U_ism (m,)."""
        if self._single:
            return self._update_single(x, float(u_mpc[0]), float(U_ism[0]))
        h_x = self.map.h_d(x)
        if self._started:
            d = x - self._h_prev - self.B_d_matrix @ self._u_prev
            miss = d - self._d_hat
            self.estimate_error = math.sqrt(miss.dot(miss))
            self.d_prev = d
            if self.estimate:
                self._d_hat = d
        h_hat = self.map.h_d(self.x_hat)
        self.s[:] = self.C @ (x - self.x_hat)
        u_star = -(self._gain @ (h_x - h_hat + self._d_hat))
        u = np.clip(u_star, -U_ism, U_ism)
        self._u_prev = np.clip(u_mpc + u, self.u_bounds[:, 0], self.u_bounds[:, 1])
        self._h_prev = h_x
        self.x_hat = h_hat + self.B_d_matrix @ u_mpc
        self._started = True
        self.u_ism[:] = u
        return self.u_ism

    def _update_single(self, x: np.ndarray, u_mpc: float, U_ism: float) -> np.ndarray:
        h_x = self.map.h_d(x)
        if self._started:
            # h_d(x_{t-1}) was computed at the previous step: d_{t-1} = x_t - h_d(x_{t-1}) - B_d u
            d = x - self._h_prev - self.B_d * self._s_u_prev
            miss = d - self._d_hat
            self.estimate_error = math.sqrt(miss.dot(miss))
            self.d_prev = d
            if self.estimate:
                self._d_hat = d
        h_hat = self.map.h_d(self.x_hat)
        self.s[0] = float(self.C1.dot(x - self.x_hat))
        u_star = -float(self._gain.dot(h_x - h_hat + self._d_hat))
        u = U_ism if u_star > U_ism else (-U_ism if u_star < -U_ism else u_star)
        total = u_mpc + u
        self._s_u_prev = self._hi if total > self._hi else max(self._lo, total)
        self._h_prev = h_x
        self.x_hat = h_hat + self.B_d * u_mpc
        self._started = True
        self.u_ism[0] = u
        return self.u_ism
