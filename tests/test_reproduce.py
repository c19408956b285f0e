"""``mpcism-mj reproduce table1`` and the event-triggered stack's bad input (exit 2)."""

import json

import pytest

from mpcism_mj.cli import main
from mpcism_mj.reproduce import PAPER, min_x_rms


@pytest.mark.slow  # in CI (-m slow), out of the default suite for its time
def test_reproduce_table1_writes_both_runs_the_table_and_the_figures(tmp_path, capsys):
    out = tmp_path / "t1"
    assert main(["reproduce", "table1", "--out", str(out), "--quiet"]) == 0
    said = capsys.readouterr()
    assert said.out == "" and said.err == ""  # --quiet: nothing on success
    printed = (out / "table1.md").read_text()
    assert "| on | 8 |" in printed and "| off | 51 | 51 |" in printed
    table = json.loads((out / "table1.json").read_text())
    assert table["paper"] == PAPER
    on, off = table["this"]["on"], table["this"]["off"]
    assert off["n_up"] == 51 and on["n_up"] < 51
    for row in ("trigger_on", "trigger_off"):
        metrics = json.loads((out / row / "metrics.json").read_text())
        assert metrics["n_up"] == table["this"][row.split("_")[1]]["n_up"]
        for figure in ("states.png", "input.png", "updates.png", "sliding.png"):
            assert (out / row / figure).stat().st_size > 10_000


@pytest.mark.slow
def test_no_input_can_beat_the_x_rms_lower_bound(cart_nominal):
    # int (x1^2 + x1'^2) dt >= x1(0)^2 for x1' = x2: the bound sits near sqrt(2.2^2 / 10).
    bound = min_x_rms(cart_nominal.A, cart_nominal.B0, [-2.2, 1.7], 2.0, 10.0, 0.01)
    assert 0.68 < bound < (2.2**2 / 10) ** 0.5


@pytest.mark.parametrize(
    ("override", "message"),
    [
        ("trigger.eps2=0.5", "trigger.eps2 must be < trigger.eps1 (0.5), got 0.5"),
        ("trigger.eps2=0.7", "trigger.eps2 must be < trigger.eps1 (0.5), got 0.7"),
        ("trigger.eps1=1.0", "trigger.eps1 must be in (0, 1), got 1.0"),
        ("trigger.eps2=0.0", "trigger.eps2 must be in (0, 1), got 0.0"),
        ("trigger.eps1=-0.5", "trigger.eps1 must be in (0, 1), got -0.5"),
        ("trigger.check_period=0.0007", "trigger.check_period = 0.0007 s must be a whole multiple"),
        ("trigger.check_period=-0.001", "trigger.check_period must be >= 0"),
        ("trigger.nominal_input='ism'", "trigger.nominal_input must be one of ['total', 'mpc']"),
        ("network.state_loss=1.5", "network.state_loss must be in [0, 1], got 1.5"),
        ("network.plan_loss=-0.1", "network.plan_loss must be in [0, 1], got -0.1"),
        ("network.state_delay=-0.01", "network.state_delay must be >= 0, got -0.01"),
        ("network.plan_delay_max=-1", "network.plan_delay_max must be >= 0"),
        ("network.plan_delay=0.0003", "network.plan_delay = 0.0003 s must be a whole multiple"),
        ("network.delay='gauss'", "network.delay must be one of ['fixed', 'uniform']"),
        ("network.jitter=1", "unknown key 'network.jitter'"),
    ],
)
@pytest.mark.parametrize("command", ["run", "reproduce"])
def test_bad_trigger_or_network_input_is_one_line_exit_2(tmp_path, capsys, command, override,
                                                        message):  # fmt: skip
    out = tmp_path / "out"
    head = ["run", "cart_event_triggered"] if command == "run" else ["reproduce", "table1"]
    rc = main([*head, "--out", str(out), "--quiet", "--set", override])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert list(tmp_path.iterdir()) == []


def test_uniform_delay_bounds_must_be_ordered(tmp_path, capsys):
    uniform = ["--set", "network.delay='uniform'", "--set", "network.state_delay=0.01"]
    rc = main(["run", "cart_event_triggered", "--out", str(tmp_path / "o"), "--quiet", *uniform])
    assert rc == 2
    err = capsys.readouterr().err
    assert "network.state_delay_max must be >= network.state_delay (0.01)" in err
    assert list(tmp_path.iterdir()) == []


def test_reproduce_refuses_a_non_empty_out_folder(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("mine")
    assert main(["reproduce", "table1", "--out", str(tmp_path), "--quiet"]) == 2
    assert "exists and is not an empty folder" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


def test_trigger_and_network_keys_are_refused_for_the_periodic_scheme(tmp_path, capsys):
    out = tmp_path / "o"
    lossy = ["--set", "network.plan_loss=0.2"]
    rc = main(["run", "cart_ism_mpc", "--out", str(out), "--quiet", *lossy])
    assert rc == 2
    err = capsys.readouterr().err
    assert "network.plan_loss applies to scheme 'event_triggered' only, not 'ism_mpc'" in err
    assert not out.exists()
