"""Each term of gamma against an independent worst case (issue 14, docs/guarantees.md 1 and 8).

``ism_residual`` derives the one-period bound gamma of the continuous ISM's residual as a sum
of terms: the re-injected unmatched disturbance, the deficit where U_max < W + c, the sampled
sign law's chattering and MuJoCo's integrator. Each term is held here to a worst case found
by another method (``tests/worst_case.py``): linear programmes over piecewise-constant
disturbance sequences on the exact discrete maps (unmatched, deficit), the same over the state
and input boxes on MuJoCo's own probed step (integrator), and a direct simulation of the
sampled ISM on that step under searched bang-bang disturbance sequences (chattering, deficit
with chattering, the whole residual). Two questions per term:

* is it a bound? the analytic term >= the worst case found (an admissible disturbance
  reaches the worst case found, so a term below it is wrong);
* is it attained? the worst case found >= 90 % of the term. Where it is not, the test is an
  ``xfail(strict=True)`` whose reason gives the measured numbers: the term is conservative
  by that much (it must not be loosened here, nor the formula tuned).

Plants: the paper's cart (``cart_ism_mpc``: G = [1, 1], U_max = W = 1 N, so the ISM does not
dominate: c = 0.02 N, a deficit), the two-cart plant (``two_carts_ism_mpc``: G = B', the ISM
dominates) and the arm's inner-loop double integrators (``arm_tracking``, box tightening: the
terms per state component, ``ISMResidual.bound``) with the sign law (the derived band) and
with the shipped filtered law (whose band is a stated assumption, ``ism.delta``).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

import mujoco
import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from mpcism_mj import build, load_config
from mpcism_mj.control.guarantees import ISMResidual, ResidualProblem, ism_residual
from mpcism_mj.control.ism import ContinuousISM, sliding_rows
from mpcism_mj.resources import model_path
from mpcism_mj.schemes.common import ism_umax
from tests.worst_case import (
    Loop,
    double_integrator_mjcf,
    effect_matrix,
    mujoco_step_map,
    search_ism,
    simulate_ism,
    step_effects,
    van_loan,
    worst_component,
    worst_norm,
)

TIGHT = 0.9  # "attained": the worst case found reaches 90 % of the term
# The analytic integrals are trapezoids on 201 instants, the worst cases exact sums on the
# physics steps: where a term is exactly attained (the double integrator's), the two agree to
# round-off and quadrature error only, far below this.
QUADRATURE = 1e-9

CASES = {
    "cart": ("cart_ism_mpc", []),
    "two_carts": ("two_carts_ism_mpc", []),
    "arm": ("arm_tracking", ["ism.variant='sign'"]),
    "arm_filtered": ("arm_tracking", []),
}
MODELS = {"cart_ism_mpc": "cart_spring_damper", "two_carts_ism_mpc": "two_carts"}
PROBLEM_FIELDS = [f.name for f in dataclasses.fields(ResidualProblem)]


@dataclass
class Case:
    """One plant's design data, its ISM loop on MuJoCo's step, and ``ism_residual``'s inputs."""

    name: str
    residual: ISMResidual  # what the run's design derived
    args: dict  # the arguments ism_residual was called with (checked against ``residual``)
    loop: Loop
    W: np.ndarray
    w_u: np.ndarray
    x_max: np.ndarray
    u_bar: np.ndarray
    u_mpc_bar: np.ndarray
    box: bool  # per component (the arm's 'box' tightening) or the Euclidean norm
    change: np.ndarray | None  # the declared bound of w_m's change per physics step

    def analytic(self, **changes) -> ISMResidual:
        args = {**self.args, **changes}
        problem = ResidualProblem(**{k: args.pop(k) for k in PROBLEM_FIELDS})
        return ism_residual(problem, **args)

    def terms(self) -> dict[str, np.ndarray | float]:
        """Each term of gamma: the reported scalars, or for a box per component, isolated
        by evaluating ``ism_residual`` with the other sources switched off (tau = 0: no
        chattering; dt = 0: no integrator error; U_max large: no deficit)."""
        if not self.box:
            r = self.residual
            return {
                "unmatched": r.unmatched,
                "deficit": r.deficit,
                "chattering": r.chattering,
                "integration": r.integration,
            }
        full = self.residual.bound
        no_chatter = self.analytic(ism_period=0.0, variant="sign").bound
        no_integrator = self.analytic(physics_dt=0.0).bound
        rates = self.analytic(ism_period=0.0, physics_dt=0.0, variant="sign").bound
        unmatched = self.analytic(
            ism_period=0.0, physics_dt=0.0, variant="sign", Umax=self.args["Umax"] + 1e6
        ).bound
        return {
            "unmatched": unmatched,
            "deficit": rates - unmatched,
            "chattering": full - no_chatter,
            "integration": full - no_integrator,
        }


