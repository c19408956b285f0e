"""``mpcism-mj campaign``: many runs of one controller file, gathered into one table
(``docs/campaigns.md``).

    mpcism-mj campaign CONFIG --runs N [--seed S] [--vary KEY=DIST ...] [--grid KEY=V1,V2,...]
        [--set KEY=VALUE ...] [--workers K | --scheduler ADDRESS] [--out DIR] [--resume]
        [--fail-on-violation] [--keep-traces] [--search OBJECTIVE] [--tradeoff X,Y]
    mpcism-mj campaign CONFIG --margin KEY [--margin-on violation|alarm] [--margin-tol TOL]
        [--bracket LO,HI] [--over KEY2=a:b:n] [--runs N --seed S --vary ... --set ...]

A plan of (run index, overrides, seed) is made up front (``plan``: the seed rule) and every
run's configuration is loaded and checked before anything runs or is written
(``preflight``); the plan stores each run's ``config_hash`` (and its model file's SHA-256), so
``--resume`` can tell that the controller file, the model or the package changed
(``resume``). The runs go through one pure worker (``worker.run_one``) on a local process
pool or an existing Dask cluster (``backends``), each finished run stored at once
(``execute``); after the last run, the table, ``summary.md`` and the figures (``report``,
``figures``). ``--search min:<metric>`` replaces sampling by CMA-ES over the ``--vary`` box
(``search``). ``--margin KEY`` bisects one scalar key for the smallest value at which the
plan fails (``margin``, ``margin_search``, ``margin_report``; ``find_margin`` from Python).
The command line and its exit statuses: ``cli``; stop signals: ``stop``.

The package sits above ``api`` (a run is ``api.run``); nothing below it imports it. Its
``__init__`` imports nothing at once, so that a pool worker importing ``worker`` pays for the
worker alone.
"""

from __future__ import annotations

import importlib
from typing import Any

_LAZY = {
    "Boundary": "margin",
    "Margin": "margin",
    "add_parser": "cli",
    "find_boundary": "margin",
    "find_margin": "margin",
    "main": "cli",
    "parse_args": "cli",
    "run_one": "worker",
}


def __getattr__(name: str) -> Any:
    if name in _LAZY:
        return getattr(importlib.import_module(f"{__name__}.{_LAZY[name]}"), name)
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "Boundary",
    "Margin",
    "add_parser",
    "find_boundary",
    "find_margin",
    "main",
    "parse_args",
    "run_one",
]
