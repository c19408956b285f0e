"""The user's own robot (issue 15, docs/manipulator.md "Your own robot"): MuJoCo Menagerie
style models as users have them.

Position servos (``<position>``, affine ``<general>``) turned into torque motors by
``plant.actuation = "torque"`` with their ``forcerange`` (or the joint's
``actuatorfrcrange``) as the limits, the user's file untouched; a payload at any site;
meshes, the implicit integrators, several chains on the world body, joints without a range;
Pinocchio/MuJoCo parity of M(q), the bias and the passive forces at build for every plant,
and the refusals: a body without ``<inertial>`` named, a servo without a torque limit named,
a nonlinear plant that is not fully actuated. Every model is written here, in the test.
"""

import mujoco
import numpy as np
import pinocchio as pin
import pytest

from mpcism_mj import ConfigError, build, load_config, run
from mpcism_mj.cli import main
from mpcism_mj.control.mpc import (
    LinearMPC,
    MPCProblem,
    SeparableMPC,
    blocks,
    design_mpc,
    make_mpc,
)
from mpcism_mj.errors import SolverError
from mpcism_mj.nominal import NominalModel, parity
from mpcism_mj.nominal.inverse_dynamics import DoubleIntegrator, invariant_joints
from mpcism_mj.plant.mjcf import load_mujoco
from mpcism_mj.resources import model_path

SHORT = ["sim.duration=0.2"]

# The planar arm of models/planar_arm.xml (its inertials, armature, damping, ranges, site),
# with the actuators and options a Menagerie file has: ``{actuators}``, ``{option}``.
ARM = """<mujoco model="user_arm">
  <compiler angle="radian" autolimits="true"/>
  <option timestep="0.001" {option} gravity="0 0 -9.81"/>
  {asset}
  <default>
    <geom contype="0" conaffinity="0" mass="0"/>
    <default class="arm">
      <joint axis="0 -1 0" damping="0.1"/>
      <general dyntype="none" biastype="affine"/>
    </default>
  </default>
  <worldbody>
    <body name="link1" childclass="arm">
      <joint name="shoulder" range="-1.6 1.6" armature="0.8" {shoulder}/>
      <inertial pos="0.25 0 0" mass="2" diaginertia="0.002 0.0417 0.0417"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.035"/>
      {geom1}
      <body name="link2" pos="0.5 0 0">
        <joint name="elbow" range="-2.2 2.2" armature="0.3"/>
        {inertial2}
        <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.03"/>
        <site name="wrist" pos="0.2 0 0"/>
        <site name="tip" pos="0.4 0 0"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    {actuators}
  </actuator>
</mujoco>
"""
INERTIAL2 = '<inertial pos="0.2 0 0" mass="1" diaginertia="0.001 0.0133 0.0133"/>'
POSITION = """<position name="shoulder_servo" joint="shoulder" kp="300" kv="30" ctrlrange="-1.6 1.6"
              forcerange="-80 80"/>
    <position name="elbow_servo" joint="elbow" kp="200" kv="20" ctrlrange="-2.2 2.2"
              forcerange="-40 40"/>"""
GENERAL = """<general class="arm" name="shoulder_servo" joint="shoulder" gainprm="300"
             biasprm="0 -300 -30" ctrlrange="-1.6 1.6" forcerange="-80 80"/>
    <general class="arm" name="elbow_servo" joint="elbow" gainprm="200" biasprm="0 -200 -20"
             ctrlrange="-2.2 2.2" forcerange="-40 40"/>"""


def arm_xml(
    actuators: str = POSITION,
    option: str = 'integrator="Euler"',
    shoulder: str = "",
    inertial2: str = INERTIAL2,
    asset: str = "",
    geom1: str = "",
) -> str:
    return ARM.format(
        actuators=actuators,
        option=option,
        shoulder=shoulder,
        inertial2=inertial2,
        asset=asset,
        geom1=geom1,
    )


def write(tmp_path, text: str, name: str = "user_arm.xml"):
    path = tmp_path / name
    path.write_text(text)
    return path


def torque_run(path, *extra: str):
    """arm_tracking's controller (inner loop, MPC/ISM, friction, damping, 0.5 kg payload) on
    the user's model with its servos turned into torque motors."""
    return run(
        "arm_tracking", [f"plant.model='{path}'", "plant.actuation='torque'", *SHORT, *extra]
    )


