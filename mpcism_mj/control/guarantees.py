"""What the robust design needs to hold by construction (``docs/guarantees.md``).

* ``residual_bound``: the one-step bound of a residual with bounded rates, the gap it opens
  between the nominal x' = A x and the plant over one period.
* ``ResidualProblem``: what every residual bound here is taken over (the nominal model, the
  disturbance bounds, the integrator's step and the boxes); ``ism_residual``,
  ``open_loop_residual``, ``open_loop_bound`` and the discrete ISM's
  ``control.allocation.residual_design`` each take one.
* ``ism_residual``: the one-period bound gamma of the residual the continuous ISM leaves,
  for any sliding rows G (m, n) with G B invertible. In sliding mode the equivalent
  control is u_eq = -w_m - (G B)^-1 G B_perp w_u (Sigma' = 0), so the closed loop is
  x' = A x + B u_MPC + (I - P) B_perp w_u + B (u_ISM - u_eq), P = B (G B)^-1 G: the ISM
  re-injects the part P B_perp w_u of the unmatched term through B (zero only when
  G B_perp = 0, e.g. G = B'). The sliding condition is U_max_j >= |u_eq_j|, guaranteed
  when U_max_j >= W_j + c_j, c = |(G B)^-1 G B_perp| w_bar_u; where it fails the deficit
  d = (W + c - U_max)_+ is left to the MPC. A sampled sign law keeps z = (G B)^-1 Sigma
  within z_bar = tau (U_max + W + c) of 0 (tau the ISM period) when it dominates, and within
  z_bar + d s at the time s since the MPC instant when it does not (z drifts at the
  deficit's rate): phi is realigned at every MPC instant (Sigma = 0 there), and by parts
  int e^{A(T-s)} B (u_ISM - u_eq) ds = B q(T) + int A e^{A(T-s)} B q(s) ds with q(s) = z(s),
  |q_j(s)| <= z_bar_j + d_j s: the chattering (the z_bar part) and the deficit (the d s
  part) bounded together, their effect on x(T). The plant's first-order integrator
  (physics step dt) adds e_int = T dt / 2 || |A| v ||, v a bound of |x'|.
  gamma = sum_j rate_j int_0^T |e^{A s} e_j| ds + chattering + deficit + e_int, rate the
  componentwise bound of |(I - P) B_perp w_u|. The integrals are trapezoids on 201
  instants of the period, not a closed form: on the cart gamma = 0.0140269 differs from
  the same on 4001 instants by 1.4e-9 (measured; ``tests/test_gamma_terms.py`` holds it
  to an independent midpoint rule on the physics steps).
* ``robust_admissible_set``: a terminal polytope X_f with the margin the shifted-plan
  argument needs: every z within rho = gamma L^{N-1} of X_f keeps the auxiliary law's
  input and the state constraints and is mapped into X_f (Kolmanovsky and Gilbert 1998).
* ``intersample_margin``: what the state may do between two sampling instants under the
  hold. Within a period each component of the nominal x_nom(tau) = e^{A tau} x_k +
  Gamma(tau) u_k stays within mu of the segment joining its two end values (mu the largest
  gap over the boxes, exact on a fine grid of tau, linear in (x_k, u_k)); the true state is
  within the residual's sup over the period of x_nom. Moving every bound of the box in by
  gamma_sup + mu keeps the true constraints at every instant (``docs/guarantees.md``,
  section 3).
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import scipy.linalg
import scipy.optimize

from mpcism_mj._memo import design_memo
from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal.linear import zoh


@dataclass(frozen=True)
class ISMResidual:
    """The continuous ISM's residual bound and its parts (reported in metrics.json)."""

    gamma: float  # the one-period bound used by the tightening
    unmatched: float  # (I - P) B_perp w_u over T
    deficit: float  # the deficit's share of the ISM's band: d s in |z(s)| <= z_bar + d s, by parts
    chattering: float  # the sampled sign law's band z_bar, by parts (all of it when dominating)
    integration: float  # MuJoCo's integrator against the exact nominal map over T
    dominates: bool  # U_max_j >= W_j + c_j for every input
    margin: np.ndarray  # (m,) U_max - (W + c): the sliding condition's margin
    reinjected: np.ndarray  # (m,) c = |(G B)^-1 G B_perp| w_bar_u
    bound: np.ndarray  # (n,) the same bound per state component (``mpc.tightening = 'box'``)
    # The band of the measured z = (G B)^-1 Sigma the bound rests on, |z_j(s)| <= band_j +
    # drift_j s at the time s [s] since the MPC instant (checked on every run,
    # ``control.monitor.band_check``): z_bar and the deficit d of the derivation, widened by
    # what the two first-order integrations (the plant's step, phi's Euler) add to Sigma's
    # rate, at most e_j = (|(G B)^-1 G| |A| v)_j max(dt, tau): band = z_bar + tau e,
    # drift = d + (e - (U_max - W - c)_+)_+ (a dominating margin absorbs e).
    band: np.ndarray  # (m,) [input units s]
    drift: np.ndarray  # (m,) [input units]


