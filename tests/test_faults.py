"""Runs that survive faults and hostile input (issue 10): each ends with one line and the
contract's exit code (2 bad input, 1 internal failure), nothing half-written, no traceback."""

import json
import os
import re
import signal
import subprocess
import sys
import threading
import time

import pytest

from mpcism_mj.cli import main
from tests.conftest import CART


def _one_line_exit_2(capsys, argv, message, tmp_path):
    rc = main(argv)
    err = capsys.readouterr().err
    assert rc == 2, err
    assert message in err
    assert err.count("\n") == 1 and "Traceback" not in err


def test_a_diverged_row_makes_reproduce_fail_and_say_which(tmp_path, capsys):
    out = tmp_path / "t1"
    rc = main(["reproduce", "table1", "--out", str(out), "--quiet",
               "--set", "disturbance.matched_amplitude=1e12", "--set", "ism.enabled=false",
               "--set", "mpc.tighten=false", "--set", "sim.duration=0.5"])  # fmt: skip
    err = capsys.readouterr().err
    assert rc == 1
    assert "runs not ok" in err and "trigger on: diverged" in err and "trigger off: diverged" in err
    assert (out / "table1.json").is_file()  # written for the post-mortem


def test_a_state_flagged_at_t0_stops_the_run_at_once(tmp_path, capsys):
    out = tmp_path / "r"
    rc = main(["run", "cart_ism_mpc", "--out", str(out), "--quiet", "--set", "sim.x0=[1e11, 0.0]",
               "--set", "sim.duration=1", "--set", "sim.allow_infeasible_x0=true"])  # fmt: skip
    assert rc == 1
    m = json.loads((out / "metrics.json").read_text())
    assert m["status"].startswith("diverged before t = 0.0005 s: MuJoCo:")
    assert m["samples"] == 1  # only x(0) itself: MuJoCo's reset state never entered the trace


@pytest.mark.parametrize("kind", ["proc", "under_file", "too_long"])
def test_an_unusable_out_is_refused_before_the_run(tmp_path, capsys, kind):
    (tmp_path / "file").write_text("x")
    out = {
        "proc": "/proc/mpcism-x",
        "under_file": str(tmp_path / "file" / "run"),
        "too_long": str(tmp_path / ("a" * 300)),
    }[kind]
    start = time.perf_counter()
    _one_line_exit_2(capsys, ["run", "cart_ism_mpc", "--out", out, "--quiet"], "--out", tmp_path)
    assert time.perf_counter() - start < 5.0  # refused before a 10 s run was simulated
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


@pytest.mark.parametrize("duration", ["1e9", "1e5"])
def test_a_run_that_cannot_fit_in_memory_is_refused(tmp_path, capsys, duration):
    _one_line_exit_2(capsys, ["run", "cart_ism_mpc", "--out", str(tmp_path / "r"), "--quiet",
                              "--set", f"sim.duration={duration}"],
                     "more than the", tmp_path)  # fmt: skip
    assert list(tmp_path.iterdir()) == []


def _wait_for_run(proc, seconds=120.0) -> list[str]:
    """Wait until the child is in its simulation loop: its progress bar (``--progress``)
    shows on stderr after one second of the loop. Returns the stderr read so far."""
    seen: list[str] = []

    def read():
        while True:
            chunk = proc.stderr.read(1)
            if not chunk:
                return
            seen.append(chunk)

    reader = threading.Thread(target=read, daemon=True)
    reader.start()
    deadline = time.monotonic() + seconds
    while "%|" not in "".join(seen) and time.monotonic() < deadline:
        assert proc.poll() is None, "".join(seen)
        time.sleep(0.05)
    assert "%|" in "".join(seen), "the run never reached its loop"
    return seen


@pytest.mark.parametrize(
    "sig",
    [signal.SIGTERM, pytest.param(signal.SIGHUP, marks=pytest.mark.slow),
     pytest.param(signal.SIGINT, marks=pytest.mark.slow)],
)  # fmt: skip
@pytest.mark.slow
def test_a_signal_leaves_nothing_half_written_and_one_line(tmp_path, sig):
    proc = subprocess.Popen(
        [sys.executable, "-m", "mpcism_mj", "run", "cart_ism_mpc", "--out", str(tmp_path / "r"),
         "--progress", "--set", "sim.duration=600"],
        cwd=tmp_path, stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True,
    )  # fmt: skip
    seen = _wait_for_run(proc)
    proc.send_signal(sig)
    proc.wait(timeout=60)
    time.sleep(0.2)  # the reader thread takes the last bytes
    err = "".join(seen)
    assert proc.returncode in (128 + sig, 130)
    without_bar = re.sub(r"[ \t]*\d+%\|[^\]]*\]", "", err.replace("\r", "\n"))
    lines = [
        line for line in without_bar.splitlines()
        if line.strip() and not line.startswith("warning: ")
    ]  # fmt: skip  # the run's own warnings and the progress bar aside
    assert "Traceback" not in err and len(lines) == 1, err
    assert lines[0].startswith("mpcism-mj: ")
    assert list(tmp_path.iterdir()) == []  # no run folder, no .partial folder


