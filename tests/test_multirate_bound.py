"""The discrete ISM's per-component bound (``control.discrete_ism_box``) against worst cases
found by other means (issue 17, docs/multirate.md, docs/manipulator.md).

The bound is derived from the ISM's equations by the triangle inequality, entrywise. Here the
package's own ``DiscreteISM`` (clipped at the level's U_ism) runs one MPC period on MuJoCo's
probed step of the arm's inner-loop double integrators (qddot = v + eta, the unmatched rate
added to the angles after each step as the plant does), after one warm-up ISM step that sets
d_hat; eta moves by at most ``assume.matched_change`` per ISM step within |eta| <= W, |w_u| <=
w_bar, u_MPC within the level's box. The worst one-period gap x(T) - (A_T x(0) + B_T u_MPC)
per component is searched two ways:

* a linear programme over the sequences on the exact map of the unclipped law (probed), its
  optimum then simulated with the clipped law (the value an admissible sequence reaches);
* a direct search over eta sequences at +-W ramped at the change bound (constant targets, one
  reversal at every instant, then block reversals), for the clipped level's deficit.

Each component must bound the worst found (is it a bound?) and the velocities' worst must
reach 90 % of theirs (is it attained?); the angles' bound is dominated by the integrator term
0.5 tau dt (u_bar + W), which the ISM's own correction keeps far from: a strict xfail states
the numbers.
"""

from __future__ import annotations

import mujoco
import numpy as np
import pytest
import scipy.optimize

from mpcism_mj import build, load_config
from mpcism_mj.control.discrete_ism import DiscreteISM, LinearNominalMap
from mpcism_mj.nominal.linear import zoh
from tests.worst_case import _rate_limited, double_integrator_mjcf, mujoco_step_map

TIGHT = 0.9  # "attained": the worst found reaches 90 % of the bound
QUADRATURE = 1e-9  # the bound's trapezoids against exact sums on the physics steps


class Period:
    """One MPC period of the discrete ISM on the probed double-integrator step."""

    def __init__(self, stack) -> None:
        scheme = stack.controller.inner
        parts = scheme.parts
        nominal, schedule = parts.nominal, parts.schedule
        assert schedule.ism_every == 1  # one ISM step per physics step (tau = dt = 1 ms)
        self.A, self.B, self.nq = nominal.A, nominal.B0, nominal.nq
        self.n, self.m = self.B.shape
        self.dt = schedule.dt
        self.M = schedule.mpc_every
        model = mujoco.MjModel.from_xml_string(double_integrator_mjcf(self.nq, self.dt))
        self.F, self.Gu = mujoco_step_map(model)
        self.map = LinearNominalMap(self.A, self.B, self.dt)
        self.C = scheme.ism.C
        self.A_T, self.B_T = zoh(self.A, self.B, self.dt * self.M)
        bounds = parts.disturbance
        self.W, self.w_bar = bounds.matched, bounds.unmatched
        self.change = np.full(self.m, float(stack.config.assume.matched_change[0]))
        self.u_bounds = parts.u_bounds
        self.levels = scheme.mpc.levels

    def gap(self, U, eta, w_u, u_mpc, u_warm) -> np.ndarray:
        """(n,) x(T) - (A_T x0 + B_T u_MPC) after one warm-up step; eta (M + 1, m) and w_u
        (M + 1, nq) per step (row 0 the warm-up's), u_mpc and u_warm (m,) held."""
        ism = DiscreteISM(self.map, self.C, True, self.u_bounds)
        x = np.zeros(self.n)
        ism.reset(x)
        for k in range(self.M + 1):
            if k <= 1:  # the warm-up step, then the MPC instant: x_hat restarts from x
                ism.reset_prediction(x)
                x0, held = x.copy(), (u_warm if k == 0 else u_mpc)
            u = held + ism.update(x, held, U)
            x = self.F @ x + self.Gu @ (u + eta[k])
            x[: self.nq] += self.dt * w_u[k]
        return x - (self.A_T @ x0 + self.B_T @ u_mpc)


_PERIOD: list[Period] = []


def _period() -> Period:
    if not _PERIOD:
        config = load_config("arm_multirate", ["sim.duration=0.1"])
        assert config.mpc.gamma < 0 and config.mpc.tightening == "box"  # derived, per component
        _PERIOD.append(Period(build(config)))
    return _PERIOD[0]


def _split(p: Period, z: np.ndarray):
    M1, m, nq = p.M + 1, p.m, p.nq
    eta = z[: M1 * m].reshape(M1, m)
    w_u = z[M1 * m : M1 * (m + nq)].reshape(M1, nq)
    rest = z[M1 * (m + nq) :]
    return eta, w_u, rest[:m], rest[m:]


