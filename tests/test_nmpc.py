"""The nonlinear MPC baseline on the arm (issue 17, docs/nmpc.md).

The symbolic rigid-body dynamics against Pinocchio's own algorithms; the NMPC's solution
(constraints, shooting gaps against an independent integration, warm starts); its fallback;
the scheme's closed loop on ``arm_tracking`` without and with the ISM; its bad inputs.
The default tests share one build and one 0.5 s run (module fixtures); the comparisons that
need more runs are marked slow.
"""

import dataclasses

import numpy as np
import pinocchio as pin
import pytest
import scipy.integrate

from mpcism_mj import ConfigError, build, load_config, run
from mpcism_mj.compare import run_variants, table
from mpcism_mj.control.nmpc import NMPCSupervisor, NonlinearMPC
from mpcism_mj.errors import SolverError
from mpcism_mj.nominal import NominalModel
from mpcism_mj.nominal.symbolic import SymbolicDynamics, rk4
from mpcism_mj.resources import model_path

ARMS = ("planar_arm", "planar_arm3")
ATOL = 1e-10  # the same rigid-body algorithm on both sides: round-off only (measured 7e-15)
NMPC = ["scheme='nmpc'", "inner_loop.kind='none'"]
SHORT = ["sim.duration=0.5"]


def _states(nominal: NominalModel, rng, count: int):
    """Random (q, qd, qdd, tau) over and beyond the joint ranges, |qd| <= 3 rad/s."""
    nv = nominal.nv
    for _ in range(count):
        yield (
            rng.uniform(-2.5, 2.5, nv),
            rng.uniform(-3.0, 3.0, nv),
            rng.uniform(-50.0, 50.0, nv),
            rng.uniform(-80.0, 80.0, nv),
        )


def _value(f, *args) -> np.ndarray:
    return np.asarray(f(*args), dtype=float).squeeze()


# ---------------------------------------------------------------------------------------------
# symbolic dynamics


@pytest.mark.parametrize("name", ARMS)
def test_the_symbolic_dynamics_are_pinocchios(name):
    """M(q) (crba), b(q, qd) and M^-1 (tau - b) (aba) at 60 random states, armature and the
    modelled damping included; the vector field is NominalModel.f."""
    nominal = NominalModel(model_path(name))
    sym = SymbolicDynamics(nominal)
    model, data = nominal.pin_model, nominal.pin_model.createData()
    rng = np.random.default_rng(7)
    worst = 0.0
    for q, qd, qdd, tau in _states(nominal, rng, 60):
        M = pin.crba(model, data, q)
        M = np.triu(M) + np.triu(M, 1).T
        checks = (
            (_value(sym.rnea_function, q, qd, qdd), pin.rnea(model, data, q, qd, qdd)),
            (_value(sym.mass_function, q), M),
            (_value(sym.bias_function, q, qd), pin.rnea(model, data, q, qd, 0 * qdd)),
            (_value(sym.aba_function, q, qd, tau), pin.aba(model, data, q, qd, tau)),
            (
                _value(sym.dynamics_function, np.concatenate([q, qd]), tau),
                nominal.f(np.concatenate([q, qd]), tau),
            ),
        )
        for ours, theirs in checks:
            worst = max(worst, float(np.abs(ours - theirs).max()))
    assert worst < ATOL


def test_the_parity_test_sees_a_missing_armature():
    """Mutation: without the armature (0.8, 0.3 kg m^2, known to the model) the mass matrix
    is off by it, far above the tolerance."""
    nominal = NominalModel(model_path("planar_arm"))
    sym = SymbolicDynamics(nominal)
    sym.armature = np.zeros_like(sym.armature)
    q = np.array([0.3, -0.4])
    M = pin.crba(nominal.pin_model, nominal.pin_model.createData(), q)
    M = np.triu(M) + np.triu(M, 1).T
    import casadi as ca

    qs = ca.SX.sym("q", 2)
    ours = _value(ca.Function("M", [qs], [sym.mass_matrix(qs)]), q)
    assert np.abs(ours - M).max() == pytest.approx(0.8, abs=1e-9)


