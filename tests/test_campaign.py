"""Campaigns: plan and seed rule, local pool vs Dask, kill and resume, bad input,
monitor alarms and --fail-on-violation, the CMA-ES search (docs/campaigns.md)."""

from __future__ import annotations

import argparse
import json
import os
import shlex
import signal
import threading
import time
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mpcism_mj
from mpcism_mj.campaign import cli as campaign
from mpcism_mj.campaign.plan import Base, Spec, make_plan
from mpcism_mj.campaign.report import is_timing
from mpcism_mj.campaign.worker import run_one

SHORT = ["--set", "sim.duration=0.5"]
X0 = ["--vary", "sim.x0[0]=uniform(-2.2,-1.8)"]
SMALL = ["cart_ism_mpc", "--runs", "8", "--seed", "3", *SHORT, *X0]
KILL = ["cart_ism_mpc", "--runs", "12", "--set", "sim.duration=2.0", *X0]
COLUMNS = ["run", "seed", "status", "sim.x0[0]", "x_rms", "min_state_margin",
           "max_state_violation", "max_input_violation", "mpc_solve_us.median", "wall_s",
           "run_wall_s"]  # fmt: skip


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="mpcism-mj")
    campaign.add_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["campaign", *argv])


def run_campaign(argv: list[str]) -> int:
    return campaign.main(parse(argv))


def messages(err: str) -> list[str]:
    """stderr lines, without the build's design warnings (printed once each before the runs)."""
    return [line for line in err.strip().splitlines() if not line.startswith("mpcism-mj: warning:")]


def deterministic(folder: Path) -> pd.DataFrame:
    """The table without its timing columns (wall_s, run_wall_s, rtf, mpc_solve_us.*)."""
    frame = pd.read_parquet(folder / "runs.parquet")
    return frame[[c for c in frame.columns if not is_timing(c)]]


def reproduce(command: str) -> dict:
    """Run the printed ``mpcism-mj run CONFIG --set ...`` command in-process: its metrics."""
    words = shlex.split(command)
    assert words[:2] == ["mpcism-mj", "run"]
    overrides = [words[j + 1] for j, w in enumerate(words) if w == "--set"]
    with warnings.catch_warnings():  # a worst case may well make the MPC fall back
        warnings.simplefilter("ignore")
        return mpcism_mj.run(words[2], overrides)[2]


