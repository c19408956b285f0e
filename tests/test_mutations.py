"""Mutation checks: break a guarantee on purpose and assert that the suite notices (issue 14).

Each test builds the mutation by monkeypatching the package (no switch in the package for
it), runs the guarantee check of ``tests/test_guarantees.py`` (``broken``: status ok, no
state or input violation at any physics step, no MPC fallback, no period whose residual
exceeds the gamma it was tightened with) on a case where the un-mutated design holds, and
asserts that the same case breaks it once mutated:

* (a) gamma x 0.5 (``schemes.common.design_gamma`` wrapped): the tightening and the residual
  monitor get half the derived bound;
* (b) the intersample margin mu set to 0 (``control.guarantees.intersample_margin``, where
  ``control.mpc_design`` reads it), on the two-cart plant: the box is tightened by gamma only;
* (c) the realignment phi <- G x at the MPC instants off (``ContinuousISM.realign`` a no-op).

The cases were found by search (each test says how) and are fixed here. Run with
``python -m pytest -m mutation`` (out of the default run, like ``slow``).
"""

from __future__ import annotations

import warnings

import numpy as np
import pytest

import mpcism_mj.control.mpc_design as mpc_design
import mpcism_mj.schemes.common as common
from mpcism_mj import _memo, build, load_config, run
from mpcism_mj.control.ism import ContinuousISM
from tests.test_guarantees import BREAKS, broken

pytestmark = pytest.mark.mutation


def _run(name: str, overrides: list[str]) -> dict:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the cart's dominance note, fallbacks
        _, _, m = run(name, overrides)
    row = {k: m.get(k) for k in ("status", "mpc_residual_worst_ratio", *BREAKS)}
    row["run"] = (name, overrides)
    row["min_state_margin"] = m["min_state_margin"]
    row["gamma"] = m["tightening_gamma"]
    return row


def _halve(monkeypatch) -> None:
    derived = common.design_gamma
    monkeypatch.setattr(common, "design_gamma", lambda *a, **k: 0.5 * derived(*a, **k))


# (a) gamma x 0.5 -------------------------------------------------------------------------------
#
# Where a halved gamma can be caught at all: the worst one-period residual must exceed half
# the derived bound. On the shipped cart no admissible disturbance found does (the search of
# tests/test_gamma_terms.py reaches 0.464 gamma, the adversarial kinds 0.39 gamma): gamma is 2x
# conservative there (xfail below). The two cases were found by a grid over the adversarial
# kinds x disturbance.sign x disturbance.switch_period in {0.005, ..., 0.3} s with the
# file's x0, 2 s each, keeping the largest mpc_residual_worst_ratio of the un-mutated design:
# the cart with its ISM sampled every 10 ms (the chattering term dominates gamma; 0.590 with
# switching every 0.15 s) and the arm's inner loop with the sign law (the derived band, which
# the velocity residual z(T) attains; 0.568 with switching every 10 ms, the torque at the
# friction's bound as in the guarantee grid).
HALVED_CASES = {
    "cart_ism_10ms": ("cart_ism_mpc", ["rates.ism_period=0.01", "disturbance.switch_period=0.15"]),
    "arm_sign_law": (
        "arm_tracking",
        [
            "ism.variant='sign'",
            "disturbance.matched_amplitude=[1.0, 0.5]",
            "disturbance.switch_period=0.01",
        ],
    ),
}


@pytest.mark.parametrize("case", list(HALVED_CASES))
def test_a_halved_gamma_is_caught(case, monkeypatch):
    name, extra = HALVED_CASES[case]
    overrides = ["disturbance.kind='switching'", "sim.duration=2.0", *extra]
    honest = _run(name, overrides)
    assert broken(honest) == [], honest  # the derived gamma holds on this case
    _halve(monkeypatch)
    mutated = _run(name, overrides)
    np.testing.assert_allclose(mutated["gamma"], 0.5 * np.asarray(honest["gamma"]))
    assert mutated["mpc_fallbacks"] == 0  # the same start is feasible for the mutant
    # caught: some period's residual exceeds the gamma the MPC was tightened with (measured
    # 1.18 on the cart, 1.14 on the arm: the un-mutated ratio doubled)
    assert mutated["mpc_residual_periods_above"] > 0, mutated
    assert "mpc_residual_periods_above" in " ".join(broken(mutated))


