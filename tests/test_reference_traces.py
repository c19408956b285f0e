"""Every shipped controller file, and the cart's design before issue 8, give the stored runs.

``tests/data/reference/`` holds each reference's trace and scalar metrics and
``versions.json`` the environment each was recorded in (``tests/record_references.py``).
The comparison is the one rule of ``tests/trace_rule.py``: exact under the lock, within a
stated relative tolerance under any other allowed versions. A change of the code that moves
a shipped run's numbers fails here; an intended one re-records the reference in its commit.

The four cart references (``mpc.design = 'nominal'``, 10 s) go back to commit 663efe7, the
single-input code before the vector core: ``versions.json`` says how they were carried over
to the lock.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from mpcism_mj import run
from mpcism_mj.resources import shipped_names
from tests.trace_rule import assert_metrics_match, assert_trace_matches

REFERENCE = Path(__file__).parent / "data" / "reference"
INDEX = json.loads((REFERENCE / "versions.json").read_text())["references"]


# The cart's references stay in the default suite (about 3 s, the newest-releases CI step sees
# them under the cross-version rule); the arms' and the two carts' are ``-m slow``.
PARAMS = [
    key
    if key.removeprefix("shipped/").startswith("cart")
    else pytest.param(key, marks=pytest.mark.slow)
    for key in sorted(INDEX)
]


@pytest.fixture(scope="module", params=PARAMS)
def pair(request):
    key = request.param
    entry = INDEX[key]
    with np.load(REFERENCE / f"{key}.npz") as stored:
        old = {k: stored[k] for k in stored.files}
    _, result, metrics = run(entry["config"], entry["overrides"])
    return key, entry["environment"], old, result.trace, metrics


def test_every_shipped_file_has_a_reference():
    assert {k.removeprefix("shipped/") for k in INDEX if k.startswith("shipped/")} == set(
        shipped_names("controllers", ".toml")
    )


def test_trace_is_the_stored_one(pair):
    key, recorded, old, new, _ = pair
    assert_trace_matches(new, old, recorded, key)


def test_metrics_are_the_stored_ones(pair):
    key, recorded, _, _, metrics = pair
    stored = json.loads((REFERENCE / f"{key}.json").read_text())
    assert_metrics_match(metrics, stored, recorded, key)


def test_the_rule_sees_a_change_of_one_ulp_in_the_same_environment_only():
    from tests.trace_rule import environment

    with np.load(REFERENCE / "cart_ism_mpc.npz") as stored:
        x = stored["x"]
    nudged = x.copy()
    nudged[1000, 0] = np.nextafter(x[1000, 0], np.inf)
    with pytest.raises(AssertionError):
        assert_trace_matches({"x": nudged}, {"x": x}, environment(), "same environment")
    other = {**environment(), "mujoco": "0.0.0"}
    assert_trace_matches({"x": nudged}, {"x": x}, other, "another environment")
    nudged[1000, 0] += 2e-9 * np.max(np.abs(x))
    with pytest.raises(AssertionError, match="across versions"):
        assert_trace_matches({"x": nudged}, {"x": x}, other, "another environment")