@pytest.fixture(scope="module")
def local(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("campaign") / "local"
    assert run_campaign([*SMALL, "--workers", "2", "--keep-traces", "--out", str(out)]) == 0
    return out


# -- the plan -------------------------------------------------------------------------------


def test_plan_follows_the_seed_rule_and_crosses_the_grid():
    spec = Spec.make("cart_multirate", 3, seed=7, vary=["sim.x0[1]=uniform(1.0,2.0)",
                     "disturbance.matched_amplitude=choice(0.5,1.0)"],
                     grid=["rates.ism_period=0.01,0.02"])  # fmt: skip
    plan = make_plan(spec, Base(spec))
    children = np.random.SeedSequence(7).spawn(3)
    assert [r.index for r in plan] == list(range(6))
    for g in range(2):
        for i, child in enumerate(children):
            run = plan[g * 3 + i]
            rng = np.random.default_rng(child)
            assert run.seed == int(child.generate_state(1)[0])
            assert run.values["sim.x0[1]"] == rng.uniform(1.0, 2.0)
            assert run.values["disturbance.matched_amplitude"] == [0.5, 1.0][rng.integers(2)]
            assert run.values["rates.ism_period"] == [0.01, 0.02][g]
            # the element replaced in the file's x0 = [-2.2, 1.7], the other kept
            assert f"sim.x0=[-2.2,{run.values['sim.x0[1]']!r}]" in run.overrides
    longer = make_plan(Spec.make("cart_multirate", 6, seed=7, vary=list(spec.vary)), Base(spec))
    shorter = make_plan(Spec.make("cart_multirate", 3, seed=7, vary=list(spec.vary)), Base(spec))
    assert [r.to_dict() for r in longer[:3]] == [r.to_dict() for r in shorter]


def test_worker_reports_an_exception_as_its_row(tmp_path):
    row = run_one("cart_ism_mpc", ["sim.x0=[9.0,0.0]"], 5, False, str(tmp_path), index=4,
                  values={"sim.x0[0]": 9.0})  # fmt: skip
    assert row["run"] == 4 and row["seed"] == 5 and row["sim.x0[0]"] == 9.0
    assert row["status"].startswith("error: ConfigError: sim.x0[0] = 9 is outside")
    assert "\n" not in row["status"] and row["run_wall_s"] > 0


# -- (a) local pool -------------------------------------------------------------------------


@pytest.mark.slow
def test_local_campaign_writes_the_table_summary_and_provenance(local):
    frame = pd.read_parquet(local / "runs.parquet")
    assert list(frame["run"]) == list(range(8)) and len(list((local / "runs").glob("*.json"))) == 8
    assert set(COLUMNS) <= set(frame.columns) and list(frame.columns[:4]) == COLUMNS[:4]
    assert not any(isinstance(v, list) for v in frame.iloc[0])  # lists dropped
    assert frame["sim.x0[0]"].between(-2.2, -1.8).all()
    assert (frame["status"] == "ok").all()
    assert (frame["max_state_violation"] == 0).all() and (frame["max_input_violation"] == 0).all()
    csv = pd.read_csv(local / "runs.csv")
    pd.testing.assert_frame_equal(csv[["run", "seed", "x_rms"]], frame[["run", "seed", "x_rms"]])
    meta = json.loads((local / "campaign.json").read_text())
    assert meta["state"] == "done" and meta["spec"]["runs"] == 8 and len(meta["plan"]) == 8
    versions = meta["provenance"]["versions"]
    assert versions["mpcism_mj"] == mpcism_mj.__version__
    assert {"numpy", "scipy", "mujoco", "pinocchio", "casadi", "python", "platform"} <= set(
        versions
    )
    assert "git" in meta["provenance"] and "seed_rule" in meta
    text = (local / "summary.md").read_text()
    assert "8 runs." in text and "| constraint_violated | 0 |" in text
    assert "## The 5 worst runs by min_state_margin" in text and "| p0 | p50 | p90 | p99 |" in text
    assert (local / "histograms.png").stat().st_size > 10_000
    with np.load(local / "traces" / "7.npz") as trace:
        assert trace["x"].shape == (1001, 2) and trace["x"][0, 0] == frame["sim.x0[0]"].iloc[7]
    worst = frame.loc[frame["min_state_margin"].idxmin()]
    record = json.loads((local / "runs" / f"{int(worst['run'])}.json").read_text())
    assert record["command"] in text
    assert reproduce(record["command"])["min_state_margin"] == worst["min_state_margin"]


# -- (b) Dask -------------------------------------------------------------------------------


@pytest.mark.slow  # in CI (-m slow), out of the default suite for its time
def test_dask_cluster_gives_the_same_table(local, tmp_path):
    distributed = pytest.importorskip("distributed")
    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, processes=True,
                                  dashboard_address=":0") as cluster:  # fmt: skip
        argv = [*SMALL, "--scheduler", cluster.scheduler_address, "--out", str(tmp_path / "d")]
        assert run_campaign(argv) == 0
    meta = json.loads((tmp_path / "d" / "campaign.json").read_text())
    assert meta["backend"].startswith("Dask cluster")
    pd.testing.assert_frame_equal(deterministic(tmp_path / "d"), deterministic(local))


