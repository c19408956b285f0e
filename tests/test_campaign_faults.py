"""Campaigns that survive faults and hostile input (issue 14, D1-D20): each ends with the
contract's exit code (2 bad input and nothing written, 1 a failure outside the runs with the
finished runs kept, 128 + signal when stopped) and one line on stderr, never a traceback."""

from __future__ import annotations

import contextlib
import errno
import json
import math
import os
import shutil
import signal
import socket
import subprocess
import sys
import threading
import time
import types
from collections.abc import Callable
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

from mpcism_mj.campaign import cli as campaign
from mpcism_mj.campaign import figures as campaign_figures
from mpcism_mj.campaign import plan as campaign_plan
from mpcism_mj.campaign import preflight as campaign_preflight
from mpcism_mj.campaign import report as campaign_report
from mpcism_mj.campaign import worker as campaign_worker
from mpcism_mj.campaign.report import is_timing
from mpcism_mj.cli import main
from mpcism_mj.resources import controller_path, model_path
from mpcism_mj.running import provenance, results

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


# -- D2: a signal while planning, checking or building stops at once ---------------------------


def test_a_stop_signal_whose_exception_python_ignored_still_stops_the_next_run_of_the_plan(
    tmp_path, capsys, monkeypatch
):
    """A handler's ``Interrupted`` raised while Python runs a weakref callback is printed as
    "Exception ignored" and lost (the flake of the test below, once in a few CI runs: 31 s
    instead of < 1 s). ``stop.check`` in the per-run loops of planning and checking still
    stops the campaign: here the raise is swallowed on purpose, as such a callback does."""
    from mpcism_mj.campaign import stop

    stopper = stop.Stopper()
    with stopper, pytest.raises(stop.Interrupted), stopper.immediate():
        # the handler raises; the exception is dropped, as Python does in a weakref callback
        with contextlib.suppress(stop.Interrupted):
            signal.raise_signal(signal.SIGTERM)
        stop.check()  # the next run of the loop
    stop.check()  # outside the block nothing is raised again
    # Python's report of the dropped exception ("Exception ignored" and a traceback) is
    # left out for a stop signal's, kept for any other
    reported: list = []
    monkeypatch.setattr(sys, "unraisablehook", reported.append)
    with stop.Stopper():
        for exc in (stop.Interrupted(15), ValueError("another")):
            sys.unraisablehook(types.SimpleNamespace(exc_value=exc))
    assert [type(r.exc_value) for r in reported] == [ValueError]
    assert sys.unraisablehook == reported.append  # put back
    swallowed = {"done": False}
    original = campaign_plan.PlannedRun

    def planned(*args, **kwargs):  # the first run's signal, lost as in a weakref callback
        if not swallowed["done"]:
            swallowed["done"] = True
            with contextlib.suppress(stop.Interrupted):
                signal.raise_signal(signal.SIGTERM)
        return original(*args, **kwargs)

    monkeypatch.setattr(campaign_plan, "PlannedRun", planned)
    start = time.perf_counter()
    line = one_line(
        capsys, ["cart_ism_mpc", "--runs", "20000", *X0, "--out", str(tmp_path / "c")], 143
    )
    assert time.perf_counter() - start < 5.0  # not the whole plan and its checks (about 30 s)
    assert (
        line == "mpcism-mj: campaign stopped by SIGTERM before its first run; nothing was written"
    )
    assert list(tmp_path.iterdir()) == []


