"""High-level MPC: the discrete-time FHOCP (28) on the nominal model, as a CasADi QP.

Design (done once, ``design_mpc``):
  * A_d, B_d: zero-order hold of the nominal linearisation at the MPC period T;
  * Pi = P and K from the DARE / discrete LQR (the paper's (33)-(34); u = -K x);
  * input bound u_bar_MPC = u_bar - U_max (18);
  * tightened state constraints X_k = X (-) B(r_k) (15), r_k = gamma * sum_{i<k} L^i
    (23)/(27), L = ||A_d||_2 the Lipschitz constant of the nominal map, gamma the one-step
    residual bound left after the ISM;
  * terminal set: the maximal output-admissible polytope of u = -K x (Gilbert & Tan 1991)
    inside X_N and |K x| <= u_bar_MPC, which keeps the FHOCP a QP (SPEC 4.1 decision); the
    ellipsoid level rho_f of (19) is computed and reported beside it.

Solve (every MPC instant, ``LinearMPC.solve``): the condensed QP over U = (u_0..u_{N-1})
with a CasADi ``conic`` built once; only the vectors (g, bounds) change with x0. The first
prediction step may span a shorter interval (asynchronous MPC, Sec. 6.2).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg
import scipy.optimize

from mpcism_mj.errors import ConfigError, SolverError
from mpcism_mj.nominal import zoh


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
    u_bar: float  # MPC input bound u_bar - U_max (18) [N]
    x_max: np.ndarray  # (n,) true state box
    gamma: float  # one-step residual bound used by the tightening
    lipschitz: float  # L = ||A_d||_2
    radii: np.ndarray  # (N + 1,) r_k, r_0 = 0
    terminal_H: np.ndarray  # (p, n) terminal polytope H x <= h
    terminal_h: np.ndarray  # (p,)
    rho_f: float  # ellipsoid level of (19), reported

    def x_bound(self, k: int) -> np.ndarray:
        """Tightened box half-widths of X_k (15): (n,)."""
        return self.x_max - self.radii[k]


def dlqr(A: np.ndarray, B: np.ndarray, Q: np.ndarray, R: np.ndarray):
    """Discrete LQR: (P (n, n) DARE solution, K (m, n)) with u = -K x."""
    P = scipy.linalg.solve_discrete_are(A, B, Q, R)
    K = np.linalg.solve(R + B.T @ P @ B, B.T @ P @ A)
    return P, K


def tightening_radii(gamma: float, lipschitz: float, horizon: int) -> np.ndarray:
    """r_k = gamma * sum_{i<k} L^i for k = 0..N, eqs. (23)/(27): (N + 1,)."""
    powers = lipschitz ** np.arange(horizon)
    return gamma * np.concatenate([[0.0], np.cumsum(powers)])


def residual_bound(A_c: np.ndarray, rate_bound: np.ndarray, period: float) -> float:
    """One-step bound gamma on the nominal-vs-plant gap caused over ``period`` [s].

    A residual w(t) with |w_j(t)| <= rate_bound[j] (n,) entering x' = A x + w moves the
    state after T by at most int_0^T ||e^{A s}||_2 ds * |rate_bound| (Euclidean norm).
    """
    if not np.any(rate_bound):
        return 0.0
    s = np.linspace(0.0, period, 201)
    norms = [np.linalg.norm(scipy.linalg.expm(A_c * si) @ np.diag(rate_bound), 2) for si in s]
    return float(np.trapezoid(norms, s))


def maximal_admissible_set(
    A_K: np.ndarray, H: np.ndarray, h: np.ndarray, max_steps: int = 200
) -> tuple[np.ndarray, np.ndarray]:
    """Maximal output-admissible set {x : H A_K^i x <= h, i >= 0} (Gilbert & Tan 1991).

    Adds the rows H A_K^t until none can be violated on the current set (an LP per row).
    Returns (H_f (p, n), h_f (p,)). Raises ConfigError if it does not terminate.
    """
    rows, rhs = [H], [h]
    power = np.eye(A_K.shape[0])
    for _ in range(max_steps):
        power = power @ A_K
        cand = H @ power
        G, g = np.vstack(rows), np.concatenate(rhs)
        redundant = True
        for a, b in zip(cand, h, strict=True):
            res = scipy.optimize.linprog(-a, A_ub=G, b_ub=g, bounds=(None, None), method="highs")
            if res.status != 0 or -res.fun > b + 1e-9:
                redundant = False
                break
        if redundant:
            return G, g
        rows.append(cand)
        rhs.append(h)
    raise ConfigError(f"terminal set: no finite determination within {max_steps} steps")


def ellipsoid_level(P: np.ndarray, H: np.ndarray, h: np.ndarray) -> float:
    """Largest rho with {x' P x <= rho} inside {H x <= h}: min_i h_i^2 / (a_i' P^-1 a_i)."""
    Pinv = np.linalg.inv(P)
    return float(min(b**2 / (a @ Pinv @ a) for a, b in zip(H, h, strict=True)))


def design_mpc(
    A_c: np.ndarray,
    B_c: np.ndarray,
    period: float,
    Q: np.ndarray,
    R: np.ndarray,
    horizon: int,
    u_bar: float,
    x_max: np.ndarray,
    gamma: float,
    terminal: str = "polytope",
) -> MPCDesign:
    """Build the FHOCP data for the nominal linearisation (A_c, B_c) at period T [s]."""
    A_d, B_d = zoh(A_c, B_c, period)
    P, K = dlqr(A_d, B_d, Q, R)
    lipschitz = float(np.linalg.norm(A_d, 2))
    radii = tightening_radii(gamma, lipschitz, horizon)
    x_bound_N = x_max - radii[horizon]
    if np.any(x_bound_N <= 0):
        raise ConfigError(
            f"mpc: the tightened state box X_N is empty (r_N = {radii[horizon]:.4g} >= "
            f"constraints.x_max); lower mpc.gamma or mpc.horizon"
        )
    n, m = B_d.shape
    eye = np.eye(n)
    H = np.vstack([K, -K, eye, -eye])
    h = np.concatenate([np.full(2 * m, u_bar), x_bound_N, x_bound_N])
    rho_f = ellipsoid_level(P, H, h)
    if terminal == "polytope":
        H_f, h_f = maximal_admissible_set(A_d - B_d @ K, H, h)
    else:
        H_f, h_f = np.zeros((0, n)), np.zeros(0)
    return MPCDesign(
        A_d=A_d, B_d=B_d, A_c=A_c, B_c=B_c, period=period, Q=Q, R=R, P=P, K=K,
        horizon=horizon, u_bar=u_bar, x_max=x_max, gamma=gamma, lipschitz=lipschitz,
        radii=radii, terminal_H=H_f, terminal_h=h_f, rho_f=rho_f,
    )  # fmt: skip


@dataclass(frozen=True)
class MPCSolution:
    """A solved FHOCP: the plan u_0..u_{N-1} (N, m), its cost and the solve time [us]."""

    plan: np.ndarray
    cost: float
    solve_us: float
    predicted: np.ndarray  # (N + 1, n) nominal prediction x_0..x_N


def _solver_options(name: str) -> dict:
    quiet = {
        "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
        "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True}},
        "qpoases": {"printLevel": "none", "sparse": False},
        "hpipm": {"hpipm": {"iter_max": 100}},
        "daqp": {},
        "proxqp": {"proxqp": {"eps_abs": 1e-9}},
        "highs": {"highs": {"output_flag": False}},
    }[name]
    return {"error_on_fail": False, **quiet}


class LinearMPC:
    """The FHOCP (28) as a condensed QP in U, CasADi ``conic`` built once.

    min_U  sum_{k<N} x_k' Q x_k + u_k' R u_k + x_N' P x_N
    s.t.   x_{k+1} = A_k x_k + B_k u_k,  |u_k| <= u_bar,  |x_k| <= x_max - r_k (k = 1..N),
           H_f x_N <= h_f.
    (A_0, B_0) is the map over the first interval: T for a periodic MPC, the time to the
    next sampling instant for the asynchronous one. The QP matrices are constants inside a
    CasADi Function of (x0, warm start), so a solve passes two small vectors; one Function
    is built per distinct first interval and cached.
    """

    def __init__(self, design: MPCDesign, solver: str = "qrqp") -> None:
        self.design = design
        self.solver_name = solver
        d = design
        self.n, self.m = d.A_d.shape[0], d.B_d.shape[1]
        N = d.horizon
        self._q_bar = scipy.linalg.block_diag(*([d.Q] * (N - 1) + [d.P]))
        self._r_bar = np.kron(np.eye(N), d.R)
        self._x_lim = np.concatenate([d.x_bound(k) for k in range(1, N + 1)])
        n_con = N * self.n + d.terminal_H.shape[0]
        try:
            self._qp = ca.conic(
                "fhocp",
                solver,
                {
                    "h": ca.Sparsity.dense(N * self.m, N * self.m),
                    "a": ca.Sparsity.dense(n_con, N * self.m),
                },
                _solver_options(solver),
            )
        except RuntimeError as exc:
            raise ConfigError(f"mpc.solver: CasADi cannot load '{solver}': {exc}") from None
        self._functions: dict[float, tuple[ca.Function, np.ndarray, np.ndarray]] = {}
        self._function(d.period)
        self._warm = np.zeros(N * self.m)

    def _condense(self, A0: np.ndarray, B0: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Prediction X = Phi x0 + Gamma U, X = (x_1..x_N): Phi (N n, n), Gamma (N n, N m)."""
        d = self.design
        n, m, N = self.n, self.m, d.horizon
        Phi = np.zeros((N * n, n))
        Gamma = np.zeros((N * n, N * m))
        A_step, B_step = A0, B0
        x_map, u_map = np.eye(n), np.zeros((n, N * m))
        for k in range(N):
            u_map = A_step @ u_map
            u_map[:, k * m : (k + 1) * m] += B_step
            x_map = A_step @ x_map
            Phi[k * n : (k + 1) * n] = x_map
            Gamma[k * n : (k + 1) * n] = u_map
            A_step, B_step = d.A_d, d.B_d
        return Phi, Gamma

    def _function(self, first_period: float) -> tuple[ca.Function, np.ndarray, np.ndarray]:
        key = round(first_period, 12)
        if key in self._functions:
            return self._functions[key]
        d = self.design
        if abs(first_period - d.period) < 1e-12:
            A0, B0 = d.A_d, d.B_d
        else:
            A0, B0 = zoh(d.A_c, d.B_c, first_period)
        Phi, Gamma = self._condense(A0, B0)
        H = 2.0 * (Gamma.T @ self._q_bar @ Gamma + self._r_bar)
        F = 2.0 * Gamma.T @ self._q_bar @ Phi  # linear term g = F x0
        A = np.vstack([Gamma, d.terminal_H @ Gamma[-self.n :]])
        x0 = ca.MX.sym("x0", self.n)
        warm = ca.MX.sym("warm", Gamma.shape[1])
        free = ca.mtimes(ca.DM(Phi), x0)
        upper = ca.vertcat(
            ca.DM(self._x_lim) - free,
            ca.DM(d.terminal_h) - ca.mtimes(ca.DM(d.terminal_H), free[-self.n :]),
        )
        lower = ca.vertcat(-ca.DM(self._x_lim) - free, ca.DM.ones(d.terminal_h.size) * -ca.inf)
        bound = ca.DM.ones(Gamma.shape[1]) * d.u_bar
        res = self._qp(h=ca.DM(H), g=ca.mtimes(ca.DM(F), x0), a=ca.DM(A), lba=lower, uba=upper,
                       lbx=-bound, ubx=bound, x0=warm)  # fmt: skip
        slack = ca.vertcat(
            ca.mtimes(ca.DM(A), res["x"]) - upper, lower - ca.mtimes(ca.DM(A), res["x"])
        )
        function = ca.Function("fhocp_step", [x0, warm], [res["x"], ca.mmax(slack)])
        # The first call of a CasADi Function allocates its work memory (milliseconds); do
        # it here, at build time, so that no solve in the loop pays for it.
        function(np.zeros(self.n), np.zeros(Gamma.shape[1]))
        self._functions[key] = (function, Phi, Gamma)
        return self._functions[key]

    def solve(self, x0: np.ndarray, first_period: float | None = None) -> MPCSolution:
        """Solve the FHOCP from x0 (n,) [m, m/s]; the first step spans ``first_period`` [s]
        (default T). Raises SolverError when the solver fails or the problem is infeasible.
        """
        d = self.design
        function, Phi, Gamma = self._function(d.period if first_period is None else first_period)
        start = time.perf_counter()
        try:
            U_dm, violation = function(x0, self._warm)
        except RuntimeError as exc:  # some backends (qpOASES) raise instead of flagging
            raise SolverError(f"{self.solver_name}: {str(exc).splitlines()[-1]}") from None
        solve_us = (time.perf_counter() - start) * 1e6
        stats = function.stats()
        U = np.asarray(U_dm).ravel()
        if not stats.get("success", False) or not np.all(np.isfinite(U)):
            raise SolverError(f"{self.solver_name}: {stats.get('return_status', 'failed')}")
        if float(violation) > 1e-6:
            raise SolverError(
                f"{self.solver_name}: infeasible (constraint excess {float(violation):.2e})"
            )
        m = self.m
        self._warm = np.concatenate([U[m:], U[-m:]])
        states = (Phi @ x0 + Gamma @ U).reshape(d.horizon, self.n)
        X = np.vstack([x0, states])
        cost = sum(X[k] @ d.Q @ X[k] for k in range(d.horizon)) + X[-1] @ d.P @ X[-1]
        cost += U @ self._r_bar @ U
        return MPCSolution(plan=U.reshape(d.horizon, m), cost=float(cost), solve_us=solve_us,
                           predicted=X)  # fmt: skip
