"""The library API: what the CLI does, a script can do.

    import mpcism_mj
    stack, result, metrics = mpcism_mj.run("cart_ism_mpc", ["sim.seed=3"])
    result.to_dataframe()                      # named columns with units

``run`` and ``build`` take a shipped controller name, a path to a TOML file, a dict of
tables (as the TOML file would hold) or a ``Config``. ``build`` and ``simulate`` are the two
halves of a run (``simulate_batch``: many built runs stepped together, each the run
``simulate`` gives); ``build`` takes a user's ``Controller`` and ``Disturbance`` objects
(``docs/api.md``, ``examples/``). Bad input is a one-line ``ConfigError`` (a key, a value, a
file) or ``ControllerError`` (a controller object), never an error from deep inside.
"""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Any

from mpcism_mj import config as config_mod
from mpcism_mj.control.base import Controller
from mpcism_mj.errors import ConfigError
from mpcism_mj.plant.disturbances import Disturbance
from mpcism_mj.running import build as build_mod
from mpcism_mj.running import metrics as metrics_mod
from mpcism_mj.running import trace_files
from mpcism_mj.running.batch import simulate_batch
from mpcism_mj.running.loop import Result, simulate
from mpcism_mj.running.stack import Stack

ConfigSource = str | os.PathLike | dict[str, Any] | config_mod.Config


def load_config(
    config: ConfigSource, overrides: list[str] | None = None, scheme: str | None = None
) -> config_mod.Config:
    """A validated ``Config`` from a name, a path, a dict of tables or a ``Config``;
    ``overrides`` are ``KEY=VALUE`` strings as for ``--set``."""
    overrides = config_mod.check_overrides(overrides)
    if not isinstance(config, str | os.PathLike | dict | config_mod.Config):
        raise ConfigError(
            f"config must be a controller name, a path, a dict of tables or a mpcism_mj.Config "
            f"(mpcism_mj.load_config), got a {type(config).__name__}"
        )
    if isinstance(config, config_mod.Config):
        if not overrides and scheme is None:
            return config
        raw = config.to_dict()
        name, source = config.name, config.source
    elif isinstance(config, dict):
        raw, name, source = config, "config", None
    else:
        return config_mod.load(str(config), overrides, scheme=scheme)
    if scheme is not None:
        raw = config_mod.for_scheme(raw, scheme)
    raw = config_mod.apply_overrides(raw, overrides)
    return config_mod.from_dict(raw, name=name, source=source)


def build(
    config: ConfigSource,
    controller: Controller | None = None,
    extra_disturbances: list[Disturbance] | None = None,
) -> Stack:
    """A ready-to-run ``Stack`` from what ``run`` takes (a name, a path, a dict of tables or a
    ``Config``): the plant, the controller (``controller``: a user's, instead of the file's
    scheme), the schedule and the bounds, all checked before anything runs."""
    return build_mod.build(
        load_config(config), controller=controller, extra_disturbances=extra_disturbances
    )


def run(
    config: ConfigSource,
    overrides: list[str] | None = None,
    progress: bool = False,
    scheme: str | None = None,
    controller: Controller | None = None,
    extra_disturbances: list[Disturbance] | None = None,
) -> tuple[Stack, Result, dict[str, Any]]:
    """Load, build, simulate and measure one run: (stack, result, metrics)."""
    stack = build(
        load_config(config, overrides, scheme),
        controller=controller,
        extra_disturbances=extra_disturbances,
    )
    result = simulate(stack, progress=progress)
    return stack, result, metrics_mod.compute(stack, result)


def load(run_dir: str | os.PathLike) -> Result:
    """A run folder read back (``mpcism-mj run --out DIR`` or ``results.write``): the
    ``Result`` with the same trace and signals (``result.signals``: channels, units,
    meaning), its ``metrics`` (metrics.json) and ``config`` (the resolved config.toml as a
    ``Config``), ``result.plot()`` for its figures. ``counters`` are not stored ({}). A
    missing folder or file is a one-line ConfigError naming it."""
    folder = Path(run_dir)
    if not folder.is_dir():
        raise ConfigError(f"{folder}: no such run folder")
    for name in ("metrics.json", "config.toml"):
        if not (folder / name).is_file():
            raise ConfigError(f"{folder / name}: no such file (not a run folder?)")
    result, name = trace_files.read(folder)
    try:
        result.metrics = json.loads((folder / "metrics.json").read_text())
    except ValueError as exc:
        raise ConfigError(f"{folder / 'metrics.json'}: not JSON: {exc}") from None
    path = folder / "config.toml"
    result.config = config_mod.from_dict(config_mod.read_toml(path), name=name, source=path)
    return result


__all__ = ["build", "load", "load_config", "run", "simulate", "simulate_batch"]
