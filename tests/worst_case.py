"""Worst cases of the one-period residual, computed without the derivation of gamma.

``mpcism_mj.control.guarantees.ism_residual`` bounds each part of the residual the continuous
ISM leaves over one MPC period T by integrals of column norms of e^{A s} (trapezoid on 201
instants) and the triangle inequality (docs/guarantees.md, section 1). This module finds, by
other means, how large each part can actually get for disturbances within the declared
bounds, so that a test can hold every term to "is it a bound?" and "is it attained?":

* Exact discrete maps. The inputs are held over each physics step dt (the plant's own
  steps), so the effect at T of a piecewise-constant signal is exactly linear in its values:
  column k of the map is e^{A (T - (k+1) h)} int_0^h e^{A s} ds M (Van Loan's block
  exponential), ``effect_matrix``.
* The worst case of a linear effect over box-bounded signals: per component a linear
  programme (``scipy.optimize.linprog``), for the Euclidean norm a search over directions d of
  the same linear programme (max_v d' M v), the best direction then realised by a signal whose
  effect is simulated: ``worst_norm`` returns |M v| of an admissible v, a value some
  disturbance really reaches.
* MuJoCo's step as it is: the plant's physics step is linear for these models, so probing
  ``mj_step`` with unit states and inputs gives its map x+ = F x + G_u u exactly
  (``mujoco_step_map``); the integrator's part of the residual is then the gap between F^K
  and the exact map, maximised over the state and input boxes.
* The sampled sign ISM, simulated on that map for a batch of disturbance sequences at once
  (``simulate_ism``), with the law re-implemented here (z = (G B)^-1 Sigma, u_ISM = -U sgn z,
  phi advanced by Euler, realigned at the period's start) and checked against the package's
  ``ContinuousISM`` in the tests; the sequences are searched by ``search_ism`` (constant,
  one-switch and local block-flip search over bang-bang sequences).
"""

from __future__ import annotations

from dataclasses import dataclass
from functools import cached_property

import mujoco
import numpy as np
import scipy.linalg
import scipy.optimize


def van_loan(A: np.ndarray, M: np.ndarray, h: float) -> tuple[np.ndarray, np.ndarray]:
    """(e^{A h} (n, n), int_0^h e^{A s} ds M (n, p)) from one block exponential."""
    n, p = M.shape
    block = np.zeros((n + p, n + p))
    block[:n, :n], block[:n, n:] = A * h, M * h
    E = scipy.linalg.expm(block)
    return E[:n, :n], E[:n, n:]


def effect_matrix(A: np.ndarray, M: np.ndarray, h: float, steps: int) -> np.ndarray:
    """(n, steps * p): the state at T = steps * h moved by a signal w held over each step,
    x' = A x + M w, from x(0) = 0. Column block k belongs to step k."""
    Phi, Gam = van_loan(A, M, h)
    blocks, carry = [], Gam
    for _ in range(steps):
        blocks.append(carry)
        carry = Phi @ carry
    return np.hstack(blocks[::-1])


def step_effects(F: np.ndarray, Gu: np.ndarray, steps: int) -> np.ndarray:
    """(n, steps * p): the same for a discrete map x+ = F x + Gu w (column block k: step k)."""
    blocks, carry = [], Gu
    for _ in range(steps):
        blocks.append(carry)
        carry = F @ carry
    return np.hstack(blocks[::-1])


def worst_component(M: np.ndarray, bound: np.ndarray) -> np.ndarray:
    """(n,): max over |v| <= bound of |(M v)_i| for every component i, one linear programme
    per component and sign."""
    out = np.zeros(M.shape[0])
    limits = list(zip(-bound, bound, strict=True))
    for i, row in enumerate(M):
        best = 0.0
        for sign in (1.0, -1.0):
            res = scipy.optimize.linprog(-sign * row, bounds=limits, method="highs")
            assert res.status == 0, res.message
            best = max(best, -res.fun)
        out[i] = best
    return out


@dataclass(frozen=True)
class Worst:
    value: float  # |M v| of the admissible v found
    v: np.ndarray  # (N,) the signal (within its bounds)
    direction: np.ndarray  # (n,) the direction it was found in


