"""Bounded ISM, residual bound and dynamic input allocation of the multirate scheme (Sec. 5).

Allocation rule (Raimondo et al. 2014, as summarised in Sec. 5 of the paper). A table of
rows (r_j, U_j), r_0 = 0 < r_1 < ..., U_0 >= U_1 >= ... >= 0 [N]. At each MPC instant,
with the measured x, the ISM gets U_ism = U_j for the last row with r_j <= |x| (Euclidean;
U_j capped at ``ism.Umax``):
little ISM authority far from the origin, where the MPC needs the input range to stay
feasible, more near it for stronger rejection. The MPC of that period is the FHOCP with
input bound u_bar - U_ism (18) and tightening radii (27) built from gamma(U_ism) below;
one ``LinearMPC`` per level is built once. If the FHOCP of the chosen level is infeasible,
the levels with less ISM (more MPC input) are tried in turn before the supervisor's
fallback; each such retry is counted. Since |u_MPC| <= u_bar - U_ism and |u_ISM| <= U_ism,
|u| <= u_bar always holds without saturation.

Residual bound. Over one ISM period tau = T / M the plant is x_{t+1} = A_d x_t + B_d u_t + d_t.
With the unsaturated law (26) the deviation e = x - x_hat from the nominal prediction
(e = 0 at the MPC instant) obeys

    e_{t+1} = Pi A_d e_t + rho_t,   rho_t = Pi d_t + P_B (d_t - d_hat_t),

with P_B = B_d (C B_d)^-1 C and Pi = I - P_B (Pi B_d = 0: the matched part B_d w_m of d_t is
cancelled, what is left is the unmatched part and the estimate error). Bounds, per ISM step:

    |d_t - d_hat_t| <= Delta_d = |B_d| Delta_m + 2 (gamma_u + e_int)   (estimate on)
    |d_t - d_hat_t| <= Delta_0 = |B_d| W + gamma_u + e_int, rho_t = d_t  (estimate off)
    |rho_t| <= rho_bar = ||Pi|| (gamma_u + e_int) + ||P_B|| Delta_d   (estimate on)

where W bounds |w_m| [N], Delta_m [N] bounds the change of the matched force between two
consecutive ISM steps (``discrete_ism.delta``, or derived: W a_max tau for the paper's
W sin(x2), a_max the largest |x2'| over X and |u| <= u_bar; 2 W for Coulomb friction, which
reverses; 0 for a constant force) and gamma_u = int_0^tau ||e^{A s} E|| ds |w_u| the effect
of the unmatched term over tau. e_int = tau dt / 2 || |A| v || bounds the gap between the
plant's first-order integrator (physics step dt) and the exact nominal map over tau, with
v = |A| x_max + |B| (u_bar + W) a bound of |x'| (componentwise). Delta_0 also bounds the very
first ISM step, where no residual has been observed yet (d_hat_0 = 0). Over one MPC period
(M ISM steps) and with the ISM clipped at U_ism, which leaves at most max(0, W - U_ism) of
the matched force unrejected,

    gamma(U_ism) = sum_{j<M} ||(Pi A_d)^j||_2 rho_bar + g_T max(0, W - U_ism),

g_T = int_0^T ||e^{A s} B|| ds the effect of a unit force over T. Without ISM,
gamma = gamma_u(T) + g_T W + e_int(T), the open-loop bound of the continuous scheme plus
the integration gap. This gamma is the one-step (per MPC period) bound used in the
tightening (27). It assumes that the clipped ISM still delivers U_ism against w_m and that
U_ism leaves room for the correction term of (26) (with U_ism = W exactly, an error made
while clipped is never corrected); the residual monitor checks the assumptions in every run
(observed |d - d_hat| against Delta_d per ISM step, observed |x - x_hat| at each MPC instant
against gamma(U_ism)).
"""

from __future__ import annotations

import bisect
import dataclasses
import time
from dataclasses import dataclass

import numpy as np
import scipy.linalg

from mpcism_mj._memo import design_memo
from mpcism_mj.control.discrete_ism import sliding_projection
from mpcism_mj.control.guarantees import ResidualProblem, residual_bound
from mpcism_mj.control.mpc import LinearMPC, MPCDesign, MPCSolution
from mpcism_mj.errors import SolverError


