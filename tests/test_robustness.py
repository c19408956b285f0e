"""Failure modes found in review: each one pinned by a test of the behaviour it must have."""

import json
import os

import numpy as np
import pytest
from threadpoolctl import threadpool_limits

from mpcism_mj import config as config_mod
from mpcism_mj import run
from mpcism_mj.cli import main
from mpcism_mj.control.guarantees import residual_bound
from mpcism_mj.running.build import build
from mpcism_mj.running.loop import simulate


def test_a_stack_runs_once():
    stack = build(config_mod.load("cart_ism_mpc", ["sim.duration=0.2"]))
    simulate(stack)
    with pytest.raises(RuntimeError, match="already run"):
        simulate(stack)


@pytest.mark.slow
def test_a_run_shorter_than_the_plot_window_still_writes_its_figures(tmp_path):
    out = tmp_path / "short"
    assert (
        main(["run", "cart_ism_mpc", "--out", str(out), "--quiet", "--set", "sim.duration=0.01"])
        == 0
    )
    assert (out / "sliding.png").is_file()


@pytest.mark.parametrize("scheme_file", ["cart_ism_mpc", "cart_multirate"])
@pytest.mark.slow
def test_no_tightening_wins_over_an_explicit_gamma_in_every_scheme(scheme_file):
    overrides = ["sim.duration=0.2", "mpc.tighten=false", "mpc.gamma=0.05"]
    _, _, m = run(scheme_file, overrides)
    assert m["tightening_radii"] == [0.0, 0.0, 0.0, 0.0]
    _, _, m = run(scheme_file, ["sim.duration=0.2", "mpc.gamma=0.05"])
    np.testing.assert_allclose(m["tightening_radii"][1], 0.05)


@pytest.fixture
def one_blas_thread():
    """Small matrices: BLAS threads only cost (an expm of a 2 x 2 in 8 ms with them,
    15 us without), as in a run's build."""
    with threadpool_limits(limits=1, user_api="blas"):
        yield


@pytest.mark.usefixtures("one_blas_thread")
def test_residual_bound_covers_every_disturbance_in_a_box_of_rates(cart_nominal):
    """|w_j| <= r_j on two channels at once, any time variation: the worst effect over T is
    found by linear programmes over w held on each physics step (tests/worst_case.py), a
    method other than the bound's sum of column-norm integrals."""
    from tests.worst_case import effect_matrix, van_loan, worst_norm

    A, T, dt = cart_nominal.A, 0.2, 5e-4
    rates = np.array([1.0, 1.0])
    bound = residual_bound(A, rates, T)
    worst = worst_norm(effect_matrix(A, np.eye(2), dt, round(T / dt)), np.ones(800)).value
    effects = van_loan(A, np.eye(2), T)[1]  # int_0^T e^{A s} ds: the constant corners' effect
    corner = max(np.linalg.norm(effects @ w) for w in ([1.0, 1.0], [1.0, -1.0]))
    assert corner == pytest.approx(worst, rel=1e-6)  # the programme found a constant corner
    assert worst <= bound
    # Measured 1.365: the two channels' effects are bounded apart and added, their worst
    # directions differ. A sum looser than that is a wrong formula, not a safe one.
    assert bound <= 1.40 * worst
    for j in range(2):  # one channel: exact up to the rotation of e^{A s} e_j (measured 0.998)
        one = np.zeros(2)
        one[j] = 1.0
        column = effect_matrix(A, np.eye(2)[:, [j]], dt, round(T / dt))
        alone = worst_norm(column, np.ones(400)).value
        assert 0.99 * residual_bound(A, one, T) <= alone <= residual_bound(A, one, T)


def test_a_diverging_plant_is_reported_and_stops_before_mujocos_reset(tmp_path, capsys):
    out = tmp_path / "diverged"
    cwd = os.getcwd()
    os.chdir(tmp_path)
    try:
        rc = main([
            "run", "cart_multirate", "--out", str(out), "--quiet",
            "--set", "disturbance.kind='constant'", "--set", "disturbance.matched_amplitude=1e11",
            "--set", "ism.enabled=false", "--set", "mpc.tighten=false",
        ])  # fmt: skip
    finally:
        os.chdir(cwd)
    assert rc == 1
    assert "diverged" in capsys.readouterr().err
    metrics = json.loads((out / "metrics.json").read_text())
    assert metrics["status"].startswith("diverged before t = 0.0005 s")
    with np.load(out / "trace.npz") as trace:
        assert len(trace["t"]) == 1  # MuJoCo's reset state (x = 0) never entered the trace
    assert not (tmp_path / "MUJOCO_LOG.TXT").exists()  # MuJoCo's warning was captured


@pytest.mark.slow  # in CI (-m slow), out of the default suite for its time
def test_reproduce_with_a_sweep_that_fails_late_writes_nothing(tmp_path, capsys):
    # network.delay = 'uniform' is valid for Table 1 but not for the sweep that sets a fixed
    # 20 ms delay: the error must come before anything is on disk.
    out = tmp_path / "t1"
    rc = main([
        "reproduce", "table1", "--out", str(out), "--quiet", "--sweeps",
        "--set", "sim.duration=1.0", "--set", "network.delay='uniform'",
        "--set", "network.state_delay_max=0.001",
    ])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 2, err
    errors = [line for line in err.splitlines() if not line.startswith("warning: ")]
    assert len(errors) == 1 and errors[0].startswith("mpcism-mj: error:")
    assert list(tmp_path.iterdir()) == []


@pytest.mark.slow
def test_a_path_model_is_saved_absolute_in_the_resolved_config(tmp_path):
    from tests.conftest import CART

    controller = tmp_path / "ctrl.toml"
    model = tmp_path / "cart.xml"
    model.write_text(CART.read_text())
    controller.write_text(
        "[plant]\nmodel = 'cart.xml'\n[sim]\nduration = 0.2\n[constraints]\nx_max = [3.0, 3.0]\n"
        "[assume]\nmatched_amplitude = 1.0\nunmatched_bound = 0.02\nfrictionloss = 0.0\n"
        "damping = 0.0\n"
    )
    out = tmp_path / "run"
    assert main(["run", str(controller), "--out", str(out), "--quiet"]) == 0
    saved = (out / "config.toml").read_text()
    assert f'model = "{model}"' in saved
    again = tmp_path / "again"
    assert main(["run", str(out / "config.toml"), "--out", str(again), "--quiet"]) == 0
