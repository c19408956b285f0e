"""The library API from a script: ``run``/``build``/``simulate``, the extension points, the
examples in ``examples/`` and the code blocks of ``docs/api.md``.

``python tests/test_api.py`` runs docs/api.md's python blocks in order in a temporary folder
and prints what each printed (the page's ``text`` blocks are that output).
"""

from __future__ import annotations

import contextlib
import io
import math
import os
import re
import runpy
import sys
import tempfile
from pathlib import Path

import numpy as np
import pytest
import tomli_w

import mpcism_mj
from mpcism_mj.registry import DISTURBANCES, SCHEMES

ROOT = Path(__file__).resolve().parent.parent
EXAMPLES = ROOT / "examples"
DOCS = ROOT / "docs" / "api.md"
SHORT = {"plant": {"model": "cart_spring_damper"}, "sim": {"duration": 0.4}}
MPC_KEYS = ("K", "P", "tightening_radii", "mpc_u_bar")


def example(name: str) -> dict:
    """The globals of ``examples/<name>.py`` (its ``__main__`` guard does not fire)."""
    return runpy.run_path(str(EXAMPLES / f"{name}.py"))


@pytest.fixture(scope="module")
def pd_class() -> type:
    return example("custom_controller")["PD"]


@pytest.fixture
def clean_registries():
    """Registrations made by a test (the docs register 'pulse' and 'lqr') are undone."""
    saved = {reg: dict(reg._entries) for reg in (SCHEMES, DISTURBANCES)}
    yield
    for reg, entries in saved.items():
        reg._entries.clear()
        reg._entries.update(entries)


# (a) the examples ---------------------------------------------------------------------------


@pytest.mark.slow
def test_custom_disturbance_example_ism_rejects_the_pulse(capsys):
    out = example("custom_disturbance")["main"]()
    assert "ISM makes the pulse's effect" in capsys.readouterr().out
    runs = ("ism_on_no_pulse", "ism_on_pulse", "ism_off_no_pulse", "ism_off_pulse")
    for key in runs:  # measured: all four keep |x_i| <= 3 and |u| <= 2 (status ok)
        assert out[key]["constraints_held"], key
    on, off = out["ism_on_pulse"], out["ism_off_pulse"]
    # Measured (seeds 0..4, 10 s): the pulse moves x by at most 0.00120 with the ISM and
    # 0.334 without it, 279x; asserted: 50x (a safety factor of about 5).
    assert on["pulse_effect"] < 0.005
    assert off["pulse_effect"] > 0.1
    assert out["pulse_effect_ratio"] == pytest.approx(off["pulse_effect"] / on["pulse_effect"])
    assert out["pulse_effect_ratio"] > 50
    # Measured: max_dev_nominal with the pulse 0.00099 with the ISM, 1.19 without (1048x to
    # 1317x over seeds 0..4; without the ISM it is W_m sin(x2)'s drift, before t = 4 s).
    assert on["max_dev_nominal"] < 0.005
    assert off["max_dev_nominal"] > 200 * on["max_dev_nominal"]
    # With the ISM the pulse leaves x_RMS unchanged (measured 0.7009399 and 0.7009396: 2.8e-7
    # apart); asserted within 3e-6, ten times that.
    assert on["x_rms"] == pytest.approx(out["ism_on_no_pulse"]["x_rms"], abs=3e-6)


@pytest.mark.slow
def test_custom_controller_example(capsys):
    out = example("custom_controller")["main"]()
    assert "u_tv [N/s]" in capsys.readouterr().out
    pd, mpc = out["pd"], out["mpc_ism"]
    for m in (pd, mpc):  # measured: both keep the constraints (0 violating steps)
        assert m["status"] == "ok"
        assert m["state_violation_steps"] == m["input_violation_steps"] == 0
        assert m["max_abs_u"] <= 2.0 + 1e-12
    assert pd["max_abs_u"] == pytest.approx(2.0)  # the PD saturates at the start (kp 3, kd 2)
    # Measured: x_RMS 0.7009 (MPC/ISM) vs 0.7489 (PD); u_tv 3260 N/s (the sign ISM's
    # chattering) vs 0.50 N/s.
    assert mpc["x_rms"] < pd["x_rms"]
    assert mpc["u_tv_per_s"] > 100 * pd["u_tv_per_s"]
    assert all(k in mpc for k in MPC_KEYS)
    assert not any(k in pd for k in MPC_KEYS)


