"""High-level MPC: the discrete-time FHOCP (28) on the nominal model, as a CasADi QP.

Design (done once, ``design_mpc``):
  * A_d, B_d: zero-order hold of the nominal linearisation at the MPC period T;
  * Pi = P and K from the DARE / discrete LQR (the paper's (33)-(34); u = -K x);
  * input bounds per input [lo + U_max, hi - U_max], the (18) u_bar_MPC = u_bar - U_max;
  * tightened state constraints X_k = X (-) B(r_k) (15): every bound of the box
    [lo, hi] moves inwards by r_k, r_k = gamma * sum_{i<k} L^i
    (23)/(27), L = ||A_d||_2 the Lipschitz constant of the nominal map, gamma the one-step
    residual bound left after the ISM;
  * terminal set: the maximal output-admissible polytope of u = -K x (Gilbert & Tan 1991)
    inside X_N and |K x| <= u_bar_MPC, which keeps the FHOCP a QP (SPEC 4.1 decision); the
    ellipsoid level rho_f of (19) is computed and reported beside it.

Solve (every MPC instant, ``LinearMPC.solve``): the condensed QP over U = (u_0..u_{N-1})
with a CasADi ``conic`` built once. The first prediction step may span a shorter interval
(asynchronous MPC, Sec. 6.2): its map is an input of the same build. A tracking MPC
(``reference=True``) takes the reference window x_ref (N + 1, n), u_ref (N, m) as further
inputs of the same build (do-mpc's time-varying parameters): no rebuild per step.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass, field

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.optimize

from mpcism_mj.errors import ConfigError, SolverError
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


def residual_bound(A_c: np.ndarray, rate_bound: np.ndarray, period: float) -> float:
    """One-step bound gamma on the nominal-vs-plant gap caused over ``period`` [s].

    A residual w(t) with |w_j(t)| <= rate_bound[j] (n,) entering x' = A x + w moves the
    state after T by |int_0^T e^{A s} w ds| <= sum_j rate_bound[j] int_0^T |e^{A s} e_j| ds
    (Euclidean norm; exact for one non-zero rate, valid for several).
    """
    if not np.any(rate_bound):
        return 0.0
    s = np.linspace(0.0, period, 201)
    columns = np.array([np.linalg.norm(scipy.linalg.expm(A_c * si), axis=0) for si in s])
    return float(np.trapezoid(columns, s, axis=0) @ np.abs(rate_bound))


def maximal_admissible_set(
    A_K: np.ndarray, H: np.ndarray, h: np.ndarray, max_steps: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """Maximal output-admissible set {x : H A_K^i x <= h, i >= 0} (Gilbert & Tan 1991).

    Adds the rows H A_K^t until none can be violated on the current set (an LP per row):
    the robust set of ``control.guarantees`` without a margin (rho = 0). Returns
    (H_f (p, n), h_f (p,)). Raises ConfigError if it does not terminate.
    """
    from mpcism_mj.control.guarantees import robust_admissible_set

    return robust_admissible_set(A_K, H, h, 0.0, max_steps)


def ellipsoid_level(P: np.ndarray, H: np.ndarray, h: np.ndarray) -> float:
    """Largest rho with {x' P x <= rho} inside {H x <= h}: min_i h_i^2 / (a_i' P^-1 a_i).

    A zero row a_i (a K row of an input the law does not use) constrains nothing (0 <= h_i):
    it is skipped, not divided by."""
    Pinv = np.linalg.inv(P)
    levels = [b**2 / q for a, b in zip(H, h, strict=True) if (q := a @ Pinv @ a) > 0]
    return float(min(levels, default=np.inf))


def design_mpc(
    A_c: np.ndarray,
    B_c: np.ndarray,
    period: float,
    Q: np.ndarray,
    R: np.ndarray,
    horizon: int,
    u_bounds: np.ndarray,
    x_bounds: np.ndarray,
    gamma: float,
    terminal: str = "polytope",
    robust: bool = False,
    aux_steps: int = 0,
    gamma_sup: float | None = None,
) -> MPCDesign:
    """Build the FHOCP data for the nominal linearisation (A_c (n, n), B_c (n, m)) at period
    T [s]; ``u_bounds`` (m, 2) the MPC's input box, ``x_bounds`` (n, 2) the true state box.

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
    ``gamma`` an (n,) array (``mpc.tightening = 'box'``): the residual bounded per component;
    the radii, the terminal set's margin and the Pontryagin differences are taken
    componentwise (``box_radii``; (30) with the Euclidean norms of gamma and r_N).
    """
    A_d, B_d = zoh(A_c, B_c, period)
    P, K = dlqr(A_d, B_d, Q, R)
    lipschitz = float(np.linalg.norm(A_d, 2))
    box = np.ndim(gamma) > 0
    if box:
        gamma = np.asarray(gamma, dtype=float)
        radii = box_radii(gamma, A_d, horizon)
    else:
        radii = tightening_radii(gamma, lipschitz, horizon)
    u_bounds = np.asarray(u_bounds, dtype=float)
    x_bounds = np.asarray(x_bounds, dtype=float)
    n = B_d.shape[0]
    x_margin = np.zeros(0)
    if robust and gamma_sup is not None:
        from mpcism_mj.control.guarantees import intersample_margin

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
        aux_radii = _aux_radii(float(np.linalg.norm(radii[horizon])),
                               float(np.linalg.norm(gamma)), A_K, P, aux_steps)  # fmt: skip
    else:
        aux_radii = _aux_radii(radii[horizon], gamma, A_K, P, aux_steps)
    margin = 0.0
    if terminal == "polytope" and robust:
        from mpcism_mj.control.guarantees import robust_admissible_set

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
        A_d=A_d, B_d=B_d, A_c=A_c, B_c=B_c, period=period, Q=Q, R=R, P=P, K=K,
        horizon=horizon, u_bounds=u_bounds, x_bounds=x_bounds, gamma=gamma, lipschitz=lipschitz,
        radii=radii, terminal_H=H_f, terminal_h=h_f, rho_f=rho_f, terminal=terminal,
        terminal_margin=margin, aux_radii=aux_radii, x_margin=x_margin,
    )  # fmt: skip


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


@dataclass(frozen=True)
class MPCSolution:
    """A solved FHOCP: the plan u_0..u_{N-1} (N, m), its cost and the solve time [us]."""

    plan: np.ndarray
    cost: float
    solve_us: float
    predicted: np.ndarray  # (N + 1, n) nominal prediction x_0..x_N


# Backends that print from C at every solve whatever their options say: OSQP's polish step
# writes "Polishing not needed - no active set detected at optimal point" with verbose off.
_PRINTS_AT_SOLVE = ("osqp",)


def _solver_options(name: str) -> dict:
    quiet = {
        "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
        "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True}},
        "qpoases": {"printLevel": "none", "sparse": False},
        "daqp": {},
        "proxqp": {"proxqp": {"eps_abs": 1e-9}},
        "highs": {"highs": {"output_flag": False}},
    }[name]
    return {"error_on_fail": False, **quiet}


class LinearMPC:
    """The FHOCP (28) as a condensed QP in U, CasADi ``conic`` built once.

    min_U  sum_{k<N} (x_k - r_k)' Q (x_k - r_k) + (u_k - v_k)' R (u_k - v_k)
             + (x_N - r_N)' P (x_N - r_N)
    s.t.   x_{k+1} = A_k x_k + B_k u_k,  u_lo <= u_k <= u_hi,  x_k in X_k (k = 1..N),
           H_f x_N <= h_f,
    with the reference window r_0..r_N, v_0..v_{N-1} (0 without ``reference``: regulation).
    (A_0, B_0) is the map over the first interval: T for a periodic MPC, the time to the
    next sampling instant for the asynchronous one (Sec. 6.2). One CasADi Function of
    (x0, A_0, B_0, warm start[, x_ref, u_ref]) does the condensing symbolically and calls the
    QP, so every first-interval length and every reference share one build; it is evaluated
    through preallocated NumPy buffers (``Function.buffer``), which skips CasADi's per-call
    argument conversion (most of the cost of a call for a QP this small). With
    ``design.terminal == 'ellipsoid'`` the terminal constraint is the ellipsoid (19)
    x_N' Pi x_N <= rho_f instead of the polytope, which makes the problem an NLP, solved by
    IPOPT behind the same interface (regulation only).
    """

    def __init__(self, design: MPCDesign, solver: str = "daqp", reference: bool = False) -> None:
        self.design = d = design
        self.solver_name = "ipopt" if d.terminal == "ellipsoid" else solver
        self.tracking = reference
        n, m, N = d.A_d.shape[0], d.B_d.shape[1], d.horizon
        self.n, self.m = n, m
        x0, warm = ca.MX.sym("x0", n), ca.MX.sym("warm", N * m)
        A0, B0 = ca.MX.sym("A0", n, n), ca.MX.sym("B0", n, m)
        x_ref, u_ref = ca.MX.sym("x_ref", (N + 1) * n), ca.MX.sym("u_ref", N * m)
        terms = self._terms(A0, B0, x0)
        if d.terminal == "ellipsoid":
            if reference:
                raise ConfigError("mpc.terminal: the ellipsoid (19) is for regulation only")
            U, excess, objective = self._nlp(terms, x0, A0, B0, warm)
            outputs = self._outputs(terms, U, excess, objective, x0, x_ref, u_ref)
        else:
            outputs = self._qp_outputs(terms, warm, solver, x0, x_ref, u_ref)
        head = [x0, A0, B0, warm]
        tail = [x_ref, u_ref] if reference else []
        self._function = ca.Function("fhocp_step", head + tail, outputs)
        # Buffers: inputs and outputs are dense, column-major, owned here for the run.
        self._x0, self._warm = np.zeros(n), np.zeros(N * m)
        self._A0, self._B0 = np.zeros(n * n), np.zeros(n * m)
        self.x_ref, self.u_ref = np.zeros((N + 1) * n), np.zeros(N * m)
        self._U, self._states = np.zeros(N * m), np.zeros(N * n)
        self._excess, self._cost = np.zeros(1), np.zeros(1)
        self._quiet = _quiet_c_stdout if self.solver_name in _PRINTS_AT_SOLVE else None
        results = (self._U, self._excess, self._states, self._cost)
        tail_args = [self.x_ref, self.u_ref] if reference else []
        args = [self._x0, self._A0, self._B0, self._warm, *tail_args]
        self._buffer, self._evaluate = _buffered(self._function, args, results)
        # The periodic MPC's first step is always T: the condensing (Gamma, Phi, the Hessian,
        # a few hundred kilo-flops for the arm of seven joints) depends on it only, so a
        # second function takes it as constants, evaluated once by CasADi from the same
        # expressions (bit for bit what the general function computes per call).
        self._fixed, self.fixed_function = None, None
        if d.terminal != "ellipsoid":
            fixed_terms = self._terms(A0, B0, x0, constant=(d.A_d, d.B_d))
            outputs = self._qp_outputs(fixed_terms, warm, solver, x0, x_ref, u_ref)
            function = ca.Function("fhocp_step_T", [x0, warm, *tail], outputs)
            self._fixed = _buffered(function, [self._x0, self._warm, *tail_args], results)
            self.fixed_function = function  # (x0, warm[, x_ref, u_ref]) -> outputs
        self._maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._period_key = round(d.period * 1e12)
        # The intersample margin asks x_0 itself to lie in X' (recursive after the first
        # solve: docs/guarantees.md); a start outside it is infeasible for this design.
        self._x0_box = d.x_box(0) if d.x_margin.size else None
        if self._x0_box is not None:  # the same box in floats (up to 1e-9), for ``solve``
            lo, hi = self._x0_box
            self._x0_limits = ((lo - 1e-9).tolist(), (hi + 1e-9).tolist())
        # The first call allocates the solver's work memory (milliseconds): do it here, at
        # build time, so that no solve in the loop pays for it.
        self._set_first_step(d.period)
        with _quiet_c_stdout():
            self._evaluate()
            if self._fixed is not None:
                self._fixed[1]()
        self._warm[:] = 0.0

    def _outputs(self, terms: tuple, U, excess, objective, x0, x_ref, u_ref) -> list:
        """[U, excess, x_1..x_N, cost (28)]: the solvers minimise U'(Gamma' Qb Gamma + Rb) U
        + 2 l' U; the FHOCP's cost adds the terms without U."""
        d, n, N = self.design, self.n, self.design.horizon
        Gamma, free, q_bar = terms[0], terms[1], terms[4]
        if self.tracking:
            e0, e_free = x0 - x_ref[:n], free - x_ref[n:]
            cost = objective + ca.bilin(ca.DM(d.Q), e0) + ca.bilin(q_bar, e_free)
            cost += ca.bilin(ca.DM(np.kron(np.eye(N), d.R)), u_ref)
        else:
            cost = objective + ca.bilin(ca.DM(d.Q), x0) + ca.bilin(q_bar, free)
        return [U, excess, free + ca.mtimes(Gamma, U), cost]

    def _qp_outputs(self, terms: tuple, warm, solver: str, x0, x_ref, u_ref) -> list:
        if self.tracking:
            terms = self._track(terms, x_ref, u_ref)
        U, excess, objective = self._qp(terms, warm, solver)
        return self._outputs(terms, U, excess, objective, x0, x_ref, u_ref)

    def _terms(self, A0, B0, x0, constant: tuple | None = None) -> tuple:
        """Symbolic condensed FHOCP with first step (A0, B0): X = free + Gamma U over x_1..x_N,
        free = Phi x0; the solvers minimise U' W U + 2 l' U. Returns (Gamma, free, W, l, Q_bar,
        Gamma' Q_bar). ``constant`` = (A0, B0) numeric: the parts that depend on the first
        step only (Gamma, Phi, W, Gamma' Q_bar) come as constants, evaluated by CasADi from
        the same expressions on the symbols A0, B0 (the same arithmetic, once)."""
        d = self.design
        n, m, N = self.n, self.m, d.horizon
        Ad, Bd = ca.DM(d.A_d), ca.DM(d.B_d)
        x_map, u_map = A0, ca.horzcat(B0, ca.DM.zeros(n, (N - 1) * m))
        phi_rows, gamma_rows = [x_map], [u_map]
        for k in range(1, N):
            x_map = ca.mtimes(Ad, x_map)
            u_map = ca.mtimes(Ad, u_map)
            u_map[:, k * m : (k + 1) * m] += Bd
            phi_rows.append(x_map)
            gamma_rows.append(u_map)
        Gamma, Phi = ca.vertcat(*gamma_rows), ca.vertcat(*phi_rows)
        q_bar = ca.DM(scipy.linalg.block_diag(*([d.Q] * (N - 1) + [d.P])))
        # Gamma' Qb once: mtimes of a list multiplies from the left, so this is the product
        # both the Hessian and the linear term start with.
        shaped = ca.mtimes(Gamma.T, q_bar)
        weight = ca.mtimes(shaped, Gamma) + ca.DM(np.kron(np.eye(N), d.R))
        if constant is not None:
            parts = ca.Function("fhocp_first_step", [A0, B0], [Gamma, Phi, weight, shaped])
            Gamma, Phi, weight, shaped = (ca.MX(v) for v in parts(*constant))
        free = ca.mtimes(Phi, x0)
        return Gamma, free, weight, ca.mtimes(shaped, free), q_bar, shaped

    def _track(self, terms: tuple, x_ref: ca.MX, u_ref: ca.MX) -> tuple:
        """The linear term of the tracking cost: Gamma' Qb (free - r_1..N) - Rb v."""
        Gamma, free, weight, _, q_bar, shaped = terms
        d, n, N = self.design, self.n, self.design.horizon
        r_bar = ca.DM(np.kron(np.eye(N), d.R))
        linear = ca.mtimes(shaped, free - x_ref[n:]) - ca.mtimes(r_bar, u_ref)
        return Gamma, free, weight, linear, q_bar, shaped

    def _x_limits(self) -> tuple[ca.DM, ca.DM]:
        """The tightened boxes X_1..X_N (15), stacked: (lower (N n,), upper (N n,))."""
        d = self.design
        boxes = [d.x_box(k) for k in range(1, d.horizon + 1)]
        return ca.DM(np.concatenate([b[0] for b in boxes])), ca.DM(
            np.concatenate([b[1] for b in boxes])
        )

    def _u_limits(self) -> tuple[ca.DM, ca.DM]:
        d = self.design
        return ca.DM(np.tile(d.u_bounds[:, 0], d.horizon)), ca.DM(
            np.tile(d.u_bounds[:, 1], d.horizon)
        )

    def _qp(self, terms: tuple, warm: ca.MX, solver: str):
        """The polytope (or no) terminal set: a QP with CasADi ``conic``."""
        d = self.design
        n, N, m = self.n, d.horizon, self.m
        Gamma, free, weight, linear = terms[:4]
        Hf = ca.DM(d.terminal_H)
        A = ca.vertcat(Gamma, ca.mtimes(Hf, Gamma[-n:, :]))
        x_lo, x_hi = self._x_limits()
        upper = ca.vertcat(x_hi - free, ca.DM(d.terminal_h) - ca.mtimes(Hf, free[-n:]))
        lower = ca.vertcat(x_lo - free, ca.DM.ones(d.terminal_h.size) * -ca.inf)
        try:
            with _quiet_c_stdout():
                qp = ca.conic(
                    "fhocp",
                    solver,
                    {"h": ca.Sparsity.dense(N * m, N * m),
                     "a": ca.Sparsity.dense(A.shape[0], N * m)},
                    _solver_options(solver),
                )  # fmt: skip
        except RuntimeError as exc:
            raise ConfigError(f"mpc.solver: CasADi cannot load '{solver}': {exc}") from None
        u_lo, u_hi = self._u_limits()
        res = qp(h=2.0 * weight, g=2.0 * linear, a=A, lba=lower, uba=upper, lbx=u_lo,
                 ubx=u_hi, x0=warm)  # fmt: skip
        U = res["x"]
        excess = ca.mmax(ca.vertcat(ca.mtimes(A, U) - upper, lower - ca.mtimes(A, U)))
        return U, excess, res["cost"]

    def _nlp(self, terms: tuple, x0: ca.MX, A0: ca.MX, B0: ca.MX, warm: ca.MX):
        """The ellipsoid x_N' Pi x_N <= rho_f (19): quadratic, so an NLP with IPOPT."""
        d = self.design
        n, N, m = self.n, d.horizon, self.m
        # nlpsol needs the problem on its own symbols, with p = (x0, A0, B0) packed.
        U_s, x0_s = ca.MX.sym("U", N * m), ca.MX.sym("x0", n)
        A0_s, B0_s = ca.MX.sym("A0", n, n), ca.MX.sym("B0", n, m)
        Gamma_s, free_s, weight_s, linear_s = self._terms(A0_s, B0_s, x0_s)[:4]
        X_s = free_s + ca.mtimes(Gamma_s, U_s)
        problem = {
            "x": U_s,
            "p": ca.vertcat(x0_s, ca.vec(A0_s), ca.vec(B0_s)),
            "f": ca.bilin(weight_s, U_s) + 2.0 * ca.dot(linear_s, U_s),
            "g": ca.vertcat(X_s, ca.bilin(ca.DM(d.P), X_s[-n:])),
        }
        options = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": False,
                   "ipopt.tol": 1e-10, "error_on_fail": False}  # fmt: skip
        nlp = ca.nlpsol("fhocp_ellipsoid", "ipopt", problem, options)
        x_lo, x_hi = self._x_limits()
        u_lo, u_hi = self._u_limits()
        res = nlp(x0=warm, p=ca.vertcat(x0, ca.vec(A0), ca.vec(B0)), lbx=u_lo, ubx=u_hi,
                  lbg=ca.vertcat(x_lo, -ca.inf), ubg=ca.vertcat(x_hi, d.rho_f))  # fmt: skip
        U = res["x"]
        Gamma, free = terms[0], terms[1]
        X = free + ca.mtimes(Gamma, U)
        terminal_excess = ca.bilin(ca.DM(d.P), X[-n:]) - d.rho_f
        excess = ca.mmax(ca.vertcat(X - x_hi, x_lo - X, terminal_excess))
        return U, excess, res["f"]

    def _set_first_step(self, first_period: float) -> None:
        key = round(first_period * 1e12)
        if key == self.__dict__.get("_loaded_key"):  # the buffers hold this map already
            return
        if key not in self._maps:
            d = self.design
            if abs(first_period - d.period) < 1e-12:
                A0, B0 = d.A_d, d.B_d
            else:
                A0, B0 = zoh(d.A_c, d.B_c, first_period)
            self._maps[key] = (A0.ravel(order="F").copy(), B0.ravel(order="F").copy())
        self._A0[:], self._B0[:] = self._maps[key]
        self._loaded_key = key

    def input_inverse(self, first_period: float | None = None) -> np.ndarray:
        """B^+ (m, n) of the map over ``first_period`` (default: T), cached: the reference
        window needs it at every MPC instant (``schemes.common.reference_window``)."""
        period = self.design.period if first_period is None else first_period
        key = round(period * 1e12)
        cache = self.__dict__.setdefault("_pinv", {})
        if key not in cache:
            cache[key] = np.linalg.pinv(self.first_step_map(period)[1])
        return cache[key]

    def first_step_map(self, first_period: float) -> tuple[np.ndarray, np.ndarray]:
        """(A_0 (n, n), B_0 (n, m)): the nominal map over the first interval, cached and
        returned read-only (the same arrays on every call)."""
        key = round(first_period * 1e12)
        cache = self.__dict__.setdefault("_first_maps", {})
        if key not in cache:
            self._set_first_step(first_period)
            n, m = self.n, self.m
            A0 = self._A0.reshape(n, n, order="F").copy()
            B0 = self._B0.reshape(n, m, order="F").copy()
            A0.flags.writeable = B0.flags.writeable = False
            cache[key] = (A0, B0)
        return cache[key]

    def set_reference(self, x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        """The window for the next solve: x_ref (N + 1, n) at k = 0..N, u_ref (N, m)."""
        self.x_ref[:] = x_ref.ravel()
        self.u_ref[:] = u_ref.ravel()

    def solve(self, x0: np.ndarray, first_period: float | None = None) -> MPCSolution:
        """Solve the FHOCP from x0 (n,); the first step spans ``first_period`` [s] (default
        T). Raises SolverError when the solver fails or the problem is infeasible, and
        for a non-finite x0 (a NaN start is no feasible start: it would otherwise reach the
        solver, whose answer to NaN bounds depends on the backend).
        """
        d = self.design
        x = np.asarray(x0).tolist()
        if not all(map(math.isfinite, x)):
            raise SolverError(f"{self.solver_name}: infeasible (x0 is not finite: {x})")
        if self._x0_box is not None:
            # x0 in X' (up to 1e-9), in floats: n comparisons cost less than four array calls
            low, high = self._x0_limits
            for j in range(self.n):
                if not low[j] <= x[j] <= high[j]:
                    raise SolverError(
                        f"{self.solver_name}: infeasible (x0 outside X less the intersample "
                        f"margin {d.x_margin.max():.3g})"
                    )
        self._set_first_step(d.period if first_period is None else first_period)
        self._x0[:] = x0
        buffer, evaluate = self._buffer, self._evaluate
        if self._fixed is not None and self._loaded_key == self._period_key:
            buffer, evaluate = self._fixed
        quiet = self._quiet() if self._quiet is not None else contextlib.nullcontext()
        with quiet:  # its stdout held back around the timed solve, not in it
            start = time.perf_counter()
            try:
                evaluate()
            except RuntimeError as exc:  # some backends (qpOASES) raise instead of flagging
                raise SolverError(f"{self.solver_name}: {str(exc).splitlines()[-1]}") from None
            solve_us = (time.perf_counter() - start) * 1e6
        stats = buffer.stats()
        U = self._U.copy()
        # U'U < inf means every entry is finite; only when it is not (a NaN or an inf, or an
        # overflow of the sum) is the entrywise check needed to tell.
        finite = U.dot(U) < np.inf or bool(np.all(np.isfinite(U)))
        if not stats.get("success", False) or not finite:
            raise SolverError(f"{self.solver_name}: {stats.get('return_status', 'failed')}")
        if self._excess[0] > 1e-6:
            raise SolverError(
                f"{self.solver_name}: infeasible (constraint excess {self._excess[0]:.2e})"
            )
        m, N = self.m, d.horizon
        self._warm[:-m], self._warm[-m:] = U[m:], U[-m:]
        return MPCSolution(
            plan=U.reshape(N, m),
            cost=float(self._cost[0]),
            solve_us=solve_us,
            predicted=np.concatenate((x0, self._states)).reshape(N + 1, self.n),
        )


def _buffered(function: ca.Function, args: list[np.ndarray], results) -> tuple:
    """(buffer, evaluate) of ``function`` on preallocated arrays (``Function.buffer``)."""
    buffer, evaluate = function.buffer()
    for j, arg in enumerate(args):
        buffer.set_arg(j, memoryview(arg))
    for j, out in enumerate(results):
        buffer.set_res(j, memoryview(out))
    return buffer, evaluate


@contextlib.contextmanager
def _quiet_c_stdout() -> Iterator[None]:
    """Silence what solver libraries print from C (qpOASES' banner, OSQP's setup at build and
    its polish line at every solve): file descriptor 1 goes to /dev/null meanwhile, and C's
    own stdout buffer is flushed there before it comes back (or the text would follow)."""
    fd = 1  # C's stdout, whatever sys.stdout is now (pytest's capture, a notebook's stream)
    try:
        saved = os.dup(fd)
    except OSError:  # no file descriptor 1 at all: nothing can be printed there
        yield
        return
    with contextlib.suppress(AttributeError, OSError, ValueError):
        sys.stdout.flush()  # Python's own text first, where it belongs
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), fd)
        try:
            yield
        finally:
            _flush_c_stdout()
            os.dup2(saved, fd)
            os.close(saved)


def _flush_c_stdout() -> None:
    """fflush(NULL): what C code wrote to stdout and the C library still holds."""
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL(None)
        except (OSError, TypeError):  # no C library to ask this way (Windows)
            _LIBC = False
    if _LIBC:
        _LIBC.fflush(None)


_LIBC: ctypes.CDLL | bool | None = None


# --- separable FHOCPs (issue 15: the arm of seven joints) -------------------------------------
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
        self._buffer, self._evaluate = _buffered(function, args, results)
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
