"""``mpcism-mj campaign``: many runs of one controller file, gathered into one table (SPEC 4.7).

    mpcism-mj campaign CONFIG --runs N [--seed S] [--vary KEY=DIST ...] [--grid KEY=V1,V2,...]
        [--set KEY=VALUE ...] [--workers K | --scheduler ADDRESS] [--out DIR] [--resume]
        [--fail-on-violation] [--keep-traces] [--search OBJECTIVE] [--tradeoff X,Y]

A plan of (run index, overrides, seed) is made up front (``campaign_plan``: the seed rule)
and every run's configuration is loaded and checked before anything runs or is written; the
plan stores each run's ``config_hash`` (and its model file's SHA-256), so ``--resume`` can
tell that the controller file, the model or the package changed. The runs go through one
pure worker (``campaign_worker.run_one``) on a local process pool or an existing Dask cluster
(``campaign_backends``); each finished run is stored at once as ``DIR/runs/<index>.json``
(atomically), so SIGINT / SIGTERM lose nothing finished and ``--resume`` runs only the
indices missing from disk (a run file that is broken or belongs to another run is not a
finished run: it runs again). After the last run: ``runs.parquet``, ``runs.csv``,
``summary.md``, histograms and ``campaign.json`` (``campaign_report``). ``--search
min:<metric>`` replaces sampling by CMA-ES over the ``--vary`` box (``campaign_search``).
Usage and numbers: ``docs/campaigns.md``.

Stop signals: while the campaign plans, checks and writes its report, SIGINT / SIGTERM /
SIGHUP stop it at once (nothing to finish: nothing written before the runs, the runs kept
after them); while runs are in flight the first signal stops submitting and lets the local
pool's running runs finish and be stored, a second stops at once.

Exit status: 0 done; 1 with ``--fail-on-violation`` when a run violated a true constraint,
diverged or errored, or on a failure outside the runs (a worker process died, a Dask cluster
left without workers, a full disk), the finished runs kept; 2 bad input, one line, nothing
written; 130 / 143 / 129 interrupted by SIGINT / SIGTERM / SIGHUP (the finished runs stay on
disk).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import importlib.util
import json
import os
import shlex
import shutil
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable, Iterator
from dataclasses import dataclass, field
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from mpcism_mj.errors import ConfigError
from mpcism_mj.running import campaign_backends as backends
from mpcism_mj.running import campaign_report as report
from mpcism_mj.running import provenance, results
from mpcism_mj.running.campaign_plan import (
    Base,
    PlannedRun,
    Spec,
    check_arguments,
    make_plan,
    planned_run,
    reproduce_command,
    resolve,
    run_label,
    seeds,
    toml_value,
)
from mpcism_mj.running.campaign_search import Objective, search
from mpcism_mj.running.campaign_worker import flatten, one_line, run_one

SEED_RULE = (
    "children = numpy.random.SeedSequence(S).spawn(N); run g*N+i: sim.seed = "
    "int(children[i].generate_state(1)[0]), varied values drawn from "
    "numpy.random.default_rng(children[i]) in --vary order; the same at every grid point"
)
POLL_S = 0.2  # how often the waiting loop looks at the stop flag [s]
MAX_NAMED = 5  # broken run files named in the resume warning
PROVENANCE = "provenance."  # the worker's provenance keys in its row: kept in the run file


class Interrupted(BaseException):
    """A stop signal arrived. A ``BaseException``, as ``KeyboardInterrupt`` is, so that no
    ``except Exception`` on its way (a probe run's, a solver's) takes it for a failure."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


class CampaignFailure(RuntimeError):
    """Something outside the runs failed (a worker process died, a full disk): exit 1."""


STOP_SIGNALS = tuple(
    getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)
)


