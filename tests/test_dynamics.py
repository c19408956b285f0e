"""The Pinocchio nominal model against MuJoCo's own dynamics, at random states."""

import mujoco
import numpy as np
import pytest

from mpcism_mj.nominal import NominalModel
from tests.conftest import CART, DATA

ATOL = 1e-10  # both are exact rigid-body algorithms; only round-off may differ


@pytest.mark.parametrize("path", [CART, DATA / "two_link_arm.xml"], ids=["cart", "two_link_arm"])
def test_mass_matrix_bias_and_passive_forces_match_mujoco(path):
    nominal = NominalModel(path)
    m = mujoco.MjModel.from_xml_path(str(path))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(7)
    for _ in range(20):
        q = rng.uniform(-2.0, 2.0, m.nq)
        v = rng.uniform(-3.0, 3.0, m.nv)
        d.qpos[:], d.qvel[:] = q, v
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(nominal.mass_matrix(q), M, atol=ATOL)
        np.testing.assert_allclose(nominal.bias(q, v), d.qfrc_bias, atol=ATOL)
        np.testing.assert_allclose(nominal.passive(q, v), d.qfrc_passive, atol=ATOL)
        # The whole drift: MuJoCo's acceleration with zero control against h(x).
        np.testing.assert_allclose(nominal.h(np.concatenate([q, v]))[m.nq :], d.qacc, atol=1e-9)


def test_cart_nominal_is_the_papers_model(cart_nominal):
    # (32): x1' = x2, x2' = (-k0 x1 - h0 x2 + u) / M with M = 1, k0 = 0.33, h0 = 1.1.
    np.testing.assert_allclose(cart_nominal.A, [[0, 1], [-0.33, -1.1]], atol=1e-9)
    np.testing.assert_allclose(cart_nominal.B0, [[0], [1]], atol=1e-12)
    assert cart_nominal.is_linear


def test_two_link_arm_is_detected_nonlinear():
    assert not NominalModel(DATA / "two_link_arm.xml").is_linear


def test_frictionloss_is_left_out_of_the_nominal(tmp_path):
    text = CART.read_text().replace('frictionloss="0"', 'frictionloss="0.4"')
    path = tmp_path / "cart_friction.xml"
    path.write_text(text)
    nominal = NominalModel(path)
    assert nominal.pin_model.friction[0] == pytest.approx(0.4)  # Pinocchio reads it ...
    x = np.array([0.5, 1.0])
    np.testing.assert_allclose(nominal.h(x), [1.0, -0.33 * 0.5 - 1.1 * 1.0])  # ... we ignore it
