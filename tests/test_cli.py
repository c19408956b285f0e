"""The CLI contract: run folder contents, and every documented bad input -> one line, exit 2,
nothing written."""

import importlib.metadata
import json
import subprocess
import sys
import tomllib

import numpy as np
import pytest

from mpcism_mj.cli import main

METRIC_KEYS = {
    "x_rms", "sigma_rms", "n_up", "n_mpc_solves", "mpc_fallbacks", "max_state_violation",
    "max_input_violation", "mpc_solve_us", "wall_s", "sim_s", "rtf",
}  # fmt: skip
TRACE_KEYS = {"t", "x", "x_nom", "u", "u_mpc", "u_ism", "sigma", "update"}


@pytest.mark.slow
def test_run_writes_the_run_folder(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", "cart_ism_mpc", "--out", str(out), "--set", "sim.duration=1.0"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert (
        f"run folder: {out}" in printed
        and "x_rms" in printed
        and "n_mpc_solves" in printed
        and "mpc_solve_us" in printed
    )
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= METRIC_KEYS
    assert set(metrics["mpc_solve_us"]) == {"median", "p99", "max"}
    assert metrics["n_up"] == 6  # t = 0, 0.2, ..., 1.0
    resolved = tomllib.loads((out / "config.toml").read_text())
    assert resolved["sim"]["duration"] == 1.0  # the override is in the resolved config
    with np.load(out / "trace.npz") as trace:
        assert set(trace.files) >= TRACE_KEYS
        assert trace["x"].shape == (2001, 2)
    for figure in ("states.png", "input.png", "updates.png", "sliding.png"):
        assert (out / figure).stat().st_size > 10_000


@pytest.mark.slow
def test_quiet_prints_nothing_and_figures_take_the_formats_asked(tmp_path, capsys):
    out = tmp_path / "run"
    argv = ["run", "cart_ism_mpc", "--out", str(out), "--quiet", "--set", "sim.duration=0.2"]
    assert main([*argv, "--figures", "pdf,svg"]) == 0
    printed = capsys.readouterr()
    assert printed.out == "" and printed.err == ""  # a run that succeeds says nothing at all
    # ... and what it did not say is in the folder: the paper cart's deficit warning
    said = json.loads((out / "metrics.json").read_text())["warnings"]
    assert len(said) == 1 and "the ISM does not dominate" in said[0]
    figures = sorted(p.name for p in out.iterdir() if p.suffix in (".png", ".pdf", ".svg"))
    names = ("input", "sliding", "states", "updates")
    assert figures == sorted(f"{n}.{ext}" for n in names for ext in ("pdf", "svg"))
    assert (out / "states.pdf").read_bytes().startswith(b"%PDF")
    assert b"<svg" in (out / "states.svg").read_bytes()[:2000]
    bare = tmp_path / "bare"
    assert main([*argv[:3], str(bare), *argv[4:], "--figures", "none"]) == 0
    data = {"config.toml", "metrics.json", "trace.npz", "trace.json", "trace.parquet"}
    assert {p.name for p in bare.iterdir()} == data
    low, high = tmp_path / "low", tmp_path / "high"
    assert main([*argv[:3], str(low), *argv[4:], "--dpi", "40"]) == 0
    assert main([*argv[:3], str(high), *argv[4:], "--dpi", "200"]) == 0
    assert (high / "states.png").stat().st_size > 2 * (low / "states.png").stat().st_size


