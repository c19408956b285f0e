"""``mpcism-mj campaign``: many runs of one controller file, gathered into one table (SPEC 4.7).

    mpcism-mj campaign CONFIG --runs N [--seed S] [--vary KEY=DIST ...] [--grid KEY=V1,V2,...]
        [--set KEY=VALUE ...] [--workers K | --scheduler ADDRESS] [--out DIR] [--resume]
        [--fail-on-violation] [--keep-traces] [--search OBJECTIVE]

A plan of (run index, overrides, seed) is made up front (``campaign_plan``: the seed rule)
and every run's configuration is loaded and checked before anything runs or is written. The
runs go through one pure worker (``campaign_worker.run_one``) on a local process pool or an
existing Dask cluster (``campaign_backends``); each finished run is stored at once as
``DIR/runs/<index>.json`` (atomically), so SIGINT / SIGTERM lose nothing finished and
``--resume`` runs only the missing indices. After the last run: ``runs.parquet``,
``runs.csv``, ``summary.md``, histograms and ``campaign.json`` (``campaign_report``).
``--search min:<metric>`` replaces sampling by CMA-ES over the ``--vary`` box
(``campaign_search``). Usage and numbers: ``docs/campaigns.md``.

Exit status: 0 done; 1 with ``--fail-on-violation`` when a run violated a true constraint,
diverged or errored (or on an internal failure); 2 bad input, nothing written; 130 / 143 / 129
interrupted by SIGINT / SIGTERM / SIGHUP (the finished runs stay on disk).
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import importlib.util
import json
import shlex
import signal
import sys
import threading
import time
import warnings
from collections.abc import Callable
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np

from mpcism_mj.errors import ConfigError
from mpcism_mj.running import campaign_backends as backends
from mpcism_mj.running import campaign_report as report
from mpcism_mj.running import provenance
from mpcism_mj.running.campaign_plan import (
    Base,
    PlannedRun,
    Spec,
    check_arguments,
    check_runs,
    make_plan,
    planned_run,
    reproduce_command,
    seeds,
    toml_value,
)
from mpcism_mj.running.campaign_search import Objective, search
from mpcism_mj.running.campaign_worker import one_line, run_one

SEED_RULE = (
    "children = numpy.random.SeedSequence(S).spawn(N); run g*N+i: sim.seed = "
    "int(children[i].generate_state(1)[0]), varied values drawn from "
    "numpy.random.default_rng(children[i]) in --vary order; the same at every grid point"
)
POLL_S = 0.2  # how often the waiting loop looks at the stop flag [s]


class Interrupted(Exception):
    """A stop signal arrived: stop submitting, keep what finished."""


class CampaignFailure(RuntimeError):
    """Something outside the runs failed (a worker process died): exit 1."""


STOP_SIGNALS = tuple(
    getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)
)


class Stopper:
    """SIGINT / SIGTERM / SIGHUP handlers for the campaign's duration (main thread only): the
    first signal asks to stop, a second one stops without waiting for the runs in flight."""

    def __init__(self) -> None:
        self.signum: int | None = None
        self.hard = False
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
        if self.signum is None:
            self.signum = signum
        else:
            self.hard = True

    @property
    def requested(self) -> bool:
        return self.signum is not None


# -- command line ---------------------------------------------------------------------------


def add_parser(subparsers: Any) -> argparse.ArgumentParser:
    """Add the ``campaign`` subcommand to ``subparsers`` (``argparse`` sub-parsers action)."""
    p = subparsers.add_parser(
        "campaign", help="many randomized or gridded runs of one controller file",
        description="Run a plan of randomized / gridded runs of one controller file on a local "
        "process pool or a Dask cluster; gather one table (docs/campaigns.md).",
    )  # fmt: skip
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
        help="how long to try to reach the scheduler (default 10)",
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
        help="metrics of the grid's trade-off figure (default n_up,x_rms when n_up "
        "varies, else x_rms,min_state_margin)",
    )
    p.add_argument("--quiet", action="store_true", help="no progress bar")  # fmt: skip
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
    words = ["mpcism-mj", "campaign", spec.config, "--runs", str(spec.runs), "--seed",
             str(spec.seed)]  # fmt: skip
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


# -- checks before anything is written ------------------------------------------------------


def _need(*modules: str) -> None:
    for name in modules:
        if importlib.util.find_spec(name) is None:
            raise ConfigError(f"campaign needs {name}: {backends.EXTRA}")


def _values_text(run: PlannedRun) -> str:
    return ", ".join(f"{k}={toml_value(v)}" for k, v in run.values.items())


def _check_builds(spec: Spec, base: Base, runs: list[PlannedRun], first_of: list[int]) -> list[str]:
    """Build the runs at ``first_of`` (each grid point's first, or the search's probes) and
    check every run's x0 against its state bounds; return the state units."""
    from mpcism_mj.running.build import build

    configs = check_runs(base, runs)
    units: list[str] = []
    bounds = {}
    for j in first_of:
        try:
            stack = build(configs[j])
        except ConfigError as exc:
            raise ConfigError(f"run {runs[j].index} ({_values_text(runs[j])}): {exc}") from None
        units = list(stack.info.state_units)
        bounds[(configs[j].plant, configs[j].constraints)] = (stack.x_bounds, stack.info)
    for run, cfg in zip(runs, configs, strict=True):
        known = bounds.get((cfg.plant, cfg.constraints))
        if not cfg.sim.x0 or cfg.sim.allow_infeasible_x0 or known is None:
            continue
        x_bounds, info = known
        x0 = np.array(cfg.sim.x0, dtype=float)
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
    return units


