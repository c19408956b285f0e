"""Bounded ISM and dynamic allocation: the input split, feasibility on the paper's scenario,
the residual-bound formula, the residual monitor, and every documented bad input."""

import numpy as np
import pytest
import scipy.linalg
from threadpoolctl import threadpool_limits

from mpcism_mj import config, run
from mpcism_mj.cli import main
from mpcism_mj.nominal.linear import zoh
from mpcism_mj.running.build import build

THRESHOLD = ["allocation.rule='threshold'"]  # the table's |x| rule (the one before issue 8)


@pytest.fixture
def one_blas_thread():
    """Small matrices: BLAS threads only cost , as in a run's build."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield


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
        d = lv.design
        assert d.u_bounds[0, 1] == pytest.approx(2.0 - lv.U_ism[0])
        # (27) from its definition, not through tightening_radii: L the largest singular value
        # of A_d (from the eigenvalues of A_d' A_d), r_k = gamma sum_{i<k} L^i
        L = float(np.sqrt(np.linalg.eigvalsh(d.A_d.T @ d.A_d).max()))
        radii = [lv.gamma * sum(L**i for i in range(k)) for k in range(d.horizon + 1)]
        np.testing.assert_allclose(d.radii, radii, rtol=1e-12)
        # and what they are for: a residual |e_i| <= gamma at each of k periods moves the
        # prediction by |sum_i A_d^i e_i|; its worst case (a direction search) is within r_k
        for k in range(1, d.horizon + 1):
            maps = np.hstack([np.linalg.matrix_power(d.A_d, i) for i in range(k)])
            assert _worst_ball(maps, d.A_d.shape[0], lv.gamma) <= d.radii[k] * (1 + 1e-12)
    # less ISM authority below W = 1 N leaves matched force unrejected: gamma grows
    assert residual_gamma[0] == residual_gamma[1] < residual_gamma[2]


def _worst_ball(maps: np.ndarray, n: int, radius: float) -> float:
    """max |sum_i M_i e_i| over |e_i| <= radius (Euclidean), maps = [M_0, M_1, ...] (n, k n):
    max over unit d of radius sum_i |M_i' d|, swept over the circle (n = 2)."""
    theta = np.linspace(0.0, 2 * np.pi, 20001)
    D = np.column_stack([np.cos(theta), np.sin(theta)])
    blocks = maps.reshape(n, -1, n).transpose(1, 0, 2)  # (k, n, n)
    values = sum(np.linalg.norm(D @ M, axis=1) for M in blocks)
    return radius * float(values.max())