def test_one_rk4_step_over_the_period_is_far_below_the_plants_own_discretisation():
    """The decision of docs/nmpc.md: one RK4 step over T = 20 ms against 200 steps, at random
    states in 0.7 x the joint box and torques in the ctrlrange: below 2e-5 (measured 7e-6
    over 200 states), against 1.3e-3 between MuJoCo's 1 ms Euler and the same ODE."""
    import casadi as ca

    nominal = NominalModel(model_path("planar_arm"))
    f = SymbolicDynamics(nominal).dynamics_function
    x, u = ca.SX.sym("x", 4), ca.SX.sym("u", 2)
    one = ca.Function("F1", [x, u], [rk4(f, x, u, 0.02, 1)])
    small = ca.Function("F_small", [x, u], [rk4(f, x, u, 0.02 / 200, 1)])
    fine = small.mapaccum(200)  # 200 steps of 0.1 ms: the ODE's solution to round-off
    rng = np.random.default_rng(3)
    worst = 0.0
    for _ in range(40):
        x0 = np.concatenate([rng.uniform(-1.1, 1.1, 2), rng.uniform(-2.0, 2.0, 2)])
        u0 = rng.uniform([-80.0, -40.0], [80.0, 40.0])
        end = np.asarray(fine(x0, np.tile(u0[:, None], 200)))[:, -1]
        worst = max(worst, float(np.abs(_value(one, x0, u0) - end).max()))
    assert 1e-7 < worst < 2e-5


# ---------------------------------------------------------------------------------------------
# the NMPC: one build and one 0.5 s run of NMPC/ISM for the module


@pytest.fixture(scope="module")
def nmpc_ism():
    """arm_tracking under scheme 'nmpc' with the ISM, 0.5 s: (stack, result, metrics)."""
    return run("arm_tracking", [*NMPC, *SHORT])


@pytest.fixture(scope="module")
def mpc(nmpc_ism) -> NonlinearMPC:
    return nmpc_ism[0].controller.mpc


def _window(stack, t0: float):
    """The reference window at t0 as the controller forms it: x_ref (N + 1, n), v (N, nq)."""
    return stack.controller.reference_window(t0)


@pytest.mark.slow
def test_the_solution_keeps_its_bounds_and_its_dynamics(nmpc_ism, mpc):
    """From x(0) towards a target the torque box cannot reach in one horizon (the elbow
    asked to move 1 rad in 0.2 s): the plan is on the torque bound and inside it, every
    predicted state inside the box, and the prediction is the nominal model's: x_1 against
    scipy's integration of NominalModel.f (Pinocchio's aba, another method), the RK4 error
    (below 2e-5, as measured above), and every gap x_{k+1} - F(x_k, u_k) below 1e-6."""
    stack = nmpc_ism[0]
    d = mpc.design
    x0 = stack.x0.copy()
    N, n = d.horizon, mpc.n
    r = np.tile(x0, (N + 1, 1))
    r[1:, 1] += 1.0  # the elbow 1 rad away from step 1 on
    mpc.reset_warm_start()
    mpc.set_reference(r, np.zeros((N, mpc.nq)))
    solution = mpc.solve(x0)
    plan, X = solution.plan, solution.predicted
    lo, hi = d.u_bounds[:, 0], d.u_bounds[:, 1]
    assert np.all(plan >= lo) and np.all(plan <= hi)  # clipped: the solver's 1e-8 relaxation
    assert np.abs(plan[:, 1]).max() == hi[1]  # the bound is active
    box = d.x_bounds
    assert np.all(X[1:] >= box[:, 0] - 1e-7) and np.all(X[1:] <= box[:, 1] + 1e-7)
    assert mpc.last_gap < 1e-6
    gaps = [X[k + 1] - _value(mpc.step_function, X[k], plan[k]) for k in range(N)]
    assert np.abs(gaps).max() < 1e-6
    nominal = stack.nominal
    ivp = scipy.integrate.solve_ivp(
        lambda _, x: nominal.f(x, plan[0]), (0.0, d.period), x0, rtol=1e-12, atol=1e-12
    )
    assert np.abs(ivp.y[:, -1] - X[1]).max() < 2e-5
    assert X.shape == (N + 1, n)