@pytest.mark.xfail(
    strict=True,
    reason="gamma x 0.5 is not caught on the shipped cart: the coarse grid's worst residual is "
    "0.39 gamma and the worst found over admissible disturbance sequences 0.464 gamma "
    "(tests/test_gamma_terms.py): the derived gamma is 2x conservative there",
)
def test_a_halved_gamma_is_caught_on_the_shipped_cart(monkeypatch):
    from tests.test_guarantees import one_run, plan

    jobs = plan(["cart_ism_mpc"], starts_per_file=1, duration=2.0)  # the coarse grid, 1 start
    _halve(monkeypatch)
    rows = [one_run(job) for job in jobs]
    assert any(broken(r) for r in rows), max(r["mpc_residual_worst_ratio"] for r in rows)


# (b) the intersample margin -------------------------------------------------------------------
#
# Found by search: 60 starts feasible for the un-mutated design (uniform in the box, then
# pushed along a random direction to the edge of its feasible set, seed 0), each run under the
# four adversarial kinds with mu = 0; this one violated under all four (worst_margin: v2 leaves
# its bound by 0.028 m/s from t = 0.22 s, 315 steps), while the un-mutated design keeps 0.071
# of margin from it.
TWO_CART_START = [2.3165925611013964, -2.0544511184314747, 0.7197636131264021, 1.941169202627826]


def test_a_zero_intersample_margin_is_caught_on_the_two_cart_plant(monkeypatch):
    overrides = [
        "disturbance.kind='worst_margin'",
        "disturbance.matched_amplitude=0.2",
        f"sim.x0={TWO_CART_START}",
        "sim.duration=1.0",
    ]
    honest = _run("two_carts_ism_mpc", overrides)
    assert broken(honest) == [], honest
    assert honest["min_state_margin"] > 0.05
    # where the MPC's design looks it up (control/mpc_design.py imports it from guarantees)
    monkeypatch.setattr(
        mpc_design, "intersample_margin", lambda A, B, period, x_max, u_bar: np.zeros(A.shape[0])
    )
    _memo.clear()  # the honest design above is remembered (mpcism_mj._memo): design again
    design = build(load_config("two_carts_ism_mpc", ["sim.duration=0.2"]))
    design = design.controller.supervisor.mpc.design
    np.testing.assert_array_equal(design.x_margin, np.full(4, design.gamma))  # gamma_sup only
    mutated = _run("two_carts_ism_mpc", overrides)
    assert mutated["mpc_fallbacks"] == 0  # a feasible start for the mutant too
    assert mutated["state_violation_steps"] > 0, mutated  # caught: the true box is left
    assert -mutated["min_state_margin"] > 0.02


# (c) the realignment ----------------------------------------------------------------------------
#
# docs/guarantees.md (section 1) measured it under worst_margin; a grid over the four kinds on
# cart_ism_mpc, cart_event_triggered and two_carts_ism_mpc found it caught only there (ratio
# 1.64, 1 period above, since the deficit and the chattering are bounded together; with the
# split's smaller gamma 1.76, 2 periods above, and the next largest 0.81 under switching).


def test_the_realignment_off_is_caught(monkeypatch):
    overrides = ["disturbance.kind='worst_margin'", "sim.duration=2.0"]
    honest = _run("cart_ism_mpc", overrides)
    assert broken(honest) == [], honest
    calls = []
    monkeypatch.setattr(ContinuousISM, "realign", lambda self, x: calls.append(x))
    mutated = _run("cart_ism_mpc", overrides)
    assert len(calls) == 11  # asked at every MPC instant, t = 0 .. 2 s; nothing is done
    assert mutated["mpc_residual_periods_above"] > 0, mutated
    assert mutated["mpc_residual_worst_ratio"] > 1.5 > 3 * honest["mpc_residual_worst_ratio"]