_CASES: dict[str, Case] = {}


def _model(name: str, nq: int, dt: float) -> mujoco.MjModel:
    """The plant's MJCF, or for the arm the inner loop's double integrators qddot = v as
    MuJoCo's Euler steps them (the arm behind its inverse dynamics, eta aside)."""
    if name in MODELS:
        return mujoco.MjModel.from_xml_path(str(model_path(MODELS[name])))
    return mujoco.MjModel.from_xml_string(double_integrator_mjcf(nq, dt))


def _case(key: str) -> Case:
    if key in _CASES:
        return _CASES[key]
    name, extra = CASES[key]
    config = load_config(name, ["sim.duration=0.2", *extra])
    stack = build(config)
    scheme = getattr(stack.controller, "inner", stack.controller)
    parts = scheme.parts
    nominal, bounds, schedule = parts.nominal, parts.disturbance, parts.schedule
    A, B = nominal.A, nominal.B0
    G = sliding_rows(np.array(config.ism.G, dtype=float), B)
    U = ism_umax(config, nominal.nu)
    args = dict(
        A=A,
        B=B,
        G=G,
        Umax=U,
        W=bounds.matched,
        w_u=bounds.unmatched,
        nq=nominal.nq,
        period=schedule.mpc_period,
        ism_period=schedule.ism_period,
        physics_dt=schedule.dt,
        x_max=parts.x_max,
        u_bar=parts.u_bar,
        variant=config.ism.variant,
        delta=config.ism.delta,
    )
    F, Gu = mujoco_step_map(_model(name, nominal.nq, schedule.dt))
    alpha = 1.0 - np.exp(-schedule.ism_period / config.ism.filter_tau)
    loop = Loop(
        A,
        B,
        G,
        U,
        F,
        Gu,
        schedule.dt,
        schedule.ism_every,
        schedule.mpc_every,
        nominal.nq,
        config.ism.variant,
        alpha,
    )
    u_mpc_bar = stack.controller.supervisor.mpc.design.u_bounds[:, 1]
    case = Case(
        key,
        scheme.guarantee,
        args,
        loop,
        bounds.matched,
        bounds.unmatched,
        parts.x_max,
        parts.u_bar,
        u_mpc_bar,
        config.mpc.tightening == "box",
        bounds.matched_change if key == "arm_filtered" else None,
    )
    _CASES[key] = case
    return case


@pytest.fixture(scope="module", autouse=True)
def _one_blas_thread():
    with threadpool_limits(limits=1, user_api="blas"):  # tiny products: threads only cost
        yield


def _xfail(key: str, term: str, numbers: str):
    """``key`` expected to fail strictly: the term is not attained (numbers measured here)."""
    reason = f"{term} on {key}: {numbers}"
    return pytest.param(key, marks=pytest.mark.xfail(strict=True, reason=reason))


# -- preconditions: the independent machinery is what it claims -----------------------------


@pytest.mark.parametrize("key", ["cart", "two_carts", "arm"])
@pytest.mark.slow
def test_the_probed_step_is_mujocos_step_and_the_nominal_model(key):
    case = _case(key)
    loop = case.loop
    n, m = loop.B.shape
    name = CASES[key][0]
    model = _model(name, loop.nq, loop.dt)
    data = mujoco.MjData(model)
    rng = np.random.default_rng(1)
    for _ in range(20):  # linear: the probed map is MuJoCo's step at any state and input
        x, u = rng.uniform(-1, 1, n) * case.x_max, rng.uniform(-1, 1, m) * case.u_bar
        mujoco.mj_resetData(model, data)
        data.qpos[:], data.qvel[:], data.ctrl[:] = x[: loop.nq], x[loop.nq :], u
        mujoco.mj_step(model, data)
        got = np.concatenate([data.qpos, data.qvel])
        np.testing.assert_allclose(got, loop.F @ x + loop.Gu @ u, rtol=0, atol=1e-12)
    # and it is the nominal model's first-order step: F = I + A dt, G_u = B dt up to O(dt^2)
    Phi, Gam = van_loan(loop.A, loop.B, loop.dt)
    scale = np.abs(loop.A).max() * loop.dt
    assert np.abs(loop.F - Phi).max() < 2 * scale**2
    assert np.abs(loop.Gu - Gam).max() < 2 * scale * loop.dt * np.abs(loop.B).max()