# ---------------------------------------------------------------------------------------------
# servos become torque motors


@pytest.mark.parametrize(
    ("actuators", "option"),
    [(POSITION, 'integrator="Euler"'), (GENERAL, 'integrator="implicit"')],
    ids=["position-euler", "general-implicit"],
)
@pytest.mark.slow
def test_menagerie_servos_run_as_torque_motors_and_the_file_is_untouched(
    tmp_path, actuators, option
):
    path = write(tmp_path, arm_xml(actuators, option))
    before = path.read_bytes()
    stack, result, m = torque_run(path)
    assert path.read_bytes() == before  # the conversion is in memory
    model = stack.plant.model
    np.testing.assert_array_equal(stack.u_bounds, [[-80.0, 80.0], [-40.0, 40.0]])  # forcerange
    assert list(model.actuator_biastype) == [0, 0] and list(model.actuator_gainprm[:, 0]) == [1, 1]
    assert list(model.actuator_dyntype) == [0, 0]
    assert m["status"] == "ok" and m["torque_saturation_steps"] == 0
    # the torques the run commanded are what the plant applied: a motor, not a servo
    applied = result.trace["u"][1:-1]
    assert np.abs(applied).max() > 1.0 and np.abs(applied).max() <= 80.0


def test_an_unknown_actuation_is_refused_listing_the_options():
    with pytest.raises(ConfigError, match=r"plant\.actuation must be one of \['as_is', 'torque'\]"):
        load_config("arm_tracking", ["plant.actuation='velocity'"])


def test_a_servo_is_refused_without_the_conversion_naming_it(tmp_path):
    path = write(tmp_path, arm_xml())
    with pytest.raises(
        ConfigError,
        match=r"actuator 'shoulder_servo' is a servo .*"
        r"plant\.actuation = 'torque'",
    ):
        build(load_config("arm_tracking", [f"plant.model='{path}'"]))


def test_the_joints_actuatorfrcrange_is_the_limit_when_there_is_no_forcerange(tmp_path):
    actuators = POSITION.replace('forcerange="-80 80"', "").replace(
        'forcerange="-40 40"', 'forcerange="-45 45"'
    )
    path = write(tmp_path, arm_xml(actuators, shoulder='actuatorfrcrange="-70 70"'))
    model = load_mujoco(path, "torque")
    np.testing.assert_array_equal(model.actuator_ctrlrange, [[-70.0, 70.0], [-45.0, 45.0]])


def test_a_servo_with_no_torque_limit_is_refused_naming_it(tmp_path, capsys):
    path = write(tmp_path, arm_xml(POSITION.replace('forcerange="-40 40"', "")))
    out = tmp_path / "run"
    rc = main(
        [
            "run",
            "arm_tracking",
            "--out",
            str(out),
            "--quiet",
            "--set",
            f"plant.model='{path}'",
            "--set",
            "plant.actuation='torque'",
        ]
    )
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and not out.exists()
    assert (
        "actuator 'elbow_servo' has no forcerange and its joint 'elbow' no actuatorfrcrange" in err
    )


def test_a_motor_stays_a_motor_with_its_lag(tmp_path):
    """Only servos are converted: a motor with activation dynamics (an actuator lag, the
    truth's) keeps them, and one without a ctrlrange gets its forcerange."""
    motors = (
        '<general name="shoulder_motor" joint="shoulder" dyntype="filter" dynprm="0.01" '
        'forcerange="-80 80"/>\n    <motor name="elbow_motor" joint="elbow" ctrlrange="-40 40"/>'
    )
    model = load_mujoco(write(tmp_path, arm_xml(motors)), "torque")
    assert int(model.actuator_dyntype[0]) == int(mujoco.mjtDyn.mjDYN_FILTER)
    assert model.actuator_dynprm[0, 0] == 0.01
    np.testing.assert_array_equal(model.actuator_ctrlrange, [[-80.0, 80.0], [-40.0, 40.0]])