@pytest.mark.parametrize(
    ("stage", "sig"),
    [
        ("planning", signal.SIGTERM),
        ("validation", signal.SIGINT),
        ("build", signal.SIGTERM),
        pytest.param("validation", signal.SIGHUP, marks=pytest.mark.slow),
    ],
)
@pytest.mark.slow
def test_a_signal_before_the_first_run_stops_at_once(tmp_path, capsys, monkeypatch, stage, sig):
    from mpcism_mj.running import build

    started = threading.Event()
    if stage == "planning":
        monkeypatch.setattr(
            campaign_preflight, "make_plan", flagging(started, campaign_preflight.make_plan)
        )
    elif stage == "validation":
        monkeypatch.setattr(
            campaign_preflight, "resolve", flagging(started, campaign_preflight.resolve)
        )
    else:  # a build that takes long (a CasADi code generation, say)
        monkeypatch.setattr(build, "build", flagging(started, lambda cfg: time.sleep(30)))
    sender = Sender(started, sig, delay=0.1)
    # planning 20000 runs takes about 2 s, checking 3000 about 6 s
    runs = {"planning": "20000", "validation": "3000", "build": "2"}[stage]
    argv = ["cart_ism_mpc", "--runs", runs, *X0, "--out", str(tmp_path / "c")]
    line = one_line(capsys, argv, 128 + sig)
    assert sender.since() < 1.0
    name = signal.Signals(sig).name
    assert line == f"mpcism-mj: campaign stopped by {name} before its first run; " + (
        "nothing was written"
    )
    assert list(tmp_path.iterdir()) == []


# -- D3, D4, D5: the scheduler address ---------------------------------------------------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--scheduler", "tls://127.0.0.1:8786"], "scheme 'tls' is not supported"),
        (["--scheduler", "inproc://x"], "scheme 'inproc' is not supported"),
        (["--scheduler", "http://127.0.0.1:8786"], "scheme 'http' is not supported"),
        (["--scheduler", "tcp://[::1:8786"], "--scheduler tcp://[::1:8786: Invalid IPv6 URL"),
        (["--scheduler", "tcp://127.0.0.1"], "--scheduler tcp://127.0.0.1: expected tcp://"),
        (
            ["--scheduler", "tcp://127.0.0.1:1", "--scheduler-timeout", "-1"],
            "--scheduler-timeout must be a positive number of seconds, got -1",
        ),
        (
            ["--scheduler", "tcp://127.0.0.1:1", "--scheduler-timeout", "nan"],
            "--scheduler-timeout must be a positive number of seconds, got nan",
        ),
        (
            ["--scheduler", "tcp://127.0.0.1:1", "--scheduler-timeout", "inf"],
            "--scheduler-timeout must be a positive number of seconds, got inf",
        ),
    ],
)
def test_a_bad_scheduler_address_is_one_line(tmp_path, capsys, monkeypatch, args, message):
    monkeypatch.setattr(campaign_preflight, "make_plan", None)  # refused before any planning
    line = one_line(capsys, ["cart_ism_mpc", "--runs", "2", *args, "--out", str(tmp_path / "c")], 2)
    assert message in line
    if "scheme" in message or "expected" in message:
        assert line.endswith("(supported schemes: tcp)")
    assert list(tmp_path.iterdir()) == []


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
@pytest.mark.slow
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


@pytest.mark.slow
def test_waiting_for_a_silent_server_stays_interruptible(tmp_path, capsys, server):
    pytest.importorskip("distributed")
    silent = server(b"", False)
    sender = Sender(silent.accepted, signal.SIGTERM, delay=0.5)
    argv = [
        "cart_ism_mpc",
        "--runs",
        "2",
        *SHORT,
        "--scheduler",
        silent.address,
        "--scheduler-timeout",
        "60",
        "--out",
        str(tmp_path / "c"),
    ]
    line = one_line(capsys, argv, 143)
    assert sender.since() < 1.0  # not the 60 s of the timeout
    assert "stopped by SIGTERM before its first run; nothing was written" in line
    assert list(tmp_path.iterdir()) == []


# -- D6, D7: the run files on --resume ---------------------------------------------------------