@pytest.mark.parametrize("key", ["cart", "two_carts", "arm", "arm_filtered"])
@pytest.mark.slow
def test_the_inputs_are_the_designs_own(key):
    # ism_residual evaluated on the arguments used here is the run's design, bit for bit
    case = _case(key)
    again = case.analytic()
    assert again.gamma == case.residual.gamma
    np.testing.assert_array_equal(again.bound, case.residual.bound)


@pytest.mark.parametrize("key", ["cart", "two_carts", "arm_filtered"])
def test_the_simulated_law_is_the_packages_ism(key):
    """The re-implemented sampled law (``simulate_ism``) against ``ContinuousISM`` driven on
    the same probed plant by the same random disturbances: the same switching, step by step."""
    case = _case(key)
    loop = case.loop
    n, m = loop.B.shape
    rng = np.random.default_rng(7)
    K = loop.steps
    w_m = rng.uniform(-1, 1, (1, K, m)) * case.W
    w_u = rng.uniform(-1, 1, (1, K, loop.nq)) * case.w_u
    x0 = rng.uniform(-0.5, 0.5, n) * case.x_max
    u_mpc = rng.uniform(-1, 1, m) * case.u_mpc_bar
    sign = np.where(rng.uniform(-1, 1, m) < 0, -1.0, 1.0)
    ism = ContinuousISM(
        loop.A,
        loop.B,
        loop.G,
        loop.U,
        loop.tau,
        loop.variant,
        case.args["delta"],
        loop.tau / -np.log(1 - loop.alpha),
    )
    # the previous period left (G B)^-1 Sigma with this sign; the MPC instant realigns phi
    ism.reset(x0 - 1e-3 * np.linalg.pinv(ism.G) @ (ism.GB @ sign))
    x, applied = x0.copy(), []
    for k in range(K):
        if k == 0:
            ism.realign(x)
        if k % loop.ism_every == 0:
            u_ism = ism.update(x, u_mpc).copy()
        applied.append(u_ism)
        x = loop.F @ x + loop.Gu @ (u_mpc + u_ism + w_m[0, k]) + loop.dt * (loop.E_u @ w_u[0, k])
    parts = simulate_ism(loop, x0[None], u_mpc[None], w_m, w_u, sign[None])
    M_B = effect_matrix(loop.A, loop.B, loop.dt, K)
    u_eq = -w_m[0] - w_u[0] @ (np.linalg.inv(loop.G @ loop.B) @ loop.G @ loop.E_u).T
    mine = (np.array(applied) - u_eq).ravel() @ M_B.T
    np.testing.assert_allclose(parts.ism[0], mine, rtol=1e-9, atol=1e-15)
    total = x - (
        van_loan(loop.A, loop.B, loop.dt * K)[0] @ x0
        + van_loan(loop.A, loop.B, loop.dt * K)[1] @ u_mpc
    )
    np.testing.assert_allclose(parts.total[0], total, rtol=1e-9, atol=1e-15)


# -- the unmatched term ----------------------------------------------------------------------


def _unmatched_worst(case: Case):
    loop = case.loop
    A, B, G = loop.A, loop.B, loop.G
    n = A.shape[0]
    P = B @ np.linalg.inv(G @ B) @ G
    M = effect_matrix(A, (np.eye(n) - P) @ loop.E_u, loop.dt, loop.steps)
    bound = np.tile(case.w_u, loop.steps)
    return worst_component(M, bound) if case.box else worst_norm(M, bound).value