@pytest.mark.slow
def test_a_warm_start_from_the_shifted_solution_takes_fewer_iterations(nmpc_ism, mpc):
    """The second solve of the run (x(T) as the plant reached it, the window at T): from the
    first solution shifted by one period (and its multipliers) against the same problem
    built with nmpc.warm_start = false (from the reference, the solver's default barrier
    start). Measured with fatrop: 4 against 5 iterations (IPOPT: 3 against 5, slow test)."""
    stack, result, _ = nmpc_ism
    every = stack.schedule.mpc_every
    x = result.trace["x"]
    cold = NonlinearMPC(
        dataclasses.replace(mpc.design, warm_start=False), mpc.dynamics, mpc.inverse
    )
    mpc.reset_warm_start()
    mpc.set_reference(*_window(stack, 0.0))
    first = mpc.solve(x[0])
    mpc.set_reference(*_window(stack, mpc.design.period))
    warm = mpc.solve(x[every])
    warm_iterations = mpc.last_iterations
    cold.set_reference(*_window(stack, mpc.design.period))
    again = cold.solve(x[every])
    assert warm_iterations < cold.last_iterations
    np.testing.assert_allclose(warm.plan, again.plan, atol=1e-5)  # the same optimum
    assert first.plan.shape == warm.plan.shape


@pytest.fixture(scope="module")
def capped(nmpc_ism, mpc) -> NonlinearMPC:
    """The same FHOCP with nmpc.max_iter = 1: every solve from off the reference fails."""
    capped = NonlinearMPC(
        dataclasses.replace(mpc.design, max_iter=1, warm_start=False), mpc.dynamics, mpc.inverse
    )
    capped.set_reference(*_window(nmpc_ism[0], 1.0))
    return capped


def test_a_failed_solve_is_a_solver_error(capped):
    """A solve that stops at its iteration cap raises SolverError (the supervisor's cue)."""
    x = capped.x_ref[: capped.n] + np.array([0.05, -0.05, 0.3, -0.3])
    with pytest.raises(SolverError, match=r"^fatrop: "):
        capped.solve(x)


def test_the_supervisor_falls_back_to_the_inverse_dynamics_of_the_auxiliary_law(capped):
    """No plan yet: the safe law u = clip(M_hat(q) v + n_hat(q, qd)), v = v_0 - K (x - r_0),
    computed here with Pinocchio's rnea (the law uses the inverse-dynamics class), counted;
    a second failure with no plan to shift gives it again."""
    d, nq = capped.design, capped.nq
    supervisor = NMPCSupervisor(capped)
    x = capped.x_ref[: capped.n] + np.array([0.05, -0.05, 0.3, -0.3])
    with pytest.warns(RuntimeWarning, match="MPC solve failed"):
        plan = supervisor.plan(x)
    v = capped.u_ref[:nq] - d.K @ (x - capped.x_ref[: capped.n])
    nominal = capped.inverse
    model = nominal._model
    tau = pin.rnea(model, model.createData(), x[:nq], x[nq:], v) + nominal._damping * x[nq:]
    expected = np.clip(tau, d.u_bounds[:, 0], d.u_bounds[:, 1])
    np.testing.assert_allclose(plan, np.tile(expected, (d.horizon, 1)), atol=1e-12)
    supervisor.plan(x)
    assert supervisor.counters()["mpc_fallbacks"] == supervisor.n_solves == 2


# ---------------------------------------------------------------------------------------------
# closed loop


def test_the_nmpc_with_the_ism_tracks_within_its_limits(nmpc_ism):
    """arm_tracking's friction, damping and payload, 0.5 s (the arm holds x(0) against them
    until the move starts): status ok, no joint, velocity or torque violation, no fallback;
    the error stays below 1.5 mrad per joint (measured max 0.45 / 0.77 mrad, RMS 0.27 /
    0.28: what the linear ID + MPC/ISM gives on the same window, 0.27 / 0.28; without the
    ISM the NMPC leaves 22 / 43 mrad, slow test below)."""
    _, result, m = nmpc_ism
    assert m["status"] == "ok" and m["within_assumption"] is True
    assert m["state_violation_steps"] == 0 and m["max_joint_limit_violation"] == 0.0
    assert m["max_velocity_violation"] == 0.0
    assert m["torque_saturation_steps"] == 0 and m["max_torque_demand_ratio"] < 1.0
    assert m["mpc_fallbacks"] == 0 and m["n_mpc_solves"] == 26
    assert max(m["max_tracking_error_joints"]) < 1.5e-3
    # The torques are the NMPC's plus the ISM's, each within its share of the limits.
    tr = result.trace
    np.testing.assert_allclose(tr["u_cmd"], tr["u_mpc"] + tr["u_ism"], atol=1e-12)
    share = np.array(m["nmpc_ism_torque_share"])
    assert np.all(np.abs(tr["u_ism"]).max(axis=0) <= share + 1e-9)
    assert np.all(np.abs(tr["u_mpc"]).max(axis=0) <= np.array(m["nmpc_u_bounds"])[:, 1] + 1e-7)
    assert m["nmpc_solver"] == "fatrop" and m["mpc_solve_us"]["median"] > 0