@pytest.mark.slow
def test_grid_crosses_the_runs_and_draws_the_trade_off(tmp_path):
    out = tmp_path / "grid"
    argv = ["cart_event_triggered", "--runs", "2", *SHORT, "--grid", "trigger.eps2=0.02,0.1",
            "--vary", "sim.x0[1]=uniform(1.5,1.9)", "--out", str(out)]  # fmt: skip
    assert run_campaign(argv) == 0
    frame = pd.read_parquet(out / "runs.parquet")
    assert list(frame["trigger.eps2"]) == [0.02, 0.02, 0.1, 0.1]
    assert list(frame["seed"][:2]) == list(frame["seed"][2:])  # the same N runs at each point
    assert list(frame["sim.x0[1]"][:2]) == list(frame["sim.x0[1]"][2:])
    assert "## Grid points (medians)" in (out / "summary.md").read_text()
    assert (out / "tradeoff.png").stat().st_size > 10_000


# -- (c) kill and resume --------------------------------------------------------------------


def _wait_for_runs(folder: Path, count: int, timeout: float = 60.0) -> None:
    end = time.monotonic() + timeout
    while len(list((folder / "runs").glob("[0-9]*.json"))) < count:
        assert time.monotonic() < end, "the campaign wrote no runs"
        time.sleep(0.01)


def _signal_after_runs(folder: Path, signum: int, count: int = 2) -> threading.Thread:
    """A thread that sends ``signum`` to this process once ``count`` runs are on disk, as a
    Ctrl-C (SIGINT) or a batch system's SIGTERM would."""

    def send() -> None:
        _wait_for_runs(folder, count)
        os.kill(os.getpid(), signum)

    thread = threading.Thread(target=send, daemon=True)
    thread.start()
    return thread


@pytest.mark.slow  # in CI (-m slow), out of the default suite for its time
def test_sigint_keeps_the_finished_runs_and_resume_runs_each_missing_one_once(tmp_path, capsys):
    out = tmp_path / "killed"
    killer = _signal_after_runs(out, signal.SIGINT)
    assert run_campaign([*KILL, "--workers", "1", "--out", str(out)]) == 130
    killer.join()
    err = messages(capsys.readouterr().err)
    assert len(err) == 1 and err[0].startswith("mpcism-mj: campaign interrupted by SIGINT: ")
    assert err[0].endswith(f"--out {out} --resume")
    first = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("[0-9]*.json")}
    assert 2 <= len(first) < 12 and not (out / "runs.parquet").exists()
    assert json.loads((out / "campaign.json").read_text())["state"] == "interrupted"

    assert run_campaign([*KILL, "--workers", "2", "--out", str(out), "--resume"]) == 0
    after = {p.name: p.stat().st_mtime_ns for p in (out / "runs").glob("[0-9]*.json")}
    assert sorted(after) == sorted(f"{i}.json" for i in range(12))
    assert all(after[name] == first[name] for name in first)  # never run twice
    meta = json.loads((out / "campaign.json").read_text())
    assert meta["runs_this_invocation"] == 12 - len(first) and meta["state"] == "done"

    assert run_campaign([*KILL, "--workers", "2", "--out", str(tmp_path / "whole")]) == 0
    pd.testing.assert_frame_equal(deterministic(out), deterministic(tmp_path / "whole"))


@pytest.mark.slow
def test_sigterm_stops_with_143_and_one_line(tmp_path, capsys):
    out = tmp_path / "term"
    killer = _signal_after_runs(out, signal.SIGTERM)
    assert run_campaign([*KILL, "--workers", "1", "--out", str(out)]) == 143
    killer.join()
    err = messages(capsys.readouterr().err)
    assert len(err) == 1 and err[0].startswith("mpcism-mj: campaign interrupted by SIGTERM: ")


