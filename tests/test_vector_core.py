"""The vector core: a multi-input plant under every scheme, limits from the MJCF, per-channel
disturbances, reference tracking, honest outcomes (issue 7)."""

import json

import numpy as np
import pytest

from mpcism_mj import ConfigError, build, load_config, run
from mpcism_mj.cli import main
from tests.conftest import DATA

TWO_CARTS = ("two_carts_ism_mpc", "two_carts_multirate", "two_carts_event_triggered")


@pytest.mark.slow  # the seeded regression campaigns (tests/test_regression.py) cover it
@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("name", TWO_CARTS)
def test_the_two_input_plant_holds_its_constraints_under_every_scheme(name, seed):
    _, result, m = run(name, [f"sim.seed={seed}", "sim.duration=5.0"])
    assert m["status"] == "ok", m["status"]
    assert m["max_state_violation"] == 0.0 and m["max_input_violation"] == 0.0
    assert m["mpc_fallbacks"] == 0
    tr = result.trace
    assert tr["u"].shape == (10001, 2) and tr["u_mpc"].shape == (10001, 2)
    assert tr["w_m"].shape == (10001, 2)
    # both motors work: neither input is identically zero
    assert np.all(np.abs(tr["u_mpc"]).max(axis=0) > 0.05)


@pytest.mark.slow
def test_the_two_input_ism_rejects_friction_on_both_channels():
    # Without the ISM the robust design has no terminal set for this friction bound (the
    # whole 0.2 N is left to the MPC), so both runs use the nominal design here.
    nominal = ["sim.duration=5.0", "mpc.design='nominal'"]
    _, _, with_ism = run("two_carts_ism_mpc", nominal)
    _, _, without = run("two_carts_ism_mpc", [*nominal, "ism.enabled=false"])
    assert without["max_dev_nominal"] > 0.05  # the friction does act
    assert with_ism["max_dev_nominal"] * 10 < without["max_dev_nominal"]


def test_a_singular_g_b_is_refused_naming_ism_g():
    # Rows on the positions only: G B = 0 (B acts on the velocities).
    with pytest.raises(ConfigError, match=r"ism\.G: G B = .* is not invertible"):
        build(
            load_config("two_carts_ism_mpc", ["ism.G=[[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]"])
        )
    with pytest.raises(ConfigError, match=r"ism\.G must be 2 row\(s\) of 4 entries"):
        build(load_config("two_carts_ism_mpc", ["ism.G=[0.0, 0.0, 1.0, 1.0]"]))


@pytest.mark.slow
def test_input_bounds_come_from_the_mjcf_and_may_only_be_tightened():
    stack = build(load_config("two_carts_ism_mpc", ["sim.duration=0.2"]))
    np.testing.assert_array_equal(stack.u_bounds, [[-3.0, 3.0], [-2.0, 2.0]])  # ctrlrange
    tight = build(load_config("two_carts_ism_mpc", ["constraints.u_max=[2.5, 1.5]"]))
    np.testing.assert_array_equal(tight.u_bounds, [[-2.5, 2.5], [-1.5, 1.5]])
    with pytest.raises(ConfigError, match=r"constraints\.u_max\[0\]: \[-4, 4\] is looser than"):
        build(load_config("two_carts_ism_mpc", ["constraints.u_max=[4.0, 2.0]"]))


def test_position_bounds_come_from_jnt_range_and_may_only_be_tightened(tmp_path):
    model = (DATA.parent.parent / "models" / "cart_spring_damper.xml").read_text()
    model = model.replace('type="slide"', 'type="slide" range="-2.5 2.5"')
    (tmp_path / "cart_range.xml").write_text(model)
    base = {
        "plant": {"model": str(tmp_path / "cart_range.xml")}, "sim": {"x0": [-2.2, 1.7]},
        "assume": {"matched_amplitude": 1.0, "unmatched_bound": 0.02, "frictionloss": 0.0,
                   "damping": 0.0},
    }  # fmt: skip
    with pytest.raises(ConfigError, match=r"constraints\.x_max: no bound for \['slide velocity'\]"):
        build(load_config(base))  # the velocity has no MJCF bound: the file must give it
    with pytest.raises(ConfigError, match=r"constraints\.x_max\[0\]: \[-3, 3\] is looser"):
        build(load_config({**base, "constraints": {"x_max": [3.0, 3.0]}}))
    stack = build(load_config({**base, "constraints": {"x_max": [2.4, 3.0]}}))
    np.testing.assert_array_equal(stack.x_bounds, [[-2.4, 2.4], [-3.0, 3.0]])


def test_an_x0_outside_the_bounds_is_refused_unless_allowed(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "cart_ism_mpc", "--out", str(out), "--quiet", "--set",
                 "sim.x0=[3.5, 0.0]"]) == 2  # fmt: skip
    err = capsys.readouterr().err
    assert "sim.x0[0] = 3.5 is outside the state bounds [-3, 3]" in err
    assert "sim.allow_infeasible_x0" in err and not out.exists()
    cfg = load_config("cart_ism_mpc", ["sim.x0=[3.5, 0.0]", "sim.allow_infeasible_x0=true"])
    assert build(cfg).x0[0] == 3.5


