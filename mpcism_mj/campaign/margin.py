"""``mpcism-mj campaign CONFIG --margin KEY``: the margin to failure of one scalar key, the
smallest value at which the plan fails (``docs/campaigns.md``, "Margin to failure").

The plan is the campaign's (``--runs``, ``--seed``, ``--vary``, ``--set``: its seeds and
starts); at each value t of the key every run of the plan runs, as one batch on the
campaign's backend, and t fails when any run fails:

* ``on = 'violation'`` (default): a true constraint violated (status
  ``constraint_violated``, ``max_state_violation > 0`` or ``max_input_violation > 0``);
* ``on = 'alarm'``: the residual monitor's alarm (``mpc_residual_periods_above > 0`` or
  ``residual_steps_above > 0``);

and a diverged or errored run fails either way. The search is ``margin_search.search``
(bisection to a relative tolerance). The robustness margin is t_fail / reference, the
reference being the key's ``[assume]`` counterpart when declared, else the file's value
(``Margin.reference_source`` says which). ``over`` (``--over KEY2=a:b:n``) repeats the
search at n values of a second key: the failure boundary (``Boundary``, figure
``margin_boundary.png``).

Files (``margin_report``): ``margin.json``, ``margin.md``, ``runs/<index>.json`` (every run,
with its command) and with ``over`` ``margin_boundary.png``, in a folder that appears only
when complete (``results.atomic_folder``).
"""

from __future__ import annotations

import argparse
import contextlib
import sys
import tempfile
import time
from collections.abc import Iterator
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any, cast

from mpcism_mj.campaign import backends, figures, margin_report, report
from mpcism_mj.campaign.execute import SEED_RULE, execute
from mpcism_mj.campaign.margin_search import (
    DEFAULT_TOL,
    ON,
    Boundary,
    Margin,
    MarginKey,
    Point,
    parse_over,
    search,
)
from mpcism_mj.campaign.plan import PlannedRun, canonical_command
from mpcism_mj.campaign.preflight import Prepared, prepare
from mpcism_mj.campaign.stop import Stopper
from mpcism_mj.errors import ConfigError
from mpcism_mj.running import provenance, results


@dataclass(frozen=True)
class Options:
    """A margin search's arguments (the CLI's ``--margin`` options, ``find_margin``'s)."""

    config: str
    key: str
    runs: int = 1
    seed: int = 0
    vary: tuple[str, ...] = ()
    sets: tuple[str, ...] = ()
    on: str = "violation"
    bracket: tuple[float, float] | None = None
    tol: float = DEFAULT_TOL
    over: str | None = None
    workers: int | None = None
    scheduler: str | None = None
    scheduler_timeout: float = 10.0
    out: Path | None = None
    keep_traces: bool = False
    quiet: bool = True

    def check(self) -> None:
        """The margin options on their own (one-line ``ConfigError``)."""
        if self.on not in ON:
            raise ConfigError(f"--margin-on must be one of {list(ON)}, got '{self.on}'")
        if not 0 < self.tol < 1:
            raise ConfigError(f"--margin-tol must be in (0, 1) (relative), got {self.tol:g}")
        parse_over(self.over)

    def namespace(self, out: Path) -> argparse.Namespace:
        """The campaign's arguments of this plan, for its checks (``preflight.prepare``)."""
        return argparse.Namespace(
            config=self.config,
            runs=self.runs,
            seed=self.seed,
            vary=list(self.vary),
            grid=[],
            overrides=list(self.sets),
            search=None,
            design=None,
            tradeoff=None,
            resume=False,
            out=out,
            workers=self.workers,
            scheduler=self.scheduler,
            scheduler_timeout=self.scheduler_timeout,
            keep_traces=self.keep_traces,
            quiet=self.quiet,
            batch=1,
        )


def find_margin(config: str, key: str, **options: Any) -> Margin:
    """The margin to failure of ``key`` in the controller file ``config`` (a shipped name or
    a TOML path), over the plan of ``runs``, ``seed``, ``vary`` and ``sets`` (as for the
    campaign). Options: ``on`` ('violation' | 'alarm'), ``bracket`` (lo, hi), ``tol``
    (relative), ``workers`` or ``scheduler``, ``out`` (the folder to write, None: none)."""
    if options.get("over") is not None:
        raise ConfigError("find_margin: over= draws a boundary, call find_boundary")
    return cast(Margin, run(Options(config, key, **options)))


