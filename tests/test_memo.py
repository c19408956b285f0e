"""The design's memo (``mpcism_mj._memo``): a run whose design came from the memo is the run
computed without it, bit for bit; the key tells apart arguments that differ in one bit; a
caller cannot change what the next one gets; what cannot be keyed is computed every time."""

from __future__ import annotations

import json
import types
import warnings

import numpy as np
import pytest

import mpcism_mj
from mpcism_mj import _memo
from mpcism_mj.campaign.report import is_timing
from mpcism_mj.campaign.worker import flatten


def _run(name: str, overrides: list[str]):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, result, metrics = mpcism_mj.run(name, overrides)
    return result, {k: v for k, v in flatten(metrics).items() if not is_timing(k)}


@pytest.mark.parametrize(
    "name",
    [
        "cart_ism_mpc",
        pytest.param("cart_multirate", marks=pytest.mark.slow),
        pytest.param("cart_event_triggered", marks=pytest.mark.slow),
        pytest.param("arm_tracking", marks=pytest.mark.slow),
    ],
)
def test_a_remembered_design_runs_as_a_computed_one(name, monkeypatch):
    overrides = ["sim.duration=0.3", "sim.seed=3"]
    _memo.clear()
    monkeypatch.setenv("MPCISM_MJ_NO_MEMO", "1")
    computed, m_computed = _run(name, overrides)
    monkeypatch.delenv("MPCISM_MJ_NO_MEMO")
    _run(name, ["sim.duration=0.2", "sim.seed=9"])  # fills the memo (another seed, duration)
    filled = sum(len(m) for m in _memo._MEMOS)
    remembered, m_remembered = _run(name, overrides)
    assert filled > 0 and sum(len(m) for m in _memo._MEMOS) == filled  # all hits, no new key
    assert list(computed.trace) == list(remembered.trace)
    for key in computed.trace:
        np.testing.assert_array_equal(computed.trace[key], remembered.trace[key], err_msg=key)
    assert json.dumps(m_computed) == json.dumps(m_remembered)


def test_the_key_tells_apart_what_differs_and_only_that():
    a = np.array([1.0, 2.0])
    b = a.copy()
    b[1] = np.nextafter(2.0, 3.0)  # one bit
    assert _memo.digest(a, 0.5) == _memo.digest(a.copy(), 0.5)
    assert _memo.digest(a, 0.5) != _memo.digest(b, 0.5)
    assert _memo.digest(0.0) != _memo.digest(-0.0)
    assert _memo.digest(1) != _memo.digest(1.0) != _memo.digest(True)
    assert _memo.digest(a) != _memo.digest(a.reshape(2, 1)) != _memo.digest(a.astype(np.float32))
    assert _memo.digest(a, key="x") != _memo.digest(a, key="y")
    assert _memo.digest(object()) is None


def test_a_caller_cannot_change_what_the_next_one_gets_and_unkeyed_calls_are_computed():
    calls = []

    @_memo.design_memo
    def design(x, scale):
        calls.append(1)
        return {"gain": np.asarray(x) * getattr(scale, "value", scale)}

    first = design(np.ones(3), 2.0)
    first["gain"][:] = -1.0  # a caller writes into its result
    second = design(np.ones(3), 2.0)
    assert len(calls) == 1 and np.array_equal(second["gain"], [2.0, 2.0, 2.0])
    design(np.ones(3), 3.0)
    assert len(calls) == 2
    for _ in range(2):  # not keyable: computed, not remembered
        design(np.ones(3), types.SimpleNamespace(value=2.0))
    assert len(calls) == 4


def test_a_call_that_raises_is_not_remembered():
    calls = []

    @_memo.design_memo
    def design(x):
        calls.append(1)
        raise ValueError("infeasible")

    for _ in range(2):
        with pytest.raises(ValueError):
            design(1.0)
    assert len(calls) == 2 and not design.memo


def test_a_controller_file_is_read_again_when_its_bytes_change_and_each_caller_owns_its_copy(
    tmp_path,
):
    """``config.loading.read_toml`` keeps parsed files by path and content: a rewrite of the
    same size (within the file system's timestamp resolution) is seen; a caller's change to
    its tables is not seen by the next caller."""
    from mpcism_mj.config.loading import read_toml

    path = tmp_path / "c.toml"
    path.write_text("[sim]\nduration = 1.0\n")
    first = read_toml(path)
    first["sim"]["duration"] = 99.0  # the caller's own copy
    assert read_toml(path) == {"sim": {"duration": 1.0}}
    path.write_text("[sim]\nduration = 2.0\n")  # the same size, at once
    assert read_toml(path) == {"sim": {"duration": 2.0}}
    assert mpcism_mj.load_config(str(path), []).sim.duration == 2.0
