"""Campaigns that survive faults and hostile input (issue 14, D1-D20): each ends with the
contract's exit code (2 bad input and nothing written, 1 a failure outside the runs with the
finished runs kept, 128 + signal when stopped) and one line on stderr, never a traceback."""

from __future__ import annotations

import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mpcism_mj.cli import main
from mpcism_mj.running import (
    campaign_plan,
    campaign_report,
)
from mpcism_mj.running.campaign_report import is_timing

SHORT = ["--set", "sim.duration=0.2"]
X0 = ["--vary", "sim.x0[0]=uniform(-2.2,-1.8)"]
FIVE = ["cart_ism_mpc", "--runs", "5", "--seed", "1", *SHORT, *X0, "--workers", "1", "--quiet"]


def errors(err: str) -> list[str]:
    """stderr lines without the design warnings printed before the runs."""
    return [line for line in err.strip().splitlines() if not line.startswith("mpcism-mj: warning:")]


def one_line(capsys, argv: list[str], code: int) -> str:
    """Run ``mpcism-mj campaign argv`` in-process; it must exit ``code`` with one line."""
    rc = main(["campaign", *argv])
    err = capsys.readouterr().err
    assert rc == code, err
    assert "Traceback" not in err and len(errors(err)) == 1, err
    return errors(err)[0]


def deterministic(folder: Path) -> pd.DataFrame:
    frame = pd.read_parquet(folder / "runs.parquet")
    return frame[[c for c in frame.columns if not is_timing(c)]]


class Sender(threading.Thread):
    """Sends ``signum`` to this process ``delay`` s after ``event`` is set; ``sent``: when
    (``time.perf_counter``)."""

    def __init__(self, event: threading.Event, signum: int, delay: float = 0.3) -> None:
        super().__init__(daemon=True)
        self.event, self.signum, self.delay = event, signum, delay
        self.sent = math.inf
        self.start()

    def run(self) -> None:
        if self.event.wait(60):
            time.sleep(self.delay)
            self.sent = time.perf_counter()
            os.kill(os.getpid(), self.signum)

    def since(self) -> float:
        """Seconds since the signal was sent (after ``join``)."""
        self.join()
        return time.perf_counter() - self.sent


def flagging(event: threading.Event, function: Callable) -> Callable:
    def wrapper(*args, **kwargs):
        event.set()
        return function(*args, **kwargs)

    return wrapper


@pytest.fixture(scope="module")
def finished(tmp_path_factory) -> Path:
    """A finished campaign of five short runs, to copy and damage."""
    out = tmp_path_factory.mktemp("faults") / "five"
    assert main(["campaign", *FIVE, "--out", str(out)]) == 0
    return out


@pytest.fixture
def copy(finished, tmp_path) -> Path:
    out = tmp_path / "copy"
    shutil.copytree(finished, out)
    return out


def resume(out: Path) -> list[str]:
    return ["campaign", *FIVE, "--out", str(out), "--resume"]


# -- D1: a plan too large is refused up front --------------------------------------------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--runs", "1000000000"], "--runs 1000000000: a campaign has at most 100000 runs"),
        (
            ["--runs", "2000", "--grid", "mpc.horizon=" + ",".join(map(str, range(3, 63)))],
            "--runs 2000 x 60 grid points = 120000 runs: a campaign has at most 100000 runs",
        ),
    ],
)
def test_a_plan_beyond_the_run_limit_is_refused_at_once(tmp_path, capsys, args, message):
    start = time.perf_counter()
    line = one_line(capsys, ["cart_ism_mpc", *args, "--out", str(tmp_path / "c")], 2)
    assert time.perf_counter() - start < 1.0  # no SeedSequence was spawned
    assert line.startswith("mpcism-mj: error: ") and message in line
    assert list(tmp_path.iterdir()) == []


def test_a_plan_larger_than_the_memory_available_is_refused(tmp_path, capsys, monkeypatch):
    monkeypatch.setattr(campaign_plan, "available_memory", lambda: 4_000_000)
    line = one_line(capsys, ["cart_ism_mpc", "--runs", "1000", "--out", str(tmp_path / "c")], 2)
    assert "--runs 1000: the plan needs about 0.008 GB at 8000 bytes a run" in line
    assert "more than the 0.004 GB of memory available" in line
    assert list(tmp_path.iterdir()) == []


# -- D4, D5: the scheduler address ---------------------------------------------------------