class Stopper:
    """SIGINT / SIGTERM / SIGHUP handlers for the campaign's duration (main thread only).

    Inside ``immediate()`` (planning, checks, the report) a signal raises ``Interrupted`` at
    once; elsewhere (runs in flight) the first signal only asks to stop, which the waiting
    loop reads, and a second one stops without waiting for the runs in flight.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self.hard = False
        self._immediate = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> Stopper:
        if threading.current_thread() is threading.main_thread():
            for signum in STOP_SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    def _handle(self, signum: int, frame: object) -> None:
        if self.signum is not None:
            self.hard = True
            return
        self.signum = signum
        if self._immediate:
            self._immediate = False  # a second signal, during the clean-up, only marks
            raise Interrupted(signum)

    @contextlib.contextmanager
    def immediate(self) -> Iterator[None]:
        """A block that a stop signal ends at once (``Interrupted``), also one that came just
        before it."""
        if self.signum is not None:
            raise Interrupted(self.signum)
        self._immediate = True
        try:
            yield
        finally:
            self._immediate = False

    @property
    def requested(self) -> bool:
        return self.signum is not None


def _signal_name(signum: int | None) -> str:
    return signal.Signals(signum).name if signum else "a signal"


# -- command line ---------------------------------------------------------------------------


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``campaign`` subcommand to ``subparsers`` (``argparse`` sub-parsers action)."""
    p = subparsers.add_parser(
        "campaign",
        help="many randomized or gridded runs of one controller file",
        description="Run a plan of randomized / gridded runs of one controller file on a local "
        "process pool or a Dask cluster; gather one table (docs/campaigns.md).",
    )
    p.add_argument("config", help="a name in controllers/ or a path to a TOML file")
    p.add_argument(
        "--runs",
        type=int,
        required=True,
        metavar="N",
        help="runs (per grid point); with --search, the search's budget",
    )
    p.add_argument("--seed", type=int, default=0, metavar="S", help="campaign seed (default 0)")
    p.add_argument(
        "--vary",
        action="append",
        default=[],
        metavar="KEY=DIST",
        help="draw KEY per run: uniform(a,b), normal(mu,sigma), choice(v1,v2,...); "
        "KEY may be a list element, sim.x0[0]",
    )
    p.add_argument(
        "--grid",
        action="append",
        default=[],
        metavar="KEY=V1,V2,...",
        help="full factorial over these values, crossed with the N runs",
    )
    p.add_argument(
        "--set",
        dest="overrides",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="override one dotted key for every run, as for `run`",
    )
    where = p.add_mutually_exclusive_group()
    where.add_argument(
        "--workers", type=int, metavar="K", help="local worker processes (default: os.cpu_count())"
    )
    where.add_argument(
        "--scheduler", metavar="ADDRESS", help="an existing Dask scheduler, tcp://HOST:PORT"
    )
    p.add_argument(
        "--scheduler-timeout",
        type=float,
        default=10.0,
        metavar="SECONDS",
        help="how long to try to reach the scheduler, and how long its cluster may have no "
        "workers during the campaign (default 10)",
    )
    p.add_argument(
        "--out",
        type=Path,
        metavar="DIR",
        help="campaign folder (default runs/campaign-<config>-<timestamp>)",
    )
    p.add_argument(
        "--resume",
        action="store_true",
        help="continue the campaign in --out DIR: run only the missing indices",
    )
    p.add_argument(
        "--fail-on-violation",
        action="store_true",
        help="exit 1 when a run violated a true constraint, diverged or errored",
    )
    p.add_argument("--keep-traces", action="store_true", help="write DIR/traces/<index>.npz")
    p.add_argument(
        "--search",
        metavar="OBJECTIVE",
        help="min:<metric> or max:<metric>: CMA-ES over the --vary box for the "
        "worst case, N runs as the budget",
    )
    p.add_argument(
        "--tradeoff",
        metavar="X,Y",
        help="metrics of the grid's trade-off figure (with --grid; default n_up,x_rms when "
        "n_up varies, else x_rms,min_state_margin)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")
    return p


class _Parser(argparse.ArgumentParser):
    def error(self, message: str) -> None:  # one line, status 2, like every bad input
        self.exit(2, f"mpcism-mj: error: {message}\n")


def parse_args(argv: list[str]) -> argparse.Namespace:
    """``argv`` after ``mpcism-mj campaign`` -> the namespace ``main`` takes."""
    parser = _Parser(prog="mpcism-mj")
    add_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["campaign", *argv])


def canonical_command(spec: Spec) -> str:
    """The command that makes this plan (backend and output options left out)."""
    words = ["mpcism-mj", "campaign", spec.config, "--runs", str(spec.runs)]
    words += ["--seed", str(spec.seed)]
    for flag, items in (("--set", spec.sets), ("--grid", spec.grid), ("--vary", spec.vary)):
        for item in items:
            words += [flag, item]
    if spec.search:
        words += ["--search", spec.search]
    return shlex.join(words)