def worst_norm(M: np.ndarray, bound: np.ndarray, starts: int = 64, seed: int = 0) -> Worst:
    """The largest Euclidean |M v| over |v_i| <= bound_i found, realised by an admissible v.

    Per direction d, max_v d' M v is a linear programme whose value is sum_i bound_i
    |d' M_i|; the directions are searched (a dense sweep of the circle for n = 2, otherwise an
    ascent d <- M v(d) / |M v(d)| from many starts, which never decreases |M v|), and the best
    one's programme is solved by ``linprog``: the returned value is the norm of that v's
    effect, which some admissible signal attains (a lower bound of the true worst case).
    """
    n = M.shape[0]

    def support(D):  # (k, n) unit directions -> (k,) LP values in closed form, for the search
        return np.abs(D @ M) @ bound

    if n == 2:
        theta = np.linspace(0.0, np.pi, 7201)
        D = np.column_stack([np.cos(theta), np.sin(theta)])
        best = D[int(np.argmax(support(D)))]
    else:
        rng = np.random.default_rng(seed)
        D = np.vstack([np.eye(n), rng.normal(size=(starts, n))])
        D /= np.linalg.norm(D, axis=1, keepdims=True)
        for _ in range(200):
            moved = (M * bound) @ np.sign(D @ M).T  # (n, k): M v(d) for every start
            moved = moved.T
            norms = np.linalg.norm(moved, axis=1, keepdims=True)
            new = moved / np.where(norms > 0, norms, 1.0)
            if np.allclose(new, D, atol=1e-13, rtol=0):
                break
            D = new
        best = D[int(np.argmax(support(D)))]
    res = scipy.optimize.linprog(
        -(best @ M), bounds=list(zip(-bound, bound, strict=True)), method="highs"
    )
    assert res.status == 0, res.message
    v = np.clip(res.x, -bound, bound)
    return Worst(float(np.linalg.norm(M @ v)), v, best)


def mujoco_step_map(model: mujoco.MjModel) -> tuple[np.ndarray, np.ndarray]:
    """(F (n, n), G_u (n, m)) with MuJoCo's physics step x+ = F x + G_u ctrl, x = [q, v]:
    probed with unit states and inputs (exact for a linear model: springs, dampers, slide
    joints; checked at random points by the caller)."""
    data = mujoco.MjData(model)
    nq, nu = model.nq, model.nu
    n = nq + model.nv

    def step(x, u):
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.qvel[:], data.ctrl[:] = x[:nq], x[nq:], u
        mujoco.mj_step(model, data)
        return np.concatenate([data.qpos, data.qvel])

    F = np.column_stack([step(e, np.zeros(nu)) for e in np.eye(n)])
    Gu = np.column_stack([step(np.zeros(n), e) for e in np.eye(nu)])
    return F, Gu


def double_integrator_mjcf(joints: int, dt: float) -> str:
    """A MuJoCo model whose physics step is the inner loop's double integrators qddot = v:
    unit masses on slide joints, no damping or springs, motors of gear 1, Euler at ``dt``."""
    bodies = "".join(
        f'<body name="b{j}"><joint name="j{j}" type="slide" axis="1 0 0"/>'
        f'<inertial pos="0 0 0" mass="1" diaginertia="1 1 1"/></body>'
        for j in range(joints)
    )
    motors = "".join(f'<motor joint="j{j}" gear="1"/>' for j in range(joints))
    return (
        f'<mujoco><option timestep="{dt!r}" integrator="Euler" gravity="0 0 0"/>'
        f"<worldbody>{bodies}</worldbody><actuator>{motors}</actuator></mujoco>"
    )


# -- the sampled ISM ------------------------------------------------------------------------------


@dataclass(frozen=True)
class Loop:
    """One MPC period of the continuous ISM on a plant step map, what ``simulate_ism`` needs.

    A (n, n), B (n, m) nominal; G (m, n) sliding rows; U (m,) [input units]; F, Gu the
    plant's step (``mujoco_step_map``), dt its step, ``ism_every`` steps per ISM period,
    ``steps`` physics steps per MPC period; nq positions (w_u enters them as rates);
    ``variant`` 'sign' or 'filtered' (``alpha`` the filter's gain per ISM period).
    """

    A: np.ndarray
    B: np.ndarray
    G: np.ndarray
    U: np.ndarray
    F: np.ndarray
    Gu: np.ndarray
    dt: float
    ism_every: int
    steps: int
    nq: int
    variant: str = "sign"
    alpha: float = 1.0

    @property
    def tau(self) -> float:
        return self.dt * self.ism_every

    @cached_property
    def E_u(self) -> np.ndarray:
        E = np.zeros((self.A.shape[0], self.nq))
        E[: self.nq, : self.nq] = np.eye(self.nq)
        return E

    @cached_property
    def maps(self) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
        """(effect of B u, effect of B_perp w_u, e^{A T}, int_0^T e^{A s} ds B), exact."""
        T = self.dt * self.steps
        M_B = effect_matrix(self.A, self.B, self.dt, self.steps)
        M_E = effect_matrix(self.A, self.E_u, self.dt, self.steps)
        return (M_B, M_E, *van_loan(self.A, self.B, T))