class Server:
    """A TCP server on loopback that is not a Dask scheduler: on each connection it sends
    ``reply`` (garbage bytes, or nothing) and then closes it or keeps it open, silent."""

    def __init__(self, reply: bytes, close: bool) -> None:
        self.sock = socket.create_server(("127.0.0.1", 0))
        self.address = f"tcp://127.0.0.1:{self.sock.getsockname()[1]}"
        self.accepted = threading.Event()
        self.connections: list[socket.socket] = []
        self.reply, self.close = reply, close
        threading.Thread(target=self._serve, daemon=True).start()

    def _serve(self) -> None:
        while True:
            try:
                conn, _ = self.sock.accept()
            except OSError:
                return
            self.accepted.set()
            if self.reply:
                conn.sendall(self.reply)
            if self.close:
                conn.close()
            else:
                self.connections.append(conn)

    def stop(self) -> None:
        self.sock.close()
        for conn in self.connections:
            conn.close()


@pytest.fixture
def server(request):
    made: list[Server] = []

    def make(reply: bytes, close: bool) -> Server:
        made.append(Server(reply, close))
        return made[-1]

    yield make
    for s in made:
        s.stop()


GARBAGE = b"HTTP/1.1 400 Bad Request\r\nContent-Length: 0\r\n\r\n" * 4


@pytest.mark.parametrize(
    ("reply", "close", "message"),
    [
        (GARBAGE, True, "not a Dask scheduler ("),
        # what other bytes do to Dask's reader depends on them: an error or a wait
        (GARBAGE, False, ("not a Dask scheduler (", "no answer from a Dask scheduler within")),
        (b"", False, "no answer from a Dask scheduler within 0.5 s"),  # D5: silent
    ],
)
def test_a_server_that_is_not_a_dask_scheduler_is_one_line(
    tmp_path, capsys, server, reply, close, message
):
    pytest.importorskip("distributed")
    address = server(reply, close).address
    argv = [
        "cart_ism_mpc",
        "--runs",
        "2",
        *SHORT,
        "--scheduler",
        address,
        "--scheduler-timeout",
        "0.5",
        "--out",
        str(tmp_path / "c"),
    ]
    start = time.perf_counter()
    line = one_line(capsys, argv, 2)
    assert time.perf_counter() - start < 5.0  # the checks, then at most the timeout
    messages = (message,) if isinstance(message, str) else message
    assert line.startswith(tuple(f"mpcism-mj: error: --scheduler {address}: {m}" for m in messages))
    assert list(tmp_path.iterdir()) == []


# -- D9: the report survives any values --------------------------------------------------------


HOSTILE = [
    [0.6, 0.5, -1e17, 0.7, 0.55],
    [-1e17, float(np.nextafter(-1e17, 0)), -1e17, -1e17, -1e17],  # "too many bins" before
    [1e308, -1e308, 1.0, 2.0, math.nan],
    [math.inf, -math.inf, math.nan, 0.5, 0.5],
    [0.5] * 5,
]


@pytest.mark.filterwarnings("error::RuntimeWarning")  # a warning would be a line on stderr
@pytest.mark.parametrize("values", HOSTILE)
def test_the_report_draws_and_lists_diverged_runs_whatever_their_values(tmp_path, values):
    frame = pd.DataFrame(
        {
            "run": range(5),
            "seed": range(5),
            "status": ["ok", "ok", "diverged at t = 1 s", "ok", "error: X"],
            "g": [1, 1, 2, 2, 2],
            "min_state_margin": values,
            "x_rms": values[::-1],
            "max_state_violation": [0.0, 0.0, 1e17, 0.0, math.nan],
        }
    )
    assert campaign_report.histograms(frame, tmp_path, "cart", ["m"]) == ["histograms.png"]
    pair = ("x_rms", "min_state_margin")
    assert campaign_report.tradeoff(frame, tmp_path, "cart", ["g"], pair, ["m"]) == "tradeoff.png"
    text = campaign_report.summary(
        frame,
        title="cart",
        command="c",
        varied=["g"],
        commands={i: f"cmd {i}" for i in range(5)},
        objective=None,
        grid_keys=["g"],
        figures=[],
        search_log=None,
    )
    assert "- run 2: diverged at t = 1 s, max_state_violation 1e+17: `cmd 2`" in text
    assert "- run 4: error: X: `cmd 4`" in text
    assert (tmp_path / "histograms.png").stat().st_size > 5000
    assert not list(tmp_path.glob(".*"))


