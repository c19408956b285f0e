"""One call from a controller name to metrics: load, build, simulate, measure."""

from __future__ import annotations

from typing import Any

from mpcism_mj import config as config_mod
from mpcism_mj import metrics as metrics_mod
from mpcism_mj.loop import Result, simulate
from mpcism_mj.stack import Stack, build


def run(
    name_or_path: str,
    overrides: list[str] | None = None,
    progress: bool = False,
    scheme: str | None = None,
) -> tuple[Stack, Result, dict[str, Any]]:
    """Run a controller file (shipped name or path) with ``KEY=VALUE`` overrides; ``scheme``
    runs it under another scheme (see ``config.load``)."""
    stack = build(config_mod.load(name_or_path, overrides, scheme=scheme))
    result = simulate(stack, progress=progress)
    return stack, result, metrics_mod.compute(stack, result)
