"""A campaign's checks before anything is written, in the order of their cost
(``docs/campaigns.md``): the arguments, the extras installed, the backend options and the
campaign folder; then the plan, every run's configuration loaded (its config hash too), each
grid point's first run built and every x0 against its state bounds; a short probe run when
``--search`` or ``--tradeoff`` name metrics; and with ``--resume`` the stored plan and run
files. Any bad input is one ``ConfigError`` line and nothing is made.
"""

from __future__ import annotations

import argparse
import importlib.util
import os
import shlex
import warnings
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from mpcism_mj.campaign import backends, batch_size, resume, stop
from mpcism_mj.campaign.arguments import toml_value
from mpcism_mj.campaign.plan import (
    Base,
    PlannedRun,
    Spec,
    canonical_command,
    check_arguments,
    make_plan,
    planned_run,
    resolve,
    run_label,
    seeds,
)
from mpcism_mj.campaign.search import Objective
from mpcism_mj.campaign.worker import PROVENANCE, flatten
from mpcism_mj.errors import ConfigError


@dataclass(frozen=True)
class Prepared:
    """What the checks decided, before anything is written: the campaign to run.

    ``plan``: every run with its hashes, in index order (None for a search: its runs are
    decided as it goes); ``units``: the state's units, for the figures; ``out``: the
    campaign folder (absolute); ``done``: the indices finished on disk (``--resume``);
    ``notes``: the builds' design warnings, once each; ``tradeoff``: the ``--tradeoff``
    metrics; ``rerun``: which run files on disk are broken and run again (``--resume``);
    ``input_units``: the inputs' units, for the summary's units; ``batchable``: whether
    the batched loop takes every run built here (``running.batch.batchable``) and
    ``trace_bytes`` an upper estimate of one run's trace (``batch_size.trace_bytes``), for
    ``--batch auto``.
    """

    args: argparse.Namespace
    spec: Spec
    objective: Objective | None
    base: Base
    plan: list[PlannedRun] | None
    units: list[str]
    out: Path
    done: frozenset[int] = frozenset()
    notes: tuple[str, ...] = ()
    tradeoff: tuple[str, str] | None = None
    rerun: str | None = None
    input_units: tuple[str, ...] = ()
    batchable: bool = False
    trace_bytes: int = 0

    @property
    def name(self) -> str:
        """The campaign's name: its controller file's stem."""
        return self.base.path.stem

    @property
    def command(self) -> str:
        """The command that makes this plan (``canonical_command``)."""
        return canonical_command(self.spec)

    @property
    def resume_command(self) -> str:
        """The command that continues this campaign in its folder."""
        return f"{self.command} --out {shlex.quote(str(self.out))} --resume"


@dataclass(frozen=True)
class Built:
    """What the builds of ``_check_builds`` tell: the state's and the inputs' units, whether
    the batched loop takes every built run, one run's trace bytes (an upper estimate)."""

    units: list[str]
    inputs: list[str]
    batchable: bool
    trace_bytes: int


def _need(*modules: str) -> None:
    for name in modules:
        if importlib.util.find_spec(name) is None:
            raise ConfigError(f"campaign needs {name}: {backends.EXTRA}")


