"""Bounded ISM and dynamic allocation: the input split, feasibility on the paper's scenario,
the residual-bound formula, the residual monitor, and every documented bad input."""

import numpy as np
import pytest

from mpcism_mj import config, run
from mpcism_mj.cli import main
from mpcism_mj.control.mpc import tightening_radii
from mpcism_mj.running.build import build

THRESHOLD = ["allocation.rule='threshold'"]  # the table's |x| rule (the one before issue 8)


@pytest.fixture(scope="module")
def paper_stack():
    return build(config.load("cart_multirate", THRESHOLD))


def test_level_is_the_last_row_whose_threshold_is_below_the_state_norm(paper_stack):
    mpc = paper_stack.controller.mpc  # table [[0, 1.5], [1, 1.2], [2, 0.5]]
    for x, level in (([0.1, 0.0], 0), ([0.0, -0.999], 0), ([1.0, 0.0], 1), ([1.2, 1.2], 1),
                     ([0.0, 2.0], 2), ([-2.2, 1.7], 2)):  # fmt: skip
        assert mpc.select(np.array(x)) == level
    assert [float(lv.U_ism[0]) for lv in mpc.levels] == [1.5, 1.2, 0.5]


def test_each_level_has_its_input_bound_and_the_radii_of_its_gamma(paper_stack):
    levels = paper_stack.controller.mpc.levels
    residual_gamma = [lv.gamma for lv in levels]
    for lv in levels:
        assert lv.design.u_bounds[0, 1] == pytest.approx(2.0 - lv.U_ism[0])
        np.testing.assert_allclose(
            lv.design.radii, tightening_radii(lv.gamma, lv.design.lipschitz, 3)
        )
    # less ISM authority below W = 1 N leaves matched force unrejected: gamma grows
    assert residual_gamma[0] == residual_gamma[1] < residual_gamma[2]