def _exp_grid(A: np.ndarray, period: float, points: int = 201):
    """(s (points,), [e^{A s_k}]): the instants of [0, T] and the state maps the integrals
    below are taken on, computed once per bound."""
    s = np.linspace(0.0, period, points)
    return s, [scipy.linalg.expm(A * si) for si in s]


def _integral_of_columns(grid, M: np.ndarray, weight: np.ndarray | None = None) -> np.ndarray:
    """int_0^T |e^{A s} M e_j| w(s) ds per column j of M on ``grid`` (``_exp_grid``): (k,);
    ``weight`` w (points,) on the grid's instants, 1 when None."""
    s, maps = grid
    norms = np.array([np.linalg.norm(E @ M, axis=0) for E in maps])
    if weight is not None:
        norms = norms * weight[:, None]
    return np.trapezoid(norms, s, axis=0)


def _integral_of_entries(grid, M: np.ndarray, weight: np.ndarray | None = None) -> np.ndarray:
    """int_0^T |e^{A s} M| w(s) ds entrywise on ``grid``: (n, k), the componentwise gain of a
    bounded rate (``weight`` as in ``_integral_of_columns``)."""
    s, maps = grid
    values = np.array([np.abs(E @ M) for E in maps])
    if weight is not None:
        values = values * weight[:, None, None]
    return np.trapezoid(values, s, axis=0)


def sliding_margin(
    B: np.ndarray, G: np.ndarray, Umax: np.ndarray, W: np.ndarray, w_u: np.ndarray, nq: int
) -> tuple[np.ndarray, np.ndarray]:
    """(U_max - (W + c), c) per input (m,): the sliding condition's margin, with
    c = |(G B)^-1 G B_perp| w_u the unmatched part the ISM's channel re-injects.

    B (n, m), G (m, n); Umax, W (m,) [input units]; w_u (nq,) on the position derivatives.
    The ISM dominates where the margin is >= 0.
    """
    n = B.shape[0]
    E_u = np.zeros((n, nq))
    E_u[:nq, :nq] = np.eye(nq)
    c = np.abs(np.linalg.inv(G @ B) @ G @ E_u) @ w_u
    return Umax - (W + c), c


@design_memo
def residual_bound(A_c: np.ndarray, rate_bound: np.ndarray, period: float) -> float:
    """One-step bound gamma on the nominal-vs-plant gap caused over ``period`` [s].

    A residual w(t) with |w_j(t)| <= rate_bound[j] (n,) entering x' = A x + w (A_c (n, n))
    moves the state after T by |int_0^T e^{A s} w ds| <= sum_j rate_bound[j]
    int_0^T |e^{A s} e_j| ds (Euclidean norm; exact for one non-zero rate, valid for several).
    """
    if not np.any(rate_bound):
        return 0.0
    s = np.linspace(0.0, period, 201)
    columns = np.array([np.linalg.norm(scipy.linalg.expm(A_c * si), axis=0) for si in s])
    return float(np.trapezoid(columns, s, axis=0) @ np.abs(rate_bound))


@dataclass(frozen=True, kw_only=True)
class ResidualProblem:
    """What a residual bound is taken over, whatever the ISM (or none) that acts on it.

    The nominal x' = A x + B u (A (n, n), B (n, m)) with nq positions; the disturbance
    bounds W (m,) matched [input units] and w_u (nq,) unmatched, on the position
    derivatives; the plant's physics step ``physics_dt`` [s] (its first-order integrator's
    error); x_max (n,) and u_bar (m,) the largest |x_j|, |u_j| in the boxes. Passed as is,
    never converted: the bounds are computed from exactly these values.
    """

    A: np.ndarray
    B: np.ndarray
    W: np.ndarray
    w_u: np.ndarray
    nq: int
    physics_dt: float
    x_max: np.ndarray
    u_bar: np.ndarray