def main(args: argparse.Namespace) -> int:
    """Run the campaign of ``args`` (from ``add_parser``); return the exit status."""
    try:
        with Stopper() as stopper:
            return _campaign(args, stopper)
    except ConfigError as exc:
        print(f"mpcism-mj: error: {exc}", file=sys.stderr)
        return 2
    except CampaignFailure as exc:
        print(f"mpcism-mj: error: {exc}", file=sys.stderr)
        return 1
    except Interrupted as exc:  # before the campaign folder was made
        name = _signal_name(exc.signum)
        print(
            f"mpcism-mj: campaign stopped by {name} before its first run; nothing was written",
            file=sys.stderr,
        )
        return 128 + exc.signum
    except Exception as exc:  # the contract: one line, never a traceback
        print(f"mpcism-mj: error: internal failure ({one_line(exc)})", file=sys.stderr)
        return 1


# -- checks before anything is written ------------------------------------------------------


@dataclass
class Prepared:
    """What the checks decided, before anything is written: the campaign to run."""

    args: argparse.Namespace
    spec: Spec
    objective: Objective | None
    base: Base
    plan: list[PlannedRun] | None  # None for a search: its runs are decided as it goes
    units: list[str]
    out: Path
    done: set[int] = field(default_factory=set)  # indices finished on disk (--resume)
    notes: list[str] = field(default_factory=list)  # the build's design warnings
    tradeoff: tuple[str, str] | None = None
    rerun: str | None = None  # which run files on disk are broken and run again (--resume)

    @property
    def name(self) -> str:
        return self.base.path.stem

    @property
    def command(self) -> str:
        return canonical_command(self.spec)

    @property
    def resume_command(self) -> str:
        return f"{self.command} --out {shlex.quote(str(self.out))} --resume"


def _need(*modules: str) -> None:
    for name in modules:
        if importlib.util.find_spec(name) is None:
            raise ConfigError(f"campaign needs {name}: {backends.EXTRA}")


def _prepare(args: argparse.Namespace) -> Prepared:
    """Every check, in the order of their cost; ``ConfigError`` on the first bad input."""
    spec = Spec.make(
        args.config,
        args.runs,
        seed=args.seed,
        vary=args.vary,
        grid=args.grid,
        sets=args.overrides,
        search=args.search,
    )
    objective = Objective.parse(spec.search) if spec.search else None
    _need("pandas", "pyarrow", *(["cma"] if objective else []))
    tradeoff = _tradeoff_arg(args.tradeoff, spec)
    if args.resume and args.out is None:
        raise ConfigError("--resume needs --out DIR (the campaign folder to continue)")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    if args.scheduler is not None:
        backends.check_address(args.scheduler)
        backends.check_timeout(args.scheduler_timeout)
    base = Base(spec)
    out = Path(os.path.abspath(args.out or _default_folder(base.path.stem)))
    stored = _check_out(out, spec, args.resume)
    out = out.resolve()  # now that its name is known to be fine (resolve: ENAMETOOLONG)
    check_arguments(spec, base)
    with warnings.catch_warnings(record=True) as design_warnings:
        warnings.simplefilter("always")
        if objective is None:
            plan: list[PlannedRun] | None = make_plan(spec, base)
            plan, units = _check_builds(spec, base, plan, range(0, spec.total, spec.runs))
            probe = plan[0]
        else:
            plan = None
            probes, units = _check_builds(spec, base, _probes(spec, base), None)
            probe = probes[0]
        if objective is not None or tradeoff is not None:
            _check_metrics(objective, args.tradeoff, tradeoff, spec, base, probe)
    prepared = Prepared(args, spec, objective, base, plan, units, out, tradeoff=tradeoff)
    prepared.notes = list(dict.fromkeys(str(w.message) for w in design_warnings))  # once each
    if stored is not None:
        _check_stored_plan(stored, prepared)
        prepared.done = _stored_runs(prepared)
    return prepared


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
) -> tuple[list[PlannedRun], list[str]]:
    """Load every run's configuration (``resolve``: its config hash too), build the runs at
    ``first_of`` (each grid point's first; None: all, the search's probes) and check every
    run's x0 against its state bounds. Returns the runs with their hashes and the state
    units. Configurations are not kept: a plan of 10^5 runs would hold 10^5 of them."""
    from mpcism_mj.running.build import build

    hashed: list[PlannedRun] = []
    x0s: list[tuple[Any, tuple[float, ...], bool]] = []
    for run in runs:
        run, cfg = resolve(base, run)
        hashed.append(run)
        x0s.append(((cfg.plant, cfg.constraints), cfg.sim.x0, cfg.sim.allow_infeasible_x0))
    units: list[str] = []
    bounds = {}
    for j in first_of if first_of is not None else range(len(runs)):
        _, cfg = resolve(base, hashed[j])
        try:
            stack = build(cfg)
        except ConfigError as exc:
            raise ConfigError(f"{run_label(runs[j])}: {exc}") from None
        units = list(stack.info.state_units)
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
    return hashed, units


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


