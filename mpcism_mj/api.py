"""The library API: what the CLI does, a script can do.

    import mpcism_mj
    stack, result, metrics = mpcism_mj.run("cart_ism_mpc", ["sim.seed=3"])
    result.to_dataframe()                      # named columns with units

``run`` takes a shipped controller name, a path to a TOML file, a dict of tables (as the
TOML file would hold) or a ``Config``. ``build`` and ``simulate`` are the two halves of a
run; ``build`` takes a user's ``Controller`` and ``Disturbance`` objects
(``docs/api.md``, ``examples/``).
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

from mpcism_mj import config as config_mod
from mpcism_mj.control.base import Controller
from mpcism_mj.plant.disturbances import Disturbance
from mpcism_mj.running import metrics as metrics_mod
from mpcism_mj.running.build import build
from mpcism_mj.running.loop import Result, simulate
from mpcism_mj.running.stack import Stack


def load_config(
    config: str | Path | dict[str, Any] | config_mod.Config,
    overrides: list[str] | None = None,
    scheme: str | None = None,
) -> config_mod.Config:
    """A validated ``Config`` from a name, a path, a dict of tables or a ``Config``;
    ``overrides`` are ``KEY=VALUE`` strings as for ``--set``."""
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
        raw = {k: v for k, v in raw.items() if config_mod.SCHEME_SECTIONS.get(k, scheme) == scheme}
        raw["scheme"] = scheme
    raw = config_mod.apply_overrides(raw, list(overrides or []))
    return config_mod.from_dict(raw, name=name, source=source)


def run(
    config: str | Path | dict[str, Any] | config_mod.Config,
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


__all__ = ["build", "load_config", "run", "simulate"]
