"""The planar manipulator (issue 9, docs/manipulator.md): inverse dynamics + ISM + MPC.

Dynamics parity of the nominal model against MuJoCo, the inverse-dynamics law, the payload,
the v box and eta's bound, closed-loop claims under the friction + damping + payload
mismatch, the limits over seeds, the residual monitor, every bad input, the comparison and
the video.
"""

import json
import os
import subprocess
import sys

import mujoco
import numpy as np
import pytest

from mpcism_mj import ConfigError, build, load_config, run
from mpcism_mj.cli import main
from mpcism_mj.compare import ARM_VARIANTS, run_variants, table, write
from mpcism_mj.control.inner_loop import InverseDynamicsLoop
from mpcism_mj.nominal import NominalModel
from mpcism_mj.nominal.inverse_dynamics import InverseDynamics, RigidBodyTerms
from mpcism_mj.plant.mujoco_plant import add_payload
from mpcism_mj.resources import model_path

ARMS = ("planar_arm", "planar_arm3")
FILES = (
    "arm_tracking",
    "arm_sinusoid",
    "arm_multirate",
    "arm_event_triggered",
    "arm_3link_tracking",
)
ATOL = 1e-9  # exact rigid-body algorithms on both sides: round-off only
SHORT = ["sim.duration=2.5"]  # the point-to-point move is over at 2.5 s


def _random_states(model, rng, count=20):
    lo, hi = model.jnt_range[:, 0], model.jnt_range[:, 1]
    for _ in range(count):
        yield rng.uniform(lo, hi), rng.uniform(-3.0, 3.0, model.nv)


def _joint_rms(metrics):
    return float(np.linalg.norm(metrics["tracking_rms_joints"]))


# ---------------------------------------------------------------------------------------------
# dynamics


@pytest.mark.parametrize("name", ARMS)
def test_mass_matrix_bias_and_acceleration_match_mujoco(name):
    """Friction, extra damping and payload off: the MJCF as written (armature and modelled
    damping included), at random states in the joint box."""
    path = model_path(name)
    nominal = NominalModel(path)
    m = mujoco.MjModel.from_xml_path(str(path))
    d = mujoco.MjData(m)
    assert not np.any(m.dof_frictionloss)
    for q, qd in _random_states(m, np.random.default_rng(3)):
        d.qpos[:], d.qvel[:] = q, qd
        mujoco.mj_forward(m, d)
        M = np.zeros((m.nv, m.nv))
        mujoco.mj_fullM(m, d, M)
        np.testing.assert_allclose(nominal.mass_matrix(q), M, atol=ATOL)
        np.testing.assert_allclose(nominal.bias(q, qd), d.qfrc_bias, atol=ATOL)
        np.testing.assert_allclose(nominal.passive(q, qd), d.qfrc_passive, atol=ATOL)
        np.testing.assert_allclose(nominal.h(np.concatenate([q, qd]))[m.nq :], d.qacc, atol=ATOL)


@pytest.mark.parametrize("name", ARMS)
def test_the_inverse_dynamics_make_the_nominal_arm_a_double_integrator(name):
    path = model_path(name)
    law = InverseDynamics(NominalModel(path))
    m = mujoco.MjModel.from_xml_path(str(path))
    d = mujoco.MjData(m)
    rng = np.random.default_rng(5)
    for q, qd in _random_states(m, rng):
        v = rng.uniform(-20.0, 20.0, m.nv)
        d.qpos[:], d.qvel[:] = q, qd
        d.ctrl[:] = law.command(np.concatenate([q, qd]), v)
        mujoco.mj_forward(m, d)
        np.testing.assert_allclose(d.qacc, v, atol=1e-8)  # qddot = v
        np.testing.assert_allclose(law.mass_matrix(q), RigidBodyTerms(m).at(q)[0], atol=ATOL)