def _probes(spec: Spec, base: Base) -> list[PlannedRun]:
    """The search box's centre and, per dimension, both ends with the others at the centre."""
    centre = {d.key.text: d.from_unit(0.5) for d in spec.dists}
    probes = [centre]
    for d in spec.dists:
        for z in (0.0, 1.0):
            probes.append({**centre, d.key.text: d.from_unit(z)})
    seed = seeds(spec)[0][0]
    return [planned_run(spec, base, 0, seed, values) for values in probes]


def _check_objective(objective: Objective, base: Base, probe: PlannedRun) -> None:
    """The objective must name a scalar metric of this scheme: a short probe run tells."""
    from mpcism_mj import api
    from mpcism_mj.running.campaign_worker import flatten

    cfg = base.load(probe.all_overrides())
    short = [*probe.all_overrides(), f"sim.duration={toml_value(2 * cfg.rates.mpc_period)}"]
    with warnings.catch_warnings():  # the probe's own MPC fallbacks are no news
        warnings.filterwarnings("ignore", message="MPC solve failed")
        try:
            _, _, metrics = api.run(base.load(short))
        except ConfigError:
            _, _, metrics = api.run(cfg)
    names = [k for k, v in flatten(metrics).items() if isinstance(v, int | float)]
    if objective.metric not in names:
        raise ConfigError(
            f"--search {'max' if objective.largest else 'min'}:{objective.metric}: no scalar "
            f"metric '{objective.metric}'. Metrics: {sorted(names)}"
        )


def _check_folder(out: Path, spec: Spec, plan: list[PlannedRun] | None, resume: bool) -> set[int]:
    """Refuse a non-empty folder without --resume; with it, check the stored plan and return
    the indices already on disk."""
    if not resume:
        if out.exists() and (not out.is_dir() or any(out.iterdir())):
            raise ConfigError(f"--out {out}: exists and is not empty; --resume continues it")
        return set()
    stored_file = out / "campaign.json"
    if not stored_file.is_file():
        raise ConfigError(f"--resume: {stored_file} not found (not a campaign folder)")
    try:
        stored = json.loads(stored_file.read_text())
    except (OSError, json.JSONDecodeError) as exc:
        raise ConfigError(f"--resume: {stored_file} is not readable JSON ({exc})") from None
    mine = spec.to_dict()
    for key, value in mine.items():
        if stored.get("spec", {}).get(key) != value:
            theirs = stored.get("spec", {}).get(key)
            raise ConfigError(
                f"--resume: {out} holds another campaign: {key} {theirs!r} there, {value!r} here"
            )
    if plan is not None and stored.get("plan") != report.json_safe([r.to_dict() for r in plan]):
        raise ConfigError(
            f"--resume: the plan in {stored_file} differs from this command's (the controller "
            f"file or the package changed since); start a new campaign"
        )
    total = spec.total
    done = set()
    for file in (out / "runs").glob("*.json"):
        if file.stem.isdigit() and int(file.stem) < total:
            done.add(int(file.stem))
    return done


# -- execution ------------------------------------------------------------------------------


