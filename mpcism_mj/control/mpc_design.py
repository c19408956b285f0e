"""The MPC's design: the FHOCP (28)'s data, fixed once before the run (``design_mpc``).

  * A_d, B_d: zero-order hold of the nominal linearisation at the MPC period T;
  * Pi = P and K from the DARE / discrete LQR (the paper's (33)-(34); u = -K x);
  * input bounds per input [lo + U_max, hi - U_max], the (18) u_bar_MPC = u_bar - U_max;
  * tightened state constraints X_k = X (-) B(r_k) (15): every bound of the box
    [lo, hi] moves inwards by r_k, r_k = gamma * sum_{i<k} L^i
    (23)/(27), L = ||A_d||_2 the Lipschitz constant of the nominal map, gamma the one-step
    residual bound left after the ISM;
  * terminal set: the maximal output-admissible polytope of u = -K x (Gilbert & Tan 1991)
    inside X_N and |K x| <= u_bar_MPC, which keeps the FHOCP a QP (a Decision of
    docs/design.md, section "MPC (28)"); the ellipsoid level rho_f of (19) is computed and
    reported beside it.

``MPCProblem`` holds what the design is made from (as qpsolvers' ``Problem``), ``MPCDesign``
what the solvers (``control.mpc_solver``, ``control.mpc_separable``) need.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np
import scipy.linalg

from mpcism_mj._memo import design_memo
from mpcism_mj.control.guarantees import intersample_margin, robust_admissible_set
from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal.linear import zoh


@dataclass(frozen=True)
class MPCDesign:
    """Everything the FHOCP needs, fixed at build time. Shapes: n states, m inputs, N steps."""

    A_d: np.ndarray  # (n, n) nominal map over T
    B_d: np.ndarray  # (n, m)
    A_c: np.ndarray  # (n, n) continuous-time nominal linearisation
    B_c: np.ndarray  # (n, m)
    period: float  # T [s]
    Q: np.ndarray  # (n, n)
    R: np.ndarray  # (m, m)
    P: np.ndarray  # (n, n) terminal weight Pi, DARE solution (34)
    K: np.ndarray  # (m, n) auxiliary law u = -K x (33)
    horizon: int  # N
    u_bounds: np.ndarray  # (m, 2) MPC input bounds [lo, hi], the true ones less U_max (18)
    x_bounds: np.ndarray  # (n, 2) true state box [lo, hi]
    gamma: float | np.ndarray  # one-step residual bound: a ball radius, or (n,) a box
    lipschitz: float  # L = ||A_d||_2
    radii: np.ndarray  # (N + 1,) r_k, r_0 = 0; (N + 1, n) per component for a box gamma
    terminal_H: np.ndarray  # (p, n) terminal polytope H x <= h
    terminal_h: np.ndarray  # (p,)
    rho_f: float  # ellipsoid level of (19), reported
    terminal: str = "polytope"  # 'polytope' (QP), 'ellipsoid' (19) (NLP) or 'none'
    # rho = gamma L^{N-1} of the robust terminal set (0: nominal); |A_d^{N-1}| gamma (n,), box
    terminal_margin: float | np.ndarray = 0.0
    aux_radii: np.ndarray = field(default_factory=lambda: np.zeros(0))  # (30), k > N
    # (n,) gamma_sup + mu: the intersample margin (``control.guarantees.intersample_margin``);
    # the design is built on the box X' = X less this margin, and x_0 must lie in X'.
    x_margin: np.ndarray = field(default_factory=lambda: np.zeros(0))

    @property
    def box(self) -> bool:
        """True when gamma bounds each component (``mpc.tightening = 'box'``)."""
        return np.ndim(self.gamma) > 0

    def x_box(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """Tightened box X_k (15) of X': (lo + margin + r_k, hi - margin - r_k), each (n,)."""
        lo, hi = self.x_bounds[:, 0] + self.radii[k], self.x_bounds[:, 1] - self.radii[k]
        if self.x_margin.size:
            return lo + self.x_margin, hi - self.x_margin
        return lo, hi

    def clip_input(self, u: np.ndarray) -> np.ndarray:
        """u (m,) clipped to the MPC's input bounds."""
        return np.clip(u, self.u_bounds[:, 0], self.u_bounds[:, 1])


def dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray):
    """Discrete LQR: (P (n, n) DARE solution, K (m, n)) with u = -K x."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return P, K


def tightening_radii(gamma: float, lipschitz: float, horizon: int) -> np.ndarray:
    """r_k = gamma * sum_{i<k} L^i for k = 0..N, eqs. (23)/(27): (N + 1,)."""
    powers = lipschitz ** np.arange(horizon)
    return gamma * np.concatenate([[0.0], np.cumsum(powers)])


def box_radii(gamma: np.ndarray, A_d: np.ndarray, horizon: int) -> np.ndarray:
    """(27) per component (``mpc.tightening = 'box'``): r_k = sum_{i<k} |A_d^i| gamma for
    k = 0..N, gamma (n,) the residual's bound per component: (N + 1, n). A deviation e with
    |e_j| <= gamma_j becomes A_d^i e, whose components are at most |A_d^i| gamma."""
    radii = np.zeros((horizon + 1, gamma.size))
    power = np.eye(A_d.shape[0])
    for k in range(horizon):
        radii[k + 1] = radii[k] + np.abs(power) @ gamma
        power = A_d @ power
    return radii


def maximal_admissible_set(
    A_K: np.ndarray, H: np.ndarray, h: np.ndarray, max_steps: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """Maximal output-admissible set {x : H A_K^i x <= h, i >= 0} (Gilbert & Tan 1991).

    Adds the rows H A_K^t until none can be violated on the current set (an LP per row):
    the robust set of ``control.guarantees`` without a margin (rho = 0). Returns
    (H_f (p, n), h_f (p,)). Raises ConfigError if it does not terminate.
    """
    return robust_admissible_set(A_K, H, h, 0.0, max_steps)


def ellipsoid_level(P: np.ndarray, H: np.ndarray, h: np.ndarray) -> float:
    """Largest rho with {x' P x <= rho} inside {H x <= h}: min_i h_i^2 / (a_i' P^-1 a_i).

    A zero row a_i (a K row of an input the law does not use) constrains nothing (0 <= h_i):
    it is skipped, not divided by."""
    Pinv = np.linalg.inv(P)
    levels = [b**2 / q for a, b in zip(H, h, strict=True) if (q := a @ Pinv @ a) > 0]
    return float(min(levels, default=np.inf))


@dataclass(frozen=True, kw_only=True)
class MPCProblem:
    """What ``design_mpc`` builds an ``MPCDesign`` from. Shapes: n states, m inputs.

    The nominal linearisation (A_c (n, n), B_c (n, m)) at period T [s]; the weights Q (n, n),
    R (m, m); the horizon N; ``u_bounds`` (m, 2) the MPC's input box (the true one less
    U_max, (18)), ``x_bounds`` (n, 2) the true state box; ``gamma`` the one-step residual
    bound, a ball radius or (n,) per component (``mpc.tightening = 'box'``).

    ``terminal``: 'polytope' (QP), 'ellipsoid' (19) (NLP) or 'none'.
    ``robust``: the terminal polytope with the margin of the shifted-plan argument
    (``control.guarantees.robust_admissible_set``, rho = gamma L^{N-1}, inside X_{N-1});
    else the nominal maximal admissible set inside X_N (the design before issue 8).
    ``aux_steps`` > 0 (the asynchronous MPC, (30)): the auxiliary law may act for that many
    periods after the horizon without a new plan, so the terminal set must also keep the
    state in X (-) B(r_k) for k = N + 1 .. N + aux_steps, r_k = L_K^{k-N} r_N +
    gamma sum_{i<k-N} L_K^i (L_K = ||A_K||_2); their supremum is used.
    ``gamma_sup`` (robust only): a bound of the residual at every instant of a period, not
    only at its end; given, the constraints hold between the sampling instants too: the
    design is built on X' = X less gamma_sup + mu (``control.guarantees.intersample_margin``,
    docs/guarantees.md), and the aux radii enter the terminal set times max(L, 1).
    ``gamma`` an (n,) array: the residual bounded per component; the radii, the terminal
    set's margin and the Pontryagin differences are taken componentwise (``box_radii``; (30)
    with the Euclidean norms of gamma and r_N).
    """

    A_c: np.ndarray
    B_c: np.ndarray
    period: float
    Q: np.ndarray
    R: np.ndarray
    horizon: int
    u_bounds: np.ndarray
    x_bounds: np.ndarray
    gamma: float | np.ndarray
    terminal: str = "polytope"
    robust: bool = False
    aux_steps: int = 0
    gamma_sup: float | np.ndarray | None = None


@design_memo
def design_mpc(problem: MPCProblem) -> MPCDesign:
    """Build the FHOCP data of ``problem`` (``MPCProblem``: the nominal linearisation, the
    weights, the horizon, the boxes, gamma and the terminal set's options; the options are
    described there). Raises ConfigError when the tightened sets leave no room."""
    A_c, B_c, period, Q, R = problem.A_c, problem.B_c, problem.period, problem.Q, problem.R
    horizon, gamma, terminal = problem.horizon, problem.gamma, problem.terminal
    robust, aux_steps, gamma_sup = problem.robust, problem.aux_steps, problem.gamma_sup
    A_d, B_d = zoh(A_c, B_c, period)
    P, K = dlqr(A_d, B_d, Q, R)
    lipschitz = float(np.linalg.norm(A_d, 2))
    box = np.ndim(gamma) > 0
    if box:
        gamma = np.asarray(gamma, dtype=float)
        radii = box_radii(gamma, A_d, horizon)
    else:
        radii = tightening_radii(gamma, lipschitz, horizon)
    u_bounds = np.asarray(problem.u_bounds, dtype=float)
    x_bounds = np.asarray(problem.x_bounds, dtype=float)
    n = B_d.shape[0]
    x_margin = np.zeros(0)
    if robust and gamma_sup is not None:
        x_max = np.max(np.abs(x_bounds), axis=1)
        u_bar = np.max(np.abs(u_bounds), axis=1)
        x_margin = gamma_sup + intersample_margin(A_c, B_c, period, x_max, u_bar)
    shrink = x_margin if x_margin.size else np.zeros(n)
    lo_N = x_bounds[:, 0] + shrink + radii[horizon]
    hi_N = x_bounds[:, 1] - shrink - radii[horizon]
    if np.any(hi_N <= lo_N) or np.any(hi_N <= 0) or np.any(lo_N >= 0):
        extra = f" and the intersample margin {shrink.max():.4g}" if x_margin.size else ""
        raise ConfigError(
            f"mpc: the tightened state box X_N does not contain the origin (r_N = "
            f"{np.max(radii[horizon]):.4g}{extra} against constraints.x_max); lower mpc.gamma or "
            f"mpc.horizon"
        )
    eye = np.eye(n)
    # |u| <= u_bar for u = -K x, and the box: rows in the order K, -K, I, -I.
    H = np.vstack([K, -K, eye, -eye])
    h = np.concatenate([-u_bounds[:, 0], u_bounds[:, 1], hi_N, -lo_N])
    rho_f = ellipsoid_level(P, H, h)
    A_K = A_d - B_d @ K
    if box:
        r_N, gamma_norm = float(np.linalg.norm(radii[horizon])), float(np.linalg.norm(gamma))
        aux_radii = _aux_radii(r_N, gamma_norm, A_K, P, aux_steps)
    else:
        aux_radii = _aux_radii(radii[horizon], gamma, A_K, P, aux_steps)
    margin = 0.0
    if terminal == "polytope" and robust:
        # Between the instants of the auxiliary law's periods the nominal restarted from the
        # true state ends within L r of the copy's next state: the radii times max(L, 1).
        aux = float(aux_radii.max(initial=0.0)) * (max(lipschitz, 1.0) if x_margin.size else 1.0)
        r_set = np.maximum(radii[horizon - 1], aux) if box else max(radii[horizon - 1], aux)
        lo, hi = x_bounds[:, 0] + shrink + r_set, x_bounds[:, 1] - shrink - r_set
        if np.any(hi <= 0) or np.any(lo >= 0):
            raise ConfigError(
                f"mpc: the auxiliary law's tightened box is empty (r = {np.max(r_set):.4g}, "
                f"(30)); lower the disturbance bound or mpc.horizon"
            )
        h_set = np.concatenate([-u_bounds[:, 0], u_bounds[:, 1], hi, -lo])
        # |A_d^{N-1}| gamma (box), gamma L^{N-1} (ball)
        margin = (
            (radii[horizon] - radii[horizon - 1]) if box else gamma * lipschitz ** (horizon - 1)
        )
        H_f, h_f = robust_admissible_set(A_K, H, h_set, margin)
    elif terminal == "polytope":
        H_f, h_f = maximal_admissible_set(A_K, H, h)
    else:
        H_f, h_f = np.zeros((0, n)), np.zeros(0)
    return MPCDesign(
        A_d=A_d,
        B_d=B_d,
        A_c=A_c,
        B_c=B_c,
        period=period,
        Q=Q,
        R=R,
        P=P,
        K=K,
        horizon=horizon,
        u_bounds=u_bounds,
        x_bounds=x_bounds,
        gamma=gamma,
        lipschitz=lipschitz,
        radii=radii,
        terminal_H=H_f,
        terminal_h=h_f,
        rho_f=rho_f,
        terminal=terminal,
        terminal_margin=margin,
        aux_radii=aux_radii,
        x_margin=x_margin,
    )


def _aux_radii(r_N: float, gamma: float, A_K: np.ndarray, P: np.ndarray, steps: int) -> np.ndarray:
    """(30) in the discrete form, for the periods the auxiliary law acts after the horizon.

    A deviation e under x+ = A_K x + w, |w| <= gamma, is bounded in the P-norm (P the DARE
    solution, so L_P = ||A_K||_P < 1 for the LQR gain even where the Euclidean ||A_K|| is
    not): |e_{N+i}|_P <= L_P^i |e_N|_P + sqrt(l_max) gamma sum_{j<i} L_P^j, and
    |e|_2 <= |e|_P / sqrt(l_min), l the eigenvalues of P. Returns r_{N+1..N+steps} (steps,).
    """
    if steps <= 0 or gamma <= 0:
        return np.zeros(max(steps, 0))
    eig = np.linalg.eigvalsh(P)
    root = np.linalg.cholesky(P).T  # |e|_P = |root e|
    L_P = float(np.linalg.norm(root @ A_K @ np.linalg.inv(root), 2))
    if L_P >= 1.0:
        raise ConfigError(
            f"mpc: the auxiliary law's closed loop has ||A_K||_P = {L_P:.4g} >= 1, so the radii "
            f"(30) grow without bound while no plan arrives (change mpc.Q / mpc.R)"
        )
    i = np.arange(1, steps + 1)
    e_P = L_P**i * np.sqrt(eig[-1]) * r_N + np.sqrt(eig[-1]) * gamma * (1 - L_P**i) / (1 - L_P)
    return e_P / np.sqrt(eig[0])
