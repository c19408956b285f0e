"""The MPC design against the paper's numbers (33)-(34) and the QP's own guarantees."""

import itertools

import numpy as np
import pytest

from mpcism_mj.control.mpc import (
    LinearMPC,
    MPCProblem,
    design_mpc,
    maximal_admissible_set,
    tightening_radii,
)
from mpcism_mj.errors import SolverError
from tests.conftest import X0, paper_problem


def test_dare_and_lqr_reproduce_33_34(design):
    np.testing.assert_allclose(design.K, [[0.6413, 0.7306]], atol=5e-5)
    np.testing.assert_allclose(design.P, [[8.7647, 3.6217], [3.6217, 4.6226]], atol=5e-5)


def test_first_move_at_x0_is_the_unconstrained_lqr_move(design):
    plan = LinearMPC(design, "daqp").solve(X0).plan
    assert plan[0, 0] == pytest.approx(0.1687, abs=1e-4)
    assert plan[0, 0] == pytest.approx(float((-design.K @ X0)[0]), abs=1e-9)


@pytest.mark.parametrize("solver", ["daqp", "qrqp", "osqp", "proxqp", "qpoases", "highs"])
def test_backends_agree_on_an_active_constrained_problem(design, solver):
    x = np.array([-2.8, 0.5])  # the input bound is active over two steps
    reference = LinearMPC(design, "daqp").solve(x).plan
    assert np.abs(reference).max() == pytest.approx(design.u_bounds[0, 1], abs=1e-9)
    np.testing.assert_allclose(LinearMPC(design, solver).solve(x).plan, reference, atol=1e-5)


def test_ellipsoid_level_is_the_specs_value(design):
    assert design.rho_f == pytest.approx(8.5995, abs=1e-4)


def test_tightening_radii_follow_27():
    np.testing.assert_allclose(tightening_radii(0.1, 2.0, 3), [0, 0.1, 0.3, 0.7])


def test_terminal_polytope_is_invariant_and_admissible(design):
    A_K = design.A_d - design.B_d @ design.K
    H, h = design.terminal_H, design.terminal_h
    rng = np.random.default_rng(1)
    pts = rng.uniform(-3, 3, size=(20000, 2))
    inside = pts[(pts @ H.T <= h).all(axis=1)]
    assert len(inside) > 1000
    nxt = inside @ A_K.T
    assert (nxt @ H.T <= h + 1e-9).all(), "A_K maps the terminal set into itself"
    assert (np.abs(inside @ design.K.T) <= design.u_bounds[0, 1] + 1e-9).all()
    assert (np.abs(inside) <= design.x_box(3)[1] + 1e-9).all()


def test_maximal_admissible_set_of_a_contraction_is_the_constraint_set():
    H = np.vstack([np.eye(2), -np.eye(2)])
    G, g = maximal_admissible_set(0.5 * np.eye(2), H, np.ones(4))
    np.testing.assert_array_equal(G, H)  # already invariant: no row is added
    np.testing.assert_array_equal(g, np.ones(4))


def test_infeasible_state_raises_solver_error(design):
    mpc = LinearMPC(design, "daqp")
    with pytest.raises(SolverError):
        mpc.solve(np.array([2.95, 2.95]))


def test_shorter_first_step_changes_the_plan(design):
    mpc = LinearMPC(design, "daqp")
    full = mpc.solve(X0).plan
    short = mpc.solve(X0, first_period=0.05).plan
    assert not np.allclose(full, short)
    assert np.abs(short).max() <= design.u_bounds[0, 1] + 1e-9


def _ellipsoid_design(cart_nominal, horizon):
    return design_mpc(paper_problem(cart_nominal, horizon=horizon, terminal="ellipsoid"))


def test_ellipsoid_19_makes_the_papers_problem_infeasible_at_x0(cart_nominal):
    # With |u| <= u_bar - U_max = 1 and N = 3 the smallest reachable x_3' Pi x_3 from x(0)
    # is 9.55 > rho_f = 8.5995: the ellipsoid (19) cannot be reached (an earlier statement said
    # 8.5995, feasible to tolerance; the QP below says otherwise). N = 4 reaches it.
    with pytest.raises(SolverError, match="ipopt"):
        LinearMPC(_ellipsoid_design(cart_nominal, 3)).solve(X0)
    design = _ellipsoid_design(cart_nominal, 4)
    solution = LinearMPC(design).solve(X0)
    x_N = solution.predicted[-1]
    assert x_N @ design.P @ x_N <= design.rho_f + 1e-6
    assert np.abs(solution.plan).max() <= design.u_bounds[0, 1] + 1e-8


def test_polytope_terminal_set_contains_the_ellipsoid(design):
    # Points on the boundary x' P x = rho_f satisfy every row of the polytope.
    angles = np.linspace(0.0, 2.0 * np.pi, 720)
    circle = np.stack([np.cos(angles), np.sin(angles)])
    boundary = (np.linalg.cholesky(np.linalg.inv(design.P)) @ circle).T * np.sqrt(design.rho_f)
    np.testing.assert_allclose(np.einsum("ij,jk,ik->i", boundary, design.P, boundary),
                               design.rho_f)  # fmt: skip
    assert (boundary @ design.terminal_H.T <= design.terminal_h + 1e-9).all()


