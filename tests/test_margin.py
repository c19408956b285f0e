"""Margin to failure (``campaign --margin KEY``, docs/campaigns.md): the bisection against a
known threshold, the key and its reference, the one-line errors, the boundary figure, and on
the cart a found margin checked by separate runs at both ends."""

from __future__ import annotations

import json
import os
import shlex
import signal
import threading
import time
import warnings
from pathlib import Path

import pytest

import mpcism_mj
from mpcism_mj.campaign import cli as campaign
from mpcism_mj.campaign import figures, margin
from mpcism_mj.campaign.margin_search import (
    MAX_DOUBLINGS,
    Boundary,
    Margin,
    MarginKey,
    Point,
    search,
)
from mpcism_mj.campaign.plan import Base, Spec
from mpcism_mj.errors import ConfigError

W = "disturbance.matched_amplitude"
SHORT = ["--set", "sim.duration=5"]  # the cart's 5 s: the violation appears near W = 3.7 N


def threshold(t_fail: float, log: list[float] | None = None):
    """A monotone plan: every value >= t_fail fails (one run per point)."""

    def evaluate(t: float) -> Point:
        if log is not None:
            log.append(t)
        failed = int(t >= t_fail)
        return Point(t, t, 1, failed, failed, 0, 0, 0)

    return evaluate


def bisect(t_fail: float, log: list[float] | None = None, **options):
    """``search`` of the threshold plan; by default from lo = 1 with hi grown from 2."""
    defaults = {"lo": 1.0, "hi": None, "tol": 0.01, "integer": False, "bracket": False}
    return search(threshold(t_fail, log), **(defaults | {"first_hi": 2.0} | options))


# -- the search on its own ------------------------------------------------------------------


@pytest.mark.parametrize("t_fail", [1.0001, 3.3, 57.0, 700.0])
def test_bisection_brackets_a_known_threshold_to_its_tolerance(t_fail):
    found = bisect(t_fail)
    assert found.outcome == "converged" and not found.lower_fails
    assert found.passing < t_fail <= found.failing
    assert found.failing - found.passing <= 0.01 * found.failing
    # each point's verdict is the plan's at that value
    assert all(p.failed == (p.value >= t_fail) for p in found.points)


def test_no_failure_up_to_the_cap_and_a_failing_lower_end_are_said():
    never = bisect(1e9)
    assert never.outcome == "no failure" and never.failing is None
    assert never.passing == 2.0**MAX_DOUBLINGS  # 2, 4, ... 2^14 times the reference tried
    below = bisect(0.3)
    assert below.lower_fails and below.passing < 0.3 <= below.failing < 1.0
    inside = bisect(0.3, hi=4.0, bracket=True)
    assert inside.outcome == "fails at the bottom" and len(inside.points) == 1  # stays in it


def test_an_integer_key_is_searched_in_whole_steps():
    log: list[float] = []
    found = bisect(37, log, lo=0, integer=True, first_hi=1)
    assert (found.passing, found.failing) == (36, 37)
    assert all(t == int(t) for t in log) and len(log) == len(set(log))


def test_a_bracket_is_searched_inside_and_its_top_passing_is_no_failure():
    log: list[float] = []
    found = bisect(2.5, log, lo=2.0, hi=3.0, bracket=True)
    assert min(log) >= 2.0 and max(log) <= 3.0 and found.passing < 2.5 <= found.failing
    open_top = bisect(5.0, lo=2.0, hi=3.0, bracket=True)
    assert open_top.outcome == "no failure" and open_top.passing == 3.0


# -- the key and its reference --------------------------------------------------------------


def resolved(config: str, sets: tuple[str, ...] = ()) -> dict:
    return Base(Spec.make(config, 1, sets=list(sets))).resolved


def test_the_reference_is_the_assumption_and_lists_are_scaled_together():
    arm = resolved("arm_tracking")
    friction = MarginKey.resolve(arm, "disturbance.frictionloss", "--margin")
    assert friction.reference == 1.0 and friction.reference_source == "assume.frictionloss"
    assert friction.direction == (1.0, 0.5) and friction.setting(3.0) == [3.0, 1.5]
    payload = MarginKey.resolve(arm, "plant.payload_mass", "--margin")
    assert (payload.reference, payload.reference_source) == (0.5, "assume.payload_mass")
    assert payload.override(0.75) == "plant.payload_mass=0.75"
    undeclared = MarginKey.resolve(
        resolved("arm_tracking", ("assume.payload_mass=-1",)), "plant.payload_mass", "--margin"
    )
    assert undeclared.reference == 0.5  # the file's value, and it says so
    assert undeclared.reference_source == (
        "the file's plant.payload_mass (assume.payload_mass is not declared)"
    )
    delay = MarginKey.resolve(resolved("cart_ism_mpc"), "sensing.delay", "--margin")
    assert delay.integer and delay.setting(3.0) == 3 and delay.first_hi(0) == 1.0