def test_an_actuator_that_is_no_servo_is_refused_naming_it(tmp_path):
    muscle = POSITION.replace(
        '<position name="elbow_servo" joint="elbow" kp="200" kv="20" ctrlrange="-2.2 2.2"\n'
        '              forcerange="-40 40"/>',
        '<damper name="elbow_damper" joint="elbow" kv="3" ctrlrange="0 1" forcerange="-40 40"/>',
    )
    path = write(tmp_path, arm_xml(muscle))
    with pytest.raises(
        ConfigError,
        match=r"actuator 'elbow_damper' .* is not a position or "
        r"velocity servo",
    ):
        load_mujoco(path, "torque")


def test_pinocchio_reads_no_actuator_so_the_file_gives_the_converted_models_dynamics(tmp_path):
    """The nominal model is built from the user's file: Pinocchio ignores actuators, so it is
    the model of the converted MJCF too (checked against MuJoCo's export of the converted
    spec), and parity holds against the converted MuJoCo model."""
    path = write(tmp_path, arm_xml(GENERAL))
    spec = mujoco.MjSpec.from_file(str(path))
    for actuator in spec.actuators:
        actuator.set_to_motor()
    converted = write(tmp_path, spec.to_xml(), "converted.xml")
    a, b = pin.buildModelFromMJCF(str(path)), pin.buildModelFromMJCF(str(converted))
    rng = np.random.default_rng(0)
    for _ in range(10):
        q, v = rng.uniform(-1.5, 1.5, 2), rng.uniform(-2, 2, 2)
        np.testing.assert_allclose(
            pin.crba(a, a.createData(), q), pin.crba(b, b.createData(), q), atol=1e-12
        )
        np.testing.assert_allclose(
            pin.rnea(a, a.createData(), q, v, 0 * v),
            pin.rnea(b, b.createData(), q, v, 0 * v),
            atol=1e-12,
        )
    mj = load_mujoco(path, "torque")
    gaps = parity.check(
        NominalModel(path, mj), mj, path, np.array([[-1.6, 1.6], [-2.2, 2.2], [-2, 2], [-2, 2]])
    )
    assert gaps.mass < 1e-12 and gaps.bias < 1e-12


# ---------------------------------------------------------------------------------------------
# the payload at a named site


@pytest.mark.slow
def test_the_payload_rides_on_the_named_site(tmp_path):
    path = write(tmp_path, arm_xml())
    at_tip = build(
        load_config("arm_tracking", [f"plant.model='{path}'", "plant.actuation='torque'", *SHORT])
    )
    at_wrist = build(
        load_config(
            "arm_tracking",
            [
                f"plant.model='{path}'",
                "plant.actuation='torque'",
                "plant.payload_site='wrist'",
                *SHORT,
            ],
        )
    )
    link2 = 2
    for stack, x in ((at_tip, 0.4), (at_wrist, 0.2)):
        assert stack.plant.model.body_mass[link2] == pytest.approx(1.5)  # 1 kg + 0.5 kg
        assert stack.plant.model.body_ipos[link2][0] == pytest.approx((0.2 + 0.5 * x) / 1.5)
    # the design's eta bound carries the payload where it is: nearer the elbow, less of it
    assert np.all(np.array(at_wrist.inner.eta_bound) < np.array(at_tip.inner.eta_bound))


def test_an_unknown_payload_site_is_refused_listing_the_sites(tmp_path):
    path = write(tmp_path, arm_xml())
    with pytest.raises(ConfigError, match=r"has no site 'flange' .* \['wrist', 'tip'\]"):
        build(
            load_config(
                "arm_tracking",
                [
                    f"plant.model='{path}'",
                    "plant.actuation='torque'",
                    "plant.payload_site='flange'",
                ],
            )
        )


# ---------------------------------------------------------------------------------------------
# meshes, integrators, several chains, joints without a range


def test_a_mesh_model_runs(tmp_path):
    """A visual mesh (a tetrahedron written here) on link 1: MuJoCo reads the file, Pinocchio
    ignores meshes; the explicit inertials keep the two models equal."""
    (tmp_path / "assets").mkdir()
    (tmp_path / "assets" / "tet.obj").write_text(
        "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
    )
    asset = '<asset><mesh name="tet" file="assets/tet.obj"/></asset>'
    path = write(tmp_path, arm_xml(asset=asset, geom1='<geom type="mesh" mesh="tet"/>'))
    stack, _, m = torque_run(path)
    assert stack.plant.model.nmesh == 1 and m["status"] == "ok"