def test_the_payload_is_a_point_mass_at_the_tip():
    path = model_path("planar_arm")
    plant = mujoco.MjModel.from_xml_path(str(path))
    add_payload(plant, 0.5, path)
    # the same 0.5 kg as a child body of the last link at the tip site (0.4 m along it)
    text = path.read_text().replace(
        '<site name="tip"',
        '<body pos="0.4 0 0"><inertial pos="0 0 0" mass="0.5" diaginertia="1e-12 1e-12 1e-12"/>'
        '</body><site name="tip"',
    )
    reference = mujoco.MjModel.from_xml_string(text)
    a, b = RigidBodyTerms(plant), RigidBodyTerms(reference)
    for q, _ in _random_states(plant, np.random.default_rng(1), 10):
        for x, y in zip(a.at(q), b.at(q), strict=True):
            np.testing.assert_allclose(x, y, atol=1e-10)
    assert plant.body_subtreemass[0] == pytest.approx(3.5)  # mj_setConst ran


def test_the_plant_carries_what_the_nominal_model_does_not_know():
    stack = build(load_config("arm_tracking", ["sim.duration=0.1"]))
    plant, nominal = stack.plant.model, stack.nominal
    np.testing.assert_allclose(plant.dof_frictionloss, [1.0, 0.5])
    np.testing.assert_allclose(plant.dof_damping, [0.1 + 0.5, 0.1 + 0.3])
    assert plant.body_mass[-1] == pytest.approx(1.5)  # link 2 (1 kg) + the 0.5 kg payload
    np.testing.assert_allclose(nominal.damping, [0.1, 0.1])  # the MJCF's, known
    qd = np.array([0.7, -1.2])
    np.testing.assert_allclose(nominal.passive(np.zeros(2), qd), -0.1 * qd)  # no friction
    assert nominal.pin_model.inertias[2].mass == pytest.approx(1.0)  # no payload


# ---------------------------------------------------------------------------------------------
# the design: the scheme's view, the v box, eta's bound


def test_the_scheme_sees_double_integrators_and_the_stack_the_true_torque_limits():
    stack = build(load_config("arm_tracking", ["sim.duration=0.1"]))
    ctrl = stack.controller
    assert isinstance(ctrl, InverseDynamicsLoop)
    d = stack.design
    np.testing.assert_allclose(d.A_c, [[0, 0, 1, 0], [0, 0, 0, 1], [0, 0, 0, 0], [0, 0, 0, 0]])
    np.testing.assert_allclose(d.B_c, [[0, 0], [0, 0], [1, 0], [0, 1]])
    np.testing.assert_array_equal(stack.u_bounds, [[-80, 80], [-40, 40]])  # the MJCF's
    v_bar = ctrl.design.v_bounds[:, 1]
    # the MPC gets the v box less the ISM's share (18)
    np.testing.assert_allclose(d.u_bounds[:, 1], v_bar - np.array([17.0, 30.0]))
    assert np.all(ctrl.design.eta_bound <= np.array([17.0, 30.0]))  # U_max covers eta


@pytest.mark.slow
def test_the_v_box_keeps_the_torque_limits_over_the_reachable_states():
    stack = build(load_config("arm_tracking", ["sim.duration=0.1"]))
    design = stack.controller.design
    law = InverseDynamics(stack.nominal)
    v_bar, tau_max = design.v_bounds[:, 1], stack.u_bounds[:, 1]
    x_bounds = stack.x_bounds
    rng = np.random.default_rng(0)
    worst = 0.0
    for _ in range(3000):
        x = rng.uniform(x_bounds[:, 0], x_bounds[:, 1])
        v = v_bar * rng.choice([-1.0, 1.0], size=2) * rng.uniform(0.9, 1.0, 2)  # box corners
        worst = max(worst, float(np.max(np.abs(law.command(x, v)) / tau_max)))
    assert worst <= 1.0
    assert worst > 0.7  # and the box is not absurdly small: measured 0.86


