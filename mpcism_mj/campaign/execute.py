"""A campaign's execution: its folder made, the plan run on the backend (a local process pool
or a Dask cluster) through the pure worker, every finished run stored at once, then the
report and the verdict (``docs/campaigns.md``).

Each finished run is stored as ``DIR/runs/<index>.json`` (atomically), so SIGINT / SIGTERM
lose nothing finished and ``--resume`` runs only the indices missing from disk (``resume``).
After the last run: ``runs.parquet``, ``runs.csv``, ``summary.md``, the figures and the final
``campaign.json`` (``report``, ``figures``). ``--search min:<metric>`` replaces sampling by
CMA-ES over the ``--vary`` box (``search``). How a stop signal ends it: ``stop``.
"""

from __future__ import annotations

import argparse
import concurrent.futures as cf
import contextlib
import json
import shutil
import signal
import sys
import time
from collections.abc import Callable
from dataclasses import dataclass
from datetime import datetime
from pathlib import Path
from typing import Any

from mpcism_mj.campaign import backends, batch_size, figures, report
from mpcism_mj.campaign.plan import PlannedRun, Spec, reproduce_command
from mpcism_mj.campaign.preflight import Prepared, prepare
from mpcism_mj.campaign.search import search
from mpcism_mj.campaign.stop import CampaignFailure, Interrupted, Stopper, signal_name
from mpcism_mj.campaign.worker import PROVENANCE, one_line, run_batch, run_one
from mpcism_mj.running import provenance

SEED_RULE = (
    "children = numpy.random.SeedSequence(S).spawn(N); run g*N+i: sim.seed = "
    "int(children[i].generate_state(1)[0]), varied values drawn from "
    "numpy.random.default_rng(children[i]) in --vary order; the same at every grid point"
)
DESIGN_RULE = (
    "; with --design {design}: the --vary values instead from scipy.stats.qmc.{method} seeded "
    "with numpy.random.default_rng(numpy.random.SeedSequence([S, 3])), a + z (b - a) per key"
)
POLL_S = 0.2  # how often the waiting loop looks at the stop flag [s]


@dataclass(frozen=True)
class Context:
    """A campaign run's context: the checked campaign, where its runs execute, what stops it.

    ``started``: ``time.perf_counter()`` when the command began [s]; the wall time that
    ``campaign.json`` and the last line report counts from it.
    """

    prepared: Prepared
    backend: backends.Backend
    stopper: Stopper
    started: float


def run_campaign(args: argparse.Namespace, stopper: Stopper) -> int:
    """Check, run and report the campaign of ``args`` (from ``cli.add_parser``) under
    ``stopper``'s signal handlers; return the exit status. Raises ``ConfigError`` (bad
    input, nothing written), ``CampaignFailure`` (a failure outside the runs) or
    ``Interrupted`` (a stop signal before the campaign folder was made)."""
    started = time.perf_counter()
    with stopper.immediate():
        prepared = prepare(args)
        backend = _backend(args)  # a Dask scheduler is reached before DIR exists
    try:
        return _run(Context(prepared, backend, stopper, started))
    finally:
        backend.close()


def _backend(args: argparse.Namespace) -> backends.Backend:
    if args.scheduler:
        return backends.dask(args.scheduler, args.scheduler_timeout)
    return backends.local(args.workers)


# -- execution -----------------------------------------------------------------------------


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
    batch: int = 1,
) -> dict[int, dict[str, Any]]:
    """Submit ``runs``, ``batch`` per task (``--batch``; 1: one ``run_one`` each, else
    ``run_batch``), store each row as it arrives; ``Interrupted`` after a stop signal,
    ``CampaignFailure`` when a worker failed or the backend cannot run them any more."""
    futures: dict[cf.Future, list[PlannedRun]] = {}
    for start in range(0, len(runs), batch):
        if stopper.requested:
            break
        chunk = runs[start : start + batch]
        futures[_submit(backend, chunk, config, out, keep_traces, batch > 1)] = chunk
    rows: dict[int, dict[str, Any]] = {}
    pending = set(futures)
    cancelled = False
    while pending:
        if stopper.requested and not cancelled:
            for future in pending:
                future.cancel()  # a batch already in a worker finishes and is kept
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
            chunk = futures[future]
            what = f"run {chunk[0].index}" + (f" (of {len(chunk)} batched)" if batch > 1 else "")
            if future.cancelled():
                if stopper.requested:
                    continue
                backend.stop_now()
                raise CampaignFailure(f"{what} was cancelled by the cluster")
            exc = future.exception()
            if exc is not None:
                if stopper.requested:
                    continue
                backend.stop_now()
                raise CampaignFailure(f"{what}: the worker failed ({one_line(exc)})")
            got = future.result()
            for run, row in zip(chunk, got if batch > 1 else [got], strict=True):
                rows[run.index] = _store(out, config, run, row)
                on_row(run, rows[run.index])
    if stopper.requested:
        raise Interrupted(stopper.signum or signal.SIGINT)
    return rows


def _submit(
    backend: backends.Backend,
    chunk: list[PlannedRun],
    config: str,
    out: Path,
    keep: bool,
    batched: bool,
) -> cf.Future:
    """One task: ``run_one`` (its row) for an unbatched campaign's run, else ``run_batch``
    (a list of rows, also for a last chunk of one run)."""
    if not batched:
        (run,) = chunk
        args = (config, list(run.overrides), run.seed, keep, str(out))
        return backend.executor.submit(run_one, *args, index=run.index, values=run.values)
    plain = [
        {"overrides": list(r.overrides), "seed": r.seed, "index": r.index, "values": r.values}
        for r in chunk
    ]
    return backend.executor.submit(run_batch, config, plain, keep, str(out))


