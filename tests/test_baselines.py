"""``compare --baselines`` (mpcism_mj.baselines): the tube row, the region column on its stated
grid, the adversarial runs and their refusals, the input statistics, the files and the CLI's
errors."""

from __future__ import annotations

import json

import numpy as np
import pytest

from mpcism_mj import baselines, compare, load_config
from mpcism_mj.cli import main
from mpcism_mj.control.mpc import LinearMPC
from mpcism_mj.control.region import state_grid
from mpcism_mj.errors import SolverError
from mpcism_mj.running.build import build

SHORT = ["sim.duration=0.3"]


@pytest.fixture(scope="module")
def cart():
    with pytest.warns(RuntimeWarning):  # the paper's cart: the ISM does not dominate
        rows, grid = compare.run_with_baselines("cart_ism_mpc", SHORT, points=7)
    return {row.label: row for row in rows}, grid


@pytest.mark.slow
def test_the_cart_gets_the_tube_row_and_every_column(cart):
    rows, grid = cart
    assert list(rows)[-1] == "tube MPC, no ISM"
    assert rows["tube MPC, no ISM"].metrics["tightening"] == "RPI set F"
    assert rows["sign ISM, T_ism"].metrics["tightening"] == "gamma"
    assert grid.shape == (49, 2)
    for row in rows.values():
        m = row.metrics
        assert 0.0 < m["region_fraction"] < 1.0  # the box's corners are never feasible
        assert set(m["adversary_violation_steps"]) == set(baselines.ADVERSARIES)
        assert len(m["peak_u"]) == len(m["rms_u"]) == 1
        assert m["rms_u"][0] <= m["peak_u"][0]


@pytest.mark.slow
def test_the_region_column_is_the_first_problem_solved_on_each_start(cart):
    rows, grid = cart
    row = rows["sign ISM, T_ism"]
    qp = LinearMPC(row.stack.controller.supervisor.mpc.design, "daqp")
    solved = 0
    for x0 in grid:
        try:
            qp.solve(x0)
            solved += 1
        except SolverError:
            pass
    assert row.metrics["region_fraction"] == pytest.approx(solved / len(grid))


@pytest.mark.slow
def test_a_refused_adversary_says_why_and_the_robust_rows_keep_their_bounds(cart):
    rows, _ = cart
    discrete = rows["discrete ISM, allocation"].metrics
    # d_hat = d_{t-1} cannot be made robust against a force that may reverse every step
    assert discrete["adversary_violation_steps"]["aligned"] == baselines.REFUSED
    assert "no robust terminal set" in discrete["adversary_refusals"]["aligned"]
    for label in ("sign ISM, T_ism", "tube MPC, no ISM"):  # within their assumption
        assert all(v == 0 for v in rows[label].metrics["adversary_violation_steps"].values())


def test_the_adversary_overrides_put_friction_files_at_their_friction_bound():
    arm = load_config("arm_tracking")
    assert arm.disturbance.kind == "friction"
    over = baselines.adversary_overrides(arm, "switching", -1)
    assert "disturbance.kind='switching'" in over and "disturbance.sign=-1" in over
    assert "disturbance.matched_amplitude=[1.0, 0.5]" in over
    assert "assume.matched_kind='switching'" in over
    cart = baselines.adversary_overrides(load_config("cart_ism_mpc"), "aligned", 1)
    assert not any("sign" in o or "matched_amplitude" in o for o in cart)  # no sign to set


def test_input_statistics_per_channel():
    u = np.array([[1.0, -4.0], [-3.0, 0.0], [1.0, 0.0], [1.0, 0.0]])
    peak, rms = baselines.input_statistics(u)
    assert peak == [3.0, 4.0]
    assert rms == pytest.approx([np.sqrt(3.0), 2.0])


@pytest.mark.slow
def test_the_nonlinear_region_leaves_the_controller_as_it_was():
    overrides = ["sim.duration=0.2", "inner_loop.kind='none'", "ism.enabled=false"]
    stack = build(load_config("arm_tracking", overrides, scheme="nmpc"))
    mpc = stack.controller.mpc
    x_ref = np.linspace(0.0, 1.0, mpc.x_ref.size)
    mpc.x_ref[:] = x_ref
    grid = state_grid(stack.x_bounds, 2)[:4]
    feasible = baselines.nonlinear_region(mpc, np.vstack([np.zeros(4), grid]))
    assert feasible[0]  # the origin, at rest: the reference itself
    np.testing.assert_array_equal(mpc.x_ref, x_ref)
    assert mpc.shifted_guess(np.zeros(4)) is None  # the warm start is cleared


@pytest.mark.slow
def test_compare_baselines_writes_both_tables_and_the_grid(tmp_path, capsys):
    out = tmp_path / "cmp"
    args = ["compare", "cart_ism_mpc", "--baselines", "--grid-points", "3", "--out", str(out)]
    assert main([*args, "--set", "sim.duration=0.2"]) == 0
    printed = capsys.readouterr().out
    assert "| tube MPC, no ISM | RPI set F |" in printed
    text = (out / "comparison.md").read_text()
    assert "mpcism-mj compare cart_ism_mpc --baselines --grid-points 3" in text
    assert "3 x 3 = 9 starts evenly spaced over slide position in [-3, 3] m" in text
    assert "## Baselines" in text and "## All columns" in text
    data = json.loads((out / "comparison.json").read_text())
    assert len(data["region_grid"]) == 9
    assert data["variants"]["tube MPC, no ISM"]["tightening"] == "RPI set F"


@pytest.mark.parametrize(
    "extra, message",
    [
        (["--grid-points", "5"], "--grid-points: only with --baselines"),
        (["--baselines", "--grid-points", "1"], "--grid-points must be in [2, 101]"),
    ],
)
def test_bad_baseline_options_are_one_line_exit_2(tmp_path, capsys, extra, message):
    out = tmp_path / "cmp"
    assert main(["compare", "cart_ism_mpc", "--out", str(out), *extra]) == 2
    err = capsys.readouterr().err
    assert message in err and len(err.strip().splitlines()) == 1
    assert not out.exists()