@pytest.mark.parametrize("key", ["cart", "two_carts", "arm"])
def test_the_unmatched_term_bounds_the_worst_reinjected_w_u(key):
    case = _case(key)
    term, worst = case.terms()["unmatched"], _unmatched_worst(case)
    assert np.all(worst <= np.asarray(term) * (1 + QUADRATURE)), (worst, term)


@pytest.mark.parametrize(
    "key",
    [
        _xfail(
            "cart",
            "unmatched",
            "worst 0.005180 of 0.007603 (0.681): |w_u| is bounded on x1 "
            "and x2 separately, where one w_u drives (I - P) B_perp = [1, -1]",
        ),
        _xfail(
            "two_carts",
            "unmatched",
            "worst 0.002870 of 0.004069 (0.705): the two channels "
            "summed in norm, the Euclidean worst is their root-sum-square",
        ),
        "arm",  # per component: T w_u on each angle, exactly
    ],
)
def test_the_unmatched_term_is_attained(key):
    case = _case(key)
    _assert_attained(case.terms()["unmatched"], _unmatched_worst(case))


# -- the deficit term ------------------------------------------------------------------------


def test_the_deficit_term_bounds_the_worst_unrejected_force_as_a_rate():
    # The cart: U_max = 1 N < W + c = 1.02 N. The deficit term bounds every input error e(s)
    # whose integral q keeps |q(s)| <= deficit s, through the integration by parts; a force
    # of 0.02 N through B, any sign at any time, is one of them. Not attained by it (0.790):
    # the term is the drift of z's band, whose own worst case the ISM's simulation finds
    # with the chattering (below).
    case = _case("cart")
    loop = case.loop
    u_eq = _equivalent_control_bound(case)
    deficit = np.maximum(0.0, u_eq - loop.U)
    assert deficit == pytest.approx([0.02], abs=1e-15)  # W + |w_u| - U_max, from the LP
    M = effect_matrix(loop.A, loop.B, loop.dt, loop.steps)
    worst = worst_norm(M, np.tile(deficit, loop.steps)).value
    term = case.residual.deficit
    assert worst <= term * (1 + QUADRATURE)
    assert worst >= 0.75 * term, worst / term  # measured 0.790: 0.00360 of 0.00456


def _equivalent_control_bound(case: Case) -> np.ndarray:
    """max |u_eq_j| over the declared boxes, u_eq = -w_m - (G B)^-1 G B_perp w_u (Sigma' = 0),
    by a linear programme per input and sign."""
    loop = case.loop
    m = loop.B.shape[1]
    coupling = np.linalg.inv(loop.G @ loop.B) @ loop.G @ loop.E_u
    M = np.hstack([-np.eye(m), -coupling])
    return worst_component(M, np.concatenate([case.W, case.w_u]))


@pytest.mark.parametrize("key", ["two_carts", "arm"])
def test_where_the_ism_dominates_there_is_no_deficit(key):
    case = _case(key)
    u_eq = _equivalent_control_bound(case)
    assert np.all(u_eq <= case.loop.U)  # the sliding condition holds everywhere
    assert np.all(np.asarray(case.terms()["deficit"]) == 0.0)
    assert case.residual.dominates


# -- the chattering term (and the deficit with it), by simulation -----------------------------


# The slow tests' search: from two random sequences too, blocks of 40, 10 and single steps
# (the last only near the end of the period, where z(T)'s phase is decided), 20 moves each.
_THOROUGH = dict(blocks=(40, 10, 1), rounds=20, random_starts=2)


def _ism_worst(case: Case, thorough: bool = False, component: int | None = None):
    """The ISM's part int e^{A (T - s)} B (u_ISM - u_eq) ds of the simulated residual under
    the searched disturbances (its norm, or one component), from x0 = 0 with u_MPC = 0 (it
    depends on them through O(dt^2) terms only). Cached per (case, budget, component)."""
    key = ("ism", case.name, thorough, component)
    if key not in _FOUND:
        n, m = case.loop.B.shape
        if component is None:
            objective = lambda p: np.linalg.norm(p.ism, axis=1)  # noqa: E731
        else:
            objective = lambda p: np.abs(p.ism[:, component])  # noqa: E731
        budget = _THOROUGH if thorough else {}
        _FOUND[key] = search_ism(
            case.loop,
            case.W,
            case.w_u,
            objective,
            np.zeros(n),
            np.zeros(m),
            change=case.change,
            **budget,
        )
    return _FOUND[key]


