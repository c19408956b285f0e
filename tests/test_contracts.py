"""The declared contracts between the controller and the run (issue 16, item 5).

``Controller.mpc_design()`` and ``Controller.run_metrics(trace)`` are what the metrics ask
(no ``getattr`` into a controller, no ``isinstance`` of the inner loop); a user's controller
can report its own metrics through ``run_metrics``. The version has a low home
(``mpcism_mj._version``): the package's lower layers do not import its top.
"""

from __future__ import annotations

import ast
import tomllib
from pathlib import Path

import numpy as np
import pytest

import mpcism_mj
from mpcism_mj import SimpleController, build, load_config, run
from mpcism_mj._version import __version__
from mpcism_mj.control.base import Controller
from mpcism_mj.control.parts import Parts
from mpcism_mj.schemes import common

ROOT = Path(__file__).resolve().parents[1]


class Hold(SimpleController):
    """u = -x_1 - x_2 (a PD on the cart), and one metric of its own."""

    def __init__(self) -> None:
        super().__init__(1)

    def law(self, t: float, x: np.ndarray) -> np.ndarray:
        return np.array([-x[0] - x[1]])

    def run_metrics(self, trace: dict[str, np.ndarray]) -> dict:
        return {"hold_peak_u": float(np.abs(trace["u"]).max())}


def test_a_controller_without_an_mpc_declares_none_and_no_metrics_of_its_own():
    law = Hold()
    assert Controller.mpc_design(law) is None
    assert Controller.run_metrics(law, {}) == {}
    stack = build("cart_ism_mpc", controller=law)
    assert stack.design is None


def test_a_users_run_metrics_reach_the_metrics_after_the_run():
    _, result, metrics = run("cart_ism_mpc", ["sim.duration=0.05"], controller=Hold())
    assert metrics["hold_peak_u"] == float(np.abs(result.trace["u"]).max())
    assert "K" not in metrics  # no MPC design to report


def test_the_stack_design_is_the_controllers_mpc_design():
    stack = build(load_config("cart_ism_mpc", ["sim.duration=0.05"]))
    design = stack.controller.mpc_design()
    assert design is stack.controller.supervisor.mpc.design
    assert stack.design is design


@pytest.mark.slow
def test_the_inner_loop_passes_the_schemes_design_and_adds_the_joint_metrics():
    stack, result, metrics = run("arm_tracking", ["sim.duration=0.1"])
    loop = stack.controller
    assert loop.mpc_design() is loop.inner.mpc_design() is stack.design
    own = loop.run_metrics(result.trace)
    assert set(own) >= {"tracking_rms_joints", "peak_torque", "eta_max"}
    assert all(metrics[key] == value for key, value in own.items())


def test_parts_moved_to_control_and_is_still_importable_from_schemes_common():
    assert common.Parts is Parts


def test_the_version_has_one_home_read_by_the_package():
    project = tomllib.loads((ROOT / "pyproject.toml").read_text())["project"]
    assert mpcism_mj.__version__ == __version__ == project["version"]


def test_no_module_below_the_top_imports_the_package_itself():
    """``import mpcism_mj`` or ``from mpcism_mj import __version__`` below the top layer would
    close a cycle through the package's ``__init__`` (and api)."""
    top = {"__init__", "__main__", "cli", "api", "compare", "reproduce", "realism"}
    offenders = []
    for path in (ROOT / "mpcism_mj").rglob("*.py"):
        if path.relative_to(ROOT / "mpcism_mj").parts[0].removesuffix(".py") in top:
            continue
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.Import) and any(a.name == "mpcism_mj" for a in node.names):
                offenders.append(str(path))
            private = isinstance(node, ast.ImportFrom) and node.module == "mpcism_mj"
            if private and any(a.name.startswith("_") for a in node.names):
                offenders.append(str(path))
    assert offenders == []