@pytest.mark.slow
def test_eta_bound_covers_the_matched_uncertainty_over_the_box():
    """eta = qddot - v of the true arm under the loop's own inverse dynamics, by MuJoCo's
    forward dynamics (not the design's grid of M_hat, n_hat): at random joint angles, the
    velocities, the v box and the friction torque at the corners of their boxes (eta is
    affine in v and in the friction, so its extremes over them are corners), for payloads up
    to the design bound and the extra damping in the plant."""
    stack = build(load_config("arm_tracking", ["sim.duration=0.1"]))
    design, law = stack.controller.design, stack.controller.law
    eta_bar, v_bar = design.eta_bound, design.v_bounds[:, 1]
    x_bounds, path = stack.x_bounds, model_path("planar_arm")
    friction, damping = np.array([1.0, 0.5]), np.array([0.5, 0.3])  # arm_tracking's plant
    rng = np.random.default_rng(0)
    worst = np.zeros(2)
    for payload in (0.0, 0.25, 0.5):  # [kg], up to inner_loop.payload_bound
        model = mujoco.MjModel.from_xml_path(str(path))
        add_payload(model, payload, path)
        model.dof_damping[:] += damping
        data = mujoco.MjData(model)
        for _ in range(300):
            q = rng.uniform(x_bounds[:2, 0], x_bounds[:2, 1])
            qd, v, f = (rng.choice([-1.0, 1.0], 2) * b for b in (x_bounds[2:, 1], v_bar, friction))
            data.qpos[:], data.qvel[:] = q, qd
            data.ctrl[:] = law.command(np.concatenate([q, qd]), v)
            data.qfrc_applied[:] = f  # the friction at its bound, as the adversary applies it
            mujoco.mj_forward(model, data)
            worst = np.maximum(worst, np.abs(data.qacc - v))
    assert np.all(worst <= eta_bar), (worst, eta_bar)
    # and the bound is not vacuous: measured 0.78 and 0.81 of it (the grid's sum of maxima
    # over the box, each term's worst at another state)
    assert np.all(worst >= 0.7 * eta_bar), worst / eta_bar


# ---------------------------------------------------------------------------------------------
# closed loop


@pytest.fixture(scope="module")
def three_stacks():
    """MPC/ISM, MPC without ISM and the computed-torque PD, point to point, same seed."""
    out = {}
    for label, extra in (
        ("ism", []),
        ("no_ism", ["ism.enabled=false", "mpc.tighten=false"]),  # as `compare`: see below
        ("pd", ["inner_loop.outer='pd'"]),
    ):
        out[label] = run("arm_tracking", SHORT + extra)[2]
    return out


def test_without_the_ism_the_derived_tightening_leaves_no_box():
    # The 2013 claim in one number: eta's open-loop bound per period (velocity 0.33, 0.59
    # rad/s) tightens the velocity box past zero within the horizon; the comparison's
    # MPC-without-ISM stack is therefore untightened.
    with pytest.raises(ConfigError, match="tightened state box X_N"):
        build(load_config("arm_tracking", ["ism.enabled=false"]))


@pytest.mark.slow
def test_the_ism_tracks_5x_better_than_the_mpc_without_it(three_stacks):
    ism, no_ism = three_stacks["ism"], three_stacks["no_ism"]
    # measured: 1.5 mrad against 47 mrad (32x)
    assert 5 * _joint_rms(ism) < _joint_rms(no_ism)
    for j in range(2):
        assert 5 * ism["tracking_rms_joints"][j] < no_ism["tracking_rms_joints"][j]


@pytest.mark.slow
def test_mpc_ism_beats_the_pd_baseline_and_what_it_costs_in_peak_torque(three_stacks):
    ism, pd = three_stacks["ism"], three_stacks["pd"]
    assert 10 * _joint_rms(ism) < _joint_rms(pd)  # measured 1.5 against 40 mrad
    # The trade-off: the ISM's switching, low-passed, still passes through M_hat, so the
    # peak torque is above the PD's (measured 30.07 against 19.14 N m on the shoulder, 1.571x;
    # 38 % of the torque limit) ...
    assert 1.4 * pd["peak_torque"][0] < ism["peak_torque"][0] < 1.6 * pd["peak_torque"][0]
    assert ism["max_torque_demand_ratio"] < 0.42
    # ... while the multirate discrete ISM beats the PD 246x at the PD's peak torque (measured
    # 19.26 against 19.14 N m, 0.64 % above it).
    _, _, mr = run("arm_multirate", SHORT)
    assert 100 * _joint_rms(mr) < _joint_rms(pd)
    assert mr["peak_torque"][0] < 1.01 * pd["peak_torque"][0]