def find_boundary(config: str, key: str, over: str, **options: Any) -> Boundary:
    """The failure boundary of ``key`` over ``over`` (``'KEY2=a:b:n'``): ``find_margin`` at
    each of the n values of KEY2 from a to b."""
    return cast(Boundary, run(Options(config, key, over=over, **options)))


def run(options: Options, stopper: Stopper | None = None) -> Margin | Boundary:
    """Check ``options``, run the search on the backend, write the folder ``options.out``
    (when given) and return the result. ``ConfigError`` for bad input (nothing written),
    ``stop.Interrupted`` after a stop signal (nothing written)."""
    with contextlib.ExitStack() as stack:
        stopper = stopper or stack.enter_context(Stopper())
        return _run(options, stopper, stack)


def default_folder(config: str) -> Path:
    """``runs/margin-<config>-<timestamp>``."""
    stem = Path(config).stem
    return Path("runs") / f"margin-{stem}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"


def _run(options: Options, stopper: Stopper, stack: contextlib.ExitStack) -> Margin | Boundary:
    started = time.perf_counter()
    options.check()
    store = options.out
    if store is None:
        store = Path(stack.enter_context(tempfile.TemporaryDirectory(prefix="margin-")))
    with stopper.immediate():
        p = prepare(options.namespace(store))
        keys = _keys(options, p)
        units = margin_report.units_of(p)
        backend = (
            backends.dask(options.scheduler, options.scheduler_timeout)
            if options.scheduler
            else backends.local(options.workers)
        )
    stack.callback(backend.close)
    folder = stack.enter_context(_folder(options.out, store))
    (folder / "runs").mkdir(exist_ok=True)
    driver = _Driver(p, options, backend, stopper, folder)
    key, over = keys
    if over is None:
        result: Margin | Boundary = driver.margin(key, [], units)
    else:
        over_key, values = over
        margins = []
        for value in values:
            extra = [over_key.override(value)]
            point_key = MarginKey.resolve(
                p.base.load([*p.base.sets, *extra]).to_dict(),
                key.text,
                f"--margin {key.text}",
                bracket=options.bracket is not None,
            )
            found = driver.margin(point_key, extra, units, {over_key.text: over_key.setting(value)})
            margins.append(found)
        result = Boundary(
            over_key.text,
            margin_report.unit(over_key.text, units),
            over_key.reference,
            over_key.reference_source,
            tuple(values),
            tuple(margins),
        )
    if options.out is not None:
        with stopper.immediate():
            meta = _meta(p, options, backend.name, result, started)
            margin_report.write(folder, meta, result, p.name)
            if isinstance(result, Boundary):
                figures.margin_boundary(result, folder, p.name)
    return result


@contextlib.contextmanager
def _folder(out: Path | None, store: Path) -> Iterator[Path]:
    if out is None:
        yield store
        return
    with results.atomic_folder(out) as folder:
        yield folder


def _keys(options: Options, p: Prepared) -> tuple[MarginKey, tuple[MarginKey, list[float]] | None]:
    """The margin key and the --over key with its values; conflicts with the plan's keys."""
    arg = f"--margin {options.key}"
    key = MarginKey.resolve(p.base.resolved, options.key, arg, bracket=options.bracket is not None)
    taken = [(d.arg, d.key.dotted) for d in p.spec.dists]
    taken += [(f"--set {s}", s.partition("=")[0].strip()) for s in p.spec.sets]
    over = None
    if options.over is not None:
        over_text, values = parse_over(options.over) or ("", [])
        over_key = MarginKey.resolve(p.base.resolved, over_text, f"--over {options.over}")
        if over_key.text == key.text:
            raise ConfigError(f"--over {options.over}: {key.text} is the --margin key")
        for where, dotted in taken:
            if dotted == over_key.text:
                raise ConfigError(f"--over {options.over}: {dotted} is also set by {where}")
        over = (over_key, values)
        for value in values:
            _check_loads(p, [over_key.override(value)], f"--over {options.over}")
    for where, dotted in taken:
        if dotted == key.text:
            raise ConfigError(f"{arg}: {key.text} is also set by {where}")
    if options.bracket is not None:
        for end in options.bracket:
            _check_loads(p, [key.override(end)], f"{arg} --bracket")
    else:
        _check_loads(p, [key.override(key.reference)], arg)
    return key, over


def _check_loads(p: Prepared, overrides: list[str], arg: str) -> None:
    try:
        p.base.load([*p.base.sets, *overrides])
    except ConfigError as exc:
        raise ConfigError(f"{arg}: {exc}") from None


