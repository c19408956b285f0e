"""One ``mpcism-mj run CONFIG --quiet --out DIR``, timed phase by phase from inside the process.

Helper of ``bench_cart.py`` (section 6), run as its own subprocess per repeat so that every
repeat pays the imports afresh. It does what ``mpcism_mj.cli`` does for ``run`` and prints
one JSON object on stdout:

* ``start``: ``time.monotonic()`` before the first package import (the parent, which knows
  when it launched the process, gets the interpreter's start-up from it) and ``end`` after
  the last phase (the parent gets the exit from it);
* ``import_s``: ``import mpcism_mj.cli`` (everything the CLI imports);
* ``build_s``: ``config.load`` + ``results.check_target`` + ``build``, and ``limits_s`` the
  part of it spent entering and leaving the one-BLAS-thread limit (``mpcism_mj._threads``;
  build wraps itself in one);
* ``loop_s``: ``simulate`` (``loop_wall_s``: the loop's own wall time, ``Result.wall_s``);
* ``write_s``: ``metrics.compute`` + ``results.write``;
* ``expm``: per phase, the number of ``scipy.linalg.expm`` calls and their total time
  (``scipy.linalg.expm`` is wrapped after the imports; the package calls it through the
  module attribute);
* ``probe``: the first matrix the build exponentiated, exponentiated again after the run,
  ``probe_calls`` times with the process's default BLAS threads and as many times under
  ``threadpool_limits(1)``: median [us] per call of each.

    python benchmarks/_process_split.py cart_ism_mpc --out /tmp/run
"""

from __future__ import annotations

import time

START = time.monotonic()

import argparse  # noqa: E402
import contextlib  # noqa: E402
import json  # noqa: E402
import sys  # noqa: E402
from pathlib import Path  # noqa: E402


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config")
    parser.add_argument("--out", type=Path, required=True)
    parser.add_argument("--probe-calls", type=int, default=20)
    args = parser.parse_args()

    t0 = time.perf_counter()
    import mpcism_mj.cli as cli

    t_import = time.perf_counter() - t0

    import numpy as np
    import scipy.linalg
    from threadpoolctl import threadpool_limits

    from mpcism_mj import config as config_mod
    from mpcism_mj.running import build as build_mod
    from mpcism_mj.running import metrics as metrics_mod
    from mpcism_mj.running import results
    from mpcism_mj.running.loop import simulate

    phase = ["build"]
    expm_stats = {p: {"calls": 0, "s": 0.0} for p in ("build", "loop", "write")}
    first_matrix: list[np.ndarray] = []
    real_expm = scipy.linalg.expm

    def timed_expm(A, *a, **kw):
        start = time.perf_counter()
        out = real_expm(A, *a, **kw)
        stats = expm_stats[phase[0]]
        stats["calls"] += 1
        stats["s"] += time.perf_counter() - start
        if not first_matrix:
            first_matrix.append(np.array(A, copy=True))
        return out

    scipy.linalg.expm = timed_expm

    limits_s = [0.0]
    real_limits = build_mod.one_blas_thread

    @contextlib.contextmanager
    def timed_limits(*a, **kw):
        start = time.perf_counter()
        ctx = real_limits(*a, **kw)
        ctx.__enter__()
        limits_s[0] += time.perf_counter() - start
        try:
            yield ctx
        finally:
            start = time.perf_counter()
            ctx.__exit__(None, None, None)
            limits_s[0] += time.perf_counter() - start

    build_mod.one_blas_thread = timed_limits

    t0 = time.perf_counter()
    cfg = config_mod.load(args.config, [])
    results.check_target(args.out)
    stack = build_mod.build(cfg)
    t_build = time.perf_counter() - t0

    phase[0] = "loop"
    run_warnings = getattr(cli, "_run_warnings", contextlib.nullcontext)
    t0 = time.perf_counter()
    with run_warnings():
        result = simulate(stack, progress=False)  # --quiet
    t_loop = time.perf_counter() - t0

    phase[0] = "write"
    t0 = time.perf_counter()
    metrics = metrics_mod.compute(stack, result)
    results.write(stack, result, metrics, args.out)
    t_write = time.perf_counter() - t0
    end = time.monotonic()

    scipy.linalg.expm = real_expm
    probe = {}
    if first_matrix and args.probe_calls > 0:
        A = first_matrix[0]
        for label, ctx in (
            ("default_threads", contextlib.nullcontext),
            ("one_thread", lambda: threadpool_limits(limits=1, user_api="blas")),
        ):
            times = []
            with ctx():
                for _ in range(args.probe_calls):
                    start = time.perf_counter()
                    real_expm(A)
                    times.append(time.perf_counter() - start)
            probe[label] = float(np.median(times)) * 1e6
        probe["shape"] = list(A.shape)

    json.dump(
        {
            "start": START, "end": end, "import_s": t_import, "build_s": t_build,
            "limits_s": limits_s[0], "loop_s": t_loop, "loop_wall_s": result.wall_s,
            "write_s": t_write, "status": result.status, "expm": expm_stats, "probe": probe,
        },
        sys.stdout,
    )  # fmt: skip
    print()
    return 0


if __name__ == "__main__":
    sys.exit(main())
