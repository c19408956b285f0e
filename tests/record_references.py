"""Record the reference traces that ``tests/test_reference_traces.py`` holds the code to.

    python tests/record_references.py            # every reference, under the lock
    python tests/record_references.py NAME ...   # some of them

Run it only when a change of the numbers is intended and explained in its commit, and only in
an environment installed through ``requirements-lock.txt``: the references record that
environment (``versions.json``), and they are exact only there (``tests/trace_rule.py``).

Two sets:
- ``<file>.npz`` / ``<file>.json``: the four cart files under the design before issue 8
  (``mpc.design = 'nominal'``, the threshold allocation rule), 10 s each: the "before" of
  docs/reproduction.md, first recorded at commit 663efe7 (single-input code).
- ``shipped/<file>.npz`` / ``.json``: every shipped controller file as shipped, its first
  ``SHIPPED_DURATION`` seconds.
"""

from __future__ import annotations

import json
import subprocess
import sys
import warnings
from datetime import date
from pathlib import Path

import numpy as np

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE.parent))

from mpcism_mj import run  # noqa: E402
from mpcism_mj.resources import shipped_names  # noqa: E402
from mpcism_mj.running.results import write_json  # noqa: E402
from tests.trace_rule import TIMING, environment  # noqa: E402

REFERENCE = HERE / "data" / "reference"
CART_FILES = ("cart_ism_mpc", "cart_multirate", "cart_multirate_friction", "cart_event_triggered")
SHIPPED_DURATION = 2.0  # [s]: every code path of a file runs by then, at a tenth of the cost


def before_overrides(name: str) -> list[str]:
    """The design of the first references: nominal (and the threshold allocation rule)."""
    extra = ["allocation.rule='threshold'"] if "multirate" in name else []
    return ["mpc.design='nominal'", *extra]


def references() -> dict[str, tuple[str, list[str]]]:
    """Reference path (under ``REFERENCE``, no suffix) -> (controller file, overrides)."""
    out = {name: (name, before_overrides(name)) for name in CART_FILES}
    for name in shipped_names("controllers", ".toml"):
        out[f"shipped/{name}"] = (name, [f"sim.duration={SHIPPED_DURATION}"])
    return out


def scalars(metrics: dict) -> dict:
    """The metrics a reference keeps: everything but the timings and the provenance."""
    return {k: v for k, v in sorted(metrics.items()) if k not in TIMING}


def main(only: list[str]) -> None:
    table = references()
    unknown = sorted(set(only) - set(table))
    if unknown:
        sys.exit(f"unknown references {unknown}; known: {sorted(table)}")
    index_file = REFERENCE / "versions.json"
    index = json.loads(index_file.read_text()) if index_file.is_file() else {"references": {}}
    commit = subprocess.run(
        ["git", "rev-parse", "HEAD"], cwd=HERE, capture_output=True, text=True, check=False
    ).stdout.strip()
    for key in only or sorted(table):
        name, overrides = table[key]
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            _, result, metrics = run(name, overrides)
        path = REFERENCE / key
        path.parent.mkdir(parents=True, exist_ok=True)
        np.savez_compressed(path.with_suffix(".npz"), **result.trace)
        write_json(path.with_suffix(".json"), scalars(metrics))
        index["references"][key] = {
            "config": name,
            "overrides": overrides,
            "environment": environment(),
            "code_commit": commit,
            "recorded": date.today().isoformat(),
        }
        print(f"recorded {key}: {result.samples} samples, status {metrics['status']}")
    write_json(index_file, index)


if __name__ == "__main__":
    main(sys.argv[1:])
