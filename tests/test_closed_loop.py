"""Closed-loop claims on the paper's scenario: constraints, determinism, counters."""

import numpy as np
import pytest

from mpcism_mj import run

TRACE_KEYS = ("t", "x", "x_nom", "u", "u_mpc", "u_ism", "sigma", "update")


@pytest.mark.slow
def test_paper_run_holds_constraints_and_counts_51_updates():
    _, result, m = run("cart_ism_mpc")
    assert m["status"] == "ok"
    assert m["max_state_violation"] == 0.0
    assert m["max_input_violation"] == 0.0
    assert m["mpc_fallbacks"] == 0
    assert m["n_up"] == 51 == m["n_mpc_solves"]  # t = 0, 0.2, ..., 10 inclusive
    assert len(result.trace["t"]) == 20001
    # x_RMS as Sec. 7 defines it, recomputed from the trace (sample 0 excluded)
    x, x_nom = result.trace["x"], result.trace["x_nom"]
    assert m["x_rms"] == pytest.approx(np.sqrt(np.mean(np.sum(x[1:] ** 2, axis=1))), rel=1e-12)
    # The ISM holds the plant on the nominal it enforces (restarted at every MPC instant):
    # measured x_RMS 0.700930 against the nominal's 0.700833 (0.014 %), |x - x_nom| <= 1.09 mm,
    # Sigma_RMS 3.4e-4; asserted with a margin of about 2x on each, 7x on x_RMS.
    x_nom_rms = np.sqrt(np.mean(np.sum(x_nom[1:] ** 2, axis=1)))
    assert m["x_rms"] == pytest.approx(x_nom_rms, rel=1e-3)
    assert m["max_dev_nominal"] < 2e-3
    assert m["sigma_rms"] < 7e-4


@pytest.mark.slow  # the seeded regression campaigns (tests/test_regression.py) cover it
@pytest.mark.parametrize("seed", range(1, 11))
def test_constraints_hold_over_other_seeds(seed):
    _, _, m = run("cart_ism_mpc", [f"sim.seed={seed}"])
    assert m["max_state_violation"] == 0.0
    assert m["max_input_violation"] == 0.0
    assert m["mpc_fallbacks"] == 0


@pytest.mark.slow
def test_same_seed_gives_an_identical_trace():
    _, a, _ = run("cart_ism_mpc", ["sim.seed=5"])
    _, b, _ = run("cart_ism_mpc", ["sim.seed=5"])
    _, c, _ = run("cart_ism_mpc", ["sim.seed=6"])
    for key in TRACE_KEYS:
        np.testing.assert_array_equal(a.trace[key], b.trace[key])
    assert not np.array_equal(a.trace["x"], c.trace["x"])


@pytest.mark.slow
def test_friction_scenario_is_rejected_by_the_ism():
    _, _, with_ism = run("cart_ism_mpc", ["disturbance.kind='friction'"])
    _, _, without = run("cart_ism_mpc", ["disturbance.kind='friction'", "ism.enabled=false"])
    assert with_ism["max_dev_nominal"] * 20 < without["max_dev_nominal"]
    assert with_ism["max_state_violation"] == 0.0


def test_an_infeasible_start_falls_back_and_is_counted():
    # x0 outside the feasible region: the FHOCP is infeasible at t = 0; the run must go on.
    with pytest.warns(RuntimeWarning, match="MPC solve failed"):
        _, _, m = run("cart_ism_mpc", ["sim.x0=[2.9, 2.9]", "sim.duration=2.0"])
    assert m["mpc_fallbacks"] >= 1
    assert m["n_mpc_solves"] == 11
    # From there no input keeps x1 <= 3: the run says so in its status, with the count.
    assert m["status"] == "constraint_violated"
    assert m["state_violation_steps"] > 0 and m["max_state_violation"] > 0


@pytest.mark.slow
def test_residual_monitor_holds_on_the_paper_run_and_flags_a_slow_ism():
    # The nominal design's gamma assumes the ISM rejects w_m (only |w_u| <= 0.02 m/s
    # remains). At the physics rate that holds with margin; sampled every 10 ms the sign ISM
    # leaves a residual several times gamma, and the monitor must say so. The robust design
    # counts the sampled ISM's chattering in gamma (docs/guarantees.md): it holds there too.
    nominal = ["mpc.design='nominal'"]
    _, _, fast = run("cart_ism_mpc", nominal)
    assert fast["mpc_residual_periods"] == 50
    assert fast["mpc_residual_periods_above"] == 0
    assert fast["mpc_residual_worst_ratio"] < 0.5
    _, _, slow = run("cart_ism_mpc", [*nominal, "rates.ism_period=0.01"])
    assert slow["mpc_residual_periods_above"] > 0
    assert slow["mpc_residual_worst_ratio"] > 2.0
    _, _, robust = run("cart_ism_mpc", ["rates.ism_period=0.01"])
    assert robust["mpc_residual_periods_above"] == 0
    assert robust["tightening_gamma"] > slow["tightening_gamma"] * 5
    assert robust["mpc_residual_worst_ratio"] < 1.0


@pytest.mark.slow
def test_without_ism_gamma_covers_the_matched_disturbance_and_is_not_loose():
    _, _, m = run("cart_ism_mpc", ["ism.enabled=false"])
    assert m["mpc_residual_periods_above"] == 0
    # measured 0.9731 on seeds 0 to 5 (0.9731 to 0.9732): W through B is nearly one direction
    # over T, so the open-loop bound is attained to 3 %; 0.95 keeps a margin below that
    assert 0.95 < m["mpc_residual_worst_ratio"] <= 1.0