@pytest.mark.parametrize(
    ("setup", "message"),
    [
        ("non_utf8", "not UTF-8 text"),
        ("timestep0", "option timestep must be > 0, got 0"),
        ("timestep_negative", "option timestep must be > 0, got -0.001"),
        ("ball", "is a free or ball joint"),
        ("free", "is a free or ball joint"),
        ("gear0", "has zero gain"),
    ],
)
def test_hostile_files_are_one_line_exit_2(tmp_path, capsys, setup, message):
    xml = CART.read_text()
    model = tmp_path / "m.xml"
    edits = {
        "timestep0": ('timestep="0.0005"', 'timestep="0"'),
        "timestep_negative": ('timestep="0.0005"', 'timestep="-0.001"'),
        "ball": ('type="slide" axis="1 0 0"', 'type="ball"'),
        "free": (
            '<joint name="slide" type="slide" axis="1 0 0"',
            '<joint name="slide" type="free"',
        ),
        "gear0": ('gear="1"', 'gear="0"'),
    }
    if setup == "non_utf8":
        config = tmp_path / "c.toml"
        config.write_bytes(b"\xff\xfe[sim]\nduration = 1.0\n")
        argv = ["run", str(config)]
    else:
        old, new = edits[setup]
        model.write_text(xml.replace(old, new))
        if setup == "free":
            model.write_text(model.read_text().replace('stiffness="0.33" springref="0"', ""))
        argv = ["run", "cart_ism_mpc", "--set", f"plant.model='{model}'"]
    out = tmp_path / "out"
    _one_line_exit_2(capsys, [*argv, "--out", str(out), "--quiet"], message, tmp_path)
    assert not out.exists()


@pytest.mark.slow
def test_an_empty_r_is_the_identity_not_a_traceback(tmp_path):
    out = tmp_path / "r"
    assert main(["run", "cart_ism_mpc", "--out", str(out), "--quiet", "--set", "mpc.R=[]",
                 "--set", "sim.duration=0.4"]) == 0  # fmt: skip
    assert json.loads((out / "metrics.json").read_text())["status"] == "ok"


@pytest.mark.slow
def test_out_dot_in_an_empty_folder_fills_it_and_keeps_it(tmp_path):
    folder = tmp_path / "here"
    folder.mkdir()
    inode = folder.stat().st_ino
    cwd = os.getcwd()
    os.chdir(folder)
    try:
        assert (
            main(["run", "cart_ism_mpc", "--out", ".", "--quiet", "--set", "sim.duration=0.2"]) == 0
        )
    finally:
        os.chdir(cwd)
    assert folder.stat().st_ino == inode  # the same folder, not a replacement
    assert (folder / "metrics.json").is_file()
    assert not [p for p in folder.iterdir() if p.name.startswith(".")]


@pytest.mark.slow
def test_default_run_folders_are_unique_for_concurrent_runs(tmp_path):
    command = [sys.executable, "-m", "mpcism_mj", "run", "cart_ism_mpc", "--quiet",
               "--set", "sim.duration=0.4"]  # fmt: skip
    procs = [subprocess.Popen(command, cwd=tmp_path, stdout=subprocess.PIPE,
                              stderr=subprocess.PIPE) for _ in range(2)]  # fmt: skip
    codes = [p.wait(timeout=120) for p in procs]
    assert codes == [0, 0]
    folders = sorted((tmp_path / "runs").iterdir())
    assert len(folders) == 2 and all((f / "metrics.json").is_file() for f in folders)


def test_messages_blame_the_right_thing(tmp_path, capsys):
    _one_line_exit_2(capsys, ["run", "cart_event_triggered", "--out", str(tmp_path / "r"),
                              "--quiet", "--set", "network.state_delay_max=0.01"],
                     "network.state_delay_max applies to network.delay = 'uniform' only",
                     tmp_path)  # fmt: skip
