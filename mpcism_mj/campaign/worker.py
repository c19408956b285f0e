"""The campaign's pure worker: one run in, one flat row out, never an exception.

``run_one`` is top level (picklable by reference, for a process pool or a Dask worker): it
loads, builds and simulates the run (``mpcism_mj.run``), and returns a row of scalars:
``run``, ``seed``, ``status``, each varied key by its dotted name, each scalar metric by its
``metrics.json`` name (nested dicts flattened, ``mpc_solve_us.median``; lists dropped) and
``run_wall_s``, the worker's whole time for the run (load, build, loop, metrics) [s]; the
metrics' own ``wall_s`` is the loop's only. Any exception inside the run becomes
``status = "error: <type>: <first line>"`` with the metrics missing.

Decision: a worker remembers the design within its process (``mpcism_mj._memo``): gamma,
the tightening and terminal set, the allocation's bounds, the inverse dynamics on the joint
grid and the MPC's CasADi functions, keyed by the exact content of what the design reads, so
a run of a design already seen builds in a few milliseconds instead of 20-120 ms (the runs
of a campaign differ mostly in what the design never reads: seed, x0, the plant's truth).
Each run gets its own copy and its own solver memory; a run is bit for bit the one built
without the memo (``tests/test_memo.py``).
"""

from __future__ import annotations

import contextlib
import io
import os
import select
import signal
import threading
import time
import warnings
from pathlib import Path
from typing import Any

import numpy as np
from threadpoolctl import threadpool_limits

MAX_MESSAGE = 300  # characters of an error message kept in the status
PROVENANCE = "provenance."  # the prefix of the row's provenance keys: kept in the run file
WATCH_S = 1.0  # how often a pool worker without pidfd looks for its campaign process [s]


def flatten(metrics: dict[str, Any], prefix: str = "") -> dict[str, Any]:
    """Scalar metrics by name; nested dicts as ``outer.inner``; lists and arrays dropped."""
    out: dict[str, Any] = {}
    for key, value in metrics.items():
        name = f"{prefix}{key}"
        if isinstance(value, dict):
            out.update(flatten(value, f"{name}."))
        elif isinstance(value, np.generic):
            out[name] = value.item()
        elif isinstance(value, bool | int | float | str) or value is None:
            out[name] = value
    return out


def one_line(exc: BaseException) -> str:
    """``'<type>: <first line of the message>'``, at most ``MAX_MESSAGE`` characters."""
    lines = str(exc).strip().splitlines()
    text = f"{type(exc).__name__}: {lines[0] if lines else ''}".rstrip(": ")
    return text[:MAX_MESSAGE]


def write_atomic(path: Path, data: bytes | str) -> None:
    """Write ``path`` whole or not at all: a temporary file beside it, then ``os.replace``.

    On any failure (a full disk: ``OSError`` ENOSPC; a signal) the temporary file is removed
    and the error raised, with ``filename`` set to ``path`` when the OS did not name it.
    """
    tmp = path.parent / f".{path.name}.tmp-{os.getpid()}"
    try:
        with open(tmp, "wb") as fh:
            fh.write(data.encode() if isinstance(data, str) else data)
        os.replace(tmp, path)
    except BaseException as exc:
        with contextlib.suppress(OSError):
            tmp.unlink(missing_ok=True)
        if isinstance(exc, OSError) and exc.filename is None:
            exc.filename = str(path)
        raise


def _write_trace(out_dir: str, index: int, trace: dict[str, np.ndarray]) -> None:
    folder = Path(out_dir) / "traces"
    folder.mkdir(parents=True, exist_ok=True)
    buffer = io.BytesIO()
    np.savez_compressed(buffer, **trace)
    write_atomic(folder / f"{index}.npz", buffer.getvalue())


def run_one(
    config_name: str,
    overrides: list[str],
    seed: int,
    keep_trace: bool,
    out_dir: str,
    *,
    index: int = 0,
    values: dict[str, Any] | None = None,
) -> dict[str, Any]:
    """Run ``config_name`` with ``overrides`` and ``sim.seed = seed``; return its row.

    ``keep_trace``: also write ``out_dir/traces/<index>.npz`` (atomically). ``values``: the
    varied keys and the values this run uses, copied into the row.
    """
    from mpcism_mj import api  # here, so that a fresh worker pays the import once, on first use
    from mpcism_mj.running import provenance

    start = time.perf_counter()
    row: dict[str, Any] = {"run": index, "seed": seed, "status": "ok", **(values or {})}
    try:
        cfg = api.load_config(config_name, [f"sim.seed={seed}", *overrides])
        # the configuration this worker ran, also when its build or simulation fails
        row[f"{PROVENANCE}config_hash"] = provenance.config_hash(cfg.to_dict())
        with warnings.catch_warnings():  # MPC fallbacks warn; the metrics count them
            warnings.simplefilter("ignore")
            _, result, metrics = api.run(cfg)
        row.update(flatten(metrics))
        if keep_trace:
            _write_trace(out_dir, index, result.trace)
    except Exception as exc:  # a run decides nothing for the campaign: report it in its row
        row["status"] = f"error: {one_line(exc)}"
    row["run_wall_s"] = time.perf_counter() - start
    return row