_FOUND: dict = {}


def test_deficit_and_chattering_together_bound_the_simulated_ism_on_the_cart():
    """The cart's ISM part: the sign law sampled every 0.5 ms with U_max = 1 N below
    W + c = 1.02 N. The derivation bounds the deficit and the chattering together (the band
    |z(s)| <= z_bar + deficit s by parts); the simulated worst case is held to their sum."""
    case = _case("cart")
    found = _ism_worst(case)
    term = case.residual.chattering + case.residual.deficit
    assert found.value <= term, (found.value, term)


@pytest.mark.xfail(
    strict=True,
    reason="deficit with chattering on the cart: worst 0.004414 of 0.005843 (0.756): the band "
    "z_bar + deficit s needs z at its edge with the kernel's sign at every instant, the "
    "sawtooth and the drift's one sign cannot hold both",
)
def test_deficit_and_chattering_together_are_attained_on_the_cart():
    case = _case("cart")
    found = _ism_worst(case)
    term = case.residual.chattering + case.residual.deficit
    assert found.value >= TIGHT * term, found.value / term


def test_the_split_premise_fails_in_the_deficit_and_the_joint_bound_holds():
    """The review's claim: bounding the deficit and the chattering together gives gamma =
    0.01403 on the paper's cart (0.01308 with the split that bounded them apart).

    The split rested on |z| <= z_bar = tau (U + W + c) for the chattering part. With a
    deficit the sign law cannot hold z in that band: z drifts at the deficit's rate,
    |z(s)| <= z_bar + deficit s, and the simulation shows it leaving z_bar. The joint bound
    takes exactly that band into the integration by parts, B q(T) + int A e^{A (T - s)} B q(s)
    ds with |q(s)| <= z_bar + deficit s: computed here by the midpoint rule on the physics
    steps with Van Loan's exponentials, z_bar and the deficit from the linear programme of
    max |u_eq| (``ism_residual``: trapezoids of e^{A u} on 201 instants), and the package's
    gamma must be that number."""
    case = _case("cart")
    loop, r = case.loop, case.residual
    found = _ism_worst(case)
    z = np.abs(found.parts.z[0, :, 0])
    u_eq = float(_equivalent_control_bound(case)[0])  # W + c = 1.02 N
    z_bar = loop.tau * (loop.U[0] + u_eq)
    deficit = u_eq - loop.U[0]
    s = loop.dt * np.arange(loop.steps + 1)
    assert z.max() > 3 * z_bar  # the split's premise |z| <= z_bar does not hold ...
    assert np.all(z <= z_bar + deficit * s + 1e-15)  # ... the joint one does
    # the joint bound: sum over the steps of |A e^{A (T - s)} B| (z_bar + deficit s) ds
    T, K = loop.dt * loop.steps, loop.steps
    mids = (np.arange(K) + 0.5) * loop.dt
    kernel = [np.linalg.norm(loop.A @ van_loan(loop.A, loop.B, T - t)[0] @ loop.B) for t in mids]
    band = z_bar + deficit * mids
    joint = np.linalg.norm(loop.B) * (z_bar + deficit * T) + loop.dt * np.dot(kernel, band)
    gamma_joint = r.unmatched + r.integration + joint
    assert gamma_joint == pytest.approx(0.01403, abs=5e-6)  # the review's number: confirmed
    # the package's joint part and gamma are that number (the two quadratures agree to 1e-9)
    assert r.chattering + r.deficit == pytest.approx(joint, abs=1e-6)
    assert r.gamma == pytest.approx(gamma_joint, abs=1e-6)
    # it bounds the worst ISM part found: 0.004414 of 0.005843, 24 % to spare
    assert found.value <= joint


def test_the_chattering_term_alone_on_the_cart_with_a_dominating_ism():
    # U_max = 1.1 N > W + c: no deficit, the sign law keeps |z| <= z_bar.
    case = _case("cart")
    U = np.array([1.1])
    loop = dataclasses.replace(case.loop, U=U)
    term = case.analytic(Umax=U).chattering
    found = search_ism(
        loop, case.W, case.w_u, lambda p: np.linalg.norm(p.ism, axis=1), np.zeros(2), np.zeros(1)
    )
    assert case.analytic(Umax=U).deficit == 0.0
    assert found.value <= term, (found.value, term)
    assert np.abs(found.parts.z).max() <= loop.tau * (1.1 + 1.02) + 1e-15