def test_a_mesh_body_without_an_inertial_is_refused_naming_it(tmp_path):
    (tmp_path / "tet.obj").write_text(
        "v 0 0 0\nv 0.1 0 0\nv 0 0.1 0\nv 0 0 0.1\nf 1 3 2\nf 1 2 4\nf 1 4 3\nf 2 3 4\n"
    )
    asset = '<asset><mesh name="tet" file="tet.obj"/></asset>'
    text = arm_xml(asset=asset, inertial2='<geom type="mesh" mesh="tet" mass="0.3"/>')
    path = write(tmp_path, text)
    with pytest.raises(
        ConfigError,
        match=r"body 'link2' has no explicit <inertial>: MuJoCo "
        r"infers 0\.3 kg from its geoms",
    ):
        build(load_config("arm_tracking", [f"plant.model='{path}'", "plant.actuation='torque'"]))


@pytest.mark.parametrize("integrator", ["implicit", "implicitfast"])
@pytest.mark.slow
def test_the_implicit_integrators_run_and_keep_the_limits(tmp_path, integrator):
    path = write(tmp_path, arm_xml(option=f'integrator="{integrator}"'))
    stack, _, m = torque_run(path)
    assert int(stack.plant.model.opt.integrator) == int(
        getattr(mujoco.mjtIntegrator, f"mjINT_{integrator.upper()}")
    )
    assert m["status"] == "ok" and m["max_state_violation"] == 0.0
    assert m["tracking_rms"] < 0.05


TWO_CHAINS = """<mujoco model="two_chains">
  <compiler angle="radian"/>
  <option timestep="0.001" integrator="Euler" gravity="0 0 -9.81"/>
  <default><geom contype="0" conaffinity="0" mass="0"/></default>
  <worldbody>
    <body name="base" pos="0 0 0"/>
    <body name="left" pos="0 -0.3 0">
      <joint name="left_shoulder" axis="0 -1 0" range="-1.6 1.6" damping="0.1" armature="0.8"/>
      <inertial pos="0.25 0 0" mass="2" diaginertia="0.002 0.0417 0.0417"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.035"/>
      <body name="left_forearm" pos="0.5 0 0">
        <joint name="left_elbow" axis="0 -1 0" range="-2.2 2.2" damping="0.1" armature="0.3"/>
        <inertial pos="0.2 0 0" mass="1" diaginertia="0.001 0.0133 0.0133"/>
        <site name="tip" pos="0.4 0 0"/>
      </body>
    </body>
    <body name="right" pos="0 0.3 0" euler="0 0 0.3">
      <joint name="right_shoulder" axis="0 -1 0" range="-1.6 1.6" damping="0.1" armature="0.8"/>
      <inertial pos="0.25 0 0.01" mass="2" diaginertia="0.002 0.0417 0.0417"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.035"/>
    </body>
  </worldbody>
  <actuator>
    <position joint="left_shoulder" kp="100" forcerange="-80 80"/>
    <position joint="left_elbow" kp="100" forcerange="-40 40"/>
    <position joint="right_shoulder" kp="100" forcerange="-80 80"/>
  </actuator>
</mujoco>
"""


@pytest.mark.slow
def test_several_chains_on_the_world_body(tmp_path):
    """Pinocchio's parser reads the first chain of the world only: it is given the chains
    under one fixed body; the joints, their order and the dynamics are MuJoCo's."""
    path = write(tmp_path, TWO_CHAINS)
    mj = load_mujoco(path, "torque")
    nominal = NominalModel(path, mj)
    assert list(nominal.pin_model.names)[1:] == ["left_shoulder", "left_elbow", "right_shoulder"]
    box = np.array([[-1.6, 1.6], [-2.2, 2.2], [-1.6, 1.6], [-2, 2], [-2, 2], [-2, 2]])
    gaps = parity.check(nominal, mj, path, box)
    assert max(gaps.mass, gaps.bias, gaps.passive) < 1e-10
    # what Pinocchio alone reads of the file: the world's first child, the fixed base
    assert pin.buildModelFromMJCF(str(path)).nq == 0
    stack, _, m = run(
        "arm_tracking",
        [
            f"plant.model='{path}'",
            "plant.actuation='torque'",
            *SHORT,
            "constraints.x_max=[1.6, 2.2, 1.6, 2.0, 2.5, 2.0]",
            "sim.x0=[-0.6, 0.8, 0.2, 0, 0, 0]",
            "reference.value=[0.7, -0.9, -0.2]",
            "ism.Umax=[17.0, 30.0, 17.0]",
            "disturbance.frictionloss=[1.0, 0.5, 1.0]",
            "assume.frictionloss=[1.0, 0.5, 1.0]",
            "disturbance.damping=[0.5, 0.3, 0.5]",
            "assume.damping=[0.5, 0.3, 0.5]",
            "mpc.Q=[]",
            "mpc.R=[]",
        ],
    )
    assert m["status"] == "ok" and stack.info.nv == 3