@pytest.mark.slow
def test_resume_runs_broken_run_files_again_and_says_so(finished, copy, capsys):
    runs = copy / "runs"
    whole = (runs / "0.json").read_bytes()
    (runs / "0.json").write_bytes(whole[: len(whole) // 2])  # cut short
    (runs / "1.json").write_bytes(b"")  # empty
    (runs / "2.json").write_text('{"row": [1, 2], "overrides": "x"}')  # another shape
    (runs / "3.json").rename(runs / "4.json")  # renamed: 4.json holds run 3, 3 is missing
    assert main(resume(copy)) == 0
    err = capsys.readouterr().err
    warned = [line for line in err.splitlines() if "not finished runs" in line]
    assert len(warned) == 1 and "Traceback" not in err
    assert warned[0].startswith(f"mpcism-mj: warning: 4 run files in {runs} are not finished ")
    for part in (
        "runs/0.json (not whole JSON",
        "runs/1.json (empty)",
        "runs/2.json (not a run record)",
        "runs/4.json (holds run 3)",
    ):
        assert part in warned[0]
    meta = json.loads((copy / "campaign.json").read_text())
    assert meta["state"] == "done" and meta["runs_this_invocation"] == 5
    pd.testing.assert_frame_equal(deterministic(copy), deterministic(finished))


@pytest.mark.slow
def test_a_run_file_copied_over_another_runs_again(finished, copy, capsys):
    runs = copy / "runs"
    shutil.copy(runs / "1.json", runs / "2.json")  # two rows of run 1
    record = json.loads((runs / "3.json").read_text())
    record["provenance"]["config_hash"] = "0" * 64  # another configuration's result
    (runs / "3.json").write_text(json.dumps(record))
    before = {p.name: p.stat().st_mtime_ns for p in runs.glob("*.json")}
    assert main(resume(copy)) == 0
    err = capsys.readouterr().err
    assert "runs/2.json (holds run 1)" in err
    assert "runs/3.json (another configuration (config_hash) than the plan's)" in err
    assert json.loads((copy / "campaign.json").read_text())["runs_this_invocation"] == 2
    after = {p.name: p.stat().st_mtime_ns for p in runs.glob("*.json")}
    assert [n for n in sorted(after) if after[n] != before[n]] == ["2.json", "3.json"]
    frame = deterministic(copy)
    assert list(frame["run"]) == [0, 1, 2, 3, 4] and frame["seed"].is_unique
    pd.testing.assert_frame_equal(frame, deterministic(finished))


@pytest.mark.parametrize(
    ("damage", "message"),
    [
        (lambda out: (out / "campaign.json").write_text("[1, 2]"), "is not a campaign record"),
        (
            lambda out: (out / "campaign.json").write_text('{"spec": "x", "plan": []}'),
            "is not a campaign record",
        ),
        (
            lambda out: (out / "campaign.json").write_text('{"spec": {"runs": 5}'),
            "is not readable JSON",
        ),
        (
            lambda out: (shutil.rmtree(out / "runs"), (out / "runs").write_text("")),
            "runs is not a folder (the campaign's run files)",
        ),
    ],
)
@pytest.mark.slow
def test_a_damaged_campaign_folder_is_refused_on_resume(copy, capsys, damage, message):
    damage(copy)
    before = sorted((p.name, p.stat().st_mtime_ns) for p in copy.rglob("*"))
    line = one_line(capsys, resume(copy)[1:], 2)
    assert line.startswith("mpcism-mj: error: --resume: ") and message in line
    assert sorted((p.name, p.stat().st_mtime_ns) for p in copy.rglob("*")) == before


# -- D8: a changed configuration is refused on --resume ----------------------------------------


@pytest.mark.slow
def test_resume_refuses_a_plan_whose_configuration_changed(tmp_path, capsys):
    config = tmp_path / "mine.toml"
    model = tmp_path / "cart.xml"
    shutil.copy(controller_path("cart_ism_mpc"), config)
    shutil.copy(model_path("cart_spring_damper"), model)
    argv = [
        str(config),
        "--runs",
        "2",
        *SHORT,
        *X0,
        "--set",
        f"plant.model='{model}'",
        "--workers",
        "1",
        "--quiet",
        "--out",
        str(tmp_path / "c"),
    ]
    assert main(["campaign", *argv]) == 0
    capsys.readouterr()
    meta = json.loads((tmp_path / "c" / "campaign.json").read_text())
    stored = json.loads((tmp_path / "c" / "runs" / "1.json").read_text())
    assert meta["plan"][1]["config_hash"] == stored["provenance"]["config_hash"]
    assert meta["plan"][1]["model_sha256"] == provenance.file_hash(model)
    files = sorted((p.name, p.stat().st_mtime_ns) for p in (tmp_path / "c").rglob("*"))

    text = config.read_text()
    assert "horizon = 3" in text
    config.write_text(text.replace("horizon = 3", "horizon = 4"))
    line = one_line(capsys, [*argv, "--resume"], 2)
    assert line.startswith("mpcism-mj: error: --resume: run 0 differs from the plan in ")
    assert "at mpc.horizon: 3 there, 4 here: the controller file, the model" in line

    config.write_text(text)
    xml = model.read_text()
    model.write_text(xml.replace('damping="1.1"', 'damping="1.3"'))
    assert xml != model.read_text()
    line = one_line(capsys, [*argv, "--resume"], 2)
    assert f"run 0 differs from the plan in {tmp_path / 'c' / 'campaign.json'} at " in line
    assert f"model_sha256: the model file {model} changed" in line
    assert sorted((p.name, p.stat().st_mtime_ns) for p in (tmp_path / "c").rglob("*")) == files

    model.write_text(xml)  # as it was: the campaign continues (nothing to run)
    assert main(["campaign", *argv, "--resume"]) == 0


@pytest.mark.slow  # a finished five-run campaign: about 5 s
def test_campaign_json_and_run_files_carry_their_provenance(finished):
    meta = json.loads((finished / "campaign.json").read_text())
    assert {"versions", "git"} <= set(meta["provenance"])
    assert meta["provenance"]["versions"]["mujoco"] == provenance.versions()["mujoco"]
    assert meta["base_config"]["mpc"]["horizon"] == 3
    frame = pd.read_parquet(finished / "runs.parquet")
    assert not [c for c in frame.columns if c.startswith("provenance")]  # not in the table
    for entry in meta["plan"]:
        record = json.loads((finished / "runs" / f"{entry['run']}.json").read_text())
        assert record["provenance"]["config_hash"] == entry["config_hash"]
        assert record["provenance"]["model_sha256"] == entry["model_sha256"]
        assert record["provenance"]["versions"]["numpy"] == np.__version__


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
@pytest.mark.slow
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
    assert campaign_figures.histograms(frame, tmp_path, "cart", ["m"]) == ["histograms.png"]
    pair = ("x_rms", "min_state_margin")
    assert campaign_figures.tradeoff(frame, tmp_path, "cart", ["g"], pair, ["m"]) == "tradeoff.png"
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


BOTH = "constraint_violated+assumption_violated"


def test_the_summary_splits_the_runs_by_the_assumption_and_lists_each_kind_of_violation():
    """Within the assumption a violation breaks the guarantee; outside it, it is expected and
    measured: summary.md counts the two groups apart and lists their violations apart."""
    frame = pd.DataFrame(
        {
            "run": range(6),
            "seed": range(6),
            "status": ["ok", "constraint_violated", "assumption_violated", *[BOTH] * 2, "diverged"],
            "within_assumption": [True, True, False, False, False, True],
            "max_state_violation": [0.0, 0.02, 0.0, 0.3, 0.1, math.nan],
        }
    )
    text = campaign_report.summary(
        frame,
        title="cart",
        command="c",
        varied=[],
        commands={i: f"cmd {i}" for i in range(6)},
        objective=None,
        grid_keys=[],
        figures=[],
        search_log=None,
    )
    # counts, rates and 95 % Wilson intervals: 1 of 3 is [6.1 %, 79 %], 2 of 3 [21 %, 94 %]
    one_of_three = "1 (33.3 %, 95 % CI 6.1-79 %)"
    assert f"| within the assumption | 3 | {one_of_three} | {one_of_three} |" in text
    assert (
        "| outside the assumption | 3 | 2 (66.7 %, 95 % CI 21-94 %) | 0 (0 %, 95 % CI 0-56 %) |"
        in text
    )
    broke, expected = text.split("Runs that broke the guarantee")[1].split(
        "outside the assumption ("
    )
    assert "- run 1: constraint_violated" in broke and "- run 5: diverged" in broke
    assert "run 3" not in broke and "run 4" not in broke
    assert "- run 3: constraint_violated+assumption_violated" in expected
    assert "- run 4: " in expected and "run 1:" not in expected


def test_wilson_intervals_are_the_textbook_ones():
    """Against the closed form (Wilson 1927), z = 1.959964 at 95 %."""
    z = 1.959963984540054
    for k, n in ((0, 10), (1, 3), (7, 1000), (1000, 1000)):
        p = k / n
        centre = (p + z**2 / (2 * n)) / (1 + z**2 / n)
        half = z * math.sqrt(p * (1 - p) / n + z**2 / (4 * n**2)) / (1 + z**2 / n)
        lo, hi = campaign_report.wilson(k, n)
        assert lo == pytest.approx(max(0.0, centre - half), abs=1e-12)
        assert hi == pytest.approx(min(1.0, centre + half), abs=1e-12)
    assert campaign_report.wilson(0, 1000)[1] > 0.003  # not 0 +- 0 at no event


def test_an_axis_shows_the_bulk_and_says_what_it_left_at_the_edge():
    axis = campaign_figures.AxisRange.of(np.array([0.6, 0.5, -1e17, 0.7, 0.55, math.nan]))
    assert (axis.lo, axis.hi) == (0.5, 0.7) and axis.outside == 1 and axis.dropped == 1
    assert axis.note == "1 run outside [0.5, 0.7] drawn at the edge; 1 non-finite not drawn"
    assert list(axis.clip(np.array([-1e17, 0.6, math.inf]))) == [0.5, 0.6]
    tight = campaign_figures.AxisRange.of(np.array([-1e17, np.nextafter(-1e17, 0)]))
    edges = np.linspace(tight.lo, tight.hi, 6)
    assert np.all(np.diff(edges) > 0) and tight.lo < -1e17 < tight.hi and tight.note == ""
    assert campaign_figures.AxisRange.of(np.array([math.nan, math.inf])) is None


# -- D10, D11: the campaign folder and the disk ------------------------------------------------


@pytest.mark.parametrize("kind", ["under_file", "too_long", "proc"])
def test_an_unusable_out_is_refused_before_planning(tmp_path, capsys, monkeypatch, kind):
    monkeypatch.setattr(campaign_preflight, "make_plan", None)  # checked before the plan is made
    (tmp_path / "file").write_text("x")
    out = {
        "under_file": tmp_path / "file" / "c",
        "too_long": tmp_path / ("a" * 300),
        "proc": Path("/proc/mpcism-campaign"),
    }[kind]
    line = one_line(capsys, ["cart_ism_mpc", "--runs", "2", "--out", str(out)], 2)
    assert line.startswith("mpcism-mj: error: --out")
    assert sorted(p.name for p in tmp_path.iterdir()) == ["file"]


class FullDisk:
    """``open`` for ``campaign_worker.write_atomic``: from the ``after``-th file whose name
    matches ``which`` on, writing fails as on a full disk (the temporary file is made)."""

    def __init__(self, which: Callable[[Path], bool], after: int = 0) -> None:
        self.which, self.left = which, after

    def __call__(self, path, mode="r", *args, **kwargs):
        fh = open(path, mode, *args, **kwargs)  # noqa: SIM115 - the caller closes it
        if not self.which(Path(path)):
            return fh
        if self.left > 0:
            self.left -= 1
            return fh
        real_write = fh.write

        def write(data):
            real_write(data[:10])
            raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

        fh.write = write
        return fh


def no_temporaries(folder: Path) -> bool:
    return not [p for p in folder.rglob("*") if ".tmp" in p.name]


@pytest.mark.slow
def test_a_full_disk_during_the_runs_keeps_the_finished_ones(tmp_path, capsys, monkeypatch):
    out = tmp_path / "c"
    full = FullDisk(lambda p: p.parent.name == "runs", after=2)
    monkeypatch.setattr(campaign_worker, "open", full, raising=False)
    line = one_line(capsys, [*FIVE, "--out", str(out)], 1)
    assert line.startswith(f"mpcism-mj: error: cannot write {out / 'runs'}/")
    assert ": No space left on device; 2 of 5 runs on disk in " in line
    assert line.endswith(f"--out {out} --resume")
    assert no_temporaries(out)
    assert sorted(p.name for p in (out / "runs").iterdir()) == ["0.json", "1.json"]
    assert json.loads((out / "campaign.json").read_text())["state"] == "failed"
    monkeypatch.undo()
    assert main(["campaign", *FIVE, "--out", str(out), "--resume"]) == 0
    assert json.loads((out / "campaign.json").read_text())["runs_this_invocation"] == 3


@pytest.mark.parametrize(
    ("which", "message", "left"),
    [
        ("campaign.json", "nothing was run", False),
        ("summary.md", "5 of 5 runs on disk", True),
        ("runs.parquet", "5 of 5 runs on disk", True),
    ],
)
@pytest.mark.slow
def test_a_full_disk_before_or_after_the_runs_is_one_line(
    tmp_path, capsys, monkeypatch, which, message, left
):
    out = tmp_path / "c"
    full = FullDisk(lambda p: p.name.startswith(f".{which}.tmp-"))  # write_atomic's
    monkeypatch.setattr(campaign_worker, "open", full, raising=False)
    line = one_line(capsys, [*FIVE, "--out", str(out)], 1)
    assert "No space left on device" in line and message in line
    assert out.exists() == left and (not left or no_temporaries(out))


def test_a_full_disk_at_the_target_check_is_bad_input(tmp_path, capsys, monkeypatch):
    def full(*args, **kwargs):
        raise OSError(errno.ENOSPC, os.strerror(errno.ENOSPC))

    monkeypatch.setattr(results.tempfile, "TemporaryDirectory", full)
    line = one_line(capsys, ["cart_ism_mpc", "--runs", "2", "--out", str(tmp_path / "c")], 2)
    assert line == f"mpcism-mj: error: --out {tmp_path / 'c'}: cannot write in {tmp_path}: " + (
        "No space left on device"
    )
    assert list(tmp_path.iterdir()) == []


# -- D16, D19: --search and --tradeoff name numeric metrics ------------------------------------


AMPLITUDE = ["--vary", "disturbance.matched_amplitude=uniform(0,1)"]


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (
            ["--search", "min:ism_dominates", *AMPLITUDE],
            "--search min:ism_dominates: 'ism_dominates' is a boolean metric; only numeric, "
            "non-boolean scalar metrics can be searched. Metrics: [",
        ),
        (
            ["--tradeoff", "x_rms,min_state_margin"],
            "--tradeoff x_rms,min_state_margin: the trade-off figure is drawn over the points of "
            "a --grid",
        ),
        (
            ["--tradeoff", "x_rms,nonsense", "--grid", "mpc.horizon=3,4"],
            "--tradeoff x_rms,nonsense: no numeric metric 'nonsense'; a trade-off axis is a "
            "varied key or a numeric metric: ['mpc.horizon', ",
        ),
        (
            ["--tradeoff", "ism_dominates,x_rms", "--grid", "mpc.horizon=3,4"],
            "--tradeoff ism_dominates,x_rms: boolean metric 'ism_dominates'",
        ),
    ],
)
@pytest.mark.slow
def test_search_and_tradeoff_need_numeric_metrics(tmp_path, capsys, args, message):
    argv = ["cart_ism_mpc", "--runs", "2", *SHORT, *args, "--out", str(tmp_path / "c")]
    assert message in one_line(capsys, argv, 2)
    assert list(tmp_path.iterdir()) == []


