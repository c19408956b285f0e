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

from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal import zoh


class LinearNominalMap:
    """The nominal map over one ISM period for a linear nominal: h_d(x) = A_d x, B_d.

    The discrete ISM needs only ``h_d(x)`` (n,) -> (n,) and ``B_d`` (n, 1); a nonlinear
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

    ``nominal_map``: h_d and B_d over the ISM period; ``C`` (n,) sliding row; ``estimate``
    False sets d_hat = 0; ``u_bar`` [N] the true input bound (the applied input is
    sat(u_MPC + u_ISM), and the residual is computed with the input actually applied).
    After ``update`` the attributes ``s`` (sliding variable (24) at this step), ``u_ism``
    [N] and, from the second step on, ``d_prev`` (n,) and ``estimate_error`` = |d_{t-1} -
    d_hat_{t-1}| (the observed one-step residual left by the ISM, Euclidean) are set.
    """

    def __init__(self, nominal_map, C: np.ndarray, estimate: bool, u_bar: float) -> None:
        B_d = np.asarray(nominal_map.B_d, dtype=float)
        if B_d.shape[1] != 1:
            raise ConfigError(f"discrete_ism: one input is supported, got {B_d.shape[1]}")
        self.C = np.asarray(C, dtype=float)
        CB = float(self.C @ B_d[:, 0])
        if abs(CB) < 1e-9 * max(1e-12, float(np.linalg.norm(self.C) * np.linalg.norm(B_d))):
            raise ConfigError(
                f"discrete_ism.C: C B_d = {CB:.3g} is singular; choose C with C B_d != 0 "
                f"(the default C = B' always works)"
            )
        self.map = nominal_map
        self.B_d = B_d[:, 0].copy()
        self.CB = CB
        self._gain = self.C / CB  # (C B_d)^-1 C
        self.estimate = estimate
        self.u_bar = u_bar
        n = self.B_d.size
        self.x_hat = np.zeros(n)
        self._h_prev = np.zeros(n)
        self._d_hat = np.zeros(n)
        self.d_prev = np.zeros(n)
        self._u_prev = 0.0
        self.reset(np.zeros(n))

    def reset(self, x0: np.ndarray) -> None:
        """Start of a run: no residual observed yet, so d_hat_0 = 0."""
        self.x_hat[:] = x0
        self._d_hat[:] = 0.0
        self.d_prev[:] = 0.0
        self._started = False
        self.s = 0.0
        self.u_ism = 0.0
        self.estimate_error = math.nan

    def reset_prediction(self, x: np.ndarray) -> None:
        """MPC instant: the nominal prediction restarts from the measured x (n,)."""
        self.x_hat[:] = x

    def update(self, x: np.ndarray, u_mpc: float, U_ism: float) -> float:
        """One ISM period at the measured x (n,) with the held u_MPC [N] and bound U_ism [N]."""
        h_x = self.map.h_d(x)
        if self._started:
            # h_d(x_{t-1}) was computed at the previous step: d_{t-1} = x_t - h_d(x_{t-1}) - B_d u
            d = x - self._h_prev - self.B_d * self._u_prev
            miss = d - self._d_hat
            self.estimate_error = math.sqrt(miss.dot(miss))
            self.d_prev = d
            if self.estimate:
                self._d_hat = d
        h_hat = self.map.h_d(self.x_hat)
        self.s = float(self.C.dot(x - self.x_hat))
        u_star = -float(self._gain.dot(h_x - h_hat + self._d_hat))
        u = U_ism if u_star > U_ism else (-U_ism if u_star < -U_ism else u_star)
        total = u_mpc + u
        self._u_prev = self.u_bar if total > self.u_bar else max(-self.u_bar, total)
        self._h_prev = h_x
        self.x_hat = h_hat + self.B_d * u_mpc
        self._started = True
        self.u_ism = u
        return u
