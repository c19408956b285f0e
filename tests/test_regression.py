"""Regression campaigns on constraint satisfaction (issue 10): every shipped controller file,
tens of seeded runs each through the campaign runner, zero true-constraint violations and
the documented metric bounds; and one campaign outside the design assumption whose alarms
reach the table. The 1000-run campaigns per cart scheme are in tests/test_campaign.py
(``-m slow``)."""

from __future__ import annotations

import argparse

import pandas as pd
import pytest

from mpcism_mj.campaign import cli as campaign
from mpcism_mj.resources import shipped_names

# The default suite keeps the main job's campaign (about 4 s); every other file's is ``-m slow``
# (CI runs them all), the 7-joint arm's among them (its builds sample the joint box).
FILES = [
    name if name == "cart_ism_mpc" else pytest.param(name, marks=pytest.mark.slow)
    for name in shipped_names("controllers", ".toml")
]
# Each file's scenario, 10 seeds, 1 s (the transient from x(0) is where the constraints are
# closest); the seeds vary the unmatched noise (and the network's draws).
RUNS, DURATION = 10, 1.0


def run_campaign(argv: list[str]) -> int:
    parser = argparse.ArgumentParser()
    campaign.add_parser(parser.add_subparsers(dest="command"))
    return campaign.main(parser.parse_args(["campaign", *argv]))


@pytest.mark.parametrize("name", FILES)
def test_every_shipped_file_holds_its_constraints_over_a_seeded_campaign(tmp_path, name):
    out = tmp_path / name
    argv = [name, "--runs", str(RUNS), "--seed", "7", "--set", f"sim.duration={DURATION}",
            "--workers", "2", "--quiet", "--fail-on-violation", "--out", str(out)]  # fmt: skip
    assert run_campaign(argv) == 0
    frame = pd.read_parquet(out / "runs.parquet")
    assert len(frame) == RUNS and frame["seed"].nunique() == RUNS
    assert (frame["status"] == "ok").all(), frame["status"].tolist()
    assert (frame["max_state_violation"] == 0).all() and (frame["max_input_violation"] == 0).all()
    assert (frame["mpc_fallbacks"] == 0).all()
    if "mpc_residual_periods_above" in frame:  # the design's residual bound held
        assert (frame["mpc_residual_periods_above"] == 0).all()
    if "allocation_retries" in frame:
        assert (frame["allocation_retries"] == 0).all()
    if "torque_saturation_steps" in frame:
        assert (frame["torque_saturation_steps"] == 0).all()


@pytest.mark.slow
def test_a_disturbance_beyond_the_design_bound_is_reported_not_hidden(tmp_path):
    # cart_ism_mpc designed for W_m = 1 N (gamma counts it) facing a constant 1.5 N: the
    # monitor must flag periods whose residual exceeds the gamma they were tightened with.
    out = tmp_path / "beyond"
    argv = ["cart_ism_mpc", "--runs", "6", "--seed", "1", "--set", "sim.duration=2.0",
            "--set", "disturbance.kind='constant'", "--set", "disturbance.matched_amplitude=1.5",
            "--set", "mpc.gamma=0.013", "--workers", "2", "--quiet", "--out", str(out)]  # fmt: skip
    assert run_campaign(argv) == 0  # alarms are not violations
    frame = pd.read_parquet(out / "runs.parquet")
    assert (frame["mpc_residual_periods_above"] > 0).all()
    assert (frame["mpc_residual_worst_ratio"] > 1.0).all()
    assert "monitor alarm" in (out / "summary.md").read_text()