def run_batch(
    config_name: str, runs: list[dict[str, Any]], keep_trace: bool, out_dir: str
) -> list[dict[str, Any]]:
    """The rows of several runs, each the one ``run_one`` returns (timing aside), simulated
    together where ``running.batch`` can (``campaign --batch N``, ``docs/campaigns.md``).

    ``runs``: one dict per run with ``overrides``, ``seed``, ``index`` and ``values`` (the
    keywords of ``run_one``). Each run is loaded and built on its own (a failure is its row's
    error); the built ones are simulated by ``simulate_batch``, which runs any stack it
    cannot batch alone. Should the batch itself fail, every run is run again by
    ``run_one``: the rows are then the single path's. ``run_wall_s``: the run's load, build
    and metrics plus its share of the batch's loop [s].
    """
    from mpcism_mj import api
    from mpcism_mj.running import batch, provenance
    from mpcism_mj.running import metrics as metrics_mod

    def single() -> list[dict[str, Any]]:
        return [
            run_one(
                config_name,
                list(r["overrides"]),
                r["seed"],
                keep_trace,
                out_dir,
                index=r["index"],
                values=r["values"],
            )
            for r in runs
        ]

    if len(runs) == 1:
        return single()
    rows, stacks, own_s = [], [], []
    with warnings.catch_warnings():  # MPC fallbacks and design notes warn; metrics count them
        warnings.simplefilter("ignore")
        for r in runs:
            start = time.perf_counter()
            row: dict[str, Any] = {"run": r["index"], "seed": r["seed"], "status": "ok"}
            row.update(r["values"] or {})
            stack = None
            try:
                cfg = api.load_config(config_name, [f"sim.seed={r['seed']}", *r["overrides"]])
                row[f"{PROVENANCE}config_hash"] = provenance.config_hash(cfg.to_dict())
                stack = api.build(cfg)
            except Exception as exc:
                row["status"] = f"error: {one_line(exc)}"
            rows.append(row)
            stacks.append(stack)
            own_s.append(time.perf_counter() - start)
        built = [s for s in stacks if s is not None]
        start = time.perf_counter()
        try:
            results = batch.simulate_batch(built)
        except Exception:  # one run's failure must not decide the others': the single path
            return single()
        share = (time.perf_counter() - start) / max(len(built), 1)
        del built
        results.reverse()  # popped in order: each trace let go once its metrics are made
        for j, (row, stack) in enumerate(zip(rows, stacks, strict=True)):
            if stack is None:
                row["run_wall_s"] = own_s[j]
                continue
            start = time.perf_counter()
            result = results.pop()
            stacks[j] = None  # the stack's controller holds the trace too
            try:
                row.update(flatten(metrics_mod.compute(stack, result)))
                if keep_trace:
                    _write_trace(out_dir, row["run"], result.trace)
            except Exception as exc:
                row["status"] = f"error: {one_line(exc)}"
            row["run_wall_s"] = own_s[j] + share + time.perf_counter() - start
    return rows


def init_worker(campaign_pid: int | None = None) -> None:
    """A pool process: Ctrl-C goes to the campaign (which stops the pool), not to the runs;
    one BLAS thread (small matrices, ``docs/campaigns.md``); the package imported once,
    here; and it ends itself when the campaign process ``campaign_pid`` is gone
    (``die_with``)."""
    signal.signal(signal.SIGINT, signal.SIG_IGN)
    threadpool_limits(limits=1, user_api="blas")
    if campaign_pid is not None:
        die_with(campaign_pid)
    import mpcism_mj.api  # noqa: F401


def die_with(pid: int) -> threading.Thread:
    """A daemon thread that ends this process (``os._exit``) once process ``pid`` has exited.

    A campaign killed by SIGKILL cannot stop its pool, and a pool worker's parent is the
    fork server, not the campaign, so ``PR_SET_PDEATHSIG`` would not fire: the worker
    watches the campaign itself, through a pidfd where Linux has one (readable when the
    process exits, no pid reuse), else by polling ``os.kill(pid, 0)`` every ``WATCH_S``.
    The fork server then exits by itself once no worker and no campaign hold its pipe.
    """
    try:
        fd: int | None = os.pidfd_open(pid)
    except (AttributeError, OSError):  # no pidfd here, or the campaign already gone
        fd = None

    def watch() -> None:
        if fd is not None:
            select.select([fd], [], [])
        else:
            while True:
                try:
                    os.kill(pid, 0)
                except ProcessLookupError:
                    break
                except PermissionError:  # alive, another user's (pid reused): keep watching
                    pass
                time.sleep(WATCH_S)
        os._exit(1)

    thread = threading.Thread(target=watch, name="campaign-watch", daemon=True)
    thread.start()
    return thread


__all__ = [
    "PROVENANCE",
    "die_with",
    "flatten",
    "init_worker",
    "one_line",
    "run_batch",
    "run_one",
    "write_atomic",
]
