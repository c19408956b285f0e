"""The 7-DOF arm (issue 15, docs/manipulator.md "The Panda"): models/panda.xml and its two
controller files.

The model against Franka's published kinematics (an independent forward kinematics from the
modified Denavit-Hartenberg table, with the joint zeros of the model's decision), its servos
turned into motors with Franka's torque limits, the design's grid, and the closed loop: both
files run ``ok`` within their limits (``-m slow``: a Panda build samples 729 poses of the
joint box five times), over 10 seeds too.
"""

import mujoco
import numpy as np
import pytest

from mpcism_mj import ConfigError, build, load_config, run
from mpcism_mj.plant.mjcf import load_mujoco
from mpcism_mj.resources import model_path

FILES = ("panda_tracking", "panda_multirate")
# Franka's angles are the model's plus these (docs/manipulator.md, models/panda.xml).
OFFSETS = np.array([0.0, -np.pi / 4, 0.0, -3 * np.pi / 4, 0.0, np.pi / 2, 0.0])
# Franka Emika's modified DH table (Craig): a_{i-1} [m], d_i [m], alpha_{i-1} [rad]; the
# flange is 0.107 m along the last axis.
DH = [
    (0.0, 0.333, 0.0),
    (0.0, 0.0, -np.pi / 2),
    (0.0, 0.316, np.pi / 2),
    (0.0825, 0.0, np.pi / 2),
    (-0.0825, 0.384, -np.pi / 2),
    (0.0, 0.0, np.pi / 2),
    (0.088, 0.0, np.pi / 2),
]


def _flange(q_franka: np.ndarray) -> np.ndarray:
    """The flange position [m] from the DH table (an independent forward kinematics)."""
    T = np.eye(4)
    for (a, d, alpha), theta in zip(DH, q_franka, strict=True):
        ca, sa, ct, st = np.cos(alpha), np.sin(alpha), np.cos(theta), np.sin(theta)
        T = T @ np.array(
            [
                [ct, -st, 0.0, a],
                [st * ca, ct * ca, -sa, -d * sa],
                [st * sa, ct * sa, ca, d * ca],
                [0.0, 0.0, 0.0, 1.0],
            ]
        )
    return (T @ np.array([0.0, 0.0, 0.107, 1.0]))[:3]


def test_the_model_is_frankas_kinematics_with_the_stated_joint_zeros():
    model = load_mujoco(model_path("panda"), "torque")
    data = mujoco.MjData(model)
    tip = mujoco.mj_name2id(model, mujoco.mjtObj.mjOBJ_SITE, "tip")
    rng = np.random.default_rng(0)
    for _ in range(20):
        q = rng.uniform(model.jnt_range[:, 0], model.jnt_range[:, 1])
        data.qpos[:] = q
        mujoco.mj_kinematics(model, data)
        np.testing.assert_allclose(data.site_xpos[tip], _flange(q + OFFSETS), atol=1e-12)
    # Franka's ranges, shifted by the offsets; q = 0 is the ready pose
    franka = [
        (-2.8973, 2.8973),
        (-1.7628, 1.7628),
        (-2.8973, 2.8973),
        (-3.0718, -0.0698),
        (-2.8973, 2.8973),
        (-0.0175, 3.7525),
        (-2.8973, 2.8973),
    ]
    np.testing.assert_allclose(model.jnt_range + OFFSETS[:, None], franka, atol=1e-4)
    assert np.all(model.jnt_range[:, 0] < 0) and np.all(model.jnt_range[:, 1] > 0)
    assert model.body_subtreemass[0] == pytest.approx(16.691901)  # the published masses


def test_its_servos_become_motors_with_frankas_torque_limits():
    model = load_mujoco(model_path("panda"), "torque")
    np.testing.assert_array_equal(model.actuator_ctrlrange[:, 1], [87.0] * 4 + [12.0] * 3)
    assert not model.actuator_biastype.any() and np.all(model.actuator_gainprm[:, 0] == 1.0)
    with pytest.raises(ConfigError, match=r"actuator 'actuator1' is a servo"):
        load_mujoco(model_path("panda"))


@pytest.mark.slow
@pytest.mark.parametrize("name", FILES)
def test_the_panda_tracks_within_its_limits(name):
    stack, _, m = run(name)
    assert m["status"] == "ok" and m["within_assumption"] is True
    assert m["max_state_violation"] == 0.0 and m["max_input_violation"] == 0.0
    assert m["torque_saturation_steps"] == 0 and m["mpc_fallbacks"] == 0
    assert max(m["tracking_rms_joints"]) < 1e-3  # [rad]: measured 0.4 mrad at most
    assert m["max_torque_demand_ratio"] < 0.5  # measured 0.27
    assert stack.info.nv == 7 and stack.inner is not None
    # the ISM does work: eta as measured is well above zero on every joint
    assert min(m["eta_max"]) > 0.3


@pytest.mark.slow
@pytest.mark.parametrize("seed", range(10))
@pytest.mark.parametrize("name", FILES)
def test_the_panda_holds_its_limits_over_10_seeds(name, seed):
    _, _, m = run(name, [f"sim.seed={seed}", "sim.duration=3.0"])
    assert m["status"] == "ok", (name, seed)
    assert m["max_state_violation"] == 0.0 and m["max_input_violation"] == 0.0
    assert m["torque_saturation_steps"] == 0 and m["mpc_fallbacks"] == 0


@pytest.mark.slow
def test_the_design_samples_joint_1_once():
    """Joint 1 is vertical at the base: M, g and Gamma do not depend on it, its grid axis has
    one point (3^6 = 729 poses) and the bound is the full grid's (2187) to round-off."""
    stack = build(load_config("panda_tracking", ["sim.duration=0.1"]))
    assert stack.inner.grid.shape[:-1] == (1, 3, 3, 3, 3, 3, 3)