@dataclass(frozen=True)
class Parts:
    """The residual of each simulated period, split the way the derivation splits it (each
    (batch, n)): ``ism`` = int e^{A(T-s)} B (u_ISM - u_eq) ds (chattering, and the deficit
    where U < W + c), ``unmatched`` = the exact effect of (I - P) B_perp w_u, ``integration``
    = MuJoCo's step against the exact map for the applied inputs and the start."""

    ism: np.ndarray
    unmatched: np.ndarray
    integration: np.ndarray
    total: np.ndarray  # x(T) - (A_d x0 + B_d u_MPC), the residual monitor's gap
    z: np.ndarray  # (batch, steps + 1, m): (G B)^-1 Sigma at every step, 0 after the realignment


def simulate_ism(
    loop: Loop,
    x0: np.ndarray,
    u_mpc: np.ndarray,
    w_m: np.ndarray,
    w_u: np.ndarray,
    first_sign: np.ndarray,
    filtered0: np.ndarray | None = None,
) -> Parts:
    """One MPC period for a batch of disturbance sequences.

    x0 (batch, n), u_mpc (batch, m) held; w_m (batch, steps, m) and w_u (batch, steps, nq),
    each held over a physics step; ``first_sign`` (batch, m) the sign of (G B)^-1 Sigma that
    the previous period left (the ISM's first output is computed from it, then phi is
    realigned: Sigma restarts from 0, as ``ContinuousISM.realign`` does); ``filtered0`` the
    filtered variant's output at the start.
    """
    A, B, G, F, Gu, dt = loop.A, loop.B, loop.G, loop.F, loop.Gu, loop.dt
    K, m = loop.steps, B.shape[1]
    batch = x0.shape[0]
    E_u = loop.E_u
    scale = np.linalg.inv(G @ B)
    tau = loop.tau
    rows_rate = tau * (G @ A)  # phi's Euler increment per unit x
    phi_input = tau * (G @ B)
    x = x0.copy()
    phi = np.zeros((batch, m))
    u_ism = np.zeros((batch, m))
    filt = np.zeros((batch, m)) if filtered0 is None else filtered0.copy()
    u_hist = np.zeros((batch, K, m))
    z_hist = np.zeros((batch, K + 1, m))
    n = A.shape[0]
    # one product per step gives G x, phi's increment tau G A x and the drift F x
    rows = np.hstack([G.T, rows_rate.T, F.T])
    scale_T, Gu_T = scale.T, Gu.T
    drift = u_mpc @ phi_input.T  # phi's increment from the held u_MPC
    forced = (u_mpc[:, None, :] + w_m) @ Gu_T + dt * (w_u @ E_u.T)  # (batch, K, n)
    for k in range(K):
        products = x @ rows
        Gx, rate, x = products[:, :m], products[:, m : 2 * m], products[:, 2 * m :]
        if k % loop.ism_every == 0:
            if k == 0:
                switching = -loop.U * first_sign
                phi = Gx + rate + drift  # realigned: Sigma restarts from 0
            else:
                z_hist[:, k] = (Gx - phi) @ scale_T
                switching = -loop.U * np.sign(z_hist[:, k])
                phi = phi + rate + drift
            if loop.variant == "sign":
                u_ism = switching
            else:
                filt = filt + loop.alpha * (switching - filt)
                u_ism = filt
            pushed = u_ism @ Gu_T
        u_hist[:, k] = u_ism
        x = x + pushed + forced[:, k]
        if k % loop.ism_every:  # between ISM updates: Sigma as the law would see it
            z_hist[:, k] = (Gx - phi) @ scale_T
    z_hist[:, K] = (x @ G.T - phi) @ scale_T
    assert x.shape[1] == n
    # The split, exact on the held signals.
    M_B, M_E, Phi_T, Gam_T = loop.maps
    u_eq = -w_m - w_u @ (scale @ G @ E_u).T  # (batch, K, m)
    ism = (u_hist - u_eq).reshape(batch, -1) @ M_B.T
    unmatched = w_u.reshape(batch, -1) @ M_E.T + (u_eq + w_m).reshape(batch, -1) @ M_B.T
    total = x - (x0 @ Phi_T.T + u_mpc @ Gam_T.T)
    integration = total - ism - unmatched
    return Parts(ism, unmatched, integration, total, z_hist)


@dataclass(frozen=True)
class Found:
    """The worst sequence ``search_ism`` found and what it leaves."""

    value: float
    w_m: np.ndarray  # (steps, m) in [-W, W]
    w_u: np.ndarray  # (steps, nq) in [-w_bar, w_bar]
    first_sign: np.ndarray  # (m,)
    parts: Parts  # of that sequence (batch of one)