@pytest.mark.slow
def test_a_violating_run_says_so_and_fails_only_when_asked(tmp_path, capsys):
    # From x0 = [2.9, 2.9] no input keeps x1 <= 3 (the MPC is infeasible and falls back).
    args = ["run", "cart_ism_mpc", "--quiet", "--set", "sim.x0=[2.9, 2.9]",
            "--set", "sim.duration=2.0"]  # fmt: skip
    assert main([*args, "--out", str(tmp_path / "a")]) == 0
    err = capsys.readouterr().err
    assert "warning: MPC solve failed" in err and "true constraints violated" in err
    m = json.loads((tmp_path / "a" / "metrics.json").read_text())
    assert m["status"] == "constraint_violated"
    assert m["state_violation_steps"] > 0 and m["max_state_violation"] > 0
    assert m["input_violation_steps"] == 0
    assert main([*args, "--out", str(tmp_path / "b"), "--fail-on-violation"]) == 3
    assert (tmp_path / "b" / "metrics.json").is_file()  # written all the same


def test_without_a_design_bound_the_residual_monitor_raises_no_alarm():
    _, _, m = run("cart_ism_mpc", ["mpc.tighten=false", "sim.duration=2.0"])
    assert m["tightening_gamma"] == 0.0
    assert m["mpc_residual_periods_above"] == 0
    assert np.isnan(m["mpc_residual_worst_ratio"])


def test_zero_reference_tracking_metrics_are_the_state_norms():
    _, result, m = run("cart_ism_mpc", ["sim.duration=2.0"])
    assert m["tracking_rms"] == m["x_rms"]
    assert m["max_tracking_error"] == pytest.approx(np.linalg.norm(result.trace["x"], axis=1).max())
    assert "x_ref" not in result.trace


@pytest.mark.slow
def test_the_mpc_tracks_a_setpoint_against_the_spring():
    _, result, m = run(
        "cart_ism_mpc",
        ["reference.kind='setpoint'", "reference.value=[1.0]", "mpc.terminal='none'"],
    )
    assert m["status"] == "ok" and m["mpc_fallbacks"] == 0
    tr = result.trace
    tail = tr["t"] >= 8.0
    np.testing.assert_array_equal(tr["x_ref"][0], [1.0, 0.0])
    # measured: |x1 - 1| <= 0.0015 after 8 s; asserted 0.003 (2x). The spring needs k0 x1 =
    # 0.33 N held: measured median u_MPC 0.3303 N, asserted within 2 mN (7x its offset)
    assert np.abs(tr["x"][tail, 0] - 1.0).max() < 0.003
    assert np.median(tr["u_mpc"][tail, 0]) == pytest.approx(0.33, abs=0.002)


@pytest.mark.slow
def test_the_mpc_tracks_a_sinusoid_with_the_constraints_held():
    ref = ["reference.kind='sinusoid'", "reference.amplitude=[0.3]", "reference.frequency=[0.2]",
           "mpc.terminal='none'", "sim.x0=[0.0, 0.0]"]  # fmt: skip
    _, result, m = run("cart_ism_mpc", ref)
    assert m["status"] == "ok" and m["max_state_violation"] == 0.0 and m["mpc_fallbacks"] == 0
    tr = result.trace
    tail = tr["t"] >= 5.0
    # measured 0.0072 after the start-up transient (the reference starts at 0.38 m/s)
    assert np.abs(tr["x"][tail, 0] - tr["x_ref"][tail, 0]).max() < 0.03
    # against regulation to the origin, the reference is followed (not ignored)
    assert m["tracking_rms"] < 0.5 * np.sqrt(np.mean(np.sum(tr["x_ref"][1:] ** 2, axis=1))) + 0.05


def test_a_reference_with_a_terminal_set_around_the_origin_is_refused():
    with pytest.raises(ConfigError, match=r"mpc\.terminal = 'polytope' is a set around the origin"):
        build(load_config("cart_ism_mpc", ["reference.kind='setpoint'", "reference.value=[1.0]"]))


@pytest.mark.slow
def test_per_channel_disturbance_values_are_checked():
    with pytest.raises(ConfigError, match=r"disturbance\.frictionloss must have 1 or 2 entries"):
        build(load_config("two_carts_ism_mpc", ["disturbance.frictionloss=[0.1, 0.2, 0.3]"]))
    stack = build(load_config("two_carts_ism_mpc", ["disturbance.frictionloss=[0.1, 0.2]"]))
    np.testing.assert_allclose(stack.plant.disturbances.bounds(2, 2).matched, [0.1, 0.2])


def test_the_loop_imports_no_scheme_module():
    import ast
    from pathlib import Path

    import mpcism_mj.running.loop as loop

    tree = ast.parse(Path(loop.__file__).read_text())
    imported = [
        node.module for node in ast.walk(tree) if isinstance(node, ast.ImportFrom) and node.module
    ] + [
        alias.name
        for node in ast.walk(tree)
        if isinstance(node, ast.Import)
        for alias in node.names
    ]
    assert imported and not [name for name in imported if "schemes" in name]
    assert "mpcism_mj.running.stack" in imported


@pytest.mark.slow
def test_no_progress_bar_when_stderr_is_not_a_terminal(tmp_path, capsys):
    assert main(["run", "cart_ism_mpc", "--out", str(tmp_path / "r"), "--set",
                 "sim.duration=1.0"]) == 0  # fmt: skip
    err = capsys.readouterr().err  # only the run's own one-line warnings, no bar
    assert all(line.startswith("warning: ") for line in err.splitlines()), err
