"""The event-triggered scheme (Sec. 6-7): transmissions, hand-over instants, Table 1 claims."""

import itertools

import numpy as np
import pytest

from mpcism_mj import run
from mpcism_mj.control.base import MPCSupervisor
from mpcism_mj.control.mpc import LinearMPC
from mpcism_mj.schemes.smart_actuator import AUX

ET = "cart_event_triggered"
OWN_KEYS = ("t", "x", "x_nom", "u", "u_mpc", "u_ism", "sigma", "update", "trigger_error",
            "threshold", "mpc_source")  # fmt: skip


@pytest.fixture(scope="module")
def periodic():
    return run(ET, ["trigger.enabled=false"])


@pytest.fixture(scope="module")
def triggered():
    return run(ET)


def _held(m, outside: bool = False):
    # outside: a lossy or delayed network lies outside A4 (docs/guarantees.md), said by status
    assert m["status"] == ("assumption_violated" if outside else "ok")
    assert m["within_assumption"] is not outside
    assert m["max_state_violation"] == 0.0
    assert m["max_input_violation"] == 0.0
    assert m["mpc_fallbacks"] == 0


@pytest.mark.slow
def test_periodic_mode_transmits_at_every_mpc_instant(periodic):
    _, result, m = periodic
    _held(m)
    assert m["n_up"] == 51 == m["state_packets_sent"] == m["plan_packets_delivered"]
    steps = np.flatnonzero(result.trace["update"])
    np.testing.assert_array_equal(steps, np.arange(0, 20001, 400))  # t = 0, 0.2, ..., 10


@pytest.mark.slow
def test_periodic_mode_is_the_periodic_scheme(periodic):
    # Trigger off over an ideal network = Sec. 4's periodic MPC/ISM, sample for sample.
    _, reference, _ = run("cart_ism_mpc")
    _, result, _ = periodic
    for key in ("x", "u_mpc", "u_ism", "sigma", "update"):
        np.testing.assert_array_equal(result.trace[key], reference.trace[key])


@pytest.mark.slow
def test_triggered_mode_transmits_far_less_with_the_same_x_rms(periodic, triggered):
    _, _, off = periodic
    _, result, on = triggered
    _held(on)
    assert 2 <= on["n_up"] <= 51 // 4
    assert on["n_mpc_solves"] == on["n_up"]
    assert abs(on["x_rms"] - off["x_rms"]) < 0.01 * off["x_rms"]
    assert result.trace["update"].sum() == on["n_up"]


@pytest.mark.slow
def test_the_sensor_transmits_exactly_when_29_is_violated(triggered):
    _, result, _ = triggered
    tr = result.trace
    violated = tr["trigger_error"] > tr["threshold"]
    sent = tr["update"].astype(bool)
    assert sent[0] and not violated[0]  # t = 0 is always sent, e = 0 there
    np.testing.assert_array_equal(sent[1:], violated[1:])
    # A transmission resets the copy to the measured state; elsewhere the copy is not x.
    np.testing.assert_array_equal(tr["x_nom"][sent], tr["x"][sent])
    recomputed = np.linalg.norm(tr["x_nom"] - tr["x"], axis=1)
    np.testing.assert_allclose(tr["trigger_error"][~sent], recomputed[~sent], rtol=1e-12)
    threshold = np.maximum(0.5 * np.linalg.norm(tr["x"], axis=1), 0.05)
    np.testing.assert_allclose(tr["threshold"], threshold, rtol=1e-12)