# (b) run's config argument ---------------------------------------------------------------------


@pytest.mark.slow
def test_run_accepts_name_path_dict_and_config(tmp_path):
    path = tmp_path / "short.toml"
    path.write_text(tomli_w.dumps(SHORT))
    config = mpcism_mj.load_config(SHORT)
    assert config == mpcism_mj.load_config("cart_ism_mpc", ["sim.duration=0.4"])
    sources = [("cart_ism_mpc", ["sim.duration=0.4"]), (str(path), None), (path, None),
               (SHORT, None), (config, None)]  # fmt: skip
    traces = [mpcism_mj.run(source, overrides)[1].trace for source, overrides in sources]
    reference = traces[0]
    assert len(reference["t"]) == 801
    for trace in traces[1:]:
        assert trace.keys() == reference.keys()
        for key, value in reference.items():
            np.testing.assert_array_equal(trace[key], value, err_msg=key)
    assert SHORT == {"plant": {"model": "cart_spring_damper"}, "sim": {"duration": 0.4}}


def test_config_with_overrides_and_scheme():
    config = mpcism_mj.load_config(SHORT)
    seeded = mpcism_mj.load_config(config, ["sim.seed=4"])
    assert (seeded.sim.seed, config.sim.seed) == (4, 0)
    multirate = mpcism_mj.load_config(config, scheme="multirate")
    assert multirate.scheme == "multirate" and multirate.sim == config.sim


# (c) the DataFrame --------------------------------------------------------------------------


@pytest.mark.parametrize("name", ["cart_ism_mpc", "two_carts_ism_mpc"])
def test_dataframe_has_named_columns_with_units(name):
    _, result, _ = mpcism_mj.run(name, ["sim.duration=0.2"])
    df = result.to_dataframe()
    assert len(df) == len(result.trace["t"]) == 401
    n, m = result.trace["x"].shape[1], result.trace["u"].shape[1]
    states = [f"x[{s}] [{u}]" for s, u in zip(result.state_names, result.state_units, strict=True)]
    inputs = [f"u[{s}] [{u}]" for s, u in zip(result.input_names, result.input_units, strict=True)]
    assert (len(states), len(inputs)) == (n, m)
    assert [c for c in df.columns if c.startswith("x[")] == states
    assert [c for c in df.columns if c.startswith("u[")] == inputs
    assert all(re.search(r"\[(m|m/s|rad|rad/s)\]$", c) for c in states)
    assert all(re.search(r"\[(N|N m)\]$", c) for c in inputs)
    np.testing.assert_array_equal(df[states].to_numpy(), result.trace["x"])
    np.testing.assert_array_equal(df[inputs].to_numpy(), result.trace["u"])
    np.testing.assert_array_equal(df["t [s]"].to_numpy(), result.trace["t"])
    if name == "cart_ism_mpc":
        assert states == ["x[slide position] [m]", "x[slide velocity] [m/s]"]
        assert inputs == ["u[force] [N]"]


# (d), (e) a custom controller ------------------------------------------------------------------


def test_custom_controller_has_no_mpc_metrics(pd_class):
    stack, result, metrics = mpcism_mj.run(SHORT, controller=pd_class())
    assert stack.design is None
    assert not any(k in metrics for k in MPC_KEYS)
    assert "max_dev_nominal" not in metrics and math.isnan(metrics["sigma_rms"])
    assert metrics["status"] == "ok" and np.isfinite(metrics["x_rms"])
    assert stack.controller.dt == stack.schedule.dt == 0.0005
    # The PD is what ran: u = sat(-3 x1 - 2 x2, 2) at every sample.
    x = result.trace["x"]
    np.testing.assert_allclose(result.trace["u"][:, 0], np.clip(-3 * x[:, 0] - 2 * x[:, 1], -2, 2))