@pytest.mark.slow
def test_with_zero_mismatch_the_ism_leaves_the_nominal_behaviour_unchanged():
    exact = [
        "plant.payload_mass=0.0",
        "disturbance.kind='none'",
        "disturbance.damping=0.0",
        "assume.payload_mass=0.0",
        *SHORT,
    ]
    _, on, m_on = run("arm_tracking", exact)
    _, off, m_off = run("arm_tracking", [*exact, "ism.enabled=false", "mpc.tighten=false"])
    gap = np.abs(on.trace["x"] - off.trace["x"]).max(axis=0)
    # Tolerance: the filtered sign still switches on round-off (|v_ISM| up to 0.4 U_max
    # after its 5 ms filter), so q and qdot move a little (measured 0.49, 0.87 mrad and 0.0122,
    # 0.0215 rad/s); asserted 1.25x of each.
    np.testing.assert_array_less(gap, 1.25 * np.array([0.49e-3, 0.87e-3, 0.0122, 0.0215]))
    # tracking RMS within 0.2 mrad of the ISM-free run (measured 0.154 mrad with phi realigned
    # at every MPC instant, docs/guarantees.md)
    assert abs(_joint_rms(m_on) - _joint_rms(m_off)) < 2e-4
    assert np.abs(on.trace["eta"][:-1]).max() < 0.01  # the loop is exact on the nominal arm


def _payload_run(mass: float) -> dict:
    overrides = [f"plant.payload_mass={mass}", "assume.payload_mass=0.5", "sim.duration=1.0"]
    return run("arm_tracking", overrides)[2]


@pytest.mark.slow
def test_a_payload_heavier_than_the_design_bound_is_reported_not_hidden():
    # At the design bound (0.5 kg) no period is flagged; at 8x it is (measured: 48 of 50
    # periods, worst ratio 2.28, against 0.24 at the bound and 0.21 without a payload).
    within = _payload_run(0.5)
    assert within["mpc_residual_periods_above"] == 0
    assert within["mpc_residual_worst_ratio"] < 0.3
    heavy = _payload_run(4.0)
    assert heavy["mpc_residual_periods_above"] > 0
    assert heavy["mpc_residual_worst_ratio"] > 2.0


@pytest.mark.slow
@pytest.mark.xfail(
    strict=True,
    reason="the monitor sees a payload only once eta leaves the ISM's reach: measured worst "
    "ratios 0.19 at 1.0 kg, 0.20 at 2.0 kg, 0.70 at 3.0 kg (first flagged between 3 and 4 kg): "
    "up to 6x the design bound goes unreported (the ISM's U_max = [17, 30] still dominates)",
)
def test_a_payload_twice_the_design_bound_is_reported():
    assert _payload_run(1.0)["mpc_residual_periods_above"] > 0


def test_a_payload_twice_the_design_bound_is_outside_the_assumption():
    # What the monitor cannot see (above), the assumption report does: eta's bound on the true
    # plant against the design's, and the payload against assume.payload_mass.
    m = _payload_run(1.0)
    assert m["status"] == "assumption_violated"
    report = m["assumption_report"]
    assert report["parameters"]["payload_mass"]["ratio"] == pytest.approx(2.0)
    assert not report["eta"]["within"] and min(report["eta"]["ratio"]) > 1.0
    assert report["residual_alarms"]["within"]  # the monitor's silence, as measured above