def _expected_source(n_rows, updates, every, horizon):
    """docs/event_triggered.md: u_0 from t_j to the first sampling instant t_kj after it, u_m
    over the m-th following period, then the auxiliary law until the next transmission."""
    source = np.full(n_rows, AUX)
    bounds = [*updates, n_rows]
    for i_j, nxt in itertools.pairwise(bounds):
        first = (i_j // every + 1) * every
        ends = [first + m * every for m in range(horizon)]
        start = i_j
        for m, end in enumerate(ends):
            source[start : min(end, nxt)] = m
            start = end
            if start >= nxt:
                break
    return source


def test_plan_and_auxiliary_law_hand_over_at_the_spec_instants(triggered):
    stack, result, _ = triggered
    tr = result.trace
    every, horizon = stack.schedule.mpc_every, stack.design.horizon
    updates = np.flatnonzero(tr["update"])
    assert any(i % every for i in updates), "some transmissions fall between sampling instants"
    expected = _expected_source(len(tr["t"]), list(updates), every, horizon)
    np.testing.assert_array_equal(tr["mpc_source"], expected)
    # The plan elements are the asynchronous FHOCP's, first step to t_kj.
    mpc = LinearMPC(stack.design, "daqp")
    for i_j in updates:
        first = (i_j // every + 1) * every
        plan = mpc.solve(tr["x"][i_j], (first - i_j) * stack.schedule.dt).plan[:, 0]
        assert tr["u_mpc"][i_j] == pytest.approx(plan[0], abs=1e-9)
        for m in range(1, horizon):
            start = first + (m - 1) * every
            if start < len(tr["t"]) and tr["mpc_source"][start] == m:
                assert tr["u_mpc"][start] == pytest.approx(plan[m], abs=1e-9)
    # The auxiliary law: -K x_hat(t_k) on the actuator's copy, held over each period.
    aux_starts = [i for i in range(0, len(tr["t"]), every) if tr["mpc_source"][i] == AUX]
    assert len(aux_starts) > 10
    K = stack.design.K[0]
    for i in aux_starts:
        expected_u = np.clip(
            -K @ tr["x_nom"][i], -stack.design.u_bounds[0, 1], stack.design.u_bounds[0, 1]
        )
        assert tr["u_mpc"][i] == pytest.approx(expected_u, abs=1e-12)
        end = min(i + every, len(tr["t"]))
        held = tr["u_mpc"][i:end][tr["update"][i:end].cumsum() == 0]
        assert np.all(held == tr["u_mpc"][i])


@pytest.mark.slow
def test_without_disturbances_the_sensor_transmits_only_at_t0():
    for nominal_input in ("total", "mpc"):
        _, _, m = run(ET, ["disturbance.kind='none'", f"trigger.nominal_input='{nominal_input}'"])
        _held(m)
        assert m["n_up"] == 1
        assert m["update_times"] == [0.0]


@pytest.mark.slow
def test_mpc_driven_copies_transmit_less_than_total_driven(triggered):
    # docs/event_triggered.md: 'mpc' copies follow what the ISM enforces; 'total' copies miss w_m.
    _, _, total = triggered
    _, _, mpc = run(ET, ["trigger.nominal_input='mpc'"])
    _held(mpc)
    assert mpc["n_up"] < total["n_up"]


@pytest.mark.slow
def test_no_network_faults_same_seed_same_trace():
    _, a, ma = run(ET, ["sim.seed=4"])
    _, b, mb = run(ET, ["sim.seed=4"])
    for key in OWN_KEYS:
        np.testing.assert_array_equal(a.trace[key], b.trace[key])
    assert ma["update_times"] == mb["update_times"]


@pytest.mark.slow
def test_check_period_checks_only_on_its_grid():
    _, result, m = run(ET, ["trigger.check_period=0.01"])
    _held(m)
    steps = np.flatnonzero(result.trace["update"])
    assert len(steps) >= 2
    assert np.all(steps % 20 == 0)


@pytest.mark.parametrize("seed", range(5))
@pytest.mark.parametrize("enabled", [True, False], ids=["triggered", "periodic"])
@pytest.mark.slow
def test_constraints_hold_under_20_percent_packet_loss(seed, enabled):
    _, _, m = run(
        ET,
        [f"sim.seed={seed}", f"trigger.enabled={str(enabled).lower()}", "network.state_loss=0.2",
         "network.plan_loss=0.2"],
    )  # fmt: skip
    _held(m, outside=True)
    assert m["state_packets_sent"] == m["n_up"]
    lost = m["state_packets_lost"] + m["plan_packets_lost"]
    # Every lost packet is noticed by the sensor's timeout, and nothing else times out.
    in_flight = m["state_packets_sent"] - m["state_packets_lost"] - m["plan_packets_sent"]
    in_flight += m["plan_packets_sent"] - m["plan_packets_lost"] - m["plan_packets_delivered"]
    assert m["sensor_timeouts"] == lost
    assert in_flight == 0  # zero delay: nothing is left in flight at the end
    if not enabled:
        assert m["plan_packets_delivered"] == 51 - lost


def test_an_infeasible_state_falls_back_and_is_counted_without_time_shifting():
    with pytest.warns(RuntimeWarning, match="MPC solve failed"):
        stack, _, m = run("cart_event_triggered", ["sim.x0=[2.9, 2.9]", "sim.duration=2.0"])
    assert m["mpc_fallbacks"] >= 1
    assert m["status"] == ("constraint_violated" if m["state_violation_steps"] else "ok")
    # Calls come at trigger times, so "one period per failed call" would be wrong here.
    assert stack.controller.supervisor.shift_plans is False


def test_supervisor_fallback_shifts_only_when_calls_are_periodic(design):
    feasible, infeasible = np.array([-2.2, 1.7]), np.array([2.95, 2.95])
    plans = {}
    for shift in (True, False):
        supervisor = MPCSupervisor(LinearMPC(design, "daqp"), shift_plans=shift)
        first = supervisor.plan(feasible)
        with pytest.warns(RuntimeWarning):
            plans[shift] = supervisor.plan(infeasible)
        assert supervisor.fallbacks == 1
    np.testing.assert_allclose(plans[True][:2], first[1:])  # the old plan, one period on
    aux = np.clip(-design.K @ infeasible, -design.u_bounds[0, 1], design.u_bounds[0, 1])
    np.testing.assert_allclose(plans[False], np.repeat(aux[None, :], 3, axis=0))


@pytest.mark.slow
def test_without_a_terminal_set_the_sensor_transmits_before_the_plan_runs_out():
    # Found by the arm's guarantee grid: tracking (mpc.terminal = 'none') leaves the auxiliary
    # law after the horizon without a guarantee; with the trigger alone no state was sent for
    # 0.55 s (27 periods > N = 10), the law ran and the shoulder's velocity left its bound.
    # The sensor now transmits before the plan runs out: the law only acts before the first
    # plan, and the run keeps its limits.
    x0 = [-1.353331812798276, -0.050823400823694964, -1.1486760186386626, -1.8365185122660637]
    _, _, m = run("arm_event_triggered", [
        "disturbance.kind='constant_sign'", "disturbance.matched_amplitude=[1.0, 0.5]",
        f"sim.x0={x0}", "sim.duration=2.0",
    ])  # fmt: skip
    assert m["status"] == "ok" and m["state_violation_steps"] == 0
    assert m["sensor_refreshes"] > 0 and m["aux_law_evaluations"] == 1
    updates = np.diff(m["update_times"])
    assert updates.max() <= (10 - 2) * 0.02 + 1e-9  # never longer than the plan lasts
    _, _, cart = run("cart_event_triggered", ["sim.duration=2.0"])  # a terminal set: no refresh
    assert cart["sensor_refreshes"] == 0