def prepare(args: argparse.Namespace) -> Prepared:
    """Every check of ``args`` (from ``cli.add_parser``), in the order of their cost;
    ``ConfigError`` on the first bad input."""
    spec = Spec.make(
        args.config,
        args.runs,
        seed=args.seed,
        vary=args.vary,
        grid=args.grid,
        sets=args.overrides,
        search=args.search,
        design=args.design,
    )
    objective = Objective.parse(spec.search) if spec.search else None
    _need("pandas", "pyarrow", *(["cma"] if objective else []))
    tradeoff = _tradeoff_arg(args.tradeoff, spec)
    if args.resume and args.out is None:
        raise ConfigError("--resume needs --out DIR (the campaign folder to continue)")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    if args.batch != batch_size.AUTO and args.batch < 1:
        raise ConfigError(f"--batch must be >= 1 (runs per worker task), got {args.batch}")
    if args.scheduler is not None:
        backends.check_address(args.scheduler)
        backends.check_timeout(args.scheduler_timeout)
    base = Base(spec)
    out = Path(os.path.abspath(args.out or _default_folder(base.path.stem)))
    stored = resume.check_out(out, spec, args.resume)
    out = out.resolve()  # now that its name is known to be fine (resolve: ENAMETOOLONG)
    check_arguments(spec, base)
    with warnings.catch_warnings(record=True) as design_warnings:
        warnings.simplefilter("always")
        if objective is None:
            plan: list[PlannedRun] | None = make_plan(spec, base)
            plan, built = _check_builds(spec, base, plan, range(0, spec.total, spec.runs))
            probe = plan[0]
        else:
            plan = None
            probes, built = _check_builds(spec, base, _probes(spec, base), None)
            probe = probes[0]
        if objective is not None or tradeoff is not None:
            _check_metrics(objective, args.tradeoff, tradeoff, spec, base, probe)
    done: frozenset[int] = frozenset()
    rerun = None
    if stored is not None:
        resume.check_stored_plan(stored, out=out, base=base, plan=plan)
        done, rerun = resume.stored_runs(out=out, spec=spec, base=base, plan=plan)
    return Prepared(
        args=args,
        spec=spec,
        objective=objective,
        base=base,
        plan=plan,
        units=built.units,
        input_units=tuple(built.inputs),
        out=out,
        done=done,
        notes=tuple(dict.fromkeys(str(w.message) for w in design_warnings)),  # once each
        tradeoff=tradeoff,
        rerun=rerun,
        batchable=built.batchable,
        trace_bytes=built.trace_bytes,
    )


def _tradeoff_arg(text: str | None, spec: Spec) -> tuple[str, str] | None:
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"--tradeoff {text}: expected two metric names, X,Y")
    if not spec.axes:
        raise ConfigError(
            f"--tradeoff {text}: the trade-off figure is drawn over the points of a --grid; "
            f"add a --grid or leave --tradeoff out"
        )
    return parts[0], parts[1]


def _default_folder(name: str) -> Path:
    return Path("runs") / f"campaign-{name}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"


def _check_builds(
    spec: Spec, base: Base, runs: list[PlannedRun], first_of: range | None
) -> tuple[list[PlannedRun], Built]:
    """Load every run's configuration (``resolve``: its config hash too), build the runs at
    ``first_of`` (each grid point's first; None: all, the search's probes) and check every
    run's x0 against its state bounds. Returns the runs with their hashes and what the
    builds tell (``Built``). Configurations are not kept: a plan of 10^5 runs would hold
    10^5 of them."""
    from mpcism_mj.running.batch import batchable
    from mpcism_mj.running.build import build

    hashed: list[PlannedRun] = []
    x0s: list[tuple[Any, tuple[float, ...], bool]] = []
    for run in runs:
        stop.check()  # a stop signal whose exception Python ignored
        run, cfg = resolve(base, run)
        hashed.append(run)
        x0s.append(((cfg.plant, cfg.constraints), cfg.sim.x0, cfg.sim.allow_infeasible_x0))
    units: list[str] = []
    inputs: list[str] = []
    bounds = {}
    every_batchable, per_run = True, 0
    for j in first_of if first_of is not None else range(len(runs)):
        _, cfg = resolve(base, hashed[j])
        try:
            stack = build(cfg)
        except ConfigError as exc:
            raise ConfigError(f"{run_label(runs[j])}: {exc}") from None
        units = list(stack.info.state_units)
        inputs = list(stack.info.input_units)
        every_batchable &= batchable(stack)
        rows = stack.schedule.n_steps + 1
        per_run = max(per_run, batch_size.trace_bytes(rows, stack.plant.n, stack.plant.nu))
        bounds[(cfg.plant, cfg.constraints)] = (stack.x_bounds, stack.info)
    for run, (where, x0_list, allow) in zip(hashed, x0s, strict=True):
        known = bounds.get(where)
        if not x0_list or allow or known is None:
            continue
        x_bounds, info = known
        x0 = np.array(x0_list, dtype=float)
        if len(x0) != len(x_bounds):
            continue
        outside = (x0 < x_bounds[:, 0]) | (x0 > x_bounds[:, 1])
        if outside.any():
            j = int(np.flatnonzero(outside)[0])
            args = [d.arg for d in spec.dists if d.key.dotted == "sim.x0"] or ["--vary"]
            raise ConfigError(
                f"{args[0]}: run {run.index} draws sim.x0[{j}] = {x0[j]:g}, outside the state "
                f"bounds [{x_bounds[j, 0]:g}, {x_bounds[j, 1]:g}] of {info.state_names[j]}; "
                f"narrow the range or --set sim.allow_infeasible_x0=true"
            )
    return hashed, Built(units, inputs, every_batchable, per_run)


