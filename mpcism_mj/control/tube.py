"""Tube MPC (Mayne, Seron & Rakovic 2005, rigid tube): the error's invariant set, the
tightening it gives, and the nominal FHOCP's design (``docs/tube.md``).

Sampled at the MPC period T with the input held over each period, the plant is

    x_{k+1} = A_d x_k + B_d u_k + w_k,   |w_k,i| <= W_i                   (box W, (n,))

W the one-period effect of the whole declared uncertainty (the matched W_m through B, the
unmatched w_u, MuJoCo's integrator; ``control.guarantees.open_loop_bound``): nothing is
cancelled, there is no ISM. The nominal z_{k+1} = A_d z_k + B_d v_k is steered by an MPC and
the plant gets u_k = v_k - K (x_k - z_k) (the project's sign, u = -K x), so the error
e = x - z obeys

    e_{k+1} = A_K e_k + w_k,   A_K = A_d - B_d K.

* ``minimal_rpi``: the epsilon outer approximation of the minimal robust positively invariant
  set of that recursion (Rakovic, Kerrigan, Kouramas & Mayne 2005, IEEE TAC 50(3),
  Algorithm 1): F(alpha, s) = (1 - alpha)^-1 (+)_{i<s} A_K^i W with the smallest s >= 1 whose
  alpha = alpha_o(s), the least alpha with A_K^s W in alpha W, satisfies
  alpha <= epsilon / (epsilon + M(s)), M(s) = max_j h_{F_s}(+-e_j). Then A_K F (+) W is in F,
  and F lies within epsilon (infinity norm) of the minimal RPI set. For a box W every
  support function is closed form: h_W(c) = sum_j |c_j| W_j. F is stored exactly, as the
  zonotope of its generators (n, n s); the tightening of boxes needs its box support
  h_F(+-e_j) and the support of K F per input.
* ``design_tube``: the nominal FHOCP on X' (-) F and U (-) K F (X' = X less the intersample
  margin W + mu, ``control.guarantees.intersample_margin``, so that the true constraints
  hold between the sampling instants too), the terminal set the maximal admissible polytope
  of v = -K_f z in those sets (Gilbert & Tan; ``control.mpc.maximal_admissible_set``),
  returned as an ``MPCDesign`` that ``control.mpc.LinearMPC`` solves unchanged: radii
  r_0 = 0, r_k = h_F (k >= 1), the margin W + mu, the input box U (-) K F.
  **Decision:** z_0 = x_0 (Rawlings, Mayne & Diehl, Sec. 3.5: the nominal then runs on its
  own, e_0 = 0 is in F and e stays in F at every sampling instant); the formulation with
  z_0 free in x_0 (-) F is evaluated for its region of attraction only
  (``control.region.free_start_region``).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.optimize

from mpcism_mj.control.guarantees import intersample_margin
from mpcism_mj.control.mpc import MPCDesign, dlqr, ellipsoid_level, maximal_admissible_set
from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal.linear import zoh


@dataclass(frozen=True)
class RPISet:
    """F(alpha, s) = (1 - alpha)^-1 (+)_{i<s} A_K^i W, a zonotope {G lam : |lam_i| <= 1}.

    ``W`` (n,) the half-widths of the box W; ``generators`` G (n, n s), the columns
    (1 - alpha)^-1 A_K^i W_j e_j; ``epsilon`` the accuracy it was computed for.
    """

    A_K: np.ndarray  # (n, n)
    W: np.ndarray  # (n,)
    s: int
    alpha: float
    epsilon: float
    generators: np.ndarray  # (n, n s)

    @property
    def box(self) -> np.ndarray:
        """h_F(e_j) = h_F(-e_j) (n,): the half-widths of the smallest box around F."""
        return np.abs(self.generators).sum(axis=1)

    def support(self, c: np.ndarray) -> np.ndarray:
        """h_F(c) = max_{e in F} c'e for each row of c (k, n) (or one c (n,)): sum |c' G|."""
        return np.abs(np.asarray(c, dtype=float) @ self.generators).sum(axis=-1)

    def gain_support(self, K: np.ndarray) -> np.ndarray:
        """h_{K F}(e_j) per input (m,) for K (m, n): the input the feedback K e may take."""
        return self.support(K)

    def contains(self, e: np.ndarray, tol: float = 1e-9) -> bool:
        """e (n,) in F up to ``tol`` (infinity norm): the LP  G lam = e, |lam| <= 1."""
        G = self.generators
        if G.shape[1] == 0:
            return bool(np.max(np.abs(e)) <= tol)
        A_ub = np.vstack([G, -G])
        b_ub = np.concatenate([e + tol, -(e - tol)])
        res = scipy.optimize.linprog(
            np.zeros(G.shape[1]), A_ub=A_ub, b_ub=b_ub, bounds=(-1.0, 1.0), method="highs"
        )
        return res.status == 0


def minimal_rpi(A_K: np.ndarray, W: np.ndarray, epsilon: float, s_max: int = 1000) -> RPISet:
    """Rakovic et al. (2005), Algorithm 1, for e+ = A_K e + w with w in the box |w_j| <= W_j.

    A_K (n, n) Schur stable; W (n,) > 0 (0 in the interior of W, which the algorithm needs;
    W = 0 gives F = {0}); ``epsilon`` > 0 the accuracy in the infinity norm. With the box's
    facets +-e_i: alpha_o(s) = max_i sum_j |A_K^s|_ij W_j / W_i and
    M(s) = max_j sum_{i<s} sum_l |A_K^i|_jl W_l. Raises ConfigError (naming ``tube.*``) when
    A_K is not stable or the condition is not met by s_max.
    """
    A_K = np.asarray(A_K, dtype=float)
    W = np.asarray(W, dtype=float)
    n = A_K.shape[0]
    radius = float(np.max(np.abs(np.linalg.eigvals(A_K))))
    if radius >= 1.0:
        raise ConfigError(
            f"tube.Q / tube.R: the tube gain's closed loop A_d - B_d K has spectral radius "
            f"{radius:.4g} >= 1, so no invariant set of the error exists"
        )
    if not np.any(W > 0):
        return RPISet(A_K, W, 0, 0.0, float(epsilon), np.zeros((n, 0)))
    if np.any(W <= 0):
        j = int(np.flatnonzero(W <= 0)[0])
        raise ConfigError(
            f"assume: the one-period disturbance box W is flat in state {j} (W = "
            f"{W.tolist()}); the invariant-set algorithm needs 0 inside W"
        )
    power = np.eye(n)
    blocks = []
    support = np.zeros(n)  # h_{F_s}(e_j) = h_{F_s}(-e_j): W is symmetric
    for s in range(1, s_max + 1):
        blocks.append(power * W)  # the columns A_K^{s-1} W_j e_j
        support = support + np.abs(power) @ W
        power = A_K @ power
        alpha = float(np.max((np.abs(power) @ W) / W))
        if alpha <= epsilon / (epsilon + float(support.max())):
            G = np.hstack(blocks) / (1.0 - alpha)
            return RPISet(A_K, W, s, alpha, float(epsilon), G)
    raise ConfigError(
        f"tube.s_max: no s <= {s_max} meets the accuracy tube.epsilon = {epsilon:g} (alpha = "
        f"{alpha:.3g}); raise tube.s_max or tube.epsilon"
    )


@dataclass(frozen=True)
class TubeDesign:
    """The tube's design: the nominal FHOCP (``mpc``, an ``MPCDesign`` for ``LinearMPC``),
    the error's invariant set and the feedback that keeps the error in it."""

    mpc: MPCDesign  # the nominal's FHOCP: X' (-) F, U (-) K F, terminal polytope of K_f
    rpi: RPISet  # F
    K: np.ndarray  # (m, n) the tube's feedback u = v - K (x - z)
    W: np.ndarray  # (n,) the one-period disturbance box
    u_support: np.ndarray  # (m,) h_{K F}(e_j): U (-) K F moves each input bound in by this
    mu: np.ndarray  # (n,) the hold's excursion (0 without the intersample margin)

    @property
    def x_box(self) -> np.ndarray:
        """(n, 2) the nominal's state box X' (-) F (k >= 1)."""
        return np.column_stack(self.mpc.x_box(1))

    def metrics(self) -> dict:
        """What metrics.json reports of the tube (prefix ``tube_``)."""
        rpi = self.rpi
        return {
            "tube_W": self.W.tolist(),
            "tube_rpi_box": rpi.box.tolist(),
            "tube_rpi_s": rpi.s,
            "tube_rpi_alpha": rpi.alpha,
            "tube_rpi_epsilon": rpi.epsilon,
            "tube_K": self.K.tolist(),
            "tube_u_support": self.u_support.tolist(),
            "tube_x_box": self.x_box.tolist(),
            "tube_u_box": self.mpc.u_bounds.tolist(),
            "tube_hold_excursion": self.mu.tolist(),
        }


