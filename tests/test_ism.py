"""Integral sliding mode: Sigma(t0) = 0, invertibility of G B, rejection of w_m."""

import numpy as np
import pytest

from mpcism_mj import run
from mpcism_mj.control.ism import ContinuousISM
from mpcism_mj.errors import ConfigError
from tests.conftest import X0


def test_sigma_is_zero_at_t0(cart_nominal):
    ism = ContinuousISM(cart_nominal.A, cart_nominal.B0, np.array([1.0, 1.0]), 1.0, 5e-4)
    ism.reset(X0)
    assert ism.update(X0, np.array([0.3]))[0] == 0.0
    assert ism.sigma[0] == 0.0


def test_sigma_is_zero_at_t0_in_a_closed_loop_run():
    _, result, _ = run("cart_ism_mpc", ["sim.duration=0.01"])
    assert result.trace["sigma"][0] == 0.0


def test_singular_g_b_is_a_clear_error(cart_nominal):
    with pytest.raises(ConfigError, match=r"ism\.G: G B = 0 is not invertible"):
        ContinuousISM(cart_nominal.A, cart_nominal.B0, np.array([1.0, 0.0]), 1.0, 5e-4)


def test_sign_law_opposes_sigma(cart_nominal):
    ism = ContinuousISM(cart_nominal.A, cart_nominal.B0, np.array([1.0, 1.0]), 1.0, 5e-4)
    ism.reset(X0)
    assert ism.update(X0 + np.array([0.0, 0.01]), np.zeros(1))[0] == -1.0
    ism.reset(X0)
    assert ism.update(X0 - np.array([0.0, 0.01]), np.zeros(1))[0] == 1.0


@pytest.mark.slow
def test_ism_keeps_the_plant_on_the_nominal_trajectory():
    _, _, with_ism = run("cart_ism_mpc", ["sim.seed=3"])
    _, _, without = run("cart_ism_mpc", ["sim.seed=3", "ism.enabled=false"])
    assert without["max_dev_nominal"] > 0.05  # the matched disturbance does act
    assert with_ism["max_dev_nominal"] * 20 < without["max_dev_nominal"]


@pytest.mark.parametrize("variant", ["boundary", "filtered"])
@pytest.mark.slow
def test_smooth_variants_still_reject_the_matched_disturbance(variant):
    _, _, base = run("cart_ism_mpc", ["ism.enabled=false"])
    _, _, smooth = run("cart_ism_mpc", [f"ism.variant='{variant}'"])
    assert smooth["max_dev_nominal"] * 10 < base["max_dev_nominal"]
    assert smooth["max_state_violation"] == 0.0


@pytest.mark.slow
def test_a_negative_g_b_is_handled_by_the_sign_of_the_law():
    # G = -[1, 1]: G B = -1. The law acts on (G B)^-1 Sigma, so it must still reject w_m.
    _, _, base = run("cart_ism_mpc", ["ism.enabled=false"])
    _, _, flipped = run("cart_ism_mpc", ["ism.G=[-1.0, -1.0]"])
    assert flipped["max_dev_nominal"] * 20 < base["max_dev_nominal"]