def _check_out(out: Path, spec: Spec, resume: bool) -> dict[str, Any] | None:
    """The campaign folder, before anything is planned: without --resume, absent or empty
    and writable (``results.check_target``); with it, a campaign record of the same spec.
    Returns the stored record (--resume) or None."""
    if not resume:
        try:
            taken = out.exists() and (not out.is_dir() or any(out.iterdir()))
        except OSError:  # a name too long, say: check_target names it
            taken = False
        if taken:
            raise ConfigError(f"--out {out}: exists and is not empty; --resume continues it")
        results.check_target(out)
        return None
    results.check_target(out, may_exist=True)
    stored_file = out / "campaign.json"
    if not stored_file.is_file():
        raise ConfigError(f"--resume: {stored_file} not found (not a campaign folder)")
    try:
        stored = json.loads(stored_file.read_text())
    except (OSError, UnicodeDecodeError, json.JSONDecodeError) as exc:
        reason = getattr(exc, "strerror", None) or one_line(exc)
        raise ConfigError(f"--resume: {stored_file} is not readable JSON ({reason})") from None
    shape_ok = (
        isinstance(stored, dict)
        and isinstance(stored.get("spec"), dict)
        and (stored.get("plan") is None or isinstance(stored.get("plan"), list))
    )
    if not shape_ok:
        raise ConfigError(
            f"--resume: {stored_file} is not a campaign record (expected a JSON object with "
            f"'spec' and 'plan'); start a new campaign"
        )
    for key, value in spec.to_dict().items():
        theirs = stored["spec"].get(key)
        if theirs != value:
            raise ConfigError(
                f"--resume: {out} holds another campaign: {key} {theirs!r} there, {value!r} here"
            )
    runs = out / "runs"
    if runs.exists() and not runs.is_dir():
        raise ConfigError(f"--resume: {runs} is not a folder (the campaign's run files)")
    return stored


_ABSENT = "(absent)"


def _first_difference(theirs: Any, ours: Any, key: str = "") -> str | None:
    """``"dotted.key: X there, Y here"`` for the first place where two JSON values differ."""
    if isinstance(theirs, dict) and isinstance(ours, dict):
        for k in [*ours, *(k for k in theirs if k not in ours)]:
            found = _first_difference(
                theirs.get(k, _ABSENT), ours.get(k, _ABSENT), f"{key}.{k}" if key else k
            )
            if found:
                return found
        return None
    if theirs == ours:
        return None
    return f"{key or 'the value'}: {_short(theirs)} there, {_short(ours)} here"


def _short(value: Any, width: int = 60) -> str:
    text = repr(value)
    return text if len(text) <= width else text[: width - 3] + "..."