@pytest.mark.parametrize(
    ("key", "message"),
    [
        ("plant.nosuch", "--margin: unknown key 'plant.nosuch'. Valid keys here: ['actuation',"),
        ("disturbance.kind", "disturbance.kind is not a number or a list of numbers"),
        ("mpc.Q", "mpc.Q is not a number or a list of numbers"),
        ("sim.x0[0]", "give the whole key sim.x0"),
        ("sim.seed", "sim.seed is set per run from --seed"),
        ("mpc.gamma", "the reference -1 (the file's mpc.gamma) is negative; give --bracket"),
    ],
)
def test_a_key_that_is_no_scalar_number_is_refused(key, message):
    with pytest.raises(ConfigError) as info:
        MarginKey.resolve(resolved("cart_ism_mpc"), key, "--margin")
    assert message in str(info.value) and "\n" not in str(info.value)


# -- the command line: one line, exit 2, nothing written ------------------------------------


def run_cli(argv: list[str]) -> int:
    return campaign.main(campaign.parse_args(argv))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--margin", W, "--bracket", "2,1"], "--bracket 2,1: expected finite 0 <= LO < HI"),
        (["--margin", W, "--bracket", "x"], "--bracket x: expected two numbers LO,HI"),
        (["--margin", W, "--margin-tol", "0"], "--margin-tol must be in (0, 1)"),
        (["--margin", W, "--over", "sim.duration=1:2"], "--over sim.duration=1:2: expected"),
        (["--margin", W, "--grid", "mpc.horizon=2,3"], f"--margin {W}: --grid (the margin's"),
        (["--bracket", "1,2", "--runs", "1"], "--bracket applies to --margin KEY only"),
        (["--margin", "plant.nosuch"], "--margin plant.nosuch: unknown key 'plant.nosuch'"),
        (["--margin", "disturbance.kind"], "disturbance.kind is not a number or a list"),
        (["--margin", W, "--vary", f"{W}=uniform(0,1)"],
         f"--margin {W}: {W} is also set by --vary {W}=uniform(0,1)"),
        (["--margin", W, "--set", f"{W}=2"], f"--margin {W}: {W} is also set by --set {W}=2"),
        (["--margin", W, "--over", f"{W}=0:1:3"], f"--over {W}=0:1:3: {W} is the --margin key"),
    ],
)  # fmt: skip
def test_bad_margin_input_is_one_line_exit_2_and_writes_nothing(tmp_path, capsys, args, message):
    out = tmp_path / "never"
    assert run_cli(["cart_ism_mpc", *args, "--out", str(out)]) == 2
    captured = capsys.readouterr()
    lines = captured.err.strip().splitlines()
    assert len(lines) == 1 and lines[0].startswith("mpcism-mj: error: ") and message in lines[0]
    assert not out.exists() and captured.out == "" and not list(tmp_path.iterdir())


# -- the boundary figure --------------------------------------------------------------------


def synthetic_margin(over: float, failing: float | None) -> Margin:
    passing = 0.98 * failing if failing else 4.0
    points = [Point(1.0, 1.0, 2, 0, 0, 0, 0, 0), Point(passing, passing, 2, 0, 0, 0, 0, 0)]
    if failing:
        points.append(Point(failing, failing, 2, 1, 1, 0, 0, 0))
    return Margin(
        config="cart_ism_mpc", key=W, on="violation", unit="N", reference=1.0,
        reference_source="assume.matched_amplitude", bracket=(1.0, failing or 4.0), tol=0.02,
        runs_per_point=2, points=tuple(points), failing=failing, passing=passing,
        outcome="converged" if failing else "no failure", lower_fails=False,
        over={"disturbance.unmatched_bound": over},
    )  # fmt: skip


def test_the_boundary_figure_has_units_labels_references_and_a_legend(tmp_path):
    margins = (synthetic_margin(0.0, 3.7), synthetic_margin(0.05, 3.2), synthetic_margin(0.1, None))
    boundary = Boundary("disturbance.unmatched_bound", "m/s", 0.02, "assume.unmatched_bound",
                        (0.0, 0.05, 0.1), margins)  # fmt: skip
    fig = figures.margin_boundary(boundary, tmp_path, "cart_ism_mpc")
    assert (tmp_path / "margin_boundary.png").stat().st_size > 10_000
    ax = fig.axes[0]
    assert ax.get_xlabel() == "disturbance.unmatched_bound [m/s]"
    assert ax.get_ylabel() == f"{W} at failure [N]"
    assert "cart_ism_mpc: true-constraint violation boundary" in ax.get_title()
    legend = [t.get_text() for t in ax.get_legend().get_texts()]
    assert "reference: assume.matched_amplitude" in legend
    assert "reference: assume.unmatched_bound" in legend
    assert "no failure up to" in legend  # the third point found none
    vertical = [line for line in ax.get_lines() if list(line.get_xdata()) == [0.02, 0.02]]
    assert len(vertical) == 1  # the assumed unmatched bound, as a line


# -- on the cart: the margin found, checked by separate runs --------------------------------