def _stored_row(out: Path, run: PlannedRun) -> dict[str, Any]:
    record = json.loads((out / "runs" / f"{run.index}.json").read_text())
    if record["overrides"] != run.all_overrides():
        raise CampaignFailure(
            f"--resume: run {run.index} on disk has other overrides than the search asks for "
            f"now; the search cannot be replayed, start a new campaign"
        )
    return record["row"]


# -- the campaign --------------------------------------------------------------------------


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


VIOLATIONS_FOUND = (
    3  # the exit status of ``run --fail-on-violation`` too (in 0.2.0 and before, campaign exited 1)
)


def _run(ctx: Context) -> int:
    """Make the folder, run what is not on disk yet, write the report; the exit status."""
    from tqdm import tqdm

    p = ctx.prepared
    meta: dict[str, Any] = {
        "command": p.command,
        "argv": list(sys.argv),
        "spec": p.spec.to_dict(),
        "seed_rule": SEED_RULE + _design_rule(p.spec.design),
        "base_config": p.base.resolved,
        "plan": [r.to_dict() for r in p.plan] if p.plan is not None else None,
        "search": None,
        "state": "running",
        "backend": ctx.backend.name,
        "build_warnings": list(p.notes),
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

    def run_missing(runs: list[PlannedRun]) -> dict[int, dict[str, Any]]:
        return execute(
            ctx.backend,
            [r for r in runs if r.index not in p.done],
            config=p.spec.config,
            out=p.out,
            keep_traces=p.args.keep_traces,
            stopper=ctx.stopper,
            on_row=counted,
            batch=batch_size.resolve(
                p.args.batch, len(runs), ctx.backend.slots, p.batchable, p.trace_bytes
            ),
        )

    search_log = None
    reporting = False
    try:
        if p.plan is not None:
            plan = p.plan
            run_missing(plan)
        else:

            def evaluate(batch: list[PlannedRun]) -> dict[int, dict[str, Any]]:
                rows = {r.index: _stored_row(p.out, r) for r in batch if r.index in p.done}
                rows |= run_missing(batch)
                return rows

            plan, search_log = search(p.spec, p.base, evaluate)
            meta["plan"] = [r.to_dict() for r in plan]
            meta["search"]["log"] = search_log
        bar.close()
        reporting = True
        commands = {r.index: reproduce_command(p.spec.config, r) for r in plan}
        with ctx.stopper.immediate():
            frame = _report(ctx, meta, commands, search_log, ran)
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
    return _verdict(ctx, frame, commands, ran)


def _design_rule(design: str | None) -> str:
    if design is None:
        return ""
    method = {"lhs": "LatinHypercube", "sobol": "Sobol (scrambled, random_base2)"}[design]
    return DESIGN_RULE.format(design=design, method=method)


def _interrupted(p: Prepared, meta: dict[str, Any], signum: int, reporting: bool) -> int:
    meta["state"] = "interrupted"
    with contextlib.suppress(OSError):  # a full disk must not hide the stop
        report.write_json(p.out / "campaign.json", meta)
    name = signal_name(signum)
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


def _report(
    ctx: Context,
    meta: dict[str, Any],
    commands: dict[int, str],
    search_log: list[dict[str, Any]] | None,
    ran: int,
) -> Any:
    """The table, figures, summary.md and the final campaign.json; returns the table.

    ``commands``: each run's reproduce command by index; ``ran``: runs run now."""
    p = ctx.prepared
    varied = p.spec.varied_keys
    grid_keys = [a.key.text for a in p.spec.axes]
    frame = report.table(p.out, range(p.spec.total), varied)
    keys = ("command", "argv", "spec", "seed_rule", "backend", "started", "provenance")
    report.write_table(frame, p.out, {key: meta[key] for key in keys})
    drawn = figures.histograms(frame, p.out, p.name, p.units, grid_keys)
    if grid_keys:
        pair = p.tradeoff or figures.tradeoff_metrics(frame)
        if pair is not None and all(c in frame for c in pair):
            drawn.append(figures.tradeoff(frame, p.out, p.name, grid_keys, pair, p.units))
    objective = (p.objective.metric, p.objective.largest) if p.objective else None
    text = report.summary(
        frame,
        title=p.name,
        command=meta["command"],
        varied=varied,
        commands=commands,
        objective=objective,
        grid_keys=grid_keys,
        figures=drawn,
        search_log=search_log,
        units=report.Units(p.units, p.input_units),
    )
    report.write_atomic(p.out / "summary.md", text)
    meta["state"] = "done"
    meta["finished"] = datetime.now().isoformat(timespec="seconds")
    meta["counts"] = report.counts(frame)
    meta["runs_this_invocation"] = ran
    meta["wall_s_this_invocation"] = time.perf_counter() - ctx.started
    report.write_json(p.out / "campaign.json", meta)
    return frame


def _verdict(ctx: Context, frame: Any, commands: dict[int, str], ran: int) -> int:
    """The lines on stdout / stderr after the report, and the exit status."""
    p = ctx.prepared
    elapsed = time.perf_counter() - ctx.started
    counts = report.counts(frame)
    total = p.spec.total
    print(
        f"campaign {p.name}: {total} runs ({ran} run now) on {ctx.backend.name} in "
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
    # as ``run``: 3 when a true constraint was violated, 1 when runs only diverged or errored
    return VIOLATIONS_FOUND if report.violated(bad).any() else 1


__all__ = ["Context", "execute", "run_campaign"]