def _check_stored_plan(stored: dict[str, Any], p: Prepared) -> None:
    """--resume: the resolved configuration of every planned run must be the stored one
    (its config_hash, its model file's hash, its seed, values and overrides); the first run
    that differs is named with the key that differs."""
    stored_file = p.out / "campaign.json"
    advice = "the controller file, the model or the package changed since; start a new campaign"
    if "base_config" not in stored:
        raise ConfigError(
            f"--resume: {stored_file} records no resolved configuration (an older mpcism-mj "
            f"made it), so a changed controller file could not be told; start a new campaign"
        )
    base_diff = _first_difference(stored.get("base_config"), report.json_safe(p.base.resolved))
    if p.plan is None:  # a search: its runs are checked one by one (_stored_runs)
        if base_diff is not None:
            raise ConfigError(
                f"--resume: the resolved configuration differs from {stored_file}'s at "
                f"{base_diff}: {advice}"
            )
        return
    mine = report.json_safe([r.to_dict() for r in p.plan])
    theirs = stored["plan"]
    if theirs == mine:
        return
    if not isinstance(theirs, list):
        raise ConfigError(f"--resume: {stored_file} has no plan: {advice}")
    if len(theirs) != len(mine):
        raise ConfigError(
            f"--resume: the plan in {stored_file} has {len(theirs)} runs, this command's "
            f"{len(mine)}: {advice}"
        )
    for entry, ours in zip(theirs, mine, strict=True):
        if entry == ours:
            continue
        if not isinstance(entry, dict):
            raise ConfigError(f"--resume: run {ours['run']} of {stored_file} is not a plan entry")
        key = next(k for k in [*ours, *entry] if entry.get(k, _ABSENT) != ours.get(k, _ABSENT))
        if key == "config_hash" and entry.get(key) is not None and base_diff is not None:
            detail = base_diff
        elif key == "model_sha256":
            model = p.base.load(p.plan[ours["run"]].all_overrides()).plant.model
            detail = f"{key}: the model file {model} changed"
        else:
            detail = _first_difference(entry.get(key, _ABSENT), ours.get(key, _ABSENT), key)
        raise ConfigError(
            f"--resume: run {ours['run']} differs from the plan in {stored_file} at {detail}: "
            f"{advice}"
        )


def _record_problem(
    file: Path, index: int, seed: int, run: PlannedRun | None
) -> tuple[str | None, dict[str, Any] | None]:
    """Why ``file`` is not the finished run ``index`` of this plan (None if it is), and the
    record. ``run``: the planned run (None for a search: only the seed is known before)."""
    try:
        text = file.read_text()
    except (OSError, UnicodeDecodeError) as exc:
        return f"unreadable: {getattr(exc, 'strerror', None) or one_line(exc)}", None
    if not text.strip():
        return "empty", None
    try:
        record = json.loads(text)
    except json.JSONDecodeError:
        return "not whole JSON (cut short?)", None
    row = record.get("row") if isinstance(record, dict) else None
    worker = record.get("provenance", {}) if isinstance(record, dict) else None
    shape_ok = (
        isinstance(row, dict)
        and isinstance(row.get("status"), str)
        and isinstance(record.get("overrides"), list)
        and isinstance(worker, dict)
    )
    if not shape_ok:
        return "not a run record", None
    if row.get("run") != index:
        return f"holds run {_short(row.get('run'), 20)}", None
    if row.get("seed") != seed:
        return "another seed than the plan's", None
    if run is None:
        return None, record
    if record["overrides"] != run.all_overrides():
        return "other overrides than the plan's", None
    ran = worker.get("config_hash")
    if ran != run.config_hash and not (ran is None and row["status"].startswith("error")):
        return "another configuration (config_hash) than the plan's", None
    return None, record


def _stored_runs(p: Prepared) -> set[int]:
    """The indices whose run files are finished runs of this plan; a run file that is not
    (cut short, empty, another shape, another run's, another configuration's) runs again,
    said in one warning line. A search's stored run that ran another configuration than its
    own overrides give now is refused: the search could not be replayed."""
    folder = p.out / "runs"
    if not folder.is_dir():
        return set()
    run_seeds = [s for s, _ in seeds(p.spec)]
    done: set[int] = set()
    broken: list[str] = []
    for file in sorted(folder.glob("*.json"), key=lambda f: (len(f.stem), f.stem)):
        if not (file.stem.isdigit() and int(file.stem) < p.spec.total):
            continue
        index = int(file.stem)
        seed = run_seeds[index % p.spec.runs]
        run = p.plan[index] if p.plan is not None else None
        problem, record = _record_problem(file, index, seed, run)
        if problem is None and record is not None and run is None:
            _check_searched_run(p, index, record)
        if problem is None:
            done.add(index)
        else:
            broken.append(f"runs/{file.name} ({problem})")
    if broken:
        named = ", ".join(broken[:MAX_NAMED])
        more = f" and {len(broken) - MAX_NAMED} more" if len(broken) > MAX_NAMED else ""
        if len(broken) == 1:
            what = f"1 run file in {folder} is not a finished run of this plan and runs again"
        else:
            what = (
                f"{len(broken)} run files in {folder} are not finished runs of this plan and "
                f"run again"
            )
        p.rerun = f"{what}: {named}{more}"
    return done


