"""The discrete ISM's one-MPC-period residual bounded per state component (Sec. 5, (24)-(26)).

The Euclidean bound of ``control.allocation`` (``ResidualBound``) adds norms of vectors of
different units (on the arm, rad and rad/s); ``mpc.tightening = 'box'`` needs a bound per
component, as ``control.guarantees.ism_residual`` gives one for the continuous ISM. The same
equations, with |.| entrywise:

Over one ISM period tau the plant's one-step residual d_t = x_{t+1} - h_d(x_t) - B_d u_t is
B_d w_m,t (the matched force over the step) + d^u_t (the unmatched rates) + d^i_t (the plant's
first-order integrator against the exact map), with, componentwise,

    |d^u_t| <= g_u = int_0^tau |e^{A s}| ds w_u          (w_u (n,): rates on the positions)
    |d^i_t| <= e_i = (tau dt / 2) |A| v,   v = |A| x_max + |B| (u_bar + W)   (a bound of |x'|)

With the unsaturated law (26) and e = x - x_hat (0 at the MPC instant),
e_{t+1} = Pi A_d e_t + rho_t, rho_t = Pi d_t + P_B (d_t - d_hat_t), P_B = B_d (C B_d)^-1 C,
Pi = I - P_B. With the estimate d_hat_t = d_{t-1}, since Pi + P_B = I and P_B B_d = B_d,

    rho_t = (d^u_t + d^i_t) - P_B (d^u_{t-1} + d^i_{t-1}) + B_d (w_m,t - w_m,t-1)
    |rho_t| <= rho = (I + |P_B|)(g_u + e_i) + |B_d| Delta_m                   (estimate on)
    |rho_t| <= rho = |B_d| W + g_u + e_i          (estimate off: rho_t = d_t, d_hat = 0)

(Delta_m (m,): the change of w_m between two ISM steps). Over the period's M ISM steps,
e_M = sum_{j<M} (Pi A_d)^j rho_{M-1-j}, and with the ISM clipped at U_ism (at most
(W - U_ism)_+ of w_m left unrejected, acting open loop over T, as in the Euclidean bound):

    gamma(U_ism) = sum_{j<M} |(Pi A_d)^j| rho + int_0^T |e^{A s} B| ds (W - U_ism)_+   (n,)

A reversal of w_m of size ``jump`` at J steps of the period adds, per component, the J
largest (|(Pi A_d)^j| |B_d| jump)_i. Without ISM: ``guarantees.open_loop_bound`` over T.
Every term is monotone in the number of steps, so gamma bounds e at every ISM instant of
the period, not only at its end. Within an ISM step the deviation at its start grows by at
most max_s |e^{A s}| (entrywise) and the held u_ISM and w_m act unopposed:
gamma_sup = max_s |e^{A s}| gamma + int_0^tau |e^{A s} B| ds (U_ism + W) + g_u + e_i.

On the arm's double integrators (C = B', tau = dt) P_B = [[0, tau/2 I], [0, I]] and
Pi A_d = [[I, tau/2 I], [0, 0]]: the velocity error is reset at every ISM step to what the
estimate missed (tau Delta_m), the angles integrate it; the deficit (W - U_ism)_+ of a clipped
level adds T (W - U_ism)_+ on the velocities and T^2/2 (W - U_ism)_+ on the angles.

Assumptions (the Euclidean bound's, checked by the run's residual monitor, not proved): the
clipped ISM still delivers U_ism against w_m, and d_hat is the previous step's residual (the
run's first ISM step, with d_hat_0 = 0, is outside: it is the per-step monitor's Delta_0).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg

from mpcism_mj._memo import design_memo
from mpcism_mj.control.discrete_ism import sliding_projection
from mpcism_mj.control.guarantees import ResidualProblem, open_loop_bound


@dataclass(frozen=True)
class ResidualBox:
    """The per-component bound of the module docstring, evaluated for one design (n states,
    m inputs); ``gamma(U_ism)`` (n,) per allocation level."""

    ism: bool  # False: no ISM, the open-loop bound over T
    W: np.ndarray  # (m,) matched bound
    rho_noise: np.ndarray  # (n,) rho's unmatched and integrator part (all of rho, estimate off)
    rho_change: np.ndarray  # (n,) rho's part |B_d| Delta_m (estimate on; 0 off)
    growth: np.ndarray  # (n, n) sum_{j<M} |(Pi A_d)^j|
    powers: np.ndarray  # (M, n, n) |(Pi A_d)^j|, j < M
    B_d: np.ndarray  # (n, m) the input map over tau
    g_T: np.ndarray  # (n, m) int_0^T |e^{A s} B| ds
    g_tau: np.ndarray  # (n, m) the same over tau
    lip_tau: np.ndarray  # (n, n) max_{s <= tau} |e^{A s}|
    step_noise: np.ndarray  # (n,) g_u + e_i: the unmatched and integrator parts of one step
    open_loop: np.ndarray  # (n,) the bound without ISM over T
    jumps: int = 0
    jump: np.ndarray | None = None  # (m,) a reversal's size

    def terms(self, U_ism: np.ndarray) -> dict[str, np.ndarray]:
        """The parts of gamma(U_ism), each (n,): ``estimate`` (the matched change the
        one-step estimate misses), ``unmatched_integration`` (w_u and the integrator), ``deficit``
        (the clipped level's unrejected force) and ``jumps`` (reversals)."""
        n = self.rho.size
        if not self.ism:
            return {"open_loop": self.open_loop.copy()}
        unrejected = np.maximum(0.0, self.W - np.asarray(U_ism, dtype=float))
        out = {
            "estimate": self.growth @ self.rho_change,
            "unmatched_integration": self.growth @ self.rho_noise,
            "deficit": self.g_T @ unrejected,
            "jumps": np.zeros(n),
        }
        if self.jumps and self.jump is not None:
            per_step = self.powers @ (np.abs(self.B_d) @ self.jump)  # (M, n)
            out["jumps"] = np.sort(per_step, axis=0)[::-1][: self.jumps].sum(axis=0)
        return out

    @property
    def rho(self) -> np.ndarray:
        """(n,) bound of the per-ISM-step residual rho_t."""
        return self.rho_noise + self.rho_change

    def gamma(self, U_ism: np.ndarray) -> np.ndarray:
        """(n,) one-MPC-period bound per component for ISM authority U_ism (m,)."""
        if not self.ism:
            return self.open_loop.copy()
        return np.sum(list(self.terms(U_ism).values()), axis=0)

    def gamma_sup(self, gamma: np.ndarray, U_ism: np.ndarray) -> np.ndarray:
        """(n,) the bound at every instant of the period (module docstring), for the
        intersample margin."""
        U = np.asarray(U_ism, dtype=float)
        return self.lip_tau @ gamma + self.g_tau @ (U + self.W) + self.step_noise


def _entries(A: np.ndarray, M: np.ndarray, period: float, points: int = 201) -> np.ndarray:
    """int_0^period |e^{A s} M| ds entrywise (trapezoid on ``points`` instants)."""
    s = np.linspace(0.0, period, points)
    values = np.array([np.abs(scipy.linalg.expm(A * si) @ M) for si in s])
    return np.trapezoid(values, s, axis=0)


@design_memo
def residual_box(
    problem: ResidualProblem,
    *,
    C: np.ndarray,
    ism_period: float,
    mpc_every_ism: int,
    delta_m: np.ndarray,
    estimate: bool,
    ism: bool = True,
    jumps: int = 0,
    jump: np.ndarray | None = None,
) -> ResidualBox:
    """The per-component bound for ``problem`` (``control.guarantees.ResidualProblem``),
    with the sliding rows C (m, n), ISM period tau [s], M = T / tau ISM steps per MPC period,
    the matched change delta_m (m,) per ISM step, ``estimate`` d_hat = d_{t-1} (else 0),
    ``ism`` False for no ISM, ``jumps`` reversals of size ``jump`` (m,) per period: the
    arguments of ``control.allocation.residual_design``."""
    A, B = problem.A, problem.B
    n = B.shape[0]
    C = np.atleast_2d(np.asarray(C, dtype=float))
    W = np.atleast_1d(np.asarray(problem.W, dtype=float))
    delta_m = np.atleast_1d(np.asarray(delta_m, dtype=float))
    u_bar = np.atleast_1d(np.asarray(problem.u_bar, dtype=float))
    A_d, B_d, P_B = sliding_projection(A, B, C, ism_period)
    step = (np.eye(n) - P_B) @ A_d
    power, powers = np.eye(n), []
    for _ in range(mpc_every_ism):
        powers.append(np.abs(power))
        power = step @ power
    powers = np.array(powers)
    rate_u = np.zeros(n)
    rate_u[: problem.nq] = problem.w_u
    v = np.abs(A) @ np.asarray(problem.x_max, dtype=float) + np.abs(B) @ (u_bar + W)
    step_noise = _entries(A, np.eye(n), ism_period) @ rate_u
    step_noise = step_noise + 0.5 * ism_period * problem.physics_dt * (np.abs(A) @ v)
    if estimate:
        noise, change = (np.eye(n) + np.abs(P_B)) @ step_noise, np.abs(B_d) @ delta_m
    else:
        noise, change = np.abs(B_d) @ W + step_noise, np.zeros(n)
    period = ism_period * mpc_every_ism
    lip = np.max([np.abs(scipy.linalg.expm(A * s)) for s in np.linspace(0, ism_period, 11)], 0)
    return ResidualBox(
        ism=ism,
        W=W,
        rho_noise=noise,
        rho_change=change,
        growth=powers.sum(axis=0),
        powers=powers,
        B_d=B_d,
        g_T=_entries(A, B, period),
        g_tau=_entries(A, B, ism_period),
        lip_tau=lip,
        step_noise=step_noise,
        open_loop=open_loop_bound(problem, period),
        jumps=int(jumps) if estimate else 0,
        jump=None if jump is None else np.asarray(jump, dtype=float),
    )