# -- D20: a signal while the report is written -------------------------------------------------


@pytest.mark.slow
def test_a_signal_during_the_report_stops_and_resume_writes_it(tmp_path, capsys, monkeypatch):
    out = tmp_path / "c"

    sent = []

    def slow_histograms(*args, **kwargs):
        sent.append(time.perf_counter())
        os.kill(os.getpid(), signal.SIGINT)
        time.sleep(30)  # a report that takes long: the signal must cut it short

    monkeypatch.setattr(campaign_figures, "histograms", slow_histograms)
    line = one_line(capsys, [*FIVE, "--out", str(out)], 130)
    assert time.perf_counter() - sent[0] < 2.0
    assert line == (
        f"mpcism-mj: campaign interrupted by SIGINT while writing its report: 5 of 5 runs on "
        f"disk in {out}; write it with: {campaign_plan.canonical_command(spec_of(FIVE))} "
        f"--out {out} --resume"
    )
    assert json.loads((out / "campaign.json").read_text())["state"] == "interrupted"
    assert not (out / "summary.md").exists() and no_temporaries(out)
    monkeypatch.undo()
    assert main(["campaign", *FIVE, "--out", str(out), "--resume"]) == 0
    meta = json.loads((out / "campaign.json").read_text())
    assert meta["state"] == "done" and meta["runs_this_invocation"] == 0
    assert "5 runs." in (out / "summary.md").read_text()


