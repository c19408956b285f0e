"""How many runs a worker task takes (``campaign --batch N|auto``, docs/campaigns.md).

``--batch auto`` (the default): the runs of a campaign whose first build the batched loop
accepts (``running.batch.batchable``) go to the workers ``auto_size`` at a time, else one
per task (today's path: nothing to gain, and the finest progress and stop). ``auto_size``:
four tasks per worker (the last ones balance the load; a stop signal waits for at most a
task), at most ``MOST`` runs (a batch of 1000 arm runs is slower than one of 100: their
models, datas and controllers leave the caches; the cart's rollout gains little beyond 100)
and at most ``MEMORY`` bytes of runs held at once per task (``trace_bytes``); below
``running.batch.MIN_SIZE`` a batch would be slower than single runs, so 1.

Measured in ``benchmarks/bench_campaign.py`` (cost model, docs/campaigns.md): per run-step
the batched cart is 1.6x a bare ``mj_step`` at 100 runs and 1.4x at 1000, against 3.3x for
single runs; the batched arm 7.1x at 100 and 9.3x at 1000.
"""

from __future__ import annotations

import argparse
import math

AUTO = "auto"
MOST = 100  # runs per task
MEMORY = 512 * 2**20  # bytes of runs a task may hold at once [B]
TASKS_PER_WORKER = 4


def trace_bytes(rows: int, n: int, m: int) -> int:
    """An estimate of what one run of ``rows`` samples holds during a batch [B]: its trace
    and the build's per-sample arrays (the disturbance's noise, the controller's records),
    (2 + 6 n + 12 m) float64 a sample: 4.2 MB for a 10 s cart run, measured 4.6 MB (peak
    RSS of 100 runs, docs/campaigns.md, Batched runs)."""
    return rows * (2 + 6 * n + 12 * m) * 8


def auto_size(runs: int, workers: int, per_run_bytes: int, min_size: int) -> int:
    """Runs per task for ``runs`` runs on ``workers`` workers (see the module's docstring)."""
    share = math.ceil(runs / max(TASKS_PER_WORKER * workers, 1))
    size = min(share, MOST, max(MEMORY // max(per_run_bytes, 1), 1))
    return size if size >= min_size else 1


def resolve(batch: int | str, runs: int, workers: int, batchable: bool, per_run_bytes: int) -> int:
    """``--batch`` as a number of runs per task: N as given, ``auto`` by ``auto_size`` for
    a batchable campaign and 1 for any other."""
    if batch != AUTO:
        return int(batch)
    if not batchable:
        return 1
    from mpcism_mj.running.batch import MIN_SIZE

    return auto_size(runs, workers, per_run_bytes, MIN_SIZE)


def parse(text: str) -> int | str:
    """``--batch``'s value as argparse's ``type``: ``auto`` or a whole number (checked to be
    >= 1 with the other arguments, ``preflight``); else argparse's one-line error."""
    if text.strip().lower() == AUTO:
        return AUTO
    try:
        return int(text)
    except ValueError:
        raise argparse.ArgumentTypeError(
            f"invalid value: '{text}' (a whole number >= 1, or auto)"
        ) from None


__all__ = ["AUTO", "MEMORY", "MOST", "auto_size", "parse", "resolve", "trace_bytes"]