@pytest.mark.parametrize("key", ["two_carts"])
@pytest.mark.slow
def test_the_chattering_term_bounds_the_simulated_worst(key):
    case = _case(key)
    found = _ism_worst(case)
    assert found.value <= case.residual.chattering, (found.value, case.residual.chattering)


def test_the_arms_chattering_terms_bound_the_simulated_worst_per_component():
    case = _case("arm")
    term = case.terms()["chattering"]
    found = np.array([_ism_worst(case, component=i).value for i in range(4)])
    assert np.all(found <= term), (found, term)


_SHOULDER = (
    "chattering on the arm's shoulder angle: worst 0.000547 of 0.000668 (0.818): the band's "
    "integral T z_bar needs |z| = z_bar with one sign all period, the sawtooth averages less"
)


@pytest.mark.parametrize(
    "component",
    [
        pytest.param(0, marks=pytest.mark.xfail(strict=True, reason=_SHOULDER)),
        1,  # measured 0.914
        2,  # the velocities: z(T) at the top of the sawtooth, measured 0.983
        3,  # 0.993
    ],
)
def test_the_arms_chattering_terms_are_attained(component):
    case = _case("arm")
    term = case.terms()["chattering"][component]
    assert _ism_worst(case, component=component).value >= TIGHT * term


@pytest.mark.xfail(
    strict=True,
    reason="not a bound: the filtered law's band is the sign law's plus ism.delta (a stated "
    "assumption, docs/manipulator.md); after a reversal of eta within its declared change "
    "bound the 5 ms filter lags and the velocity residual reaches 0.13 and 0.24 rad/s against "
    "the terms 0.043 and 0.070 (3.0x and 3.5x)",
)
def test_the_filtered_arms_chattering_terms_bound_the_simulated_worst():
    case = _case("arm_filtered")
    term = case.terms()["chattering"]
    found = np.array([_ism_worst(case, component=i).value for i in (2, 3)])
    assert np.all(found <= term[2:]), (found, term[2:])


@pytest.mark.parametrize(
    "key",
    [
        _xfail(
            "two_carts",
            "chattering",
            "worst 0.00183 of 0.00243 (0.754, thorough search): "
            "the two inputs' bands summed in norm, and |z| = z_bar with the sign that "
            "suits the kernel at every instant, which the sawtooth cannot hold",
        ),
    ],
)
@pytest.mark.slow
def test_the_chattering_term_is_attained(key):
    case = _case(key)
    found = _ism_worst(case, thorough=True)
    assert found.value <= case.residual.chattering
    assert found.value >= TIGHT * case.residual.chattering, found.value / case.residual.chattering


# -- the integrator term ---------------------------------------------------------------------


def _integrator_worst(case: Case):
    """max over x0 in the state box, inputs |u + w_m| <= u_bar + W at every step and |w_u| <=
    w_bar of MuJoCo's state after T less the exact map's: linear in all of them."""
    loop = case.loop
    A, B, K, dt = loop.A, loop.B, loop.steps, loop.dt
    F_K = np.linalg.matrix_power(loop.F, K)
    M = np.hstack(
        [
            F_K - van_loan(A, B, dt * K)[0],
            step_effects(loop.F, loop.Gu, K) - effect_matrix(A, B, dt, K),
            step_effects(loop.F, dt * loop.E_u, K) - effect_matrix(A, loop.E_u, dt, K),
        ]
    )
    bound = np.concatenate([case.x_max, np.tile(case.u_bar + case.W, K), np.tile(case.w_u, K)])
    return worst_component(M, bound) if case.box else worst_norm(M, bound).value


@pytest.mark.parametrize("key", ["cart", "two_carts", "arm"])
def test_the_integrator_term_bounds_mujocos_step_against_the_exact_map(key):
    case = _case(key)
    term, worst = case.terms()["integration"], _integrator_worst(case)
    assert np.all(worst <= np.asarray(term) * (1 + QUADRATURE)), (worst, term)