def test_the_api_refuses_what_the_cli_refuses(tmp_path):
    from mpcism_mj import run
    from mpcism_mj.errors import ConfigError
    from mpcism_mj.running import results

    stack, result, metrics = run("cart_ism_mpc", ["sim.duration=0.2"])
    for kw, message in ((dict(figures=("jpg",)), "'jpg' is not one of"), (dict(dpi=0), "dpi")):
        with pytest.raises(ConfigError, match=message):
            results.write(stack, result, metrics, tmp_path / "r", **kw)
        assert not (tmp_path / "r").exists()


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--figures", "jpg"], "--figures: 'jpg' is not one of"),
        (["--figures", "png,none"], "--figures"),
        (["--dpi", "0"], "--dpi must be in (0, 1200]"),
        (["--dpi", "nan"], "--dpi must be in (0, 1200]"),
    ],
)
def test_bad_figure_options_are_one_line_exit_2(tmp_path, capsys, args, message):
    out = tmp_path / "run"
    assert main(["run", "cart_ism_mpc", "--out", str(out), *args]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and message in err, err
    assert not out.exists()


BROKEN_MJCF = "<mujoco><worldbody><body><joint type='slide'/></body></worldbody"


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--set", "mpc.foo=1"], "unknown key 'mpc.foo'"),
        (["--set", "bogus.x=1"], "unknown key 'bogus'"),
        (["--set", "sim.duration='ten'"], "sim.duration must be a number, got 'ten'"),
        (["--set", "sim.seed=1.5"], "sim.seed must be an integer"),
        (["--set", "ism.enabled=1"], "ism.enabled must be true or false"),
        (["--set", "rates.mpc_period=-0.2"], "rates.mpc_period must be > 0"),
        (["--set", "rates.ism_period=-0.001"], "rates.ism_period must be >= 0"),
        (["--set", "ism.Umax=-1"], "ism.Umax must be > 0"),
        (["--set", "ism.Umax=2.0"], "ism.Umax must be < constraints.u_max"),
        (["--set", "ism.Umax=3.0"], "ism.Umax must be < constraints.u_max"),
        (
            ["--set", "rates.mpc_period=0.2003"],
            "rates.mpc_period = 0.2003 s must be a whole multiple",
        ),
        (
            ["--set", "rates.ism_period=0.0007"],
            "rates.ism_period = 0.0007 s must be a whole multiple",
        ),
        (["--set", "sim.duration=10.0001"], "sim.duration = 10.0001 s must be a whole multiple"),
        (["--set", "plant.model='missing.xml'"], "MJCF model file not found: missing.xml"),
        (["--set", "plant.model='no_such_model'"], "no MJCF model named 'no_such_model'"),
        (["--set", "ism.G=[1.0, 0.0]"], "ism.G: G B = 0 is not invertible"),
        (["--set", "sim.x0=[1.0]"], "sim.x0 must have 2 entries"),
        (["--set", "ism.variant='chatter'"], "ism.variant must be one of"),
        (["--set", "mpc.Q=[[1.0, 0.0], [0.0, -1.0]]"], "mpc.Q must be symmetric positive"),
        (["--set", "nokey"], "--set expects KEY=VALUE"),
        (["--set", "sim.duration=inf"], "sim.duration must be a finite number"),
        (["--set", "sim.x0=[nan, 0.0]"], "sim.x0[0] must be a finite number"),
        (["--set", "disturbance.unmatched_bound=inf"], "disturbance.unmatched_bound must be a"),
        (["--set", "allocation.table=[[0.0, 0.5]]"], "applies to scheme 'multirate' only"),
        (["--set", "trigger.eps1=0.4"], "applies to scheme 'event_triggered' only"),
    ],
)
def test_bad_override_is_one_line_exit_2_nothing_written(tmp_path, capsys, args, message):
    out = tmp_path / "run"
    rc = main(["run", "cart_ism_mpc", "--out", str(out), "--quiet", *args])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()
    assert list(tmp_path.iterdir()) == []


def _controller_with(tmp_path, text: str):
    path = tmp_path / "ctrl.toml"
    path.write_text(text)
    return path


@pytest.mark.parametrize(
    ("text", "message"),
    [
        ("[sim\nduration = 1", "malformed TOML"),
        ("[sim]\nduration = 1.0\ncolour = 'red'\n", "unknown key 'sim.colour'"),
        ("[plant]\nmodel = 'broken.xml'\n", "broken.xml: broken MJCF"),
    ],
)
def test_bad_controller_file_is_one_line_exit_2(tmp_path, capsys, text, message):
    (tmp_path / "broken.xml").write_text(BROKEN_MJCF)
    config = _controller_with(tmp_path, text)
    out = tmp_path / "run"
    rc = main(["run", str(config), "--out", str(out), "--quiet"])
    err = capsys.readouterr().err
    assert rc == 2
    assert message in err
    assert err.count("\n") == 1
    assert not out.exists()