@pytest.mark.slow  # the seeded regression campaigns (tests/test_regression.py) cover it
@pytest.mark.parametrize("name", FILES)
def test_every_arm_file_holds_its_limits(name):
    _, result, m = run(name)
    assert m["status"] == "ok", m["status"]
    assert m["max_joint_limit_violation"] == 0.0 and m["max_velocity_violation"] == 0.0
    assert m["torque_saturation_steps"] == 0 and m["max_torque_demand_ratio"] <= 1.0
    assert m["mpc_fallbacks"] == 0 and m["mpc_residual_periods_above"] == 0
    assert _joint_rms(m) < 0.005  # [rad]; measured 0.2 to 2.4 mrad
    n_joints = len(m["tracking_rms_joints"])
    assert result.trace["u"].shape == result.trace["v"].shape == (m["samples"], n_joints)


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("name", FILES)
def test_every_arm_file_holds_its_limits_over_10_seeds(name, seed):
    _, _, m = run(name, [f"sim.seed={seed}"])
    assert m["status"] == "ok", m["status"]
    assert m["max_joint_limit_violation"] == 0.0 and m["max_velocity_violation"] == 0.0
    assert m["torque_saturation_steps"] == 0 and m["max_torque_demand_ratio"] <= 1.0
    assert m["mpc_fallbacks"] == 0


@pytest.mark.slow
def test_a_run_is_a_function_of_its_seed():
    a = run("arm_tracking", ["sim.duration=0.5", "sim.seed=4"])[1].trace
    b = run("arm_tracking", ["sim.duration=0.5", "sim.seed=4"])[1].trace
    c = run("arm_tracking", ["sim.duration=0.5", "sim.seed=5"])[1].trace
    np.testing.assert_array_equal(a["x"], b["x"])
    assert not np.array_equal(a["x"], c["x"])


def test_torque_saturation_is_counted_and_said():
    # A PD far too stiff for the limits, started 0.1 rad off the reference: the plant clips
    # the torque, and the run says so.
    stiff = [
        "inner_loop.outer='pd'",
        "inner_loop.pd_kp=1e5",
        "sim.x0=[-0.5, 0.8, 0.0, 0.0]",
        "reference.initial=[-0.6, 0.8]",
        "sim.duration=0.5",
    ]
    with pytest.warns(RuntimeWarning, match=r"commanded torque beyond the limits in \d+ step"):
        _, result, m = run("arm_tracking", stiff)
    assert m["torque_saturation_steps"] > 0 and m["max_torque_demand_ratio"] > 1.0
    assert np.abs(result.trace["u"]).max(axis=0) == pytest.approx([80.0, 40.0])


def test_the_input_fields_are_torques_and_add_up():
    _, result, _ = run("arm_tracking", ["sim.duration=0.3"])
    tr = result.trace
    np.testing.assert_allclose(tr["u_mpc"] + tr["u_ism"], tr["u_cmd"], atol=1e-9)
    np.testing.assert_allclose(tr["v_mpc"] + tr["v_ism"], tr["v"], atol=1e-12)


@pytest.mark.slow  # in CI (-m slow), out of the default suite for its time
def test_the_run_prints_and_writes_the_arm_metrics(tmp_path, capsys):
    out = tmp_path / "run"
    assert main(["run", "arm_tracking", "--out", str(out), "--set", "sim.duration=0.5"]) == 0
    printed = capsys.readouterr().out
    assert "tracking_rms_joints" in printed and "torque_saturation_steps" in printed
    m = json.loads((out / "metrics.json").read_text())
    for key in (
        "tracking_rms",
        "max_tracking_error",
        "max_joint_limit_violation",
        "max_velocity_violation",
        "torque_saturation_steps",
        "max_torque_demand_ratio",
        "tracking_rms_joints",
        "inner_loop_v_max",
        "inner_loop_eta_bound",
    ):
        assert key in m, key
    assert len(m["tracking_rms_joints"]) == 2


def test_the_cart_has_no_arm_metrics():
    _, _, m = run("cart_ism_mpc", ["sim.duration=0.2"])
    assert "torque_saturation_steps" not in m and "tracking_rms_joints" not in m


# ---------------------------------------------------------------------------------------------
# bad input: one line naming the key or file, exit 2, nothing written


def _refused(overrides, match, name="arm_tracking"):
    with pytest.raises(ConfigError, match=match):
        build(load_config(name, overrides))