def run_command(command: str) -> dict:
    """The ``mpcism-mj run CONFIG --set ...`` command, in-process: its metrics."""
    words = shlex.split(command)
    overrides = [words[j + 1] for j, w in enumerate(words) if w == "--set"]
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return mpcism_mj.run(words[2], overrides)[2]


def violated(metrics: dict) -> bool:
    status = metrics["status"].split("+")
    return "constraint_violated" in status or metrics["max_state_violation"] > 0


@pytest.mark.slow  # about 3 s: a pool and about ten cart runs of 5 s
def test_the_cart_margin_fails_at_its_failing_value_and_passes_below(tmp_path, capsys):
    out = tmp_path / "m"
    argv = ["cart_ism_mpc", "--margin", W, *SHORT, "--runs", "2", "--workers", "1"]
    assert run_cli([*argv, "--vary", "sim.x0[0]=uniform(-2.3,-2.1)", "--out", str(out)]) == 0
    record = json.loads((out / "margin.json").read_text())
    result = record["result"]
    failing, passing = result["failing"], result["passing"]
    assert result["reference"] == 1.0 and result["reference_source"] == "assume.matched_amplitude"
    assert failing - passing <= 0.01 * failing and result["runs_per_point"] == 2
    assert result["margin"] == failing / 1.0 > 1
    # the folder's commands, run on their own: a run fails at the failing value, none passes
    # at the largest passing value (the two runs of each point by their seeds and starts)
    points = {p["value"]: p for p in result["points"]}
    assert violated(run_command(points[failing]["failing_command"]))
    runs = [json.loads(f.read_text()) for f in (out / "runs").glob("*.json")]
    at_passing = [r for r in runs if r["row"][W] == passing]
    assert len(at_passing) == 2
    assert not any(violated(run_command(r["command"])) for r in at_passing)
    assert points[1.0]["failed"] is False  # the assumption itself passes
    stdout = capsys.readouterr().out
    assert f"margin cart_ism_mpc: {W} fails at" in stdout and "margin folder:" in stdout
    assert "# fails at" in (out / "margin.md").read_text()
    assert record["provenance"]["versions"]["mpcism_mj"] == mpcism_mj.__version__


@pytest.mark.slow  # about 2 s
def test_a_design_that_fails_within_its_assumption_says_so(tmp_path, capsys):
    # starting at x0 = [2.9, 2.9], 0.1 from the bound and moving towards it: any W fails
    argv = ["cart_ism_mpc", "--margin", W, "--set", "sim.x0=[2.9,2.9]", "--set", "sim.duration=1"]
    assert run_cli([*argv, "--workers", "1", "--out", str(tmp_path / "m")]) == 0
    stdout = capsys.readouterr().out
    assert "the design fails within its assumption" in stdout and "(margin < 1)" in stdout


@pytest.mark.slow  # about 4 s: three bisections
def test_the_boundary_folder_holds_the_figure_and_every_margin(tmp_path):
    found = margin.find_boundary(
        "cart_ism_mpc", W, "disturbance.unmatched_bound=0:0.04:3",
        sets=("sim.duration=5",), bracket=(2.0, 6.0), tol=0.05, workers=1, out=tmp_path / "b",
    )  # fmt: skip
    assert isinstance(found, Boundary) and len(found.margins) == 3
    assert all(m.failing is not None and 2.0 < m.failing <= 6.0 for m in found.margins)
    assert {p.name for p in (tmp_path / "b").iterdir()} >= {"margin.json", "margin.md",
                                                            "margin_boundary.png"}  # fmt: skip


def test_find_margin_is_exported_with_the_campaign_api():
    from mpcism_mj import campaign as api

    assert api.find_margin is margin.find_margin and api.Margin is Margin
    assert Path(margin.__file__).name == "margin.py"


@pytest.mark.mutation
def test_the_threshold_test_notices_a_bisection_that_stops_early(monkeypatch):
    from mpcism_mj.campaign import margin_search

    monkeypatch.setattr(margin_search, "_close", lambda *args: True)  # no bisection at all
    with pytest.raises(AssertionError):
        test_bisection_brackets_a_known_threshold_to_its_tolerance(3.3)


@pytest.mark.slow  # about 3 s
def test_sigint_during_the_search_writes_nothing(tmp_path, capsys):
    out = tmp_path / "m"

    def interrupt_after_the_first_runs() -> None:
        deadline = time.monotonic() + 30
        while time.monotonic() < deadline:  # the hidden folder holds run files by then
            if any(tmp_path.glob(".partial-*/runs/*.json")):
                break
            time.sleep(0.05)
        os.kill(os.getpid(), signal.SIGINT)

    killer = threading.Thread(target=interrupt_after_the_first_runs)
    killer.start()
    argv = ["cart_ism_mpc", "--margin", W, *SHORT, "--runs", "2", "--workers", "1"]
    assert run_cli([*argv, "--quiet", "--out", str(out)]) == 130
    killer.join()
    err = capsys.readouterr().err.strip().splitlines()
    assert err == ["mpcism-mj: margin search stopped by SIGINT; nothing was written"]
    assert not list(tmp_path.iterdir())  # neither DIR nor its hidden folder