def test_missing_controller_file_and_name(tmp_path, capsys):
    assert main(["run", str(tmp_path / "nope.toml"), "--quiet"]) == 2
    assert "controller file not found" in capsys.readouterr().err
    assert main(["run", "no_such_controller", "--quiet"]) == 2
    assert "Available names: [" in capsys.readouterr().err
    assert not (tmp_path / "runs").exists()


def test_non_empty_out_folder_is_refused(tmp_path, capsys):
    (tmp_path / "keep.txt").write_text("mine")
    assert main(["run", "cart_ism_mpc", "--out", str(tmp_path), "--quiet"]) == 2
    assert "exists and is not an empty folder" in capsys.readouterr().err
    assert [p.name for p in tmp_path.iterdir()] == ["keep.txt"]


@pytest.mark.slow  # in CI (-m slow), out of the default suite for its time
def test_console_script_exit_status_and_no_traceback(tmp_path):
    out = tmp_path / "run"
    proc = subprocess.run(
        [sys.executable, "-m", "mpcism_mj", "run", "cart_ism_mpc", "--out", str(out),
         "--set", "rates.mpc_period=0.3001"],
        capture_output=True, text=True, check=False,
    )  # fmt: skip
    assert proc.returncode == 2
    assert proc.stderr.strip().startswith("mpcism-mj: error: rates.mpc_period")
    assert "Traceback" not in proc.stderr
    assert not out.exists()
    bad_cli = subprocess.run(
        [sys.executable, "-m", "mpcism_mj", "fly"], capture_output=True, text=True, check=False
    )
    assert bad_cli.returncode == 2


@pytest.mark.slow
def test_multirate_run_folder_has_the_residual_monitor(tmp_path, capsys):
    out = tmp_path / "run"
    rc = main(["run", "cart_multirate", "--out", str(out), "--set", "sim.duration=1.0"])
    assert rc == 0
    printed = capsys.readouterr().out
    assert "residual_worst_ratio" in printed and "mpc_residual_periods_above" in printed
    metrics = json.loads((out / "metrics.json").read_text())
    assert set(metrics) >= METRIC_KEYS | {"residual_bound", "residual_steps_above",
                                          "allocation_levels", "u_tv_per_s"}  # fmt: skip
    with np.load(out / "trace.npz") as trace:
        assert set(trace.files) >= TRACE_KEYS | {"residual", "residual_bound", "u_ism_bound"}
    assert (out / "sliding.png").stat().st_size > 10_000


@pytest.mark.slow
def test_compare_writes_table_json_and_figure(tmp_path, capsys):
    out = tmp_path / "cmp"
    rc = main(["compare", "cart_multirate", "--out", str(out), "--set", "sim.duration=1.0"])
    assert rc == 0
    printed = capsys.readouterr().out
    for label in ("no ISM", "sign ISM, T_ism", "discrete ISM, allocation"):
        assert f"| {label} |" in printed
    data = json.loads((out / "comparison.json").read_text())
    variants = data["variants"]
    assert (
        variants["sign ISM, T_ism"]["u_tv_per_s"]
        > 10 * variants["discrete ISM, allocation"]["u_tv_per_s"]
    )
    assert data["provenance"]["versions"]["mujoco"] == importlib.metadata.version("mujoco")
    hashes = {v["config_hash"] for v in variants.values()}
    assert len(hashes) == len(variants)  # each variant ran its own configuration
    assert (
        "mpcism-mj compare cart_multirate --set sim.duration=1.0"
        in (out / "comparison.md").read_text()
    )
    assert (out / "comparison.png").stat().st_size > 20_000


def test_compare_bad_override_is_exit_2_nothing_written(tmp_path, capsys):
    out = tmp_path / "cmp"
    assert (
        main(["compare", "cart_multirate", "--out", str(out), "--set", "rates.ism_period=0.03"])
        == 2
    )
    assert "rates.mpc_period = 0.2 s must be a whole multiple" in capsys.readouterr().err
    assert not out.exists()