def test_controller_with_wrong_number_of_inputs_is_refused(pd_class):
    with pytest.raises(mpcism_mj.ConfigError, match=r"it has 1 input, two_carts\.xml has 2"):
        mpcism_mj.run("two_carts_ism_mpc", ["sim.duration=0.2"], controller=pd_class())

    class TwoInputs(mpcism_mj.SimpleController):
        def law(self, t, x):
            return np.zeros(2)

    with pytest.raises(mpcism_mj.ConfigError, match=r"2 inputs, cart_spring_damper\.xml has 1"):
        mpcism_mj.build(mpcism_mj.load_config(SHORT), controller=TwoInputs(2))


# (f) docs/api.md -------------------------------------------------------------------------------


def docs_blocks(text: str) -> list[tuple[str, str | None]]:
    """The page's python blocks in order, each with the text block right after it (or None)."""
    fences = list(re.finditer(r"^```(\w*)\n(.*?)^```\s*$", text, re.M | re.S))
    blocks = []
    for j, fence in enumerate(fences):
        if fence.group(1) != "python":
            continue
        nxt = fences[j + 1] if j + 1 < len(fences) else None
        between = text[fence.end() : nxt.start()] if nxt else ""
        expected = nxt.group(2) if nxt and nxt.group(1) == "text" and not between.strip() else None
        blocks.append((fence.group(2), expected))
    return blocks


def run_docs(folder: Path) -> list[tuple[str, str | None, str]]:
    """Exec the python blocks of docs/api.md in order in one namespace, inside ``folder``:
    (code, expected output or None, printed output) per block."""
    namespace: dict = {"__name__": "api_md"}
    done = []
    previous = os.getcwd()
    os.chdir(folder)
    try:
        for k, (code, expected) in enumerate(docs_blocks(DOCS.read_text())):
            printed = io.StringIO()
            with contextlib.redirect_stdout(printed):
                # as a script of its own: not under this file's ``from __future__`` imports
                name = f"docs/api.md python block {k + 1}"
                block = compile(code, name, "exec", dont_inherit=True)
                exec(block, namespace)
            done.append((code, expected, printed.getvalue()))
    finally:
        os.chdir(previous)
    return done


NUMBER = re.compile(r"-?\d+(?:\.\d+)?(?:e[-+]?\d+)?")


def same_output(expected: str, printed: str) -> bool:
    """Equal text, numbers equal to 0.1 % (or 1e-9 absolute)."""
    if NUMBER.sub("#", expected).split() != NUMBER.sub("#", printed).split():
        return False
    pairs = zip(NUMBER.findall(expected), NUMBER.findall(printed), strict=True)
    return all(math.isclose(float(a), float(b), rel_tol=1e-3, abs_tol=1e-9) for a, b in pairs)


@pytest.mark.slow
def test_docs_blocks_run(tmp_path, clean_registries):
    done = run_docs(tmp_path)
    assert len(done) >= 15
    for k, (code, expected, printed) in enumerate(done, start=1):
        if "print(" in code:
            assert expected is not None, f"block {k} prints but has no text block after it"
        if expected is not None:
            assert same_output(expected, printed), f"block {k}:\n{printed}\n!=\n{expected}"
    assert (tmp_path / "runs" / "demo" / "metrics.json").is_file()


if __name__ == "__main__":
    with tempfile.TemporaryDirectory() as tmp:
        for k, (code, _, printed) in enumerate(run_docs(Path(tmp)), start=1):
            first = code.strip().splitlines()[0]
            sys.stdout.write(f"--- block {k}: {first}\n{printed}")
