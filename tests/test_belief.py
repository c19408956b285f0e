"""Truth apart from belief (docs/design.md, "Truth and belief"): the design reads [assume] and
the nominal model only; every run says whether the plant lay inside what the design assumed."""

from __future__ import annotations

import dataclasses
import json
import warnings

import numpy as np
import pytest

from mpcism_mj import ConfigError, build, load_config, run
from mpcism_mj.cli import main

# Every key of the sections that make the plant, each moved well away from the shipped value.
TRUTH = [
    "plant.payload_mass={payload}",
    "disturbance.kind='constant_sign'",
    "disturbance.matched_amplitude=0.37",
    "disturbance.unmatched_bound=0.0123",
    "disturbance.frictionloss=0.77",
    "disturbance.damping=0.41",
    "disturbance.sign=-1",
    "disturbance.switch_period=0.13",
]
FILES = ("cart_ism_mpc", "cart_multirate", "two_carts_event_triggered", "arm_tracking",
         "arm_multirate")  # fmt: skip


def design_of(stack) -> dict:
    """Everything the design decided: its metrics, the MPC design's arrays, the bounds it was
    designed with and, on an arm, the inner loop's v box and eta bound."""
    out = {"metrics": stack.controller.design_metrics()}
    sup = stack.controller.supervisor
    mpc = sup.mpc
    designs = [level.design for level in mpc.levels] if hasattr(mpc, "levels") else [mpc.design]
    for j, d in enumerate(designs):
        for f in dataclasses.fields(d):
            value = getattr(d, f.name)
            out[f"design[{j}].{f.name}"] = np.asarray(value).tolist()
    b = stack.design_bounds
    out["bounds"] = [np.asarray(b.matched).tolist(), np.asarray(b.unmatched).tolist(),
                     None if b.matched_change is None else np.asarray(b.matched_change).tolist(),
                     b.kind, b.reversal_interval]  # fmt: skip
    if stack.inner is not None:
        out["v_box"] = stack.inner.v_bounds.tolist()
        out["eta"] = stack.inner.eta_bound.tolist()
    return out


@pytest.mark.parametrize("name", FILES)
@pytest.mark.slow
def test_changing_every_truth_key_leaves_the_design_bit_identical(name):
    payload = 0.9 if name.startswith("arm") else 0.0  # the cart has no payload site
    truth = [t.format(payload=payload) for t in TRUTH]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        shipped = build(load_config(name, ["sim.duration=0.2"]))
        changed = build(load_config(name, ["sim.duration=0.2", *truth]))
    before, after = design_of(shipped), design_of(changed)
    assert json.dumps(before, sort_keys=True) == json.dumps(after, sort_keys=True)
    # ... while the plant did change: the truth keys are not dead
    assert not np.array_equal(shipped.plant.model.dof_damping, changed.plant.model.dof_damping)


def test_changing_the_belief_changes_the_design():
    # the other side of the test above: the design does read [assume]
    a = design_of(build(load_config("cart_ism_mpc", ["sim.duration=0.2"])))
    b = design_of(build(load_config("cart_ism_mpc", ["sim.duration=0.2",
                                                     "assume.unmatched_bound=0.01"])))  # fmt: skip
    assert a["metrics"]["tightening_gamma"] > b["metrics"]["tightening_gamma"]


@pytest.mark.parametrize(
    "overrides", [["plant.payload_mass=0.8"], ["disturbance.frictionloss=[1.5, 0.5]"]]
)
@pytest.mark.slow
def test_a_payload_or_a_friction_above_its_bound_is_outside_the_assumption(overrides):
    _, _, m = run("arm_tracking", ["sim.duration=0.5", *overrides])
    assert m["status"] == "assumption_violated" and m["within_assumption"] is False
    report = m["assumption_report"]
    assert {k for k, row in report.items() if k != "parameters" and not row["within"]} == {"eta"}
    # the design kept its declared numbers (eta's bound for the 0.5 kg of assume.payload_mass)
    _, _, shipped = run("arm_tracking", ["sim.duration=0.5"])
    assert m["inner_loop_eta_bound"] == shipped["inner_loop_eta_bound"]
    assert report["eta"]["bound"] == shipped["inner_loop_eta_bound"]
    assert min(report["eta"]["ratio"]) > 1.0


@pytest.mark.slow
def test_outside_the_assumption_is_one_line_and_exit_4_when_asked(tmp_path, capsys):
    base = ["run", "arm_tracking", "--quiet", "--set", "sim.duration=0.2", "--set",
            "video.kind='none'", "--set", "plant.payload_mass=0.8"]  # fmt: skip
    assert main([*base, "--out", str(tmp_path / "a")]) == 0  # said, not failed, by default
    assert main([*base, "--out", str(tmp_path / "b"), "--fail-outside-assumption"]) == 4
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 2 and err[0] == err[1]
    assert err[0].startswith("mpcism-mj: outside the design's assumption: eta ")
    assert err[0].endswith("(plant payload_mass above assume.payload_mass)")
    m = json.loads((tmp_path / "b" / "metrics.json").read_text())
    assert m["status"] == "assumption_violated"


