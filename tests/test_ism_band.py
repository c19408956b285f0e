"""The continuous ISM's band checked on every run (issue 17, docs/guarantees.md section 1).

gamma rests on |z_j(s)| <= band_j + drift_j s for z = (G B)^-1 Sigma between two MPC
instants: derived for the sign law, a stated assumption for the filtered law (z_bar +
``ism.delta``). ``control.monitor.band_check`` measures it from the trace
(``ism_band_worst_ratio`` in metrics.json) and a run whose ratio exceeds 1 is outside the
design's assumption (the ``ism_band`` row of ``assumption_report``).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

from mpcism_mj import build, load_config, run, simulate
from mpcism_mj.control.monitor import band_check
from mpcism_mj.running.assumption import violated_line

SWITCHING = ["disturbance.kind='switching'", "disturbance.switch_period=0.1"]


def _run(name: str, overrides: list[str]) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the cart's dominance note
        return run(name, overrides)[2]


def test_band_check_holds_each_row_to_the_band_at_its_time_since_the_mpc_instant():
    # two inputs, G B not diagonal; 4 steps of 0.1 s per MPC period
    GB = np.array([[2.0, 0.5], [0.0, 1.0]])
    band, drift = np.array([0.1, 0.2]), np.array([1.0, 0.0])
    z = np.zeros((9, 2))
    z[4] = [0.5, 0.1]  # an MPC instant: Sigma before the realignment, s = T = 0.4 s
    z[5] = [0.15, 0.3]  # 0.1 s after it: allowed [0.2, 0.2]
    sigma = z @ GB.T  # Sigma = G B z
    ratio = band_check(sigma, GB, band, drift, every=(1, 4), dt=0.1)
    np.testing.assert_allclose(ratio, [max(0.5 / 0.5, 0.15 / 0.2), 0.3 / 0.2], rtol=1e-12)
    # a band of 0 allows nothing but 0
    zero = band_check(sigma, GB, np.zeros(2), np.zeros(2), every=(1, 4), dt=0.1)
    assert np.all(np.isinf(zero))
    assert np.all(band_check(0.0 * sigma, GB, np.zeros(2), np.zeros(2), (1, 4), 0.1) == 0.0)
    # sampled every 2 steps: row 5 holds the Sigma of step 4, the MPC instant (s = T)
    held = band_check(sigma, GB, band, drift, every=(2, 4), dt=0.1)
    np.testing.assert_allclose(held, [0.5 / 0.5, 0.3 / 0.2], rtol=1e-12)


def test_the_sign_laws_derived_band_holds_and_is_nearly_reached():
    # the two-cart plant (the ISM dominates): the band tau (U + W + c) per input, under a
    # force reversing at the friction's bound (within the belief)
    m = _run(
        "two_carts_ism_mpc",
        ["sim.duration=2.0", "disturbance.matched_amplitude=0.2", *SWITCHING],
    )
    ratio = np.array(m["ism_band_worst_ratio"])
    assert np.all(ratio <= 1.0) and np.all(ratio > 0.9), ratio  # measured 0.970, 0.982
    assert m["assumption_report"]["ism_band"]["within"]


def test_a_halved_band_is_seen_on_the_same_trace():
    # the check can fail: the same run held to half the band exceeds it
    stack = build(load_config("two_carts_ism_mpc", ["sim.duration=1.0"]))
    result = simulate(stack)
    controller = stack.controller
    residual, schedule = controller.guarantee, controller.schedule
    every = (schedule.ism_every, schedule.mpc_every)
    honest = band_check(
        result.trace["sigma"], controller.ism.GB, residual.band, residual.drift, every, schedule.dt
    )
    halved = band_check(
        result.trace["sigma"],
        controller.ism.GB,
        0.5 * residual.band,
        0.5 * residual.drift,
        every,
        schedule.dt,
    )
    assert np.all(honest <= 1.0) and np.all(halved > 1.5), (honest, halved)


def test_the_cart_with_its_deficit_keeps_the_drifting_band():
    # U_max < W + c: z drifts at the deficit's rate, inside z_bar + deficit s
    m = _run("cart_ism_mpc", ["sim.duration=2.0", "disturbance.kind='worst_margin'"])
    assert 0.5 < m["ism_band_worst_ratio"] <= 1.0, m["ism_band_worst_ratio"]
    assert m["within_assumption"]


@pytest.mark.parametrize("period", [0.01, 0.1])
def test_the_filtered_arms_stated_band_holds_under_reversing_torques(period):
    # arm_tracking as shipped (filtered law, band z_bar + ism.delta), the torque reversing
    # at the friction's bound every 10 ms or 100 ms: measured [0.21, 0.32] and [0.25, 0.32]
    m = _run(
        "arm_tracking",
        [
            "sim.duration=2.0",
            "disturbance.kind='switching'",
            "disturbance.matched_amplitude=[1.0, 0.5]",
            f"disturbance.switch_period={period}",
        ],
    )
    ratio = np.array(m["ism_band_worst_ratio"])
    assert ratio.shape == (2,) and np.all(ratio < 0.5), ratio
    assert m["assumption_report"]["ism_band"]["within"] and m["within_assumption"]


def test_a_filtered_band_stated_too_narrow_is_reported_outside_the_assumption():
    # The cart's filtered law with ism.delta = 0.005: a reversal of the switching force
    # (every 0.1 s, within W) leaves z outside the stated band (1.63x), while the residual
    # monitor sees nothing (0.58 gamma): only the band check tells.
    m = _run(
        "cart_ism_mpc",
        ["sim.duration=2.0", "ism.variant='filtered'", "ism.delta=0.005", *SWITCHING],
    )
    row = m["assumption_report"]["ism_band"]
    assert not row["within"] and m["ism_band_worst_ratio"] > 1.3, m["ism_band_worst_ratio"]
    assert m["mpc_residual_periods_above"] == 0
    others = {
        k: r for k, r in m["assumption_report"].items() if k not in ("parameters", "ism_band")
    }
    assert all(r["within"] for r in others.values())  # the disturbance is within its bounds
    assert m["within_assumption"] is False and m["status"] == "assumption_violated"
    assert "ism_band 1.6" in violated_line(m["assumption_report"])
    # the shipped delta (0.01) holds it on the same run: measured 0.93
    m = _run("cart_ism_mpc", ["sim.duration=2.0", "ism.variant='filtered'", *SWITCHING])
    assert m["ism_band_worst_ratio"] <= 1.0 and m["within_assumption"]