# -- (d) bad input: exit 2, one line, nothing written ---------------------------------------


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--vary", "sim.x0[0]=uniform(1)"],
         "--vary sim.x0[0]=uniform(1): uniform takes two numbers, uniform(a,b)"),
        (["--vary", "sim.x0[0]=gauss(0,1)"],
         "--vary sim.x0[0]=gauss(0,1): 'gauss(0,1)' is not uniform(a,b), normal(mu,sigma) or "
         "choice(v1,v2,...)"),
        (["--vary", "sim.x0[0]=uniform(2,1)"], "uniform(a,b) needs a < b"),
        (["--vary", "sim.speed=uniform(0,1)"],
         "--vary sim.speed=uniform(0,1): unknown key 'sim.speed'. Valid keys in [sim]"),
        (["--grid", "mpc.horizn=2,3"], "--grid mpc.horizn=2,3: unknown key 'mpc.horizn'"),
        (["--vary", "sim.x0[2]=uniform(0,1)"], "sim.x0 has 2 entries, index 2 is out of range"),
        (["--vary", "sim.x0[1]=uniform(-2.5,3.5)"], "outside the state bounds [-3, 3]"),
        (["--vary", "mpc.horizon=uniform(2,4)"], "mpc.horizon must be an integer, got 2.0"),
        (["--workers", "0"], "--workers must be >= 1, got 0"),
        (["--scheduler", "tcp://127.0.0.1:1"],
         "--scheduler tcp://127.0.0.1:1: cannot connect"),
        (["--search", "min:nonsense", "--vary", "disturbance.matched_amplitude=uniform(0,1)"],
         "--search min:nonsense: no scalar metric 'nonsense'"),
    ],
)  # fmt: skip
@pytest.mark.slow
def test_bad_input_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "never"
    assert run_campaign(["cart_ism_mpc", "--runs", "4", *SHORT, *args, "--out", str(out)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mpcism-mj: error: ") and message in lines[0]
    assert not out.exists() and captured.out == ""


@pytest.mark.slow
def test_a_used_folder_needs_resume_and_the_same_plan(local, capsys):
    before = sorted(p.name for p in local.iterdir())
    assert run_campaign([*SMALL, "--out", str(local)]) == 2
    assert "exists and is not empty; --resume continues it" in capsys.readouterr().err
    other = ["cart_ism_mpc", "--runs", "8", "--seed", "4", *SHORT, *X0]
    assert run_campaign([*other, "--out", str(local), "--resume"]) == 2
    assert "holds another campaign: seed 3 there, 4 here" in capsys.readouterr().err
    assert sorted(p.name for p in local.iterdir()) == before


# -- (e) outside the design assumption: alarms, and --fail-on-violation ---------------------


@pytest.mark.slow
def test_monitor_alarms_reach_the_table_and_only_violations_fail(tmp_path, capsys):
    # the threshold allocation gives the far-from-origin level U_ism = 0.5 N, under the
    # plant's 1 N: with a design assuming 0.3 N the monitor must raise its alarms
    beyond = ["cart_multirate", "--runs", "4", "--set", "sim.duration=1.0",
              "--set", "assume.matched_amplitude=0.3", "--set", "allocation.rule='threshold'",
              "--vary", "sim.x0[1]=uniform(1.5,1.9)", "--fail-on-violation"]  # fmt: skip
    assert run_campaign([*beyond, "--workers", "2", "--out", str(tmp_path / "alarm")]) == 0
    frame = pd.read_parquet(tmp_path / "alarm" / "runs.parquet")
    assert (frame["mpc_residual_periods_above"] > 0).any()
    assert (frame["residual_steps_above"] > 0).any()
    assert (frame["max_state_violation"] == 0).all()  # alarms, not violations: exit 0
    assert (
        "mpc_residual_periods_above > 0 (monitor alarm)"
        in (tmp_path / "alarm" / "summary.md").read_text()
    )
    capsys.readouterr()

    # x0 = [x, -1.7] (moving away from the bound x = 3): the runs from x > 3 start violating
    outside = ["cart_ism_mpc", "--runs", "6", *SHORT, "--set", "sim.allow_infeasible_x0=true",
               "--set", "sim.x0=[3.0,-1.7]", "--vary", "sim.x0[0]=uniform(2.8,3.2)",
               "--workers", "2", "--out", str(tmp_path / "fail")]  # fmt: skip
    assert run_campaign([*outside, "--fail-on-violation"]) == 3  # as run --fail-on-violation
    frame = pd.read_parquet(tmp_path / "fail" / "runs.parquet")
    bad = frame[frame["status"] != "ok"]
    assert 0 < len(bad) < 6 and (bad["status"] == "constraint_violated").all()
    assert (bad["max_state_violation"] > 0).all()
    err = messages(capsys.readouterr().err)
    listed = [line for line in err if line.startswith("mpcism-mj: run ")]
    assert len(listed) == len(bad)
    assert all("constraint_violated, max_state_violation" in line for line in listed)
    assert all("mpcism-mj run cart_ism_mpc --set sim.seed=" in line for line in listed)
    total = f"mpcism-mj: {len(bad)} of 6 runs violated a true constraint, diverged or errored"
    assert err[-1] == total
    # without the flag the same campaign exits 0 (and says so); --resume: nothing runs again
    assert run_campaign([*outside, "--resume"]) == 0
    assert "runs violated a true constraint" in capsys.readouterr().err
    meta = json.loads((tmp_path / "fail" / "campaign.json").read_text())
    assert meta["runs_this_invocation"] == 0


# -- (f) search -----------------------------------------------------------------------------


@pytest.mark.slow  # in CI (-m slow), out of the default suite for its time
def test_search_reports_the_worst_case_with_its_command(tmp_path, capsys):
    out = tmp_path / "search"
    argv = ["cart_ism_mpc", "--runs", "8", *SHORT, "--vary", "sim.x0[0]=uniform(-2.5,2.5)",
            "--vary", "disturbance.matched_amplitude=uniform(0,1)",
            "--search", "min:min_state_margin", "--workers", "2", "--out", str(out)]  # fmt: skip
    assert run_campaign(argv) == 0
    printed = capsys.readouterr().out
    frame = pd.read_parquet(out / "runs.parquet")
    assert len(frame) == 8 and frame["sim.x0[0]"].between(-2.5, 2.5).all()
    meta = json.loads((out / "campaign.json").read_text())
    assert meta["search"]["objective"] == "min:min_state_margin"
    assert sum(g["last_run"] - g["first_run"] + 1 for g in meta["search"]["log"]) == 8
    worst = frame.loc[frame["min_state_margin"].idxmin()]
    command = json.loads((out / "runs" / f"{int(worst['run'])}.json").read_text())["command"]
    assert f"worst min_state_margin: {worst['min_state_margin']:.6g}" in printed
    assert command in printed and command in (out / "summary.md").read_text()
    assert "## Search (CMA-ES)" in (out / "summary.md").read_text()
    assert reproduce(command)["min_state_margin"] == worst["min_state_margin"]
    # --resume replays the search (deterministic for its seed): every candidate is on disk
    assert run_campaign([*argv, "--resume"]) == 0
    assert json.loads((out / "campaign.json").read_text())["runs_this_invocation"] == 0
    pd.testing.assert_frame_equal(pd.read_parquet(out / "runs.parquet"), frame)


# -- slow: a regression campaign ------------------------------------------------------------


@pytest.mark.slow
@pytest.mark.parametrize("name", ["cart_ism_mpc", "cart_multirate", "cart_event_triggered"])
def test_a_thousand_in_assumption_runs_violate_nothing(tmp_path, name):
    argv = [name, "--runs", "1000", "--seed", "0",
            "--vary", "sim.x0[0]=uniform(-2.4,-2.0)", "--vary", "sim.x0[1]=uniform(1.5,1.9)",
            "--vary", "disturbance.matched_amplitude=uniform(0,1)",
            "--fail-on-violation", "--workers", "2", "--out", str(tmp_path / "k")]  # fmt: skip
    assert run_campaign(argv) == 0
    frame = pd.read_parquet(tmp_path / "k" / "runs.parquet")
    assert len(frame) == 1000 and (frame["status"] == "ok").all()
    assert (frame["max_state_violation"] == 0).all() and (frame["max_input_violation"] == 0).all()
    # batched (--batch auto): 100 runs a task on 2 workers, a batch's loop time shared by its runs
    assert frame["wall_s"].nunique() == 10