@pytest.mark.parametrize(
    "key",
    [
        _xfail(
            "cart",
            "integration",
            "worst 0.000470 of 0.000581 (0.809): ||A| v| with v a "
            "componentwise bound of |x'| over the whole box exceeds max |A x'|",
        ),
        _xfail("two_carts", "integration", "worst 0.001965 of 0.002535 (0.775), as on the cart"),
        "arm",  # the double integrator: 0.5 T dt (u_bar + W) on each angle, exactly
    ],
)
def test_the_integrator_term_is_attained(key):
    case = _case(key)
    _assert_attained(case.terms()["integration"], _integrator_worst(case))


def _assert_attained(term, worst) -> None:
    """worst >= TIGHT term for every component the term is not 0 on."""
    term, worst = np.atleast_1d(term), np.atleast_1d(worst)
    mask = term > 0
    assert np.all(worst[mask] >= TIGHT * term[mask]), worst[mask] / term[mask]


# -- the whole residual ----------------------------------------------------------------------


def _total_worst(case: Case, thorough: bool = False, component: int | None = None):
    """The simulated residual x(T) - (A_d x0 + B_d u_MPC) under the searched disturbances,
    from x0 = +-x_max (two corners of the state box) with u_MPC = +-its bound (both signs
    alike: the integrator's part grows with |A x + B u|). Cached: two slow tests share it."""
    key = ("total", case.name, thorough, component)
    if key in _FOUND:
        return _FOUND[key]
    if component is None:
        objective = lambda p: np.linalg.norm(p.total, axis=1)  # noqa: E731
    else:
        objective = lambda p: np.abs(p.total[:, component])  # noqa: E731
    budget = _THOROUGH if thorough else {}
    best = None
    for sign in (1.0, -1.0):
        x0, u_mpc = sign * case.x_max, sign * case.u_mpc_bar
        found = search_ism(
            case.loop, case.W, case.w_u, objective, x0, u_mpc, change=case.change, **budget
        )
        if best is None or found.value > best.value:
            best = found
    _FOUND[key] = best
    return best


def _bound(case: Case):
    return case.residual.bound if case.box else case.residual.gamma


@pytest.mark.slow
@pytest.mark.parametrize("key", ["cart", "two_carts", "arm"])
def test_a_thorough_search_finds_no_part_above_its_terms(key):
    """The searches of the default tests from random sequences too, down to single steps:
    neither the ISM's part nor the whole residual exceeds what the terms allow."""
    case = _case(key)
    terms = case.terms()
    ism_terms = np.asarray(terms["chattering"]) + np.asarray(terms["deficit"])
    if case.box:
        ism = np.array([_ism_worst(case, True, i).value for i in range(4)])
        total = np.array([_total_worst(case, True, i).value for i in range(4)])
    else:
        ism, total = _ism_worst(case, True).value, _total_worst(case, True).value
    assert np.all(ism <= ism_terms), (ism, ism_terms)
    assert np.all(total <= _bound(case)), (total, _bound(case))


@pytest.mark.slow
@pytest.mark.parametrize(
    "key",
    [
        _xfail(
            "cart",
            "gamma",
            "worst residual found 0.006515 of gamma 0.014027 (0.464): each "
            "term's own worst case needs another direction and another disturbance, the "
            "terms are added in norm",
        ),
        _xfail("two_carts", "gamma", "worst residual found 0.003864 of gamma 0.009034 (0.428)"),
        _xfail(
            "arm",
            "gamma",
            "per component [0.65, 0.68, 0.98, 0.99] of the bound: the velocities' band "
            "is attained, the angles' terms add the band's T z_bar to the integrator's "
            "and w_u's, which no one sequence reaches together",
        ),
    ],
)
def test_gamma_is_attained(key):
    case = _case(key)
    if case.box:
        total = np.array([_total_worst(case, True, i).value for i in range(4)])
    else:
        total = _total_worst(case, True).value
    _assert_attained(_bound(case), total)


@pytest.mark.xfail(
    strict=True,
    reason="not a bound: the filtered arm's whole residual reaches 3.4x and 3.9x of its "
    "per-component bound (the chattering term's stated band, above)",
)
def test_the_filtered_arms_gamma_bounds_the_simulated_worst_residual():
    case = _case("arm_filtered")
    total = np.array([_total_worst(case, component=i).value for i in (2, 3)])
    assert np.all(total <= case.residual.bound[2:]), (total, case.residual.bound[2:])