@dataclass(frozen=True)
class ResidualBound:
    """The residual-bound formula of the module docstring, evaluated for one design."""

    ism: bool  # False: no ISM at all, gamma is the open-loop bound over T
    estimate: bool  # d_hat = d_{t-1} (True) or 0
    W: np.ndarray  # (m,) matched bound per input [N, N m]
    delta_m: np.ndarray  # (m,) matched change between two ISM steps
    b: float  # ||B_d||_F over tau
    gamma_u: float  # unmatched effect over tau (state norm)
    pi_norm: float  # ||Pi||_2
    pb_norm: float  # ||P_B||_2
    growth: float  # sum_{j<M} ||(Pi A_d)^j||_2
    g_T: np.ndarray  # (m,) effect of a unit matched force on each input over T (state norm)
    gamma_u_T: float  # unmatched effect over T
    e_int: float  # plant integrator vs exact nominal map over tau
    e_int_T: float  # the same over T
    powers: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # ||(Pi A_d)^j||
    jumps: int = 0  # at most this many ISM steps per MPC period with a reversal of w_m
    jump: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # its size (m,)
    lip_tau: float = 1.0  # max_{s <= tau} ||e^{A s}||_2
    g_tau: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros(0))  # (m,) g_T over tau

    def gamma_sup(self, gamma: float, U_ism: np.ndarray) -> float:
        """A bound of the residual at every instant of the period, not only at the ISM
        instants, for the intersample margin: within an ISM step the deviation e_j at its
        start grows by at most max_s ||e^{A s}|| and the held u_ISM (|u_ISM| <= U_ism) with
        the matched force (|w_m| <= W) and w_u act unopposed, ``gamma`` the bound at the
        instants: lip_tau gamma + g_tau (U_ism + W) + gamma_u + e_int."""
        U = np.asarray(U_ism, dtype=float)
        return self.lip_tau * gamma + _dot(self.g_tau, U + self.W) + self.gamma_u + self.e_int

    @property
    def estimate_error(self) -> float:
        """Delta_d: design bound of the observed |d_t - d_hat_t| per ISM step (state norm)."""
        if self.estimate:
            return self.b * _norm(self.delta_m) + 2.0 * (self.gamma_u + self.e_int)
        return self.first_step

    @property
    def step_bound(self) -> float:
        """What one ISM step's observed |d - d_hat| may reach: Delta_d, plus |B_d| times a
        reversal of w_m at the (at most ``jumps`` per period) steps that carry one."""
        if self.jumps and self.estimate:
            return self.estimate_error + self.b * _norm(self.jump)
        return self.estimate_error

    @property
    def first_step(self) -> float:
        """Delta_0: bound of |d_t| itself, the estimate error when d_hat = 0."""
        return self.b * _norm(self.W) + self.gamma_u + self.e_int

    @property
    def rho_bar(self) -> float:
        """Bound of the per-ISM-step residual rho_t left by the unsaturated ISM."""
        if self.estimate:
            return self.pi_norm * (self.gamma_u + self.e_int) + self.pb_norm * self.estimate_error
        return self.estimate_error

    def gamma(self, U_ism: np.ndarray) -> float:
        """One-MPC-period residual bound for ISM authority U_ism (m,) (used in (27))."""
        if not self.ism:
            return self.gamma_u_T + _dot(self.g_T, self.W) + self.e_int_T
        unrejected = np.maximum(0.0, self.W - np.asarray(U_ism, dtype=float))
        gamma = self.growth * self.rho_bar + _dot(self.g_T, unrejected)
        if self.jumps and self.estimate:
            # A reversal makes d_hat = d_{t-1} wrong by |B_d| jump at that step only: the
            # J worst-placed steps of the period carry it (the smooth part is in rho_bar).
            worst = np.sort(self.powers)[::-1][: self.jumps].sum()
            gamma += float(worst) * self.pb_norm * self.b * _norm(self.jump)
        return gamma


def _norm(v: np.ndarray) -> float:
    """Euclidean norm; |v| itself for one entry (the single-input formula, exactly)."""
    v = np.atleast_1d(v)
    return abs(float(v[0])) if v.size == 1 else float(np.linalg.norm(v))


def _dot(a: np.ndarray, b: np.ndarray) -> float:
    a, b = np.atleast_1d(a), np.atleast_1d(b)
    return float(a[0] * b[0]) if a.size == 1 else float(a @ b)