@pytest.mark.slow
def test_every_failed_solve_falls_back_and_the_safe_law_holds_the_arm():
    """nmpc.max_iter = 1: every solve fails, is counted, and the run goes on (no plan to
    shift: the linear stack's auxiliary law through the inverse dynamics, the ISM below it):
    no crash, no violation, the arm held within 2 mrad of x(0) (measured 0.43 / 0.47 mrad;
    over the whole 4 s move 0.67 / 0.75 mrad RMS, the linear MPC/ISM's order)."""
    with pytest.warns(RuntimeWarning, match="MPC solve failed"):
        _, _, m = run("arm_tracking", [*NMPC, "sim.duration=0.2", "nmpc.max_iter=1"])
    assert m["status"] == "ok"
    assert m["mpc_fallbacks"] == m["n_mpc_solves"] == 11
    assert m["state_violation_steps"] == 0 and m["torque_saturation_steps"] == 0
    assert max(m["max_tracking_error_joints"]) < 2e-3
    assert list(m["mpc_fallback_reasons"]) == ["fatrop: 1 after 2 iteration(s)"]  # its count


@pytest.mark.slow
def test_the_ism_under_the_nmpc_rejects_what_the_nmpc_alone_leaves(nmpc_ism):
    """The same 0.5 s without the ISM: the NMPC alone leaves the payload's gravity and the
    friction to its feedback, RMS 16 / 30 mrad against 0.27 / 0.28 (58x and 108x, measured);
    asserted at least 20x per joint. The NMPC/ISM is the linear ID + MPC/ISM to 5 % (both
    make the plant follow the same nominal closed loop; measured 0.1 %)."""
    _, _, with_ism = nmpc_ism
    _, trace, alone = run("arm_tracking", [*NMPC, *SHORT, "ism.enabled=false"])
    _, _, linear = run("arm_tracking", SHORT)
    assert alone["status"] == "ok" and alone["state_violation_steps"] == 0
    assert alone["nmpc_u_bounds"] == [[-80.0, 80.0], [-40.0, 40.0]]  # the whole box
    assert "u_ism" not in trace.trace
    ratio = np.array(alone["tracking_rms_joints"]) / np.array(with_ism["tracking_rms_joints"])
    assert np.all(ratio > 20.0)
    np.testing.assert_allclose(
        with_ism["tracking_rms_joints"], linear["tracking_rms_joints"], rtol=0.05
    )


@pytest.mark.slow
def test_ipopt_solves_the_same_problem_and_its_warm_start_saves_iterations(nmpc_ism, mpc):
    """IPOPT on the same FHOCP: the same plan as fatrop (to 1e-5), and from the shifted
    primal-dual point fewer iterations than cold (measured 3 against 5)."""
    stack, result, _ = nmpc_ism
    x = result.trace["x"]
    every = stack.schedule.mpc_every
    warm = NonlinearMPC(dataclasses.replace(mpc.design, solver="ipopt"), mpc.dynamics, mpc.inverse)
    cold = NonlinearMPC(
        dataclasses.replace(mpc.design, solver="ipopt", warm_start=False), mpc.dynamics, mpc.inverse
    )
    warm.set_reference(*_window(stack, 0.0))
    warm.solve(x[0])
    for solver in (warm, cold, mpc):
        solver.set_reference(*_window(stack, mpc.design.period))
    mpc.reset_warm_start()
    plans = [solver.solve(x[every]).plan for solver in (warm, cold, mpc)]
    assert warm.last_iterations < cold.last_iterations
    np.testing.assert_allclose(plans[0], plans[2], atol=1e-5)
    np.testing.assert_allclose(plans[1], plans[2], atol=1e-5)


