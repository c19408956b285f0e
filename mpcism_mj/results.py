"""The run folder: config.toml, metrics.json, trace.npz and the figures.

Written into a hidden sibling folder first and renamed at the end, so a run folder either
exists whole or not at all.
"""

from __future__ import annotations

import json
import math
import os
import shutil
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from mpcism_mj import plots
from mpcism_mj.errors import ConfigError
from mpcism_mj.loop import Result
from mpcism_mj.stack import Stack


def default_folder(name: str) -> Path:
    """``runs/<config>-<timestamp>`` under the working directory."""
    return Path("runs") / f"{name}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"


def check_target(out: Path) -> None:
    """Refuse a target that exists and is not an empty folder (checked before the run)."""
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise ConfigError(f"--out {out}: exists and is not an empty folder")


def _json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [_json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    return value


def write(stack: Stack, result: Result, metrics: dict[str, Any], out: Path) -> Path:
    """Write the run folder ``out`` atomically; return its path."""
    out = out.resolve()
    check_target(out)
    out.parent.mkdir(parents=True, exist_ok=True)
    tmp = out.parent / f".{out.name}.partial-{os.getpid()}"
    shutil.rmtree(tmp, ignore_errors=True)
    tmp.mkdir()
    try:
        (tmp / "config.toml").write_text(tomli_w.dumps(stack.config.to_dict()))
        (tmp / "metrics.json").write_text(json.dumps(_json_safe(metrics), indent=2) + "\n")
        np.savez_compressed(tmp / "trace.npz", **result.trace)
        if result.samples > 1:
            plots.all_figures(
                result.trace, stack.x_max, stack.u_max, np.array(stack.config.ism.G), tmp
            )
        if out.exists():
            out.rmdir()
        tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise
    return out