def _lp_worst(p: Period, level) -> tuple[np.ndarray, np.ndarray]:
    """Per component: the LP's value on the unclipped law's exact map, and the gap the LP's
    sequence leaves under the clipped law (an admissible disturbance's)."""
    M1, m, nq = p.M + 1, p.m, p.nq
    u_mpc_bar = level.design.u_bounds[:, 1]
    size = M1 * (m + nq) + 2 * m
    free = np.full(m, 1e9)  # unclipped: the map is linear in the sequences

    def gap(z):
        return p.gap(free, *_split(p, z))

    base = gap(np.zeros(size))
    L = np.column_stack([gap(e) - base for e in np.eye(size)])
    np.testing.assert_allclose(base, 0.0, atol=1e-15)
    z = np.random.default_rng(0).uniform(-1, 1, size)  # the probe is exact: linear map
    np.testing.assert_allclose(gap(z), L @ z, atol=1e-12)
    bounds = [(-w, w) for w in np.tile(p.W, M1)] + [(-w, w) for w in np.tile(p.w_bar, M1)]
    bounds += [(-u, u) for u in np.concatenate([u_mpc_bar, u_mpc_bar])]
    rows = []  # |eta_{k+1} - eta_k| <= change
    for k in range(M1 - 1):
        for j in range(m):
            r = np.zeros(size)
            r[(k + 1) * m + j], r[k * m + j] = 1.0, -1.0
            rows += [r, -r]
    A_ub = np.array(rows)
    b_ub = np.tile(np.repeat(p.change, 2), M1 - 1)
    value, realised = np.zeros(p.n), np.zeros(p.n)
    for i in range(p.n):
        for sign in (1.0, -1.0):
            res = scipy.optimize.linprog(-sign * L[i], A_ub=A_ub, b_ub=b_ub, bounds=bounds)
            assert res.status == 0, res.message
            value[i] = max(value[i], -res.fun)
            clipped = p.gap(level.U_ism, *_split(p, np.clip(res.x, *np.array(bounds).T)))
            realised[i] = max(realised[i], abs(clipped[i]))
    return value, realised


def _search_worst(p: Period, level, rounds: int = 3) -> np.ndarray:
    """Per component: eta at +-W ramped at the change bound, searched (module docstring)."""
    M1, m, nq = p.M + 1, p.m, p.nq
    u_mpc_bar = level.design.u_bounds[:, 1]
    best = np.zeros(p.n)

    def value(targets, w_sign, u_sign, i):
        eta = _rate_limited((targets * p.W)[None], p.change)[0]
        return abs(p.gap(level.U_ism, eta, w_sign * p.w_bar, u_sign * u_mpc_bar, np.zeros(m))[i])

    signs = [np.array(s) for s in np.array(np.meshgrid(*[[-1.0, 1.0]] * m)).reshape(m, -1).T]
    for i in range(p.n):
        pool = []
        for s in signs:  # constant targets, and one reversal at every instant
            for t in range(M1):
                targets = np.tile(s, (M1, 1))
                targets[t:] *= -1.0 if t else 1.0
                for u in signs:
                    pool.append((value(targets, np.tile(s[:nq], (M1, 1)), u, i), targets, u))
        pool.sort(key=lambda c: -c[0])
        score, targets, u = pool[0]
        for _ in range(rounds):  # reverse one block of one joint's targets at a time
            moves = []
            for lo in range(0, M1, 3):
                for j in range(m):
                    cand = targets.copy()
                    cand[lo : lo + 3, j] *= -1.0
                    moves.append((value(cand, np.sign(cand[:, :nq]), u, i), cand))
            top = max(moves, key=lambda c: c[0])
            if top[0] <= score:
                break
            score, targets = top
        best[i] = score
    return best


@pytest.fixture(scope="module")
def worst():
    p = _period()
    out = []
    for level in p.levels:
        lp_value, lp_realised = _lp_worst(p, level)
        out.append((level, lp_value, np.maximum(lp_realised, _search_worst(p, level))))
    return p, out


def test_the_derived_box_is_what_the_shipped_file_tightens_with(worst):
    p, levels = worst
    for level, *_ in levels:
        assert np.ndim(level.gamma) == 1 and level.gamma.size == p.n
        np.testing.assert_array_equal(level.design.gamma, level.gamma)
        np.testing.assert_allclose(sum(level.terms.values()), level.gamma, rtol=1e-12)


def test_the_box_bounds_the_worst_found_on_every_level_and_component(worst):
    p, levels = worst
    for level, lp_value, found in levels:
        bound = np.asarray(level.gamma)
        assert np.all(found <= bound * (1 + QUADRATURE)), (level.U_ism, found, bound)
        # where the unclipped law's LP is attainable (no deficit) it is below the bound too
        if np.all(level.U_ism >= p.W):
            assert np.all(lp_value <= bound * (1 + QUADRATURE)), (lp_value, bound)


def test_the_velocity_bounds_are_attained(worst):
    p, levels = worst
    for level, _, found in levels:
        bound = np.asarray(level.gamma)[p.nq :]
        assert np.all(found[p.nq :] >= TIGHT * bound), (level.U_ism, found[p.nq :], bound)


@pytest.mark.xfail(
    strict=True,
    reason="the angles' bound is not attained: worst found / bound 0.000310 / 0.000649 "
    "(0.48) and 0.000357 / 0.000952 (0.38) at U_ism = [17, 30], 0.001253 / 0.001532 (0.82) "
    "and 0.001993 / 0.002472 (0.81) at [12, 22]: its integrator term takes |qddot| <= "
    "u_bar + W, while the ISM's correction keeps qddot near u_MPC",
)
def test_the_angle_bounds_are_attained(worst):
    p, levels = worst
    for level, _, found in levels:
        bound = np.asarray(level.gamma)[: p.nq]
        assert np.all(found[: p.nq] >= TIGHT * bound), (level.U_ism, found[: p.nq], bound)


def test_a_bound_without_its_deficit_or_with_half_its_estimate_term_is_caught(worst):
    # the test can fail: the clipped level's worst exceeds its bound less the deficit term,
    # and the unclipped level's velocity worst exceeds its estimate term halved
    p, levels = worst
    (first, _, found_0), (second, _, found_1) = levels[0], levels[-1]
    assert np.any(second.U_ism < p.W)
    less = np.asarray(second.gamma) - second.terms["deficit"]
    assert np.all(found_1[p.nq :] > less[p.nq :])
    half = np.asarray(first.gamma) - 0.5 * first.terms["estimate"]
    assert np.all(found_0[p.nq :] > half[p.nq :])
