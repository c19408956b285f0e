"""The FHOCP with a first step of any length (asynchronous MPC, Sec. 6.2) against an
independent transcription: multiple shooting in CasADi Opti, states as variables."""

import casadi as ca
import numpy as np
import pytest

from mpcism_mj.control.mpc import LinearMPC
from mpcism_mj.errors import SolverError
from mpcism_mj.nominal import zoh


def _multiple_shooting(design, x0, first_period):
    """The same problem with x_1..x_N as decision variables; None when infeasible."""
    d, N = design, design.horizon
    A0, B0 = zoh(d.A_c, d.B_c, first_period)
    opti = ca.Opti("conic")
    X, U = opti.variable(2, N + 1), opti.variable(1, N)
    opti.subject_to(X[:, 0] == x0)
    cost = 0
    for k in range(N):
        A, B = (A0, B0) if k == 0 else (d.A_d, d.B_d)
        opti.subject_to(X[:, k + 1] == A @ X[:, k] + B @ U[:, k])
        opti.subject_to(opti.bounded(-d.u_bounds[0, 1], U[:, k], d.u_bounds[0, 1]))
        bound = d.x_box(k + 1)[1]
        opti.subject_to(opti.bounded(-bound, X[:, k + 1], bound))
        cost += ca.bilin(d.Q, X[:, k]) + ca.bilin(d.R, U[:, k])
    opti.subject_to(d.terminal_H @ X[:, N] <= d.terminal_h)
    opti.minimize(cost + ca.bilin(d.P, X[:, N]))
    opti.solver("qrqp", {"print_iter": False, "print_header": False, "print_info": False,
                         "error_on_fail": False})  # fmt: skip
    try:
        sol = opti.solve()
    except RuntimeError:  # Opti raises when qrqp reports the QP infeasible
        return None
    return np.atleast_1d(sol.value(U)), float(sol.value(cost + ca.bilin(d.P, X[:, N])))


@pytest.mark.slow
def test_plans_and_costs_equal_the_multiple_shooting_problem_for_any_first_step(design):
    mpc = LinearMPC(design, "daqp")
    rng = np.random.default_rng(11)
    solved = infeasible = 0
    for _ in range(40):
        x = rng.uniform(-2.9, 2.9, 2)
        first = int(rng.integers(1, 401)) * 5e-4
        reference = _multiple_shooting(design, x, first)
        if reference is None:
            with pytest.raises(SolverError):
                mpc.solve(x, first)
            infeasible += 1
            continue
        solution = mpc.solve(x, first)
        np.testing.assert_allclose(solution.plan.ravel(), reference[0], atol=1e-6)
        assert solution.cost == pytest.approx(reference[1], rel=1e-6)
        solved += 1
    assert solved > 15 and infeasible > 0  # both branches were exercised


def test_a_full_first_period_counted_in_physics_steps_is_the_periodic_problem(design):
    # The event-triggered controller passes (t_kj - t_j) as steps * dt; for a state sent at
    # a sampling instant that is 400 * 5e-4 s, which must select the periodic A_d, B_d
    # exactly, as an independently built periodic MPC has them.
    x = np.array([-2.2, 1.7])
    periodic = LinearMPC(design, "daqp").solve(x)
    steps = LinearMPC(design, "daqp").solve(x, 400 * 5e-4)
    np.testing.assert_array_equal(steps.plan, periodic.plan)
    np.testing.assert_array_equal(steps.predicted, periodic.predicted)
    assert periodic.plan[0, 0] == pytest.approx(0.1687, abs=1e-4)


def test_predicted_states_follow_the_first_step_map(design):
    mpc = LinearMPC(design, "daqp")
    x = np.array([-2.2, 1.7])
    solution = mpc.solve(x, 0.05)
    A0, B0 = zoh(design.A_c, design.B_c, 0.05)
    np.testing.assert_allclose(solution.predicted[1], A0 @ x + B0 @ solution.plan[0], atol=1e-12)
    step = design.A_d @ solution.predicted[1] + design.B_d @ solution.plan[1]
    np.testing.assert_allclose(solution.predicted[2], step, atol=1e-12)