def test_an_axis_shows_the_bulk_and_says_what_it_left_at_the_edge():
    axis = campaign_report.AxisRange.of(np.array([0.6, 0.5, -1e17, 0.7, 0.55, math.nan]))
    assert (axis.lo, axis.hi) == (0.5, 0.7) and axis.outside == 1 and axis.dropped == 1
    assert axis.note == "1 run outside [0.5, 0.7] drawn at the edge; 1 non-finite not drawn"
    assert list(axis.clip(np.array([-1e17, 0.6, math.inf]))) == [0.5, 0.6]
    tight = campaign_report.AxisRange.of(np.array([-1e17, np.nextafter(-1e17, 0)]))
    edges = np.linspace(tight.lo, tight.hi, 6)
    assert np.all(np.diff(edges) > 0) and tight.lo < -1e17 < tight.hi and tight.note == ""
    assert campaign_report.AxisRange.of(np.array([math.nan, math.inf])) is None


# -- D18: the pool dies with the campaign ------------------------------------------------------


def _stat(pid: int) -> tuple[str, int] | None:
    """(state, parent pid) of a process from /proc, None when it is gone."""
    try:
        text = Path(f"/proc/{pid}/stat").read_text()
    except OSError:
        return None
    state, parent = text[text.rindex(")") + 2 :].split()[:2]
    return state, int(parent)


def _descendants(pid: int) -> set[int]:
    stats = {int(p.name): _stat(int(p.name)) for p in Path("/proc").glob("[0-9]*")}
    parents = {child: stat[1] for child, stat in stats.items() if stat is not None}
    found, frontier = set(), {pid}
    while frontier:
        frontier = {p for p, parent in parents.items() if parent in frontier} - found
        found |= frontier
    return found


def _alive(pids: set[int]) -> set[int]:
    """The processes of ``pids`` still running (a zombie has ended)."""
    return {pid for pid in pids if (stat := _stat(pid)) is not None and stat[0] != "Z"}


WATCHER = """
import os, sys, time
from mpcism_mj.running.campaign_worker import die_with
if sys.argv[2] == "poll":
    del os.pidfd_open  # the fallback of a system without pidfd
die_with(int(sys.argv[1]))
print("watching", flush=True)
time.sleep(60)
"""


@pytest.mark.parametrize("how", ["pidfd", "poll"])
def test_a_worker_ends_itself_when_its_campaign_is_gone(how):
    pipe = subprocess.PIPE
    stand_in = subprocess.Popen([sys.executable, "-c", "input()"], stdin=pipe)  # the campaign
    watcher = subprocess.Popen(
        [sys.executable, "-c", WATCHER, str(stand_in.pid), how], stdout=pipe, text=True
    )
    try:
        assert watcher.stdout.readline() == "watching\n"
        stand_in.communicate(b"\n", timeout=30)  # it ends (and is reaped)
        assert watcher.wait(timeout=10) == 1  # os._exit(1) within WATCH_S, not after 60 s
    finally:
        for proc in (stand_in, watcher):
            proc.kill()
            proc.wait()


@pytest.mark.slow  # a subprocess campaign with its pool: several seconds
@pytest.mark.skipif(not Path("/proc/self/stat").exists(), reason="reads /proc")
def test_sigkill_of_the_campaign_leaves_no_process_behind(tmp_path):
    out = tmp_path / "c"
    command = [sys.executable, "-m", "mpcism_mj", "campaign", "cart_ism_mpc", "--runs", "40"]
    command += ["--set", "sim.duration=2.0", *X0, "--workers", "2", "--quiet", "--out", str(out)]
    proc = subprocess.Popen(command, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)
    family: set[int] = set()
    try:
        deadline = time.monotonic() + 120
        while not list(out.glob("runs/*.json")):
            assert proc.poll() is None and time.monotonic() < deadline
            time.sleep(0.05)
        family = _alive(_descendants(proc.pid))
        assert len(family) >= 3  # the fork server, two workers (and the resource tracker)
    finally:
        proc.kill()
        proc.wait(timeout=30)
    deadline = time.monotonic() + 15
    while _alive(family) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = _alive(family)
    for pid in left:  # do not leave them to the next test
        os.kill(pid, signal.SIGKILL)
    assert not left, f"still running after the campaign's SIGKILL: {sorted(left)}"