@pytest.mark.slow
def test_a_joint_without_a_range_takes_its_bound_from_the_file(tmp_path):
    text = arm_xml().replace('range="-2.2 2.2" armature="0.3"', 'armature="0.3"')
    path = write(tmp_path, text)
    assert not load_mujoco(path, "torque").jnt_limited[1]
    stack, _, m = torque_run(path, "constraints.x_max=[1.6, 1.9, 2.0, 2.5]")
    np.testing.assert_array_equal(stack.x_bounds[1], [-1.9, 1.9])
    assert m["status"] == "ok"
    with pytest.raises(ConfigError, match=r"constraints\.x_max: no bound for \['elbow position', "):
        build(
            load_config(
                "arm_tracking",
                [f"plant.model='{path}'", "plant.actuation='torque'", "constraints.x_max=[]"],
            )
        )


# ---------------------------------------------------------------------------------------------
# parity at build, for every plant


NO_INERTIALS = """<mujoco model="no_inertials">
  <compiler angle="radian"/>
  <option timestep="0.001" gravity="0 0 -9.81"/>
  <default><geom contype="0" conaffinity="0"/></default>
  <worldbody>
    <body name="upper">
      <joint name="shoulder" axis="0 -1 0" range="-1.6 1.6" armature="0.8" damping="0.1"/>
      <geom type="capsule" fromto="0 0 0 0.5 0 0" size="0.035"/>
      <body name="lower" pos="0.5 0 0">
        <joint name="elbow" axis="0 -1 0" range="-2.2 2.2" armature="0.3" damping="0.1"/>
        <geom type="capsule" fromto="0 0 0 0.4 0 0" size="0.03"/>
      </body>
    </body>
  </worldbody>
  <actuator>
    <motor joint="shoulder" ctrlrange="-80 80"/>
    <motor joint="elbow" ctrlrange="-40 40"/>
  </actuator>
</mujoco>
"""


def _no_inertials_run(path) -> list[str]:
    return ["run", str(path), "--quiet", "--set", "sim.duration=0.2"]


