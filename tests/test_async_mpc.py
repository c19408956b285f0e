"""The asynchronous FHOCP (first step of any length) against LinearMPC's own."""

import numpy as np
import pytest

from mpcism_mj.async_mpc import AsyncLinearMPC
from mpcism_mj.errors import SolverError
from mpcism_mj.mpc import LinearMPC, design_mpc


@pytest.fixture(scope="module")
def design(cart_nominal):
    return design_mpc(
        cart_nominal.A, cart_nominal.B0, 0.2, np.eye(2), np.eye(1), 3, 1.0,
        np.array([3.0, 3.0]), 0.004,
    )  # fmt: skip


def test_async_plans_equal_linear_mpc_for_any_first_step(design):
    reference = LinearMPC(design, "daqp")
    asynchronous = AsyncLinearMPC(LinearMPC(design, "daqp"))
    rng = np.random.default_rng(11)
    solved = infeasible = 0
    for _ in range(60):
        x = rng.uniform(-2.9, 2.9, 2)
        first = int(rng.integers(1, 400)) * 5e-4
        try:
            a = reference.solve(x, first)
        except SolverError:
            with pytest.raises(SolverError):
                asynchronous.solve(x, first)
            infeasible += 1
            continue
        b = asynchronous.solve(x, first)
        np.testing.assert_allclose(b.plan, a.plan, atol=1e-9)
        np.testing.assert_allclose(b.predicted, a.predicted, atol=1e-9)
        assert b.cost == pytest.approx(a.cost, abs=1e-9)
        solved += 1
    assert solved > 20 and infeasible > 0  # both branches were exercised


def test_a_full_first_period_is_the_periodic_problem(design):
    asynchronous = AsyncLinearMPC(LinearMPC(design, "daqp"))
    x = np.array([-2.2, 1.7])
    periodic = LinearMPC(design, "daqp").solve(x).plan
    np.testing.assert_array_equal(asynchronous.solve(x, 0.2).plan, periodic)
    assert asynchronous.solve(x).plan[0, 0] == pytest.approx(0.1687, abs=1e-4)