def test_without_a_terminal_set_the_qp_has_only_the_stage_constraints(cart_nominal):
    design = design_mpc(paper_problem(cart_nominal, terminal="none"))
    assert design.terminal_H.shape == (0, 2)
    # From x = [2.5, 0.3] the terminal polytope (|K x_3| <= 1) cannot be reached in three
    # steps, but the tightened boxes alone can be kept: infeasible with, feasible without.
    x = np.array([2.5, 0.3])
    with pytest.raises(SolverError):
        LinearMPC(design_mpc(paper_problem(cart_nominal))).solve(x)
    solution = LinearMPC(design, "daqp").solve(x)
    for k in range(1, 4):
        assert (np.abs(solution.predicted[k]) <= design.x_box(k)[1] + 1e-9).all()
    np.testing.assert_allclose(solution.plan.ravel(), [-1.0, -1.0, -1.0], atol=1e-9)


def _double_integrator():
    A = np.array([[0.0, 1.0], [0.0, 0.0]])
    B = np.array([[0.0], [1.0]])
    return A, B


def test_box_radii_propagate_each_component_through_the_map():
    from mpcism_mj.control.mpc import box_radii

    T, a, b = 0.02, 1e-3, 0.05
    A_d = np.array([[1.0, T], [0.0, 1.0]])  # the double integrator over T
    r = box_radii(np.array([a, b]), A_d, 4)
    k = np.arange(5)
    np.testing.assert_allclose(r[:, 0], k * a + T * b * k * (k - 1) / 2)
    np.testing.assert_allclose(r[:, 1], k * b)


def test_the_box_design_keeps_its_margins_per_component():
    A, B = _double_integrator()
    gamma = np.array([2e-3, 0.05])  # a few mrad on the angle, a velocity band
    problem = MPCProblem(
        A_c=A,
        B_c=B,
        period=0.02,
        Q=np.diag([1e4, 10.0]),
        R=np.eye(1),
        horizon=10,
        u_bounds=[[-20.0, 20.0]],
        x_bounds=[[-1.6, 1.6], [-2.0, 2.0]],
        gamma=gamma,
        robust=True,
    )
    design = design_mpc(problem)
    assert design.box and design.radii.shape == (11, 2)
    # the angle's bound moves by its own share, not by the velocity's: a ball would take
    # r_10 >= 10 |gamma| = 0.5 from both
    assert design.radii[-1, 0] < 0.1 and design.radii[-1, 1] == pytest.approx(0.5)
    # Y = X_f (+) box(rho) is robustly invariant: every vertex of the box around points of
    # X_f keeps the aux law admissible, stays in X_{N-1}, and is mapped into X_f.
    A_K = design.A_d - design.B_d @ design.K
    H, h, rho = design.terminal_H, design.terminal_h, design.terminal_margin
    np.testing.assert_allclose(rho, design.radii[-1] - design.radii[-2])
    rng = np.random.default_rng(0)
    pts = rng.uniform([-1.6, -2.0], [1.6, 2.0], size=(20000, 2))
    inside = pts[(pts @ H.T <= h).all(axis=1)]
    assert len(inside) > 300
    lo, hi = design.x_box(9)
    for corner in itertools.product((-1.0, 1.0), repeat=2):
        z = inside + np.array(corner) * rho
        assert (np.abs(z @ design.K.T) <= 20.0 + 1e-9).all()
        assert ((z >= lo - 1e-9) & (z <= hi + 1e-9)).all()
        assert ((z @ A_K.T) @ H.T <= h + 1e-9).all()


def test_the_monitor_checks_a_box_bound_per_component():
    from mpcism_mj.control.monitor import PeriodMonitor

    monitor = PeriodMonitor()
    gamma = np.array([1e-3, 0.05])
    monitor.observe_box(np.array([5e-4, 0.04]), gamma)  # inside both
    monitor.observe_box(np.array([2e-3, 0.0]), gamma)  # the angle twice its bound
    out = monitor.counters()
    assert out["mpc_residual_periods_above"] == 1 and out["mpc_residual_periods"] == 2
    assert out["mpc_residual_worst_ratio"] == pytest.approx(2.0)
    assert out["mpc_residual_max"] == pytest.approx(np.hypot(5e-4, 0.04))


@pytest.mark.parametrize(
    "extra", [[], ["mpc.intersample=false"], ["mpc.design='nominal'"], ["mpc.tighten=false"]]
)
@pytest.mark.slow
def test_a_non_finite_start_is_refused_before_the_solver(extra, capfd):
    # With the intersample box (the default) NaN passed the x0 check (it compares false) and
    # without it nothing checked x0: CasADi then refused the ill-posed bounds, after printing
    # the whole problem to stdout. Now every design refuses it at once, with its reason.
    from mpcism_mj import build, load_config
    from mpcism_mj.errors import SolverError

    mpc = build(load_config("cart_ism_mpc", ["sim.duration=0.2", *extra])).controller
    mpc = mpc.supervisor.mpc
    capfd.readouterr()
    for x in ([np.nan, 0.0], [0.0, np.nan], [np.inf, 0.0], [0.0, -np.inf]):
        with pytest.raises(SolverError, match=r"infeasible \(x0 is not finite"):
            mpc.solve(np.array(x))
    assert capfd.readouterr().out == ""  # refused before CasADi saw it
    mpc.solve(np.array([0.1, -0.1]))  # and a finite start still solves