def test_payload_0p8_reports_eta_on_the_true_plant_against_u_max():
    # Done-when of the issue: the run says assumption_violated and the design's numbers stay
    # those of assume.payload_mass = 0.5.
    _, _, m = run("arm_tracking", ["plant.payload_mass=0.8", "sim.duration=0.5"])
    assert m["status"] == "assumption_violated"
    params = m["assumption_report"]["parameters"]
    assert params["payload_mass"] == {"true": 0.8, "bound": 0.5, "ratio": 1.6, "within": False}
    assert m["inner_loop_payload_bound"] == 0.5
    eta_true = np.array(m["assumption_report"]["eta"]["true"])
    umax = np.array([17.0, 30.0])  # arm_tracking's ism.Umax
    assert m["ism_dominates"] is True and m["ism_dominates_true"] is False
    np.testing.assert_allclose(m["ism_margin_true"], umax - eta_true)


def test_within_the_belief_every_shipped_kind_of_entry_is_inside():
    _, _, m = run("arm_tracking", ["sim.duration=0.5"])
    assert m["status"] == "ok" and m["within_assumption"] is True
    # truth = belief on the shipped file: eta's true bound is the design's, exactly
    eta = m["assumption_report"]["eta"]
    assert eta["true"] == eta["bound"] and eta["ratio"] == [1.0, 1.0]


def test_an_adversary_that_moves_the_frictions_bound_into_a_torque_stays_inside():
    # the guarantee test's adversary replaces the friction by a torque at its bound: the
    # parameter keys say so, the bound the design rests on holds
    _, _, m = run("arm_tracking", ["disturbance.kind='constant_sign'", "sim.duration=0.5",
                                   "disturbance.matched_amplitude=[1.0, 0.5]"])  # fmt: skip
    assert m["within_assumption"] is True
    params = m["assumption_report"]["parameters"]
    assert params["matched_amplitude"]["within"] is False and params["frictionloss"]["within"]


def test_a_disturbance_above_the_cart_belief_is_caught_three_ways():
    _, _, m = run("cart_ism_mpc", ["disturbance.matched_amplitude=1.5", "sim.duration=2"])
    report = m["assumption_report"]
    assert m["status"] == "assumption_violated"
    assert report["matched"]["ratio"] == [pytest.approx(1.5)]
    assert report["matched_felt"]["ratio"][0] == pytest.approx(1.5, rel=1e-3)
    assert report["residual_alarms"]["true"] > 0  # the monitor saw it too
    assert m["ism_dominates_true"] is False and m["ism_margin_true"] < m["ism_margin"]


def test_an_undeclared_bound_the_design_needs_is_refused_naming_the_key():
    with pytest.raises(ConfigError, match=r"^assume\.payload_mass: not declared, and the design"):
        build(load_config("arm_tracking", ["assume.payload_mass=-1"]))
    raw = {"plant": {"model": "two_carts"}}  # no scenario declares a belief for two_carts
    with pytest.raises(ConfigError, match=r"^assume\.matched_amplitude: not declared"):
        build(load_config(raw))


@pytest.mark.parametrize(
    ("key", "moved"),
    [
        ("inner_loop.payload_bound=0.5", "assume.payload_mass"),
        ("discrete_ism.matched_bound=0.3", "assume.matched_amplitude"),
        ("discrete_ism.delta=2.0", "assume.matched_change"),
    ],
)
def test_a_moved_key_says_where_it_went(key, moved):
    name = "arm_multirate"
    with pytest.raises(ConfigError, match=rf"^{key.split('=')[0]} is now {moved}"):
        load_config(name, [key])


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["reference.kind='setpoint'", "reference.value=[5.0]", "mpc.terminal='none'"],
         r"^reference\.value: the reference of slide position reaches 5 at t = 0\.000 s, "
         r"outside the position bound \[-3, 3\]$"),
        (["reference.kind='sinusoid'", "reference.amplitude=[2.0]", "reference.frequency=[3.0]",
          "mpc.terminal='none'"],
         r"^reference\.frequency: the reference of slide velocity reaches .* outside the "
         r"velocity bound \[-3, 3\]$"),
    ],
)  # fmt: skip
def test_a_cart_reference_outside_the_bounds_is_refused(overrides, message):
    with pytest.raises(ConfigError, match=message):
        build(load_config("cart_ism_mpc", overrides))