def _check_searched_run(p: Prepared, index: int, record: dict[str, Any]) -> None:
    overrides = record["overrides"]
    ran = record["provenance"].get("config_hash")
    if ran is None:
        return
    try:
        now = provenance.config_hash(p.base.load(overrides).to_dict())
    except ConfigError:
        now = None
    if now != ran:
        raise ConfigError(
            f"--resume: run {index} on disk ran another configuration (config_hash) than its "
            f"overrides give now: the controller file or the package changed since, the "
            f"search cannot be replayed; start a new campaign"
        )


def _backend(args: argparse.Namespace) -> backends.Backend:
    if args.scheduler:
        return backends.dask(args.scheduler, args.scheduler_timeout)
    return backends.local(args.workers)


# -- execution ------------------------------------------------------------------------------


def _split_provenance(row: dict[str, Any]) -> tuple[dict[str, Any], dict[str, Any]]:
    """The worker's row -> (its table row, its provenance as nested tables): the versions,
    git commit, config and model hashes stay in the run file, not in the table."""
    table_row: dict[str, Any] = {}
    worker: dict[str, Any] = {}
    for key, value in row.items():
        if not key.startswith(PROVENANCE):
            table_row[key] = value
            continue
        *tables, last = key[len(PROVENANCE) :].split(".")
        node = worker
        for part in tables:
            node = node.setdefault(part, {})
        node[last] = value
    return table_row, worker


def _store(out: Path, config: str, run: PlannedRun, row: dict[str, Any]) -> dict[str, Any]:
    table_row, worker = _split_provenance(row)
    record = {
        "row": table_row,
        "overrides": run.all_overrides(),
        "command": reproduce_command(config, run),
        "provenance": worker,
    }
    report.write_json(out / "runs" / f"{run.index}.json", record)
    return table_row


def execute(
    backend: backends.Backend,
    runs: list[PlannedRun],
    *,
    config: str,
    out: Path,
    keep_traces: bool,
    stopper: Stopper,
    on_row: Callable[[PlannedRun, dict[str, Any]], None],
) -> dict[int, dict[str, Any]]:
    """Submit ``runs``, store each row as it arrives; ``Interrupted`` after a stop signal,
    ``CampaignFailure`` when a worker failed or the backend cannot run them any more."""
    futures: dict[cf.Future, PlannedRun] = {}
    for run in runs:
        if stopper.requested:
            break
        future = backend.executor.submit(
            run_one,
            config,
            list(run.overrides),
            run.seed,
            keep_traces,
            str(out),
            index=run.index,
            values=run.values,
        )
        futures[future] = run
    rows: dict[int, dict[str, Any]] = {}
    pending = set(futures)
    cancelled = False
    while pending:
        if stopper.requested and not cancelled:
            for future in pending:
                future.cancel()  # a run already in a worker finishes and is kept
            cancelled = True
        if stopper.hard:
            backend.stop_now()
            break
        if cancelled:
            pending = {f for f in pending if not f.cancelled()}
        else:
            reason = backend.lost()
            if reason is not None:
                backend.stop_now()
                raise CampaignFailure(reason)
        done, pending = cf.wait(pending, timeout=POLL_S, return_when=cf.FIRST_COMPLETED)
        for future in done:
            run = futures[future]
            if future.cancelled():
                if stopper.requested:
                    continue
                backend.stop_now()
                raise CampaignFailure(f"run {run.index} was cancelled by the cluster")
            exc = future.exception()
            if exc is not None:
                if stopper.requested:
                    continue
                backend.stop_now()
                raise CampaignFailure(f"run {run.index}: the worker failed ({one_line(exc)})")
            row = _store(out, config, run, future.result())
            rows[run.index] = row
            on_row(run, row)
    if stopper.requested:
        raise Interrupted(stopper.signum or signal.SIGINT)
    return rows


def _stored_row(out: Path, run: PlannedRun) -> dict[str, Any]:
    record = json.loads((out / "runs" / f"{run.index}.json").read_text())
    if record["overrides"] != run.all_overrides():
        raise CampaignFailure(
            f"--resume: run {run.index} on disk has other overrides than the search asks for "
            f"now; the search cannot be replayed, start a new campaign"
        )
    return record["row"]


# -- the campaign ---------------------------------------------------------------------------


def _campaign(args: argparse.Namespace, stopper: Stopper) -> int:
    started = time.perf_counter()
    with stopper.immediate():
        prepared = _prepare(args)
        backend = _backend(args)  # a Dask scheduler is reached before DIR exists
    try:
        return _run(prepared, backend, stopper, started)
    finally:
        backend.close()