@design_memo
def residual_design(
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
) -> ResidualBound:
    """Evaluate the norms of the residual-bound formula (module docstring) for ``problem``
    (``control.guarantees.ResidualProblem``: the nominal (A (n, n), B (n, m)), the matched
    bounds W (m,) and unmatched ones w_u (nq,), physics step dt [s], state box half-widths
    x_max (n,) and input bounds u_bar (m,), the largest |u_j|), with the sliding rows C (m, n),
    ISM period tau [s], M = T / tau ISM steps per MPC period and changes delta_m (m,).
    ``estimate``: the discrete ISM's disturbance estimate is on; ``ism`` False: no ISM at all;
    ``jumps``: at most that many reversals of w_m a period, each a change of ``jump`` (m,)."""
    A_c, B_c, nq, W, unmatched = problem.A, problem.B, problem.nq, problem.W, problem.w_u
    physics_dt, x_max, u_bar = problem.physics_dt, problem.x_max, problem.u_bar
    n, m = B_c.shape
    C = np.atleast_2d(np.asarray(C, dtype=float))
    W, delta_m = np.atleast_1d(np.asarray(W, float)), np.atleast_1d(np.asarray(delta_m, float))
    u_bar = np.atleast_1d(np.asarray(u_bar, float))
    A_d, B_d, P_B = sliding_projection(A_c, B_c, C, ism_period)
    Pi = np.eye(n) - P_B
    step = Pi @ A_d
    power, growth, powers = np.eye(n), 0.0, []
    for _ in range(mpc_every_ism):
        powers.append(float(np.linalg.norm(power, 2)))
        growth += powers[-1]
        power = step @ power
    rate_u = np.zeros(n)
    rate_u[:nq] = unmatched
    period = ism_period * mpc_every_ism
    if m == 1:
        rate = np.abs(A_c) @ np.asarray(x_max) + np.abs(B_c[:, 0]) * float(u_bar[0] + W[0])
    else:
        rate = np.abs(A_c) @ np.asarray(x_max) + np.abs(B_c) @ (u_bar + W)
    accel = float(np.linalg.norm(np.abs(A_c) @ rate))
    g_T = np.array([residual_bound(A_c, np.abs(B_c[:, j]), period) for j in range(m)])
    g_tau = np.array([residual_bound(A_c, np.abs(B_c[:, j]), ism_period) for j in range(m)])
    lip_tau = max(
        float(np.linalg.norm(scipy.linalg.expm(A_c * s), 2))
        for s in np.linspace(0.0, ism_period, 11)
    )
    return ResidualBound(
        ism=ism,
        estimate=estimate,
        W=W,
        delta_m=delta_m,
        b=float(np.linalg.norm(B_d)),
        gamma_u=residual_bound(A_c, rate_u, ism_period),
        pi_norm=float(np.linalg.norm(Pi, 2)),
        pb_norm=float(np.linalg.norm(P_B, 2)),
        growth=growth,
        g_T=g_T,
        gamma_u_T=residual_bound(A_c, rate_u, period),
        e_int=0.5 * ism_period * physics_dt * accel,
        e_int_T=0.5 * period * physics_dt * accel,
        powers=np.array(powers),
        jumps=int(jumps),
        jump=np.zeros(m) if jump is None else np.asarray(jump, dtype=float),
        lip_tau=lip_tau,
        g_tau=g_tau,
    )


def derived_delta(
    kind: str, W: np.ndarray, A_c: np.ndarray, B_c: np.ndarray, nq: int, x_max, u_bar, tau
) -> np.ndarray:
    """Delta_m (m,) for a disturbance kind: the largest change of w_m between two ISM steps.

    'paper' (W sin(v)): |d/dt w_m_j| <= W_j |v_j'| <= W_j a_max, a_max = max over the velocity
    rows of sum_j |A_ij| x_max_j + sum_k |B_ik| (u_bar_k + W_k); 'friction' and a user's
    kind without a stated change bound: 2 W (a reversal); 'constant', 'none': 0.
    """
    W = np.atleast_1d(np.asarray(W, dtype=float))
    u_bar = np.atleast_1d(np.asarray(u_bar, dtype=float))
    if kind == "paper":
        rows = slice(nq, A_c.shape[0])
        if B_c.shape[1] == 1:
            a_max = np.abs(A_c[rows]) @ np.asarray(x_max) + np.abs(B_c[rows, 0]) * float(
                u_bar[0] + W[0]
            )
        else:
            a_max = np.abs(A_c[rows]) @ np.asarray(x_max) + np.abs(B_c[rows]) @ (u_bar + W)
        return W * float(np.max(a_max)) * tau
    if kind in ("constant", "none"):
        return np.zeros_like(W)
    return 2.0 * W


@dataclass(frozen=True)
class AllocationLevel:
    """One row of the allocation table, with the MPC built for it."""

    threshold: float  # |x| from which this level applies
    U_ism: np.ndarray  # (m,) ISM authority per input
    gamma: float | np.ndarray  # one-MPC-period residual bound: a ball radius, or (n,) a box
    design: MPCDesign  # u_bar = u_bar_true - U_ism
    mpc: LinearMPC
    terms: dict[str, np.ndarray] | None = None  # the box bound's parts (n,) each, when derived