@design_memo
def ism_residual(
    problem: ResidualProblem,
    period: float,
    *,
    G: np.ndarray,
    Umax: np.ndarray,
    ism_period: float,
    variant: str = "sign",
    delta: float = 0.01,
) -> ISMResidual:
    """gamma over one MPC period ``period`` [s] for the continuous ISM (module docstring).

    ``problem``: the nominal model, the disturbance bounds and the boxes (``ResidualProblem``);
    G (m, n) the sliding rows, Umax (m,) the ISM's gain [input units], ``ism_period`` [s]
    (the integration term uses the problem's x_max, u_bar). ``variant``: 'sign', or
    'boundary' (|z| <= delta + tau (U + W + c) instead); 'filtered' is not covered: its
    chattering term is taken as the boundary layer's with delta = U_max * filter lag, which
    the residual monitor checks on the run.
    """
    A, B, W, w_u, nq = problem.A, problem.B, problem.W, problem.w_u, problem.nq
    physics_dt, x_max, u_bar = problem.physics_dt, problem.x_max, problem.u_bar
    n = B.shape[0]
    GB_inv = np.linalg.inv(G @ B)
    E_u = np.zeros((n, nq))
    E_u[:nq, :nq] = np.eye(nq)  # B_perp w_u: rates on the position derivatives
    P = B @ GB_inv @ G
    margin, c = sliding_margin(B, G, Umax, W, w_u, nq)
    deficit = np.maximum(0.0, -margin)
    rate = np.abs((np.eye(n) - P) @ E_u) @ w_u  # the deficit is in the band of z, below
    grid = _exp_grid(A, period)
    columns = _integral_of_columns(grid, np.eye(n))
    unmatched_part = float(columns @ rate)
    z_bar = ism_period * (Umax + W + c)
    if variant != "sign":
        z_bar = z_bar + delta
    # Sigma restarts from 0 at every MPC instant (``ContinuousISM.realign``): q(0) = 0, and
    # |q_j(s)| = |z_j(s)| <= z_bar_j + deficit_j s (the sign law opposes z from the last
    # sample on, u_eq outruns it by at most the deficit). By parts, with u = T - s:
    # |B e_j| (z_bar_j + deficit_j T) + int_0^T |e^{A u} A B e_j| (z_bar_j + deficit_j (T - u)) du.
    s_grid = grid[0]
    to_end = period - s_grid
    by_parts = np.linalg.norm(B, axis=0) + _integral_of_columns(grid, A @ B)
    drift = period * np.linalg.norm(B, axis=0) + _integral_of_columns(grid, A @ B, to_end)
    chattering = float(z_bar @ by_parts)
    deficit_part = float(deficit @ drift)
    v = np.abs(A) @ x_max + np.abs(B) @ (u_bar + W + c)
    integration = 0.5 * period * physics_dt * float(np.linalg.norm(np.abs(A) @ v))
    gamma = unmatched_part + chattering + deficit_part + integration
    sigma_rate = np.abs(GB_inv @ G) @ (np.abs(A) @ v) * max(physics_dt, ism_period)
    # Per component: the same terms with |.| entrywise instead of the Euclidean norm.
    entries = _integral_of_entries(grid, np.eye(n))
    by_parts_entries = np.abs(B) + _integral_of_entries(grid, A @ B)
    drift_entries = period * np.abs(B) + _integral_of_entries(grid, A @ B, to_end)
    bound = (
        entries @ rate
        + by_parts_entries @ z_bar
        + drift_entries @ deficit
        + 0.5 * period * physics_dt * (np.abs(A) @ v)
    )
    return ISMResidual(
        gamma=gamma,
        unmatched=unmatched_part,
        deficit=deficit_part,
        chattering=chattering,
        integration=integration,
        dominates=bool(np.all(margin >= 0)),
        margin=margin,
        reinjected=c,
        bound=bound,
        band=z_bar + ism_period * sigma_rate,
        drift=deficit + np.maximum(0.0, sigma_rate - np.maximum(margin, 0.0)),
    )


def open_loop_residual(problem: ResidualProblem, period: float) -> float:
    """gamma over ``period`` [s] without an ISM: the whole matched W through B and w_u, plus
    the integrator (``problem``: ``ResidualProblem``)."""
    A = problem.A
    rate, v = _open_loop_rates(problem)
    integration = 0.5 * period * problem.physics_dt * float(np.linalg.norm(np.abs(A) @ v))
    return residual_bound(A, rate, period) + integration


def open_loop_bound(problem: ResidualProblem, period: float) -> np.ndarray:
    """``open_loop_residual`` per state component (n,)."""
    A = problem.A
    rate, v = _open_loop_rates(problem)
    entries = _integral_of_entries(_exp_grid(A, period), np.eye(A.shape[0]))
    return entries @ rate + 0.5 * period * problem.physics_dt * (np.abs(A) @ v)


def _open_loop_rates(problem: ResidualProblem) -> tuple[np.ndarray, np.ndarray]:
    """The residual's rate bound (n,) without an ISM, and the bound v (n,) of |x'|."""
    A, B, W = problem.A, problem.B, problem.W
    rate = np.zeros(A.shape[0])
    rate[: problem.nq] = problem.w_u
    rate += np.abs(B) @ W
    return rate, np.abs(A) @ problem.x_max + np.abs(B) @ (problem.u_bar + W)


