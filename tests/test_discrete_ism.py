"""Discrete ISM (24)-(26): rejection of a constant matched force to the one-step estimate error,
the cost of switching the estimate off, chattering against the sign ISM, and C B_d checks."""

import numpy as np
import pytest

from mpcism_mj import run
from mpcism_mj.compare import period_residual
from mpcism_mj.control.discrete_ism import DiscreteISM, LinearNominalMap
from mpcism_mj.errors import ConfigError
from tests.conftest import X0

TAU = 0.01  # ISM period of cart_multirate [s]
D = 0.5  # constant matched force [N]
CONSTANT = [
    "disturbance.kind='constant'", f"disturbance.matched_amplitude={D}",
    "disturbance.unmatched_bound=0.0", "allocation.table=[]",  # fixed U_ism = ism.Umax > D
    # the design assumes what the plant has: a constant force D, no unmatched term
    "assume.matched_kind='constant'", f"assume.matched_amplitude={D}", "assume.unmatched_bound=0.0",
]  # fmt: skip


def _exact_plant_run(cart_nominal, estimate: bool, steps: int = 60, mpc_every: int = 20):
    """The discrete ISM on an exact discrete plant x+ = A_d x + B_d (u + D), u_MPC = -0.2."""
    nominal_map = LinearNominalMap(cart_nominal.A, cart_nominal.B0, TAU)
    ism = DiscreteISM(nominal_map, np.array([0.0, 1.0]), estimate, np.array([[-2.0, 2.0]]))
    A_d, B_d = nominal_map.A_d, nominal_map.B_d[:, 0]
    x = X0.copy()
    ism.reset(x)
    s = []
    for t in range(steps):
        if t % mpc_every == 0:
            ism.reset_prediction(x)
        u = -0.2 + ism.update(x, np.array([-0.2]), np.array([1.0]))[0]
        s.append(ism.s[0])
        x = A_d @ x + B_d * (u + D)
    return np.array(s), float(ism.CB)


def test_constant_matched_force_is_rejected_exactly_on_an_exact_plant(cart_nominal):
    # s_{t+1} = C (d_t - d_hat_t): the first step has no estimate (s_1 = C B_d D), from then on
    # d_t = d_{t-1} = B_d D exactly, so s_t = 0 up to round-off (analytic bound 1e-12).
    s, CB = _exact_plant_run(cart_nominal, estimate=True)
    assert s[0] == 0.0
    assert s[1] == pytest.approx(CB * D, rel=1e-9)
    assert np.abs(s[2:]).max() < 1e-12


def test_without_the_estimate_every_step_leaves_c_b_d_d(cart_nominal):
    # d_hat = 0: s_{t+1} = C d_t = C B_d D at every ISM step except the MPC instants (reset).
    s, CB = _exact_plant_run(cart_nominal, estimate=False)
    off_reset = np.array([t % 20 != 0 for t in range(len(s))])
    np.testing.assert_allclose(s[off_reset], CB * D, rtol=1e-9)


@pytest.mark.slow
def test_mujoco_cart_constant_force_left_at_the_one_step_estimate_error():
    # On the MuJoCo cart the residual also holds the gap between its Euler step and the exact
    # map; the design bound is Delta_d = 2 e_int (no unmatched term, constant force). Claim:
    # after the first ISM step |s| <= |C| Delta_d, and that is below 2 % of C B_d D.
    stack, result, m = run("cart_multirate", CONSTANT)
    k = stack.schedule.ism_every
    s = result.trace["sigma"][::k]
    CBd_D = stack.controller.ism.CB * D
    assert s[1] == pytest.approx(CBd_D, rel=1e-2)  # no estimate at the first step
    assert np.abs(s[2:]).max() <= m["residual_bound"]  # |C| = 1
    assert m["residual_bound"] < 0.02 * CBd_D
    assert m["residual_steps_above"] == 0


@pytest.mark.slow
def test_estimate_off_leaves_a_residual_at_least_100x_larger():
    stack, with_est, _ = run("cart_multirate", CONSTANT)
    _, without, m_off = run("cart_multirate", [*CONSTANT, "discrete_ism.estimate=false"])
    k, M = stack.schedule.ism_every, stack.schedule.mpc_every // stack.schedule.ism_every
    s_on = np.abs(with_est.trace["sigma"][::k][2:])
    s_off = np.abs(without.trace["sigma"][::k])
    off_reset = np.arange(len(s_off)) % M != 0
    CBd_D = stack.controller.ism.CB * D
    assert s_off[off_reset].min() > 0.95 * CBd_D  # the whole force, every step
    assert s_off[off_reset].min() > 100 * s_on.max()
    assert m_off["residual_steps_above"] == 0  # and its own (larger) bound holds


@pytest.mark.slow
def test_discrete_ism_chatters_far_less_than_the_sign_ism_at_the_same_period():
    # Same U = ism.Umax = 1.5 N, same T_ism = 0.01 s, same seed and disturbance.
    discrete = run("cart_multirate", ["allocation.table=[]"])
    sign = run("cart_multirate", ["ism.variant='sign'"], scheme="ism_mpc")
    assert sign[2]["ism_period"] == discrete[2]["ism_period"] == TAU
    assert discrete[2]["u_tv_per_s"] * 100 < sign[2]["u_tv_per_s"]
    # and it is not bought with worse rejection: the gap between the plant and the MPC's
    # one-period prediction, measured the same way for both, is smaller
    assert period_residual(*discrete[:2]) < period_residual(*sign[:2])


def test_c_b_d_singular_is_a_config_error(cart_nominal):
    nominal_map = LinearNominalMap(cart_nominal.A, cart_nominal.B0, TAU)
    with pytest.raises(ConfigError, match=r"discrete_ism\.C: C B_d = 0 is singular"):
        DiscreteISM(nominal_map, np.array([0.0, 0.0]), True, np.array([[-2.0, 2.0]]))
    B_d = nominal_map.B_d[:, 0]
    with pytest.raises(ConfigError, match=r"discrete_ism\.C: C B_d = .* is singular"):
        DiscreteISM(
            nominal_map, np.array([B_d[1], -B_d[0]]), True, np.array([[-2.0, 2.0]])
        )  # C orthogonal to B_d


@pytest.mark.slow
def test_same_seed_same_multirate_trace_and_another_seed_another():
    _, a, _ = run("cart_multirate", ["sim.seed=4"])
    _, b, _ = run("cart_multirate", ["sim.seed=4"])
    _, c, _ = run("cart_multirate", ["sim.seed=5"])
    for key in ("x", "u", "u_ism", "sigma", "residual", "u_ism_bound"):
        np.testing.assert_array_equal(a.trace[key], b.trace[key])
    # the other way: the seed does reach the run (the unmatched draws), so a trace that
    # ignored it would fail here
    for key in ("x", "u", "u_ism", "sigma", "residual"):
        assert not np.array_equal(a.trace[key], c.trace[key]), key