class AllocatedMPC:
    """One FHOCP per allocation level, with the ``LinearMPC`` interface the supervisor uses.

    ``select(x)`` picks the level from |x| at an MPC instant; ``solve`` solves that level's
    FHOCP and, if it is infeasible, the levels with less ISM in turn (``retries`` counts
    them); ``used`` is the level whose plan was returned (or the last one tried), and
    ``design`` is its design (the supervisor's fallback law clips with its u_bar).
    """

    def __init__(self, levels: list[AllocationLevel], rule: str = "threshold") -> None:
        self.levels = levels
        self.tracking = levels[0].mpc.tracking
        self.rule = rule
        self.current: int | None = None  # the feasibility rule's level in use
        self.probes = 0  # feasibility rule: levels with more ISM tried and found infeasible
        self._thresholds = [level.threshold for level in levels]
        self.selected = 0
        self.used = 0
        self.retries = 0
        self.level_counts = [0] * len(levels)

    @property
    def design(self) -> MPCDesign:
        return self.levels[self.used].design

    @property
    def x_ref(self) -> np.ndarray:
        return self.levels[self.used].mpc.x_ref

    @property
    def u_ref(self) -> np.ndarray:
        return self.levels[self.used].mpc.u_ref

    def set_reference(self, x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        for level in self.levels:
            level.mpc.set_reference(x_ref, u_ref)

    def select(self, x: np.ndarray) -> int:
        """The level for the measured x (n,): the threshold rule's last row with threshold
        <= |x|; the feasibility rule's (see ``solve``) is decided when solving."""
        if self.rule == "feasibility":
            self.selected = self.used = self.current if self.current is not None else 0
        else:
            self.selected = self.used = self.level_of(x)
        return self.selected

    def _solve_feasibility(self, x0: np.ndarray, first_period: float | None) -> MPCSolution:
        """The feasibility rule, monotone by design: at the first instant, the level with
        the most ISM authority whose FHOCP is feasible; after that, one level up (more ISM)
        when its FHOCP is feasible, else the current one, which the shifted-plan argument
        keeps feasible. It never moves to less ISM (if the current level ever turned out
        infeasible, the lower levels would be tried and counted in ``retries``)."""
        start = time.perf_counter()
        last = len(self.levels) - 1
        if self.current is None:
            order, first = list(range(last + 1)), True
        else:
            order = ([self.current - 1] if self.current > 0 else []) + [self.current]
            order += list(range(self.current + 1, last + 1))
            first = False
        for pos, j in enumerate(order):
            self.used = j
            try:
                solution = self.levels[j].mpc.solve(x0, first_period)
            except SolverError:
                if j == last and pos == len(order) - 1:
                    raise
                if first or (self.current is not None and j < self.current):
                    self.probes += 1  # a level with more ISM is not yet feasible
                else:
                    self.retries += 1  # the level in use failed: not by design
                continue
            self.current = self.selected = j
            self.level_counts[j] += 1
            spent = (time.perf_counter() - start) * 1e6
            return dataclasses.replace(solution, solve_us=spent) if pos else solution
        raise SolverError("allocation: no level tried")  # unreachable

    def solve(self, x0: np.ndarray, first_period: float | None = None) -> MPCSolution:
        """The selected level's FHOCP, else the next levels down; the time of all attempts."""
        if self.rule == "feasibility":
            return self._solve_feasibility(x0, first_period)
        start = time.perf_counter()
        last = len(self.levels) - 1
        for j in range(self.selected, last + 1):
            self.used = j
            try:
                solution = self.levels[j].mpc.solve(x0, first_period)
            except SolverError:
                if j == last:
                    raise  # every level tried: the supervisor falls back
                self.retries += 1
                continue
            self.level_counts[j] += 1
            if j == self.selected:
                return solution
            spent = (time.perf_counter() - start) * 1e6
            return dataclasses.replace(solution, solve_us=spent)
        raise SolverError("allocation: no level selected")  # unreachable: selected <= last

    def describe(self) -> list[dict]:
        """The levels as JSON-able rows for the metrics."""
        rows = []
        for lv, count in zip(self.levels, self.level_counts, strict=True):
            row = {
                "threshold": lv.threshold,
                "U_ism": _scalar_or_list(lv.U_ism),
                "u_bar_mpc": _scalar_or_list(lv.design.u_bounds[:, 1]),
                "gamma": lv.gamma if np.ndim(lv.gamma) == 0 else np.asarray(lv.gamma).tolist(),
                "radii": lv.design.radii.tolist(),
                "mpc_instants": count,
            }
            if lv.terms is not None:
                row["gamma_terms"] = {k: v.tolist() for k, v in lv.terms.items()}
            rows.append(row)
        return rows

    def level_of(self, x0: np.ndarray) -> int:
        """The level |x0| selects, without changing the state."""
        return bisect.bisect_right(self._thresholds, float(np.sqrt(x0.dot(x0)))) - 1


def _scalar_or_list(values: np.ndarray) -> float | list[float]:
    values = np.atleast_1d(values)
    return float(values[0]) if values.size == 1 else [float(v) for v in values]