def design_tube(
    *,
    A_c: np.ndarray,
    B_c: np.ndarray,
    period: float,
    Q: np.ndarray,
    R: np.ndarray,
    horizon: int,
    u_bounds: np.ndarray,
    x_bounds: np.ndarray,
    W: np.ndarray,
    K: np.ndarray | None = None,
    epsilon: float = 1e-4,
    s_max: int = 1000,
    terminal: str = "polytope",
    intersample: bool = True,
    names: tuple[str, ...] = (),
) -> TubeDesign:
    """The tube's design for the nominal A_c (n, n), B_c (n, m) at period T [s].

    ``u_bounds`` (m, 2) and ``x_bounds`` (n, 2) the true boxes; ``W`` (n,) the one-period
    disturbance box; ``K`` (m, n) the tube's gain (None: the LQR gain of Q, R, which is also
    the nominal's terminal law K_f and P its DARE solution). ``intersample``: build on X less
    W + mu (the true constraints hold between the sampling instants), else on X (at the
    sampling instants only). ``terminal``: 'polytope' or 'none' (tracking). ``names``: the
    states' names then the inputs', for the messages. A ConfigError in one line when F
    leaves no feasible region.
    """
    A_d, B_d = zoh(A_c, B_c, period)
    P, K_f = dlqr(A_d, B_d, Q, R)
    K = K_f if K is None else np.asarray(K, dtype=float)
    W = np.asarray(W, dtype=float)
    u_bounds = np.asarray(u_bounds, dtype=float)
    x_bounds = np.asarray(x_bounds, dtype=float)
    n, m = B_d.shape
    names = tuple(names) or tuple(f"state {j}" for j in range(n)) + tuple(
        f"input {j}" for j in range(m)
    )
    rpi = minimal_rpi(A_d - B_d @ K, W, epsilon, s_max)
    F = rpi.box
    KF = rpi.gain_support(K)
    u_nom = np.column_stack([u_bounds[:, 0] + KF, u_bounds[:, 1] - KF])
    if np.any(u_nom[:, 0] >= 0) or np.any(u_nom[:, 1] <= 0):
        j = int(np.flatnonzero((u_nom[:, 0] >= 0) | (u_nom[:, 1] <= 0))[0])
        raise ConfigError(
            f"constraints.u_max: the tube's feedback K F takes up to {KF[j]:.4g} of "
            f"'{names[n + j]}' (bound {min(-u_bounds[j, 0], u_bounds[j, 1]):g}): no input is left "
            f"for the nominal (tube F box {np.round(F, 4).tolist()}); change tube.Q / tube.R"
        )
    x_max = np.max(np.abs(x_bounds), axis=1)
    u_bar = np.max(np.abs(u_bounds), axis=1)
    mu = intersample_margin(A_c, B_c, period, x_max, u_bar) if intersample else np.zeros(n)
    margin = W + mu if intersample else np.zeros(0)
    shrink = margin if intersample else np.zeros(n)
    lo, hi = x_bounds[:, 0] + shrink + F, x_bounds[:, 1] - shrink - F
    if np.any(lo >= 0) or np.any(hi <= 0):
        j = int(np.flatnonzero((lo >= 0) | (hi <= 0))[0])
        raise ConfigError(
            f"constraints.x_max: the tube leaves no feasible region: '{names[j]}' has the box "
            f"[{x_bounds[j, 0]:g}, {x_bounds[j, 1]:g}], the error set F takes {F[j]:.4g} and the "
            f"intersample margin {shrink[j]:.4g} of it (tube F box {np.round(F, 4).tolist()}); "
            f"another tube gain (tube.Q, tube.R) changes F"
        )
    radii = np.vstack([np.zeros(n), np.tile(F, (horizon, 1))])
    eye = np.eye(n)
    H = np.vstack([K_f, -K_f, eye, -eye])
    h = np.concatenate([u_nom[:, 1], -u_nom[:, 0], hi, -lo])
    if terminal == "polytope":
        H_f, h_f = maximal_admissible_set(A_d - B_d @ K_f, H, h)
    elif terminal == "none":
        H_f, h_f = np.zeros((0, n)), np.zeros(0)
    else:
        raise ConfigError(
            f"mpc.terminal = '{terminal}': scheme 'tube_mpc' keeps the FHOCP a QP; use "
            f"'polytope' (regulation) or 'none' (tracking)"
        )
    design = MPCDesign(
        A_d=A_d,
        B_d=B_d,
        A_c=A_c,
        B_c=B_c,
        period=period,
        Q=Q,
        R=R,
        P=P,
        K=K_f,
        horizon=horizon,
        u_bounds=u_nom,
        x_bounds=x_bounds,
        gamma=W,
        lipschitz=float(np.linalg.norm(A_d, 2)),
        radii=radii,
        terminal_H=H_f,
        terminal_h=h_f,
        rho_f=ellipsoid_level(P, H, h),
        terminal=terminal,
        x_margin=margin,
    )
    return TubeDesign(mpc=design, rpi=rpi, K=K, W=W, u_support=KF, mu=mu)


__all__ = ["RPISet", "TubeDesign", "design_tube", "minimal_rpi"]