def _store(out: Path, config: str, run: PlannedRun, row: dict[str, Any]) -> None:
    record = {"row": row, "overrides": run.all_overrides(),
              "command": reproduce_command(config, run)}  # fmt: skip
    report.write_json(out / "runs" / f"{run.index}.json", record)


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
    """Submit ``runs``, store each row as it arrives; ``Interrupted`` after a stop signal."""
    futures: dict[cf.Future, PlannedRun] = {}
    for run in runs:
        if stopper.requested:
            break
        future = backend.executor.submit(
            run_one, config, list(run.overrides), run.seed, keep_traces, str(out),
            index=run.index, values=run.values,
        )  # fmt: skip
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
        pending = {f for f in pending if not f.cancelled()}
        done, pending = cf.wait(pending, timeout=POLL_S, return_when=cf.FIRST_COMPLETED)
        for future in done:
            run = futures[future]
            if future.cancelled():
                continue
            exc = future.exception()
            if exc is not None:
                if stopper.requested:
                    continue
                backend.stop_now()
                raise CampaignFailure(
                    f"run {run.index}: the worker failed ({one_line(exc)}); the finished runs "
                    f"are on disk, --resume continues"
                )
            row = future.result()
            _store(out, config, run, row)
            rows[run.index] = row
            on_row(run, row)
    if stopper.requested:
        raise Interrupted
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
    spec = Spec.make(args.config, args.runs, args.seed, args.vary, args.grid, args.overrides,
                     args.search)  # fmt: skip
    objective = Objective.parse(spec.search) if spec.search else None
    _need("pandas", "pyarrow", *(["cma"] if objective else []))
    tradeoff_pair = _tradeoff_arg(args.tradeoff)
    if args.resume and args.out is None:
        raise ConfigError("--resume needs --out DIR (the campaign folder to continue)")
    if args.workers is not None and args.workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {args.workers}")
    base = Base(spec)
    check_arguments(spec, base)
    with warnings.catch_warnings(record=True) as design_warnings:
        warnings.simplefilter("always")
        if objective is None:
            plan: list[PlannedRun] | None = make_plan(spec, base)
            units = _check_builds(spec, base, plan, list(range(0, spec.total, spec.runs)))
        else:
            plan = None
            probes = _probes(spec, base)
            units = _check_builds(spec, base, probes, list(range(len(probes))))
            _check_objective(objective, base, probes[0])
    out = (args.out or _default_folder(base.path.stem)).resolve()
    done = _check_folder(out, spec, plan, args.resume)
    if args.scheduler:
        backend = backends.dask(args.scheduler, args.scheduler_timeout)
    else:
        backend = backends.local(args.workers)
    notes = list(dict.fromkeys(str(w.message) for w in design_warnings))  # once each
    for message in notes:
        print(f"mpcism-mj: warning: {message}", file=sys.stderr)
    try:
        return _run(args, spec, objective, base, plan, units, out, done, backend, stopper,
                    started, tradeoff_pair, notes)  # fmt: skip
    finally:
        backend.close()


def _tradeoff_arg(text: str | None) -> tuple[str, str] | None:
    if text is None:
        return None
    parts = [p.strip() for p in text.split(",")]
    if len(parts) != 2 or not all(parts):
        raise ConfigError(f"--tradeoff {text}: expected two metric names, X,Y")
    return parts[0], parts[1]


def _default_folder(name: str) -> Path:
    return Path("runs") / f"campaign-{name}-{datetime.now().strftime('%Y%m%d-%H%M%S')}"


def _run(
    args: argparse.Namespace, spec: Spec, objective: Objective | None, base: Base,
    plan: list[PlannedRun] | None, units: list[str], out: Path, done: set[int],
    backend: backends.Backend, stopper: Stopper, started: float,
    tradeoff_pair: tuple[str, str] | None, notes: list[str],
) -> int:  # fmt: skip
    from tqdm import tqdm

    (out / "runs").mkdir(parents=True, exist_ok=True)
    for stale in (out / "runs").glob(".*.tmp-*"):  # a write cut short by a kill
        stale.unlink(missing_ok=True)
    command = canonical_command(spec)
    meta: dict[str, Any] = {
        "command": command, "argv": list(sys.argv), "spec": spec.to_dict(), "seed_rule": SEED_RULE,
        "plan": [r.to_dict() for r in plan] if plan is not None else None,
        "search": None, "state": "running", "backend": backend.name, "build_warnings": notes,
        "started": datetime.now().isoformat(timespec="seconds"),
        "provenance": provenance.record(),
    }  # fmt: skip
    if objective is not None:
        meta["search"] = {"objective": spec.search, "box": _box(spec)}
    report.write_json(out / "campaign.json", meta)
    show = not args.quiet and sys.stderr.isatty()
    bar = tqdm(total=spec.total, initial=len(done), unit="run", disable=not show,
               file=sys.stderr, desc=base.path.stem, dynamic_ncols=True)  # fmt: skip
    ran = 0

    def counted(run: PlannedRun, row: dict[str, Any]) -> None:
        nonlocal ran
        ran += 1
        bar.update()

    common = {"config": spec.config, "out": out, "keep_traces": args.keep_traces,
              "stopper": stopper, "on_row": counted}  # fmt: skip
    search_log = None
    try:
        if plan is not None:
            execute(backend, [r for r in plan if r.index not in done], **common)
        else:

            def evaluate(batch: list[PlannedRun]) -> dict[int, dict[str, Any]]:
                rows = {r.index: _stored_row(out, r) for r in batch if r.index in done}
                rows |= execute(backend, [r for r in batch if r.index not in done], **common)
                return rows

            plan, search_log = search(spec, base, evaluate)
            meta["plan"] = [r.to_dict() for r in plan]
            meta["search"]["log"] = search_log
    except Interrupted:
        bar.close()
        on_disk = len(list((out / "runs").glob("[0-9]*.json")))
        meta["state"] = "interrupted"
        report.write_json(out / "campaign.json", meta)
        name = signal.Signals(stopper.signum).name if stopper.signum else "signal"
        resume = f"{command} --out {shlex.quote(str(out))} --resume"
        print(f"mpcism-mj: campaign interrupted by {name}: {on_disk} of {spec.total} runs on "
              f"disk in {out}; continue with: {resume}", file=sys.stderr)  # fmt: skip
        return 128 + (stopper.signum or signal.SIGINT)
    bar.close()
    return _finish(args, spec, objective, base, plan, units, out, meta, search_log, ran,
                   started, backend, tradeoff_pair)  # fmt: skip