def search_ism(
    loop: Loop,
    W: np.ndarray,
    w_bar: np.ndarray,
    objective,
    x0: np.ndarray,
    u_mpc: np.ndarray,
    blocks: tuple[int, ...] | None = None,
    rounds: int = 6,
    random_starts: int = 0,
    seed: int = 0,
    change: np.ndarray | None = None,
) -> Found:
    """Bang-bang disturbance sequences (w_m = +-W, w_u = +-w_bar per channel and step) that
    maximise ``objective(parts) -> (batch,)``, by search on the simulation itself.

    Candidates: every constant sign pattern with every first ISM sign; then every one-switch
    pattern (a single reversal of all channels at each of 50 instants); then, from the best
    and from random sequences, a local search that reverses one block of one channel at a
    time (all such moves evaluated in one batch, the best taken, until none improves), with
    the blocks of ``blocks`` steps in turn (coarse to fine), at most ``rounds`` moves per
    block size. The defaults are the default suite's budget; the slow tests search from
    ``random_starts`` random sequences too, down to single steps. ``change`` (m,): the declared
    bound of the change of w_m over one physics step (a reversal then ramps over several
    steps instead of jumping); None: reversals are free.
    """
    K, m, nq = loop.steps, loop.B.shape[1], loop.nq
    if blocks is None:  # a tenth of the period, down to single steps on a short one
        blocks = (max(1, K // 10),) if K > 40 else (max(1, K // 10), 1)
    rng = np.random.default_rng(seed)
    channels = m + nq
    scale = np.concatenate([W, w_bar])

    def run(signs: np.ndarray, first: np.ndarray) -> np.ndarray:
        """signs (batch, K, channels) in {-1, 1}; first (batch, m)."""
        batch = signs.shape[0]
        values = signs * scale
        w_m = values[:, :, :m]
        if change is not None:
            w_m = _rate_limited(w_m, change)
        parts = simulate_ism(
            loop, np.tile(x0, (batch, 1)), np.tile(u_mpc, (batch, 1)), w_m, values[:, :, m:], first
        )
        return objective(parts), parts, w_m, values[:, :, m:]

    patterns = np.array(np.meshgrid(*[[-1.0, 1.0]] * (channels + m))).reshape(channels + m, -1).T
    signs = np.repeat(patterns[:, None, :channels], K, axis=1)
    first = patterns[:, channels:]
    values, *_ = run(signs, first)
    pool = [(float(v), s, f) for v, s, f in zip(values, signs, first, strict=True)]
    # one reversal of the best constants' pattern at each of 50 instants
    best_constant = sorted(pool, key=lambda p: -p[0])[:4]
    switches = np.unique(np.linspace(1, K - 1, 50).astype(int))
    for _, s, f in best_constant:
        cand = np.repeat(s[None], switches.size, axis=0)
        for row, t in enumerate(switches):
            cand[row, t:] *= -1.0
        vals, *_ = run(cand, np.tile(f, (switches.size, 1)))
        pool += [(float(v), c, f) for v, c in zip(vals, cand, strict=True)]
    pool.sort(key=lambda p: -p[0])
    starts = [pool[0][1:], pool[1][1:]]
    for _ in range(random_starts):
        starts.append((rng.choice([-1.0, 1.0], size=(K, channels)), pool[0][2]))
    best_value, best_signs, best_first = pool[0]
    for s0, f0 in starts:
        current, first_sign = s0.copy(), f0.copy()
        value = run(current[None], first_sign[None])[0][0]
        for size in blocks:
            edges = list(range(0, K, size))
            if size * 40 < K:  # fine blocks: where single steps matter, z(T)'s phase at the end
                edges = [e for e in edges if e >= K - K // 10]
            for _ in range(rounds):
                moves = []
                for lo in edges:
                    for ch in range(channels):
                        cand = current.copy()
                        cand[lo : lo + size, ch] *= -1.0
                        moves.append(cand)
                moves += [current.copy() for _ in range(m)]  # and the sign left before
                cand = np.array(moves)
                firsts = np.tile(first_sign, (len(moves), 1))
                for j in range(m):
                    firsts[len(moves) - m + j, j] *= -1.0
                vals, *_ = run(cand, firsts)
                k = int(np.argmax(vals))
                if vals[k] <= value * (1 + 1e-12):
                    break
                value, current, first_sign = float(vals[k]), cand[k], firsts[k]
        if value > best_value:
            best_value, best_signs, best_first = value, current, first_sign
    value, parts, w_m, w_u = run(best_signs[None], best_first[None])
    return Found(float(value[0]), w_m[0], w_u[0], best_first, parts)


def _rate_limited(w_m: np.ndarray, change: np.ndarray) -> np.ndarray:
    """w_m (batch, K, m) followed by a signal that moves at most ``change`` per step."""
    out = np.empty_like(w_m)
    current = w_m[:, 0]
    for k in range(w_m.shape[1]):
        current = current + np.clip(w_m[:, k] - current, -change, change)
        out[:, k] = current
    return out
