"""The cart's four controller files give the traces main gave before the vector core.

``tests/data/reference/`` holds each file's trace and scalar metrics as produced at commit
663efe7 (single-input code). Single-input fields were (rows,) there and are (rows, 1) now.
The comparison is exact (``assert_array_equal``): the generalisation to m inputs and n
states keeps the cart's floating-point operations in the same order. They are the design
before issue 8, reached with ``mpc.design = 'nominal'`` (and ``allocation.rule =
'threshold'``): that design must stay reproducible, the "before" of docs/reproduction.md.
"""

import json
from pathlib import Path

import numpy as np
import pytest

from mpcism_mj import run

REFERENCE = Path(__file__).parent / "data" / "reference"
FILES = ("cart_ism_mpc", "cart_multirate", "cart_multirate_friction", "cart_event_triggered")
# The design of the stored traces: the nominal one (the robust design of docs/guarantees.md
# moves the cart's numbers, by design) and the threshold allocation rule.
BEFORE = ["mpc.design='nominal'"]
BEFORE_MULTIRATE = [*BEFORE, "allocation.rule='threshold'"]


@pytest.fixture(scope="module", params=FILES)
def pair(request):
    name = request.param
    with np.load(REFERENCE / f"{name}.npz") as stored:
        old = {k: stored[k] for k in stored.files}
    _, result, metrics = run(name, BEFORE_MULTIRATE if "multirate" in name else BEFORE)
    return name, old, result.trace, metrics


def test_trace_is_identical_to_the_single_input_code(pair):
    name, old, new, _ = pair
    for key, before in old.items():
        after = new[key]
        if before.ndim == 1 and after.ndim == 2:
            assert after.shape == (len(before), 1), (name, key)
            after = after[:, 0]
        np.testing.assert_array_equal(after, before, err_msg=f"{name}: {key}")


def test_metrics_are_the_single_input_codes(pair):
    name, _, _, metrics = pair
    old = json.loads((REFERENCE / f"{name}.json").read_text())
    for key, before in old.items():
        after = metrics[key]
        assert after == pytest.approx(before, rel=1e-12, abs=1e-15), (name, key)