def test_an_arm_without_inertials_is_refused_naming_the_body(tmp_path, capsys):
    """It used to run with no inner loop, found linear (Pinocchio gave it no mass), and report
    ``ok`` at 2 rad of tracking error. Now the build refuses it, without the inner loop too."""
    model = write(tmp_path, NO_INERTIALS, "arm.xml")
    controller = tmp_path / "user.toml"
    controller.write_text(
        'scheme = "ism_mpc"\n[plant]\nmodel = "arm.xml"\n[constraints]\n'
        "x_max = [1.6, 2.2, 2.0, 2.5]\n[assume]\nmatched_amplitude = 0.0\n"
        "unmatched_bound = 0.0\nfrictionloss = 0.0\ndamping = 0.0\n"
    )
    out = tmp_path / "run"
    rc = main(["run", str(controller), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2 and err.count("\n") == 1 and not out.exists()
    assert f"{model}: Pinocchio's M(q) differs from MuJoCo's" in err
    assert "body 'upper' has no explicit <inertial>" in err


def test_pinocchio_reads_gravity_and_actuator_armature_from_mujoco(tmp_path):
    """Pinocchio keeps -9.81 z whatever <option> says and knows no actuator armature or
    damping (MuJoCo 4): the nominal model takes them from MuJoCo, parity holds."""
    text = arm_xml(
        '<motor joint="shoulder" ctrlrange="-80 80" armature="0.05" damping="0.2" gear="2"/>\n'
        '    <motor joint="elbow" ctrlrange="-40 40"/>'
    ).replace('gravity="0 0 -9.81"', 'gravity="0 0 -3.7"')
    path = write(tmp_path, text)
    mj = load_mujoco(path)
    nominal = NominalModel(path, mj)
    np.testing.assert_array_equal(nominal.pin_model.gravity.linear, [0, 0, -3.7])
    assert nominal.pin_model.armature[0] == pytest.approx(0.8 + 4 * 0.05)
    assert nominal.damping[0] == pytest.approx(0.1 + 4 * 0.2)
    box = np.array([[-1.6, 1.6], [-2.2, 2.2], [-2, 2], [-2, 2]])
    gaps = parity.check(nominal, mj, path, box)
    assert max(gaps.mass, gaps.bias, gaps.passive) < 1e-10


@pytest.mark.parametrize("name", ["planar_arm", "planar_arm3", "panda", "cart_spring_damper"])
def test_pinocchio_and_mujoco_agree_on_the_shipped_models(name):
    """M(q), the bias forces (gravity, Coriolis) and the passive forces at 50 random states of
    the joint box (velocities up to 3 rad/s): round-off only."""
    path = model_path(name)
    mj = load_mujoco(path, "torque")
    info_box = np.where(mj.jnt_limited[:, None], mj.jnt_range, [[-3.0, 3.0]])
    box = np.vstack([info_box, np.tile([-3.0, 3.0], (mj.nv, 1))])
    gaps = parity.gaps(NominalModel(path, mj), mj, box, samples=50, seed=1)
    assert gaps.mass <= 1e-8 * max(1.0, gaps.mass_scale)
    assert gaps.bias <= 1e-8 * max(1.0, gaps.bias_scale)
    assert gaps.passive <= 1e-8 * max(1.0, gaps.passive_scale)


def test_the_parity_check_sees_a_body_that_weighs_otherwise(tmp_path):
    """A mutation: the plant's link2 100 g heavier than the file Pinocchio read."""
    path = write(tmp_path, arm_xml())
    mj = load_mujoco(path, "torque")
    nominal = NominalModel(path, mj)
    mj.body_mass[2] += 0.1
    box = np.array([[-1.6, 1.6], [-2.2, 2.2], [-2, 2], [-2, 2]])
    with pytest.raises(
        ConfigError,
        match=r"body 'link2' \(joint 'elbow'\) weighs 1\.1 kg in "
        r"MuJoCo and 1 kg in Pinocchio",
    ):
        parity.check(nominal, mj, path, box)
    # gravity compensation is a passive force in MuJoCo, unknown to the nominal model
    path = write(
        tmp_path,
        arm_xml().replace(
            '<body name="link2" pos="0.5 0 0">', '<body name="link2" pos="0.5 0 0" gravcomp="1">'
        ),
    )
    mj = load_mujoco(path, "torque")
    with pytest.raises(ConfigError, match=r"passive forces differ .* body 'link2' has gravcomp"):
        parity.check(NominalModel(path, mj), mj, path, box)


CART_POLE = """<mujoco model="cart_pole">
  <compiler angle="radian"/>
  <option timestep="0.001" gravity="0 0 -9.81"/>
  <worldbody>
    <body name="cart">
      <joint name="slide" type="slide" axis="1 0 0" range="-2 2"/>
      <inertial pos="0 0 0" mass="1" diaginertia="0.01 0.01 0.01"/>
      <body name="pole">
        <joint name="hinge" type="hinge" axis="0 1 0" range="-1 1"/>
        <inertial pos="0 0 0.5" mass="0.2" diaginertia="0.02 0.02 0.001"/>
      </body>
    </body>
  </worldbody>
  <actuator><motor joint="slide" ctrlrange="-10 10"/></actuator>
</mujoco>
"""


def test_a_nonlinear_plant_that_is_not_fully_actuated_is_refused_saying_why(tmp_path):
    model = write(tmp_path, CART_POLE, "cart_pole.xml")
    tables = {
        "scheme": "ism_mpc",
        "plant": {"model": str(model)},
        "constraints": {"x_max": [2.0, 1.0, 3.0, 3.0]},
        "assume": {
            "matched_amplitude": 0.0,
            "unmatched_bound": 0.0,
            "frictionloss": 0.0,
            "damping": 0.0,
        },
    }
    with pytest.raises(
        ConfigError,
        match=r"nonlinear nominal model; .* not fully actuated \(1 "
        r"motor\(s\) for 2 joint\(s\)\), so the inverse-dynamics inner loop, "
        r"which needs one motor per joint",
    ):
        build(load_config(tables))
    tables["inner_loop"] = {"kind": "inverse_dynamics"}
    with pytest.raises(ConfigError, match=r"needs one motor per joint; .* not fully actuated"):
        build(load_config(tables))


# ---------------------------------------------------------------------------------------------
# the design's fast paths against their general paths


def test_a_root_joint_along_gravity_is_sampled_once():
    assert invariant_joints(load_mujoco(model_path("panda"), "torque")).tolist() == [
        True,
        False,
        False,
        False,
        False,
        False,
        False,
    ]
    assert not invariant_joints(load_mujoco(model_path("planar_arm"))).any()


@pytest.mark.slow
def test_the_separable_mpc_finds_the_single_qps_minimiser():
    """Seven decoupled double integrators (the Panda behind the inverse dynamics), tracking
    windows at random states: the seven QPs' plan is the one QP's, to solver tolerance."""
    model = DoubleIntegrator(7)
    rng = np.random.default_rng(3)
    Q = np.diag([1e4] * 7 + [10.0] * 7)
    x_box = np.vstack([np.tile([-0.3, 0.3], (7, 1)), np.tile([-0.8, 0.8], (7, 1))])
    u_box = np.tile([-4.0, 4.0], (7, 1))
    gamma = np.full(14, 1e-3)
    problem = MPCProblem(
        A_c=model.A,
        B_c=model.B0,
        period=0.02,
        Q=Q,
        R=np.eye(7),
        horizon=10,
        u_bounds=u_box,
        x_bounds=x_box,
        gamma=gamma,
        terminal="none",
    )
    design = design_mpc(problem)
    assert len(blocks(design)) == 7
    separable = make_mpc(design, "daqp", reference=True)
    single = LinearMPC(design, "daqp", reference=True)
    assert isinstance(separable, SeparableMPC)
    for _ in range(5):
        x0 = rng.uniform(-0.2, 0.2, 14)
        x_ref = np.tile(rng.uniform(-0.2, 0.2, 14), (11, 1))
        u_ref = np.zeros((10, 7))
        for mpc in (separable, single):
            mpc.set_reference(x_ref, u_ref)
        # the periodic step (one function for the parts) and a shorter first step (the
        # asynchronous MPC's: the parts one by one)
        for first in (None, 0.013):
            a, b = separable.solve(x0, first), single.solve(x0, first)
            np.testing.assert_allclose(a.plan, b.plan, atol=1e-6)
            np.testing.assert_allclose(a.predicted, b.predicted, atol=1e-6)
            assert a.cost == pytest.approx(b.cost, rel=1e-8)
    # joint 1 at its bound moving out at the velocity bound: its part cannot hold the box,
    # and the whole solve fails, as the single QP does
    x0 = np.zeros(14)
    x0[0], x0[7] = 0.299, 0.799
    for mpc in (separable, single):
        with pytest.raises(SolverError):
            mpc.solve(x0)


def test_the_fixed_first_step_function_is_the_general_one_bit_for_bit():
    """The periodic MPC evaluates the condensing once (first step T): the same numbers as the
    function that takes the first step as an input, on the planar arm's design."""
    stack = build(load_config("arm_tracking", ["sim.duration=0.1"]))
    mpc = stack.controller.supervisor.mpc
    rng = np.random.default_rng(5)
    for _ in range(5):
        mpc._x0[:] = rng.uniform(-0.5, 0.5, 4)
        mpc.x_ref[:] = rng.uniform(-0.5, 0.5, mpc.x_ref.size)
        mpc._warm[:] = 0.0
        mpc._set_first_step(mpc.design.period)
        mpc._evaluate()
        general = (mpc._U.copy(), mpc._states.copy(), mpc._cost.copy())
        mpc._warm[:] = 0.0
        mpc._fixed[1]()
        np.testing.assert_array_equal(mpc._U, general[0])
        np.testing.assert_array_equal(mpc._states, general[1])
        np.testing.assert_array_equal(mpc._cost, general[2])