def spec_of(argv: list[str]) -> campaign_plan.Spec:
    args = campaign.parse_args(argv)
    return campaign_plan.Spec.make(
        args.config, args.runs, args.seed, args.vary, args.grid, args.overrides
    )


# -- D17: a Dask cluster that loses its workers ------------------------------------------------


@pytest.mark.slow  # a Dask scheduler and a worker process: several seconds
def test_a_dask_cluster_without_workers_ends_the_campaign(tmp_path, capsys):
    distributed = pytest.importorskip("distributed")
    out = tmp_path / "c"
    with distributed.LocalCluster(n_workers=0, processes=True, dashboard_address=":0") as cluster:
        address = cluster.scheduler_address
        options = ["--no-nanny", "--nthreads", "1", "--no-dashboard"]  # no nanny to restart it
        worker = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", address, *options],
            stdout=subprocess.DEVNULL,
            stderr=subprocess.DEVNULL,
        )
        try:
            with distributed.Client(address, set_as_default=False) as client:
                client.wait_for_workers(1, timeout=60)

            killed = []

            def kill_worker() -> None:
                deadline = time.monotonic() + 120
                while len(list((out / "runs").glob("*.json"))) < 2:
                    if time.monotonic() > deadline:
                        return
                    time.sleep(0.01)
                worker.kill()  # SIGKILL: the scheduler sees its connection drop
                killed.append(time.monotonic())

            killer = threading.Thread(target=kill_worker, daemon=True)
            killer.start()
            argv = ["cart_ism_mpc", "--runs", "30", "--set", "sim.duration=1.0", *X0]
            argv += ["--scheduler", address, "--scheduler-timeout", "2", "--out", str(out)]
            line = one_line(capsys, argv, 1)
            ended = time.monotonic()
            killer.join()
        finally:
            worker.kill()
            worker.wait(timeout=30)
    assert ended - killed[0] < 20.0  # the 2 s of patience, not for ever
    assert "the Dask cluster has had no workers for 2 s" in line
    assert line.endswith(f"--out {out} --resume")
    on_disk = sorted(out.glob("runs/*.json"))
    assert 2 <= len(on_disk) < 30 and all(json.loads(p.read_text())["row"] for p in on_disk)
    assert json.loads((out / "campaign.json").read_text())["state"] == "failed"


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
from mpcism_mj.campaign.worker import die_with
if sys.argv[2] == "poll":
    del os.pidfd_open  # the fallback of a system without pidfd
die_with(int(sys.argv[1]))
print("watching", flush=True)
time.sleep(60)
"""


@pytest.mark.parametrize("how", ["pidfd", "poll"])
@pytest.mark.slow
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
