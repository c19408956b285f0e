"""Run folders as data (issue 18): every trace field's declared channels and units
(``running.signals``), the self-describing trace.parquet, and ``mpcism_mj.load`` giving back
the same trace, metrics, signals and config."""

from __future__ import annotations

import json

import numpy as np
import pandas as pd
import pyarrow.parquet as pq
import pytest

import mpcism_mj
from mpcism_mj.errors import ConfigError
from mpcism_mj.running import results
from mpcism_mj.running.signals import UNDECLARED, Channels, describe


@pytest.fixture(scope="module")
def arm_folder(tmp_path_factory):
    stack, result, metrics = mpcism_mj.run("arm_tracking", ["sim.duration=0.3"])
    out = tmp_path_factory.mktemp("arm") / "run"
    results.write(stack, result, metrics, out, figures=())
    return out, stack, result, metrics


def test_a_run_folder_loads_back_with_the_same_numbers_and_units(arm_folder):
    out, stack, result, metrics = arm_folder
    loaded = mpcism_mj.load(out)
    assert list(loaded.trace) == list(result.trace)
    for key, value in result.trace.items():
        np.testing.assert_array_equal(loaded.trace[key], value)  # bit for bit
        assert loaded.trace[key].dtype == value.dtype
    assert loaded.signals == result.signals
    assert loaded.metrics == json.loads((out / "metrics.json").read_text())
    for key in ("tracking_rms", "x_rms", "n_mpc_solves", "state_violation_steps"):
        assert loaded.metrics[key] == metrics[key], key
    assert (loaded.status, loaded.samples, loaded.sim_s) == (
        result.status,
        result.samples,
        result.sim_s,
    )
    np.testing.assert_array_equal(loaded.solve_us, result.solve_us)
    assert loaded.config.to_dict() == stack.config.to_dict()
    assert loaded.config.name == "arm_tracking"
    # the arm's inner-loop fields are accelerations, not torques
    for key in ("v", "v_mpc", "v_ism", "eta"):
        assert loaded.signals[key].units == ("rad/s^2", "rad/s^2"), key
    assert loaded.signals["u_mpc"].units == ("N m", "N m")
    frame = loaded.to_dataframe()
    assert "v[shoulder] [rad/s^2]" in frame.columns and "eta[elbow] [rad/s^2]" in frame.columns
    assert "u[shoulder] [N m]" in frame.columns


def test_the_parquet_copy_describes_itself(arm_folder):
    out, _, result, _ = arm_folder
    table = pq.read_table(out / "trace.parquet")
    frame = pd.read_parquet(out / "trace.parquet")
    expected = result.to_dataframe()
    assert list(frame.columns) == list(expected.columns)
    np.testing.assert_array_equal(frame.to_numpy(), expected.to_numpy())
    field = table.schema.field("v[elbow] [rad/s^2]").metadata
    assert field[b"field"] == b"v" and field[b"unit"] == b"rad/s^2"
    assert field[b"channel"] == b"elbow"
    whole = json.loads(table.schema.metadata[b"mpcism_mj"])
    assert whole["signals"]["x"]["units"] == ["rad", "rad", "rad/s", "rad/s"]
    assert whole["figure"]["x_bounds"][0] == [-1.6, 1.6]


def test_the_loaded_run_plots_with_its_stored_bounds_and_units(arm_folder):
    out, *_ = arm_folder
    figures = mpcism_mj.load(out).plot()
    try:
        assert len(figures) >= 2
        states = figures[0]
        assert "[rad]" in states.axes[0].get_ylabel()
        assert states.get_suptitle().startswith("arm_tracking · scheme ism_mpc")
        ylabels = [fig.axes[0].get_ylabel() for fig in figures]
        assert any("|error|" in label and "[rad]" in label for label in ylabels)  # tracking
        assert any(label.endswith("[N m]") for label in ylabels)  # the inputs
    finally:
        import matplotlib.pyplot as plt

        for fig in figures:
            plt.close(fig)


def test_the_cart_fields_units_and_kinds():
    _, result, _ = mpcism_mj.run("cart_multirate", ["sim.duration=0.4"])
    s = result.signals
    assert s["t"].units == ("s",) and s["t"].channels == ()
    assert s["u_ism_bound"].units == ("N",)
    assert s["w_m"].units == ("N",)
    assert s["sigma"].kind == "sliding" and s["sigma"].units == ("",)  # G x mixes units
    assert s["residual"].kind == "state_norm" and s["update"].kind == "flag"
    assert all(sig.meaning != UNDECLARED for sig in s.values())
    assert list(s) == list(result.trace)


def test_an_undeclared_field_is_said_to_be_so_and_a_declared_width_is_checked():
    ch = Channels(("q", "qd"), ("rad", "rad/s"), ("tau",), ("N m",), ("rad/s^2",))
    trace = {"t": np.zeros(3), "x": np.zeros((3, 2)), "mine": np.zeros((3, 3))}
    out = describe(trace, ch)
    assert out["mine"].meaning == UNDECLARED and out["mine"].channels == ("0", "1", "2")
    assert out["x"].column(1) == "x[qd] [rad/s]"
    declared = describe(trace, ch, {"mine": ("state_norm", "my norm")})
    assert declared["mine"].kind == "state_norm"
    with pytest.raises(ValueError, match="'mine': 3 channel"):
        describe(trace, ch, {"mine": ("accel", "joint accelerations")})


def test_load_names_what_is_missing(tmp_path, arm_folder):
    with pytest.raises(ConfigError, match="no such run folder"):
        mpcism_mj.load(tmp_path / "nowhere")
    out, *_ = arm_folder
    partial = tmp_path / "partial"
    partial.mkdir()
    for name in ("metrics.json", "config.toml", "trace.npz"):
        (partial / name).write_bytes((out / name).read_bytes())
    with pytest.raises(ConfigError, match=r"trace\.json: no such file"):
        mpcism_mj.load(partial)