@pytest.mark.slow
def test_the_same_seed_gives_the_same_nmpc_trace(nmpc_ism):
    result = nmpc_ism[1]
    _, again, _ = run("arm_tracking", [*NMPC, *SHORT])
    for key in ("x", "u_cmd", "u_mpc", "u_ism", "sigma"):
        np.testing.assert_array_equal(again.trace[key], result.trace[key])


@pytest.mark.slow
def test_compare_writes_the_nmpc_rows():
    rows = run_variants("arm_tracking", ["sim.duration=1.0"])
    by_label = {row.label: row.metrics for row in rows}
    text = table(rows)
    assert "| NMPC, no ISM |" in text and "| NMPC/ISM |" in text and "real-time factor" in text
    for label in ("NMPC, no ISM", "NMPC/ISM"):
        m = by_label[label]
        assert m["status"] == "ok" and m["state_violation_steps"] == 0
        assert m["solve_median"] > by_label["ID + MPC/ISM"]["solve_median"]
        assert m["n_mpc_solves"] == 51 and np.isnan(m["period_residual"])
    nmpc, ism = by_label["NMPC, no ISM"], by_label["NMPC/ISM"]
    assert max(ism["tracking_rms_joints"]) * 20 < min(nmpc["tracking_rms_joints"])


# ---------------------------------------------------------------------------------------------
# bad input: one line, naming the key


def test_the_nmpc_needs_the_inner_loop_off():
    config = load_config("arm_tracking", ["scheme='nmpc'"])
    with pytest.raises(
        ConfigError,
        match=r"^scheme 'nmpc' drives the joint torques itself; "
        r"set inner_loop\.kind = 'none' \(got 'inverse_dynamics'\)$",
    ):
        build(config)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["nmpc.solver='acados'"], r"^nmpc\.solver must be one of \['ipopt', 'fatrop'\]"),
        (["nmpc.substeps=0"], r"^nmpc\.substeps must be >= 1, got 0$"),
        (["nmpc.max_iter=0"], r"^nmpc\.max_iter must be >= 1, got 0$"),
        (["nmpc.tol=0.0"], r"^nmpc\.tol must be > 0"),
    ],
)
def test_bad_nmpc_settings_are_refused_by_name(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config("arm_tracking", [*NMPC, *overrides])


def test_nmpc_settings_belong_to_the_nmpc_scheme():
    with pytest.raises(ConfigError, match=r"^nmpc\.solver applies to scheme 'nmpc' only"):
        load_config("arm_tracking", ["nmpc.solver='ipopt'"])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (
            ["ism.Umax=[40.0, 100.0]"],
            r"^ism\.Umax: the ISM's torque share \|M_hat\| U_max = 80\.67 N m on joint "
            r"'shoulder' leaves the nonlinear MPC nothing of the limit 80 N m; lower ism\.Umax$",
        ),
        (["mpc.terminal='polytope'"], r"^mpc\.terminal: scheme 'nmpc' has no terminal set"),
        (["ism.G=[[0.0, 0.0, 1.0, 0.0], [0.0, 0.0, 0.0, 1.0]]"], r"^ism\.G: scheme 'nmpc'"),
    ],
)
def test_bad_nmpc_designs_are_refused_in_one_line(overrides, message):
    config = load_config("arm_tracking", [*NMPC, *overrides])
    with pytest.raises(ConfigError, match=message) as info:
        build(config)
    assert "\n" not in str(info.value)


def test_the_torque_split_leaves_the_nmpc_the_limits_less_the_isms_share(nmpc_ism):
    """tau_bar_NMPC = tau_bar - M_bar U_max, M_bar the inner loop's mass bound (docs/
    manipulator.md: [[1.543, 0.190], [0.190, 0.353]]) and U_max = [17, 30]: [48.1, 26.2]."""
    m = nmpc_ism[2]
    M_bar = np.array(m["nmpc_mass_bound"])
    np.testing.assert_allclose(M_bar, [[1.543, 0.190], [0.190, 0.353]], atol=1e-3)
    np.testing.assert_allclose(
        np.array(m["nmpc_u_bounds"])[:, 1], [80.0, 40.0] - M_bar @ [17.0, 30.0], rtol=1e-12
    )
    np.testing.assert_allclose(np.array(m["nmpc_u_bounds"])[:, 1], [48.08, 26.18], atol=0.01)