@pytest.mark.usefixtures("one_blas_thread")
def test_residual_bound_formula_on_the_cart(paper_stack):
    from mpcism_mj.control.allocation import derived_delta, residual_design
    from mpcism_mj.control.guarantees import ResidualProblem

    nominal, dt = paper_stack.nominal, paper_stack.schedule.dt
    x_max = np.array([3.0, 3.0])
    # Delta_m for W sin(x2): W a_max tau, a_max = k0 3 + h0 3 + (u_bar + W) = 7.29 m/s^2
    delta_m = derived_delta("paper", 1.0, nominal.A, nominal.B0, 1, x_max, 2.0, 0.01)
    assert delta_m == pytest.approx(1.0 * 7.29 * 0.01)
    assert derived_delta("friction", 0.3, nominal.A, nominal.B0, 1, x_max, 2.0, 0.01) == 0.6
    assert derived_delta("constant", 0.5, nominal.A, nominal.B0, 1, x_max, 2.0, 0.01) == 0.0

    def design(**kw):
        problem = ResidualProblem(
            A=nominal.A, B=nominal.B0, W=1.0, w_u=0.02, nq=1, physics_dt=dt, x_max=x_max, u_bar=2.0
        )
        return residual_design(
            problem,
            C=np.array([0.0, 1.0]),
            ism_period=0.01,
            mpc_every_ism=20,
            delta_m=delta_m,
            estimate=True,
            **kw,
        )

    rb = design()
    # U_ism >= W: only the estimate error and the unmatched part remain, whatever U_ism
    assert rb.gamma(1.0) == rb.gamma(1.7)
    # ... a per-step residual |rho_t| <= rho_bar amplified over the 20 ISM steps of a period:
    # rho_bar from the formula of docs/multirate.md written out here, the amplification's
    # worst case by a direction search over e = sum_j (Pi A_d)^j rho_j (growth bounds it)
    A_d, B_d = zoh(nominal.A, nominal.B0, 0.01)
    C = np.array([[0.0, 1.0]])
    P_B = B_d @ C / float((C @ B_d)[0, 0])
    Pi = np.eye(2) - P_B
    s = np.linspace(0.0, 0.01, 2001)  # e^{A s} by powers of one step's map: one expm
    step, column, E = scipy.linalg.expm(nominal.A * s[1]), [], np.eye(2)
    for _ in s:
        column.append(np.linalg.norm(E[:, 0]))
        E = step @ E
    gamma_u = 0.02 * np.trapezoid(column, s)  # |w_u| <= 0.02 on x1, over one ISM step
    v = np.abs(nominal.A) @ x_max + np.abs(nominal.B0[:, 0]) * (2.0 + 1.0)
    e_int = 0.5 * 0.01 * dt * np.linalg.norm(np.abs(nominal.A) @ v)
    delta_d = np.linalg.norm(B_d) * delta_m + 2 * (gamma_u + e_int)
    rho_bar = np.linalg.norm(Pi, 2) * (gamma_u + e_int) + np.linalg.norm(P_B, 2) * delta_d
    assert rb.rho_bar == pytest.approx(rho_bar, rel=1e-6)
    maps = np.hstack([np.linalg.matrix_power(Pi @ A_d, j) for j in range(20)])
    worst = _worst_ball(maps, 2, 1.0)
    assert worst <= rb.growth and rb.gamma(1.0) == pytest.approx(rb.growth * rho_bar, rel=1e-6)
    assert worst >= 0.99 * rb.growth  # measured 1.000: the errors along ker C add up
    assert 19.0 < rb.growth < 21.0  # ~ M
    # each newton below W adds the effect of a unit force over T: its worst case over any
    # time variation, by linear programmes on the physics steps (tests/worst_case.py)
    from tests.worst_case import effect_matrix, worst_norm

    unit = worst_norm(effect_matrix(nominal.A, nominal.B0, dt, 400), np.ones(400)).value
    increment = rb.gamma(0.5) - rb.gamma(1.0)
    assert 0.5 * unit <= increment <= 0.5 * unit / 0.99  # measured 0.998 of the increment
    # a zero-authority ISM is never credited with more than no ISM at all
    assert rb.gamma(0.0) >= design(ism=False).gamma(0.0)
    # and the full-authority design is far below the no-ISM one (what the ISM buys the MPC)
    assert rb.gamma(1.0) * 5 < design(ism=False).gamma(0.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
@pytest.mark.slow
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
    # the residual bound the MPC was tightened with holds, and is not vacuous: measured 0.789
    # on seeds 0 to 2 (the clipped level's g_T (W - U_ism), docs/multirate.md); 0.7 below that
    assert m["mpc_residual_periods_above"] == 0
    assert 0.7 < m["mpc_residual_worst_ratio"] <= 1.0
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


@pytest.mark.slow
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


@pytest.mark.slow
def test_friction_variant_holds_its_derived_bound_and_the_constraints():
    _, _, m = run("cart_multirate_friction")
    assert m["residual_steps_above"] == m["mpc_residual_periods_above"] == 0
    assert m["max_state_violation"] == 0.0 and m["max_input_violation"] == 0.0
    assert m["mpc_fallbacks"] == 0


@pytest.mark.slow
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