def test_residual_bound_formula_on_the_cart(paper_stack):
    from mpcism_mj.control.allocation import derived_delta, residual_design

    nominal, dt = paper_stack.nominal, paper_stack.schedule.dt
    x_max = np.array([3.0, 3.0])
    # Delta_m for W sin(x2): W a_max tau, a_max = k0 3 + h0 3 + (u_bar + W) = 7.29 m/s^2
    delta_m = derived_delta("paper", 1.0, nominal.A, nominal.B0, 1, x_max, 2.0, 0.01)
    assert delta_m == pytest.approx(1.0 * 7.29 * 0.01)
    assert derived_delta("friction", 0.3, nominal.A, nominal.B0, 1, x_max, 2.0, 0.01) == 0.6
    assert derived_delta("constant", 0.5, nominal.A, nominal.B0, 1, x_max, 2.0, 0.01) == 0.0

    def design(**kw):
        return residual_design(
            nominal.A, nominal.B0, np.array([0.0, 1.0]), 1, 0.01, 20, 1.0, delta_m, 0.02, True,
            dt, x_max, 2.0, **kw,
        )  # fmt: skip

    rb = design()
    # U_ism >= W: only the estimate error and the unmatched part remain
    assert rb.gamma(1.0) == rb.gamma(1.7) == pytest.approx(rb.growth * rb.rho_bar)
    # each newton below W adds the open-loop effect of a unit force over T
    assert rb.gamma(0.5) - rb.gamma(1.0) == pytest.approx(0.5 * rb.g_T)
    assert 19.0 < rb.growth < 21.0  # ~ M: errors along ker C add up over the 20 steps
    # a zero-authority ISM is never credited with more than no ISM at all
    assert rb.gamma(0.0) >= design(ism=False).gamma(0.0)
    # and the full-authority design is far below the no-ISM one (what the ISM buys the MPC)
    assert rb.gamma(1.0) * 5 < design(ism=False).gamma(0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_allocation_keeps_u_within_u_bar_and_the_mpc_feasible_on_the_paper_scenario(seed):
    _, result, m = run("cart_multirate", [f"sim.seed={seed}", *THRESHOLD])
    tr = result.trace
    bound = tr["u_ism_bound"]
    assert np.all(np.abs(tr["u_ism"]) <= bound + 1e-12)
    assert np.all(np.abs(tr["u_mpc"]) <= 2.0 - bound + 1e-12)
    assert np.abs(tr["u_mpc"] + tr["u_ism"]).max() <= 2.0 + 1e-12  # before any saturation
    assert m["mpc_fallbacks"] == 0 and m["allocation_retries"] == 0
    assert m["max_state_violation"] == 0.0 and m["max_input_violation"] == 0.0
    assert set(np.unique(bound)) == {0.5, 1.2, 1.5}  # all three levels were used
    # the residual bound the MPC was tightened with holds, and is not vacuous
    assert m["mpc_residual_periods_above"] == 0
    assert 0.3 < m["mpc_residual_worst_ratio"] <= 1.0
    assert m["residual_steps_above"] == 0


def test_an_infeasible_level_is_retried_with_less_ism(paper_stack):
    # (U_ism = 0 would leave gamma 0.21 and, with the intersample margin, no robust terminal
    # set: a level the build refuses; 0.5 keeps one.)
    stack = build(config.load("cart_multirate", ["allocation.table=[[0.0, 1.9], [2.9, 0.5]]",
                                                 *THRESHOLD]))  # fmt: skip
    mpc = stack.controller.mpc
    x = np.array([-2.8, 0.5])  # |x| < 2.9: level 0, u_bar_MPC = 0.1 cannot hold x1 >= -3
    assert mpc.select(x) == 0
    solution = mpc.solve(x)
    assert mpc.used == 1 and mpc.retries == 1
    assert mpc.design.u_bounds[0, 1] == 1.5
    assert np.abs(solution.plan).max() <= 1.5 + 1e-9


def test_monitor_flags_a_disturbance_beyond_the_design_bound():
    # The design assumes |w_m| <= 0.3 N, the plant has W_m sin(x2) with W_m = 1 N: far from the
    # origin U_ism = 0.5 N is taken as enough, the tightening has no saturation term, and the
    # monitor reports both the first ISM step (|d_0| = |B_d| w_m(x0) ~ 3x its bound) and MPC
    # periods whose deviation exceeds the gamma they were tightened with.
    _, _, m = run("cart_multirate", ["assume.matched_amplitude=0.3", *THRESHOLD])
    assert m["residual_steps_above"] >= 1 and m["residual_worst_ratio"] > 2.0
    assert m["mpc_residual_periods_above"] >= 1 and m["mpc_residual_worst_ratio"] > 2.0
    _, _, honest = run("cart_multirate")  # designed for the scenario's own W_m = 1 N
    assert honest["residual_steps_above"] == honest["mpc_residual_periods_above"] == 0


def test_friction_variant_holds_its_derived_bound_and_the_constraints():
    _, _, m = run("cart_multirate_friction")
    assert m["residual_steps_above"] == m["mpc_residual_periods_above"] == 0
    assert m["max_state_violation"] == 0.0 and m["max_input_violation"] == 0.0
    assert m["mpc_fallbacks"] == 0


def test_monitor_flags_an_mpc_tightened_for_too_small_a_gamma():
    _, _, m = run("cart_multirate", ["mpc.gamma=0.001", *THRESHOLD])
    assert m["mpc_residual_periods_above"] >= 1
    assert m["mpc_residual_worst_ratio"] > 10.0


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "rates.ism_period=0.03"],
         "rates.mpc_period = 0.2 s must be a whole multiple of the ISM period (0.03 s)"),
        (["--set", "discrete_ism.C=[0.0, 0.0]"], "discrete_ism.C: C B_d = 0 is singular"),
        (["--set", "discrete_ism.C=[1.0]"], "discrete_ism.C must have 2 entries"),
        (["--set", "allocation.table=[[0.0, 2.0]]"],
         "allocation.table[0]: U_ism must be in [0, constraints.u_max) = [0, 2.0), got 2.0"),
        (["--set", "allocation.table=[[0.0, -0.1]]"],
         "allocation.table[0]: U_ism must be >= 0, got -0.1"),
        (["--set", "allocation.table=[[0.0, 1.0], [1.0, 1.2]]"],
         "allocation.table[1]: U_ism must not increase with |x| (monotone non-increasing)"),
        (["--set", "allocation.table=[[0.0, 1.0], [0.0, 0.5]]"],
         "allocation.table[1]: thresholds must increase, got 0.0 after 0.0"),
        (["--set", "allocation.table=[[0.5, 1.0]]"],
         "allocation.table[0]: the first threshold must be 0, got 0.5"),
        (["--set", "allocation.table=[[0.0, 1.0, 2.0]]"],
         "allocation.table[0] must give 1 U_ism value, got 2"),
        (["--set", "discrete_ism.estimate=1"], "discrete_ism.estimate must be true or false"),
        (["--set", "ism.Umax=2.5", "--set", "allocation.table=[]"],
         "ism.Umax must be < constraints.u_max"),
    ],
)  # fmt: skip
def test_bad_multirate_input_is_one_line_exit_2(tmp_path, capsys, args, message):
    out = tmp_path / "run"
    rc = main(["run", "cart_multirate", "--out", str(out), "--quiet", *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()


def test_ism_umax_caps_every_allocation_level():
    stack = build(config.load("cart_multirate", ["ism.Umax=1.0"]))
    assert [float(lv.U_ism[0]) for lv in stack.controller.mpc.levels] == [1.0, 1.0, 0.5]
    assert [lv.design.u_bounds[0, 1] for lv in stack.controller.mpc.levels] == [1.0, 1.0, 1.5]


@pytest.mark.slow  # the seeded regression campaigns (tests/test_regression.py) cover it
@pytest.mark.parametrize("seed", range(3, 11))
def test_multirate_holds_constraints_and_its_residual_bound_over_more_seeds(seed):
    _, _, m = run("cart_multirate", [f"sim.seed={seed}"])
    assert m["max_state_violation"] == 0.0 and m["max_input_violation"] == 0.0
    assert m["mpc_fallbacks"] == 0 and m["allocation_retries"] == 0
    assert m["residual_steps_above"] == 0 and m["mpc_residual_periods_above"] == 0