def _on_disk(out: Path) -> int:
    return len(list((out / "runs").glob("[0-9]*.json")))


def _make_folder(p: Prepared, meta: dict[str, Any]) -> None:
    """DIR/runs and the first campaign.json; on a failure (a full disk) what was made here is
    removed again and the campaign ends (exit 1), nothing run."""
    made = [d for d in (p.out, p.out / "runs") if not d.exists()]
    try:
        (p.out / "runs").mkdir(parents=True, exist_ok=True)
        for folder in ("runs", "traces"):  # writes cut short by a kill
            for stale in (p.out / folder).glob(".*.tmp-*"):
                stale.unlink(missing_ok=True)
        report.write_json(p.out / "campaign.json", meta)
    except OSError as exc:
        if made:
            shutil.rmtree(made[0], ignore_errors=True)
        raise CampaignFailure(f"{_write_error(exc)}; nothing was run") from None


def _write_error(exc: OSError) -> str:
    where = f" {exc.filename}" if exc.filename else ""
    return f"cannot write{where}: {exc.strerror or one_line(exc)}"


def _run(p: Prepared, backend: backends.Backend, stopper: Stopper, started: float) -> int:
    from tqdm import tqdm

    meta: dict[str, Any] = {
        "command": p.command,
        "argv": list(sys.argv),
        "spec": p.spec.to_dict(),
        "seed_rule": SEED_RULE,
        "base_config": p.base.resolved,
        "plan": [r.to_dict() for r in p.plan] if p.plan is not None else None,
        "search": None,
        "state": "running",
        "backend": backend.name,
        "build_warnings": p.notes,
        "started": datetime.now().isoformat(timespec="seconds"),
        "provenance": provenance.record(),
    }
    if p.objective is not None:
        meta["search"] = {"objective": p.spec.search, "box": _box(p.spec)}
    _make_folder(p, meta)
    for message in [*p.notes, *([p.rerun] if p.rerun else [])]:
        print(f"mpcism-mj: warning: {message}", file=sys.stderr)
    show = not p.args.quiet and sys.stderr.isatty()
    bar = tqdm(
        total=p.spec.total,
        initial=len(p.done),
        unit="run",
        disable=not show,
        file=sys.stderr,
        desc=p.name,
        dynamic_ncols=True,
    )
    ran = 0

    def counted(run: PlannedRun, row: dict[str, Any]) -> None:
        nonlocal ran
        ran += 1
        bar.update()

    common = {
        "config": p.spec.config,
        "out": p.out,
        "keep_traces": p.args.keep_traces,
        "stopper": stopper,
        "on_row": counted,
    }
    search_log = None
    reporting = False
    try:
        if p.plan is not None:
            execute(backend, [r for r in p.plan if r.index not in p.done], **common)
        else:

            def evaluate(batch: list[PlannedRun]) -> dict[int, dict[str, Any]]:
                rows = {r.index: _stored_row(p.out, r) for r in batch if r.index in p.done}
                rows |= execute(backend, [r for r in batch if r.index not in p.done], **common)
                return rows

            p.plan, search_log = search(p.spec, p.base, evaluate)
            meta["plan"] = [r.to_dict() for r in p.plan]
            meta["search"]["log"] = search_log
        bar.close()
        reporting = True
        with stopper.immediate():
            frame = _report(p, meta, search_log, ran, started)
    except Interrupted as exc:
        bar.close()
        return _interrupted(p, meta, exc.signum, reporting)
    except (CampaignFailure, OSError) as exc:
        bar.close()
        message = _write_error(exc) if isinstance(exc, OSError) else str(exc)
        meta["state"] = "failed"
        with contextlib.suppress(OSError):
            report.write_json(p.out / "campaign.json", meta)
        raise CampaignFailure(
            f"{message}; {_on_disk(p.out)} of {p.spec.total} runs on disk in {p.out}; "
            f"continue with: {p.resume_command}"
        ) from None
    return _verdict(p, frame, backend, ran, started)


def _interrupted(p: Prepared, meta: dict[str, Any], signum: int, reporting: bool) -> int:
    meta["state"] = "interrupted"
    with contextlib.suppress(OSError):  # a full disk must not hide the stop
        report.write_json(p.out / "campaign.json", meta)
    name = _signal_name(signum)
    on_disk = f"{_on_disk(p.out)} of {p.spec.total} runs on disk in {p.out}"
    if reporting:
        line = f" while writing its report: {on_disk}; write it with: {p.resume_command}"
    else:
        line = f": {on_disk}; continue with: {p.resume_command}"
    print(f"mpcism-mj: campaign interrupted by {name}{line}", file=sys.stderr)
    return 128 + signum