def intersample_margin(
    A: np.ndarray,
    B: np.ndarray,
    period: float,
    x_max: np.ndarray,
    u_bar: np.ndarray,
    points: int = 201,
) -> np.ndarray:
    """mu (n,): how far the nominal x' = A x + B u under a held u may leave, between the two
    ends of one period, the segment joining its end values, from any |x(0)| <= x_max (n,)
    with |u| <= u_bar (m,).

    The gap d(tau) = x(tau) - ((1 - tau/T) x(0) + tau/T x(T)) is linear in (x(0), u):
    d(tau) = C(tau) [x(0); u], so its largest value over the boxes is |C(tau)| [x_max; u_bar]
    exactly, taken on a grid of ``points`` instants. Between two grid points (spacing delta)
    d lies below its larger grid value plus (delta^2 / 8) sup |x''|, x'' = A^2 x + A B u and
    |x(tau)| <= max_tau |e^{A tau}| x_max + |Gamma(tau)| u_bar: that term is added.
    """
    x_max = np.asarray(x_max, dtype=float)
    u_bar = np.asarray(u_bar, dtype=float)
    n = A.shape[0]
    taus = np.linspace(0.0, period, points)
    maps = [zoh(A, B, float(tau)) for tau in taus]
    Phi_T, Gam_T = maps[-1]
    box = np.concatenate([x_max, u_bar])
    gap, x_sup = np.zeros(n), x_max.copy()
    for tau, (Phi, Gam) in zip(taus, maps, strict=True):
        s = tau / period
        C = np.hstack([Phi - (1 - s) * np.eye(n) - s * Phi_T, Gam - s * Gam_T])
        gap = np.maximum(gap, np.abs(C) @ box)
        x_sup = np.maximum(x_sup, np.abs(Phi) @ x_max + np.abs(Gam) @ u_bar)
    accel = np.abs(A @ A) @ x_sup + np.abs(A @ B) @ u_bar
    delta = period / (points - 1)
    return gap + delta**2 / 8.0 * accel


def _support(rows: np.ndarray, rho: float | np.ndarray) -> np.ndarray:
    """max of a z over the ball |z| <= rho (a scalar) or the box |z_i| <= rho_i (an (n,))
    for every row a: (p,)."""
    if np.ndim(rho) == 0:
        return float(rho) * np.linalg.norm(rows, axis=1)
    return np.abs(rows) @ np.asarray(rho, dtype=float)


def robust_admissible_set(
    A_K: np.ndarray,
    H: np.ndarray,
    h: np.ndarray,
    rho: float | np.ndarray,
    max_steps: int = 200,
) -> tuple[np.ndarray, np.ndarray]:
    """X_f = Y (-) D, Y the maximal robust positively invariant set of z+ = A_K z + d,
    d in D, inside {H z <= h} (Kolmanovsky and Gilbert 1998); D the ball |d| <= rho (rho a
    scalar) or the box |d_i| <= rho_i (rho an (n,), ``mpc.tightening = 'box'``).

    Y = {z : H A_K^i z <= h - sum_{j<i} support_D(rows of H A_K^j), i >= 0}, determined
    finitely by the LP redundancy test; the Pontryagin difference with D moves every row of
    Y inwards by its support (rho |row| for the ball). With rho = 0 this is the nominal
    maximal admissible set. Returns (H_f (p, n), h_f (p,)). Raises ConfigError if the set is
    empty or does not terminate.
    """
    rows, rhs = [H], [h.copy()]
    power = np.eye(A_K.shape[0])
    used = np.zeros_like(h)  # sum_{j<i} support_D(H A_K^j) per row
    rho_text = f"{np.max(rho):.3g}"
    for _ in range(max_steps):
        used = used + _support(H @ power, rho)
        power = power @ A_K
        cand, bound = H @ power, h - used
        if np.any(bound <= 0):
            raise ConfigError(
                "mpc: no robust terminal set: the residual margin rho = "
                f"{rho_text} exhausts the constraints; lower the disturbance bound or mpc.horizon"
            )
        G, g = np.vstack(rows), np.concatenate(rhs)
        redundant = True
        for a, b in zip(cand, bound, strict=True):
            res = scipy.optimize.linprog(-a, A_ub=G, b_ub=g, bounds=(None, None), method="highs")
            if res.status != 0 or -res.fun > b + 1e-9:
                redundant = False
                break
        if redundant:
            H_f = G
            h_f = g - _support(G, rho)
            if np.any(h_f <= 0):
                raise ConfigError(f"mpc: the robust terminal set is empty (rho = {rho_text})")
            return H_f, h_f
        rows.append(cand)
        rhs.append(bound)
    raise ConfigError(f"terminal set: no finite determination within {max_steps} steps")