def test_a_reference_outside_the_joint_range_is_refused():
    # the first sample outside is named: 1.601 rad at 2.041 s on the way to 1.8
    _refused(
        ["reference.value=[1.8, 0.0]"],
        r"^reference\.value: the reference of shoulder position reaches 1\.601 at t = "
        r"2\.041 s, outside the position bound \[-1\.6, 1\.6\]$",
    )
    _refused(
        ["reference.amplitude=[0.6, 2.5]"],
        r"reference\.amplitude: .* elbow position",
        name="arm_sinusoid",
    )


def test_a_reference_faster_than_the_velocity_bound_is_refused():
    _refused(
        ["reference.duration=0.5"],
        r"^reference\.duration: the reference of shoulder velocity reaches 2\.027 at t = "
        r"0\.601 s, outside the velocity bound \[-2, 2\]$",
    )
    _refused(
        ["reference.frequency=[1.0, 0.4]"],
        r"reference\.frequency: .* shoulder velocity",
        name="arm_sinusoid",
    )


def test_a_negative_payload_is_refused_at_exit_2_with_nothing_written(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(
        ["run", "arm_tracking", "--out", str(out), "--quiet", "--set", "plant.payload_mass=-0.5"]
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1
    assert "plant.payload_mass must be >= 0, got -0.5" in err
    assert not out.exists()


def _arm_file(tmp_path, text, name="arm.xml"):
    path = tmp_path / name
    path.write_text(text)
    return str(path)


def test_a_model_without_one_motor_per_joint_is_refused(tmp_path):
    text = model_path("planar_arm").read_text()
    one_motor = text.replace(
        '<motor name="elbow" joint="elbow" gear="1" ctrllimited="true" ctrlrange="-40 40"/>', ""
    )
    two_on_one = text.replace('joint="elbow" gear="1"', 'joint="shoulder" gear="1"')
    for case, body in (("one", one_motor), ("two", two_on_one)):
        path = _arm_file(tmp_path, body, f"{case}.xml")
        with pytest.raises(
            ConfigError,
            match=rf"{case}\.xml: the inverse-dynamics inner loop "
            r"needs one motor per joint",
        ):
            build(
                load_config(
                    "arm_tracking",
                    [f"plant.model='{path}'", "plant.payload_mass=0.0", "disturbance.kind='none'"],
                )
            )


def test_a_model_pinocchio_cannot_parse_is_refused(tmp_path, capsys):
    text = (
        model_path("planar_arm")
        .read_text()
        .replace(
            "<worldbody>",
            '<asset><hfield name="h" nrow="2" ncol="2" size="1 1 1 1"/></asset><worldbody>',
        )
    )
    path = _arm_file(tmp_path, text)
    out = tmp_path / "run"
    rc = main(
        ["run", "arm_tracking", "--out", str(out), "--quiet", "--set", f"plant.model='{path}'"]
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and not out.exists()
    assert f"{path}: Pinocchio cannot build the model" in err


def test_a_body_without_an_explicit_inertial_is_refused(tmp_path):
    text = model_path("planar_arm").read_text()
    text = text.replace('<inertial pos="0.2 0 0" mass="1" diaginertia="0.001 0.0133 0.0133"/>', "")
    text = text.replace(
        '<geom contype="0" conaffinity="0" mass="0"/>', '<geom contype="0" conaffinity="0"/>'
    )
    path = _arm_file(tmp_path, text)
    with pytest.raises(
        ConfigError,
        match=r"arm\.xml: Pinocchio's M\(q\) differs from MuJoCo's .* "
        r"explicit <inertial>",
    ):
        build(load_config("arm_tracking", [f"plant.model='{path}'"]))


def test_a_payload_needs_a_tip_site(tmp_path):
    text = model_path("planar_arm").read_text().replace('name="tip"', 'name="end"')
    path = _arm_file(tmp_path, text)
    _refused([f"plant.model='{path}'"], r"plant\.payload_mass: arm\.xml has no site 'tip'")


def test_inconsistent_inner_loop_settings_are_refused():
    _refused(
        ["ism.Umax=[40.0, 30.0]"],
        r"ism\.Umax must be < the v box 34\.5\d* rad/s\^2 of "
        r"joint 'shoulder'",
    )
    _refused(
        ["inner_loop.v_max=[60.0, 40.0]"],
        r"inner_loop\.v_max: the box \[60\.0, 40\.0\] "
        r"rad/s\^2 needs up to .* on joint 'shoulder'",
    )
    with pytest.raises(
        ConfigError,
        match=r"inner_loop\.v_max applies to inner_loop\.kind = "
        r"'inverse_dynamics' only",
    ):
        load_config("cart_ism_mpc", ["inner_loop.v_max=[1.0]"])
    with pytest.raises(ConfigError, match=r"inner_loop\.outer must be one of \['scheme', 'pd'\]"):
        load_config("arm_tracking", ["inner_loop.outer='lqr'"])


# ---------------------------------------------------------------------------------------------
# comparison and video


@pytest.mark.slow
def test_compare_runs_the_manipulator_stacks(tmp_path):
    rows = run_variants("arm_tracking", ["sim.duration=1.0"])
    assert [r.label for r in rows] == [label for label, _, _ in ARM_VARIANTS]
    text = table(rows)
    assert "| computed-torque PD |" in text and "tracking RMS [mrad]" in text
    paths = write(rows, tmp_path / "cmp", "mpcism-mj compare arm_tracking")
    data = json.loads(paths[1].read_text())["variants"]  # beside "command" and "provenance"
    assert data["ID + MPC/ISM"]["torque_saturation_steps"] == 0
    assert data["ID + event-triggered MPC/ISM"]["n_up"] < data["ID + MPC/ISM"]["n_up"]
    assert data["computed-torque PD"]["n_mpc_solves"] is None
    assert paths[2].stat().st_size > 20_000


@pytest.mark.slow  # in CI (-m slow), out of the default suite for its time
def test_the_video_replays_the_run_with_the_reference(tmp_path):
    from mpcism_mj.running import video

    stack, result, _ = run("arm_tracking", ["sim.duration=0.5", "video.kind='filmstrip'"])
    path = video.write(tmp_path, stack, result)
    if path is None:
        pytest.skip("no OpenGL context here (MUJOCO_GL=egl renders offscreen)")
    assert path.name == "filmstrip.png" and path.stat().st_size > 10_000
    # The frame itself, rendered in a child as write does (a GL backend may abort a process).
    probe = (
        "import sys; from mpcism_mj import run; from mpcism_mj.running import video\n"
        "stack, result, _ = run('arm_tracking', ['sim.duration=0.5'])\n"
        "r = video.FrameRenderer(stack, 160, 120); f = r.frame(result, 0.25); r.close()\n"
        "sys.exit(0 if f.shape == (120, 160, 3) and f.max() > 50 else 1)\n"
    )
    env = {**os.environ, "MUJOCO_GL": os.environ.get("MUJOCO_GL") or "egl"}
    assert subprocess.run([sys.executable, "-c", probe], env=env, check=False).returncode == 0


@pytest.mark.slow
def test_without_a_gl_context_the_video_is_skipped_in_one_line(tmp_path, capsys, monkeypatch):
    from mpcism_mj.running import video

    stack, result, _ = run("arm_tracking", ["sim.duration=0.2", "video.kind='filmstrip'"])
    # The renderer runs in a child process; a GL backend that cannot start there (here one
    # MuJoCo does not know) must cost one line, not the run.
    monkeypatch.setenv("MUJOCO_GL", "no-such-backend")
    assert video.write(tmp_path, stack, result) is None
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("video: no OpenGL context")
    assert list(tmp_path.iterdir()) == []


def test_the_cart_gets_no_video_by_default(tmp_path):
    from mpcism_mj.running import video

    stack, result, _ = run("cart_ism_mpc", ["sim.duration=0.2"])
    assert video.write(tmp_path, stack, result) is None