def _box(spec: Spec) -> dict[str, Any]:
    box = {}
    for d in spec.dists:
        if d.kind == "choice":
            box[d.key.text] = {"choice": list(d.options)}
        else:
            box[d.key.text] = [d.from_unit(0.0), d.from_unit(1.0)]
    return box


def _commands(p: Prepared) -> dict[int, str]:
    return {r.index: reproduce_command(p.spec.config, r) for r in p.plan or []}


def _report(
    p: Prepared,
    meta: dict[str, Any],
    search_log: list[dict[str, Any]] | None,
    ran: int,
    started: float,
) -> Any:
    """The table, figures, summary.md and the final campaign.json; returns the table."""
    varied = p.spec.varied_keys
    grid_keys = [a.key.text for a in p.spec.axes]
    frame = report.table(p.out, range(p.spec.total), varied)
    report.write_table(frame, p.out)
    figures = report.histograms(frame, p.out, p.name, p.units)
    if grid_keys:
        pair = p.tradeoff or report.tradeoff_metrics(frame)
        if pair is not None and all(c in frame for c in pair):
            figures.append(report.tradeoff(frame, p.out, p.name, grid_keys, pair, p.units))
    objective = (p.objective.metric, p.objective.largest) if p.objective else None
    text = report.summary(
        frame,
        title=p.name,
        command=meta["command"],
        varied=varied,
        commands=_commands(p),
        objective=objective,
        grid_keys=grid_keys,
        figures=figures,
        search_log=search_log,
    )
    report.write_atomic(p.out / "summary.md", text)
    meta["state"] = "done"
    meta["finished"] = datetime.now().isoformat(timespec="seconds")
    meta["counts"] = report.counts(frame)
    meta["runs_this_invocation"] = ran
    meta["wall_s_this_invocation"] = time.perf_counter() - started
    report.write_json(p.out / "campaign.json", meta)
    return frame


def _verdict(p: Prepared, frame: Any, backend: backends.Backend, ran: int, started: float) -> int:
    """The lines on stdout / stderr after the report, and the exit status."""
    elapsed = time.perf_counter() - started
    counts = report.counts(frame)
    commands = _commands(p)
    total = p.spec.total
    print(
        f"campaign {p.name}: {total} runs ({ran} run now) on {backend.name} in "
        f"{elapsed:.1f} s: {counts['ok']} ok, {counts['constraint_violated']} violated a true "
        f"constraint ({counts['constraint_violated outside the assumption']} of them outside "
        f"the assumption), {counts['outside the assumption']} outside the assumption, "
        f"{counts['diverged']} diverged, {counts['error']} errors"
    )
    shown = [("min_state_margin", False)]
    if p.objective and (p.objective.metric, p.objective.largest) != shown[0]:
        shown.append((p.objective.metric, p.objective.largest))
    for column, largest in shown:
        rows = report.worst(frame, column, largest, 1)
        if len(rows):
            row = rows.iloc[0]
            run = int(row["run"])
            print(f"worst {column}: {row[column]:.6g} (run {run}): {commands[run]}")
    print(f"campaign folder: {p.out}")
    bad = report.violations(frame)
    if not len(bad):
        return 0
    summary = f"{len(bad)} of {total} runs violated a true constraint, diverged or errored"
    if not p.args.fail_on_violation:
        print(f"mpcism-mj: {summary} (listed in summary.md)", file=sys.stderr)
        return 0
    for _, row in bad.head(report.MAX_LISTED).iterrows():
        run = int(row["run"])
        print(f"mpcism-mj: run {run}: {report.reason(row)}: {commands[run]}", file=sys.stderr)
    if len(bad) > report.MAX_LISTED:
        print(f"mpcism-mj: ... and {len(bad) - report.MAX_LISTED} more", file=sys.stderr)
    print(f"mpcism-mj: {summary}", file=sys.stderr)
    return 1


__all__ = ["add_parser", "canonical_command", "execute", "main", "parse_args", "run_one"]

if __name__ == "__main__":
    sys.exit(main(parse_args(sys.argv[1:])))