class _Driver:
    """Evaluates points of a search: every run of the plan at the key's value, one batch."""

    def __init__(
        self,
        p: Prepared,
        options: Options,
        backend: backends.Backend,
        stopper: Stopper,
        folder: Path,
    ) -> None:
        self.p, self.options, self.backend = p, options, backend
        self.stopper, self.folder = stopper, folder
        self.next_index = 0
        self.checked_alarms = options.on != "alarm"

    def margin(
        self,
        key: MarginKey,
        extra: list[str],
        units: dict[str, list[str]],
        over: dict[str, Any] | None = None,
    ) -> Margin:
        """The search of ``key`` with the overrides ``extra`` on every run."""
        bracket = self.options.bracket
        lo = bracket[0] if bracket else key.reference
        found = search(
            lambda t: self.point(key, t, extra, over or {}),
            lo=lo,
            hi=bracket[1] if bracket else None,
            tol=self.options.tol,
            integer=key.integer,
            bracket=bracket is not None,
            first_hi=key.first_hi(lo),
        )
        return Margin(
            config=self.p.name,
            key=key.text,
            on=self.options.on,
            unit=margin_report.unit(key.text, units),
            reference=key.reference,
            reference_source=key.reference_source,
            bracket=(lo, max(pt.value for pt in found.points)) if bracket is None else bracket,
            tol=self.options.tol,
            runs_per_point=len(self.p.plan or []),
            points=found.points,
            failing=found.failing,
            passing=found.passing,
            outcome=found.outcome,
            lower_fails=found.lower_fails,
            over=dict(over or {}),
        )

    def point(self, key: MarginKey, t: float, extra: list[str], over: dict[str, Any]) -> Point:
        plan = self.p.plan or []
        setting = key.setting(t)
        batch = []
        for run in plan:
            values = {**run.values, **over, key.text: setting}
            overrides = (*run.overrides, *extra, key.override(t))
            batch.append(PlannedRun(self.next_index, run.seed, values, overrides))
            self.next_index += 1
        _check_loads(self.p, [*extra, key.override(t)], f"--margin {key.text} at {setting}")
        rows = execute(
            self.backend,
            batch,
            config=self.p.spec.config,
            out=self.folder,
            keep_traces=self.options.keep_traces,
            stopper=self.stopper,
            on_row=lambda run, row: None,
        )
        if not self.checked_alarms:
            if not any(row.get(c) is not None for row in rows.values() for c in report.ALARMS):
                raise ConfigError(
                    f"--margin-on alarm: {self.p.name} reports no residual monitor "
                    f"({' or '.join(report.ALARMS)}); use --margin-on violation"
                )
            self.checked_alarms = True
        point = margin_report.classify(t, setting, batch, rows, self.options.on, self.p.spec)
        if not self.options.quiet:
            print(margin_report.progress_line(key.text, point), file=sys.stderr, flush=True)
        return point


def _meta(
    p: Prepared, options: Options, backend: str, result: Margin | Boundary, started: float
) -> dict[str, Any]:
    """margin.json: the command, the plan, the backend, the result, provenance."""
    return {
        "command": command(p, options),
        "argv": list(sys.argv),
        "spec": p.spec.to_dict(),
        "margin": {
            "key": options.key,
            "on": options.on,
            "bracket": list(options.bracket) if options.bracket else None,
            "tol": options.tol,
            "over": options.over,
        },
        "seed_rule": SEED_RULE,
        "base_config": p.base.resolved,
        "plan": [r.to_dict() for r in p.plan or []],
        "backend": backend,
        "build_warnings": list(p.notes),
        "finished": datetime.now().isoformat(timespec="seconds"),
        "wall_s": time.perf_counter() - started,
        "provenance": provenance.record(),
        "result": result.to_dict(),
    }


def command(p: Prepared, options: Options) -> str:
    """The command that makes this search (backend and output options left out)."""
    words = [canonical_command(p.spec), "--margin", options.key, "--margin-on", options.on]
    words += ["--margin-tol", f"{options.tol:g}"]
    if options.bracket:
        words += ["--bracket", ",".join(f"{v:g}" for v in options.bracket)]
    if options.over:
        words += ["--over", options.over]
    return " ".join(words)


__all__ = [
    "Boundary",
    "Margin",
    "Options",
    "command",
    "default_folder",
    "find_boundary",
    "find_margin",
    "run",
]