def _probes(spec: Spec, base: Base) -> list[PlannedRun]:
    """The search box's centre and, per dimension, both ends with the others at the centre."""
    centre = {d.key.text: d.from_unit(0.5) for d in spec.dists}
    probes = [centre]
    for d in spec.dists:
        for z in (0.0, 1.0):
            probes.append({**centre, d.key.text: d.from_unit(z)})
    seed = seeds(spec)[0][0]
    return [planned_run(spec, base, 0, seed, values) for values in probes]


def _probe_metrics(base: Base, probe: PlannedRun) -> dict[str, Any]:
    """The flattened metrics of a short run (two MPC periods) of ``probe``."""
    from mpcism_mj import api

    cfg = base.load(probe.all_overrides())
    short = [*probe.all_overrides(), f"sim.duration={toml_value(2 * cfg.rates.mpc_period)}"]
    with warnings.catch_warnings():  # the probe's own MPC fallbacks are no news
        warnings.filterwarnings("ignore", message="MPC solve failed")
        try:
            _, _, metrics = api.run(base.load(short))
        except ConfigError:
            _, _, metrics = api.run(cfg)
    return {k: v for k, v in flatten(metrics).items() if not k.startswith(PROVENANCE)}


def _check_metrics(
    objective: Objective | None,
    tradeoff_text: str | None,
    tradeoff: tuple[str, str] | None,
    spec: Spec,
    base: Base,
    probe: PlannedRun,
) -> None:
    """``--search`` must name a numeric, non-boolean scalar metric of this scheme, and
    ``--tradeoff`` two numeric columns of the table: a short probe run tells."""
    metrics = _probe_metrics(base, probe)
    numeric = sorted(
        k for k, v in metrics.items() if isinstance(v, int | float) and not isinstance(v, bool)
    )
    if objective is not None and objective.metric not in numeric:
        arg = f"--search {'max' if objective.largest else 'min'}:{objective.metric}"
        if isinstance(metrics.get(objective.metric), bool):
            why = (
                f"'{objective.metric}' is a boolean metric; only numeric, non-boolean scalar "
                f"metrics can be searched"
            )
        else:
            why = f"no scalar metric '{objective.metric}'"
        raise ConfigError(f"{arg}: {why}. Metrics: {numeric}")
    if tradeoff is not None:
        columns = [*spec.varied_keys, *numeric, "run_wall_s"]
        for name in tradeoff:
            if name not in columns:
                kind = "boolean" if isinstance(metrics.get(name), bool) else "no numeric"
                raise ConfigError(
                    f"--tradeoff {tradeoff_text}: {kind} metric '{name}'; a trade-off axis is "
                    f"a varied key or a numeric metric: {columns}"
                )


__all__ = ["Prepared", "prepare"]