def _box(spec: Spec) -> dict[str, Any]:
    box = {}
    for d in spec.dists:
        if d.kind == "choice":
            box[d.key.text] = {"choice": list(d.options)}
        else:
            box[d.key.text] = [d.from_unit(0.0), d.from_unit(1.0)]
    return box


def _finish(
    args: argparse.Namespace, spec: Spec, objective: Objective | None, base: Base,
    plan: list[PlannedRun], units: list[str], out: Path, meta: dict[str, Any],
    search_log: list[dict[str, Any]] | None, ran: int, started: float,
    backend: backends.Backend, tradeoff_pair: tuple[str, str] | None,
) -> int:  # fmt: skip
    name = base.path.stem
    varied = spec.varied_keys
    grid_keys = [a.key.text for a in spec.axes]
    frame = report.table(out, range(spec.total), varied)
    report.write_table(frame, out)
    figures = report.histograms(frame, out, name, units)
    if grid_keys:
        pair = tradeoff_pair or report.tradeoff_metrics(frame)
        if pair is not None and all(c in frame for c in pair):
            figures.append(report.tradeoff(frame, out, name, grid_keys, pair, units))
    commands = {r.index: reproduce_command(spec.config, r) for r in plan}
    worst_key = (objective.metric, objective.largest) if objective else None
    text = report.summary(
        frame, title=name, command=meta["command"], varied=varied, commands=commands,
        objective=worst_key, grid_keys=grid_keys, figures=figures, search_log=search_log,
    )  # fmt: skip
    report.write_atomic(out / "summary.md", text)
    elapsed = time.perf_counter() - started
    counts = report.counts(frame)
    meta.update({"state": "done", "finished": datetime.now().isoformat(timespec="seconds"),
                 "counts": counts, "runs_this_invocation": ran,
                 "wall_s_this_invocation": elapsed})  # fmt: skip
    report.write_json(out / "campaign.json", meta)
    bad = report.violations(frame)
    print(f"campaign {name}: {spec.total} runs ({ran} run now) on {backend.name} in "
          f"{elapsed:.1f} s: {counts['ok']} ok, {counts['constraint_violated']} violated a true "
          f"constraint ({counts['constraint_violated outside the assumption']} of them outside "
          f"the assumption), {counts['outside the assumption']} outside the assumption, "
          f"{counts['diverged']} diverged, {counts['error']} errors")  # fmt: skip
    shown = [("min_state_margin", False)]
    if worst_key and worst_key != shown[0]:
        shown.append(worst_key)
    for column, largest in shown:
        rows = report.worst(frame, column, largest, 1)
        if len(rows):
            row = rows.iloc[0]
            print(f"worst {column}: {row[column]:.6g} (run {int(row['run'])}): "
                  f"{commands[int(row['run'])]}")  # fmt: skip
    print(f"campaign folder: {out}")
    if not len(bad):
        return 0
    if not args.fail_on_violation:
        print(f"mpcism-mj: {len(bad)} of {spec.total} runs violated a true constraint, diverged "
              f"or errored (listed in summary.md)", file=sys.stderr)  # fmt: skip
        return 0
    for _, row in bad.head(report.MAX_LISTED).iterrows():
        print(f"mpcism-mj: run {int(row['run'])}: {report.reason(row)}: "
              f"{commands[int(row['run'])]}", file=sys.stderr)  # fmt: skip
    if len(bad) > report.MAX_LISTED:
        print(f"mpcism-mj: ... and {len(bad) - report.MAX_LISTED} more", file=sys.stderr)
    print(f"mpcism-mj: {len(bad)} of {spec.total} runs violated a true constraint, diverged or "
          f"errored", file=sys.stderr)  # fmt: skip
    return 1


__all__ = ["add_parser", "canonical_command", "execute", "main", "parse_args", "run_one"]

if __name__ == "__main__":
    sys.exit(main(parse_args(sys.argv[1:])))
