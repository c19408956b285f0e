"""Campaign throughput: 200 cart rollouts of 10 s on 1 and 2 local workers, batched
(``--batch``) on 2 workers and on a 2-worker Dask cluster on loopback, and each run's overhead
outside its simulation loop; the build of a design already seen, with and without the
design's memo; then the speed targets of issue 19: whole campaigns of
``cart_ism_mpc`` (1000 runs), ``cart_multirate``, ``cart_event_triggered`` and
``arm_tracking`` on 2 workers, batched (the default ``--batch auto``) and one run per task
(``--batch 1``), against the same number of bare ``mj_step`` calls of each file's plant on 2
worker processes running at once (the slowest one's loop time; beside it, one process's bare
rate halved, which assumes two processes step as fast as one), and whether the two tables
are identical; then the batched loop's cost
model: the per run-step cost of the single loop (``simulate``) and of the batched loop
(``simulate_batch``) against a bare ``mj_step``, for the cart and the arm, for batches of 1,
10, 100 (and 1000 with ``--sizes``) runs.

All campaigns of a section run the same plan (seed 0, x0 varied), one after the other in this
run; the Dask scheduler and its worker are started here on 127.0.0.1 and stopped at the end.
Per-run overhead: ``run_wall_s`` (the worker's whole run: build, simulate, metrics) against
``wall_s`` (the simulation loop alone), from the table. The 200-run section's "bare mj_step
calls on 2 workers" is one process's bare rate halved.

    python benchmarks/bench_campaign.py [--runs 200] [--batch 100] [--sizes 1,10,100]
        [--duration 2.0] [--targets-runs 1000] [--others-runs 1000]
        [--cost-configs cart_ism_mpc,arm_tracking] [--no-campaigns] [--no-builds]
        [--target-configs cart_ism_mpc,...] [--no-targets] [--no-cost-model]

Targets (README, Speed): 1 -> 2 local workers >= 1.7x; Dask on loopback <= 1.2x the local pool's
time; per-run overhead outside the loop below the loop's own time. Issue 19: the 1000-run
``cart_ism_mpc`` campaign <= 2x its bare steps on the same workers, ``cart_multirate`` and
``cart_event_triggered`` <= 3x, ``arm_tracking`` <= 3x its bare arm steps; tables identical.
"""

from __future__ import annotations

import argparse
import contextlib
import io
import os
import socket
import statistics
import subprocess
import sys
import tempfile
import time
import warnings
from concurrent.futures import ProcessPoolExecutor
from pathlib import Path

import pandas as pd

import mpcism_mj
from mpcism_mj._mujoco import mujoco
from mpcism_mj.cli import main as cli
from mpcism_mj.running.batch import batchable, simulate_batch


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def campaign(out: Path, runs: int, backend: list[str]) -> float:
    argv = ["campaign", "cart_ism_mpc", "--runs", str(runs), "--seed", "0", "--quiet",
            "--vary", "sim.x0[0]=uniform(-2.4,-2.0)", "--out", str(out), *backend]  # fmt: skip
    start = time.perf_counter()
    with contextlib.redirect_stdout(io.StringIO()):  # its summary lines
        assert cli(argv) == 0, argv
    return time.perf_counter() - start


#: each file's x0 spread (a campaign's --vary and the cost model's starts): (index, lo, hi)
SPREAD = {
    "cart_ism_mpc": (0, -2.4, -2.0),
    "cart_multirate": (0, -2.4, -2.0),
    "cart_event_triggered": (0, -2.4, -2.0),
    "arm_tracking": (0, -0.2, 0.2),
}


def _stacks(runs: int, duration: float, name: str = "cart_ism_mpc") -> list:
    """``runs`` stacks of ``name``, seeds 0.. and x0[index] spread over the file's range."""
    index, lo, hi = SPREAD[name]
    stacks = []
    for j in range(runs):
        cfg = mpcism_mj.load_config(name, [f"sim.seed={j}", f"sim.duration={duration}"])
        x0 = list(cfg.sim.x0) if cfg.sim.x0 else [0.0] * 2
        x0[index] = lo + (hi - lo) * j / max(runs - 1, 1)
        cfg = mpcism_mj.load_config(
            name, [f"sim.seed={j}", f"sim.duration={duration}", f"sim.x0={x0!r}"]
        )
        stacks.append(mpcism_mj.build(cfg))
    return stacks


def _bare_step_s(name: str = "cart_ism_mpc", steps: int = 200_000) -> float:
    """One bare ``mj_step`` of ``name``'s plant model [s] (its payload, friction, damping):
    a tight loop over one MjData from the file's x0, zero command, reset every 1000 steps."""
    stack = _stacks(1, 0.1, name)[0]
    model, data = stack.plant.model, mujoco.MjData(stack.plant.model)
    nq = model.nq
    total = 0.0
    for _ in range(steps // 1000):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = stack.x0[:nq]
        data.qvel[:] = stack.x0[nq:]
        start = time.perf_counter()
        for _ in range(1000):
            mujoco.mj_step(model, data)
        total += time.perf_counter() - start
    return total / (steps // 1000 * 1000)


def _bare_loop(path: str, x0: list[float], steps: int) -> float:
    """A worker's share of the bare steps: ``steps`` mj_step calls of the model saved at
    ``path`` (MJB) from x0, zero command, reset every 1000 steps; the loop's own time [s]."""
    model = mujoco.MjModel.from_binary_path(path)
    data = mujoco.MjData(model)
    nq = model.nq
    total = 0.0
    for _ in range(steps // 1000):
        mujoco.mj_resetData(model, data)
        data.qpos[:] = x0[:nq]
        data.qvel[:] = x0[nq:]
        start = time.perf_counter()
        for _ in range(1000):
            mujoco.mj_step(model, data)
        total += time.perf_counter() - start
    return total


def _bare_on_workers(name: str, steps: int, workers: int) -> float:
    """The wall time [s] of ``steps`` bare ``mj_step`` calls of ``name``'s plant model (its
    payload, friction, damping) spread over ``workers`` processes running at once, as the
    campaign's workers do: the slowest worker's loop time (the processes are started and
    warmed up first, outside the timing)."""
    stack = _stacks(1, 0.1, name)[0]
    with tempfile.TemporaryDirectory() as tmp:
        path = str(Path(tmp) / "plant.mjb")
        mujoco.mj_saveModel(stack.plant.model, path, None)
        x0 = [float(v) for v in stack.x0]
        with ProcessPoolExecutor(workers) as pool:
            list(pool.map(_bare_loop, [path] * workers, [x0] * workers, [1000] * workers))
            shares = [steps // workers] * workers
            return max(pool.map(_bare_loop, [path] * workers, [x0] * workers, shares))


def cost_model(sizes: list[int], duration: float, name: str = "cart_ism_mpc") -> None:
    """Per run-step cost of the single and the batched loop against a bare mj_step."""
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the paper cart's deficit note, the MPC fallbacks
        bare = _bare_step_s(name)
        probe = _stacks(1, duration, name)[0]
        steps = probe.schedule.n_steps
        print(f"cost model: {name}, {duration:g} s runs ({steps} steps), loop only (no build)")
        print(f"  bare mj_step {bare * 1e6:.2f} us")
        for size in sizes:
            alone = _stacks(size, duration, name)
            start = time.perf_counter()
            for stack in alone:
                mpcism_mj.simulate(stack)
            single = (time.perf_counter() - start) / (size * steps)
            del alone
            together = _stacks(size, duration, name)
            batched_here = all(batchable(s) for s in together)
            start = time.perf_counter()
            simulate_batch(together)
            batched = (time.perf_counter() - start) / (size * steps)
            del together
            note = "" if batched_here else " (not batched: each run alone)"
            print(
                f"  batch of {size:5d}: single {single * 1e6:5.2f} us = {single / bare:4.2f}x, "
                f"batched {batched * 1e6:5.2f} us = {batched / bare:4.2f}x bare mj_step per "
                f"run-step{note}"
            )


#: issue 19's campaign targets: file -> (ratio to its bare steps on the workers <=)
TARGETS = {
    "cart_ism_mpc": 2.0,
    "cart_multirate": 3.0,
    "cart_event_triggered": 3.0,
    "arm_tracking": 3.0,
}


def targets(runs_first: int, runs_others: int, names: list[str], workers: int = 2) -> None:
    """Each file's campaign (of ``names``, in ``TARGETS``) batched (default) and one run per
    task, against its bare steps spread over ``workers``; whether the tables are identical."""
    print(f"campaigns against their bare mj_step calls on {workers} workers (issue 19)")
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        for name in names:
            target = TARGETS[name]
            runs = runs_first if name == "cart_ism_mpc" else runs_others
            index, lo, hi = SPREAD[name]
            with warnings.catch_warnings():
                warnings.simplefilter("ignore")
                probe = _stacks(1, 0.1, name)[0]
                cfg = mpcism_mj.load_config(name, [])
                steps = round(cfg.sim.duration / probe.schedule.dt)
            physics = _bare_on_workers(name, runs * steps, workers)
            ideal = runs * steps * _bare_step_s(name) / workers  # one process's rate, halved
            vary = f"sim.x0[{index}]=uniform({lo},{hi})"
            walls = {}
            for label, batch in (("batched", "auto"), ("one per task", "1")):
                argv = ["campaign", name, "--runs", str(runs), "--seed", "0", "--quiet",
                        "--vary", vary, "--workers", str(workers), "--batch", batch,
                        "--out", str(root / f"{name}-{batch}")]  # fmt: skip
                start = time.perf_counter()
                with contextlib.redirect_stdout(io.StringIO()):  # its summary lines
                    assert cli(argv) == 0, argv
                walls[label] = time.perf_counter() - start
            frames = [pd.read_parquet(root / f"{name}-{b}" / "runs.parquet") for b in ("auto", "1")]
            same = _fixed(frames[0]).equals(_fixed(frames[1]))
            ratio = walls["batched"] / physics
            print(
                f"  {name:21s} {runs:5d} runs of {cfg.sim.duration:g} s: batched "
                f"{walls['batched']:6.1f} s = {ratio:4.2f}x the bare steps ({physics:5.1f} s "
                f"on {workers} workers; target <= {target:g}x), one per task "
                f"{walls['one per task']:6.1f} s = {walls['one per task'] / physics:4.2f}x; "
                f"tables identical: {same}; against one process's bare rate on {workers} "
                f"workers ({ideal:5.1f} s): batched {walls['batched'] / ideal:4.2f}x"
            )


def builds(repeats: int = 8) -> None:
    """The median build of a design already seen in the process, with the design's memo
    (``mpcism_mj._memo``) and without it (``MPCISM_MJ_NO_MEMO=1``), interleaved."""
    print(f"build of a seen design (median of {repeats} seeds, one process)")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        for name in TARGETS:
            times: dict[str, list[float]] = {"memo": [], "no memo": []}
            mpcism_mj.build(mpcism_mj.load_config(name, []))  # the first build: imports, memo
            for j in range(repeats):
                for label in times:
                    if label == "no memo":
                        os.environ["MPCISM_MJ_NO_MEMO"] = "1"
                    cfg = mpcism_mj.load_config(name, [f"sim.seed={j}"])
                    start = time.perf_counter()
                    mpcism_mj.build(cfg)
                    times[label].append(time.perf_counter() - start)
                    os.environ.pop("MPCISM_MJ_NO_MEMO", None)
            memo, none = (statistics.median(times[k]) * 1e3 for k in ("memo", "no memo"))
            print(f"  {name:21s} without the memo {none:6.1f} ms, with it {memo:6.1f} ms")


def _fixed(f: pd.DataFrame) -> pd.DataFrame:
    timing = ("wall_s", "rtf", "run_wall_s")
    return f.drop(columns=[c for c in f if c in timing or c.startswith("mpc_solve_us")])


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--batch", type=int, default=100, help="--batch of the batched campaign")
    parser.add_argument("--sizes", default="1,10,100", help="batch sizes of the cost model")
    parser.add_argument("--duration", type=float, default=2.0, help="cost model runs [s]")
    parser.add_argument("--targets-runs", type=int, default=1000, help="cart_ism_mpc's runs")
    parser.add_argument("--others-runs", type=int, default=1000, help="the other files' runs")
    parser.add_argument("--no-campaigns", action="store_true", help="skip the 200-run section")
    parser.add_argument("--no-targets", action="store_true", help="skip issue 19's campaigns")
    parser.add_argument("--no-cost-model", action="store_true", help="skip the cost model")
    parser.add_argument("--no-builds", action="store_true", help="skip the builds' section")
    parser.add_argument(
        "--cost-configs", default="cart_ism_mpc,arm_tracking", help="the cost model's files"
    )
    parser.add_argument(
        "--target-configs", default=",".join(TARGETS), help="the targets' files (of the four)"
    )
    args = parser.parse_args()
    if not args.no_campaigns:
        campaigns(args.runs, args.batch)
    if not args.no_builds:
        builds()
    if not args.no_targets:
        names = args.target_configs.split(",")
        unknown = sorted(set(names) - set(TARGETS))
        if unknown:
            parser.error(f"--target-configs: no target for {unknown}; one of {list(TARGETS)}")
        targets(args.targets_runs, args.others_runs, names)
    if not args.no_cost_model:
        sizes = [int(v) for v in args.sizes.split(",")]
        for name in args.cost_configs.split(","):
            cost_model(sizes, args.duration, name)
    return 0


def campaigns(runs: int, batch: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        one = campaign(root / "one", runs, ["--workers", "1", "--batch", "1"])
        two = campaign(root / "two", runs, ["--workers", "2", "--batch", "1"])
        batched = campaign(root / "batched", runs, ["--workers", "2", "--batch", str(batch)])
        port = _free_port()
        address = f"tcp://127.0.0.1:{port}"
        scheduler = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_scheduler", "--host", "127.0.0.1",
             "--port", str(port), "--dashboard-address", ":0"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        worker = subprocess.Popen(
            [sys.executable, "-m", "distributed.cli.dask_worker", address, "--nworkers", "2",
             "--nthreads", "1", "--dashboard-address", ":0"],
            stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
        )  # fmt: skip
        try:
            time.sleep(5.0)  # the worker registers with the scheduler
            dask = campaign(root / "dask", runs, ["--scheduler", address, "--batch", "1"])
        finally:
            for proc in (worker, scheduler):
                proc.terminate()
                proc.wait(timeout=30)
        names = ("one", "two", "batched", "dask")
        frames = {name: pd.read_parquet(root / name / "runs.parquet") for name in names}
    same = all(_fixed(frames["two"]).equals(_fixed(frames[n])) for n in ("one", "batched", "dask"))
    table = frames["one"]
    loop, whole = table["wall_s"].median(), table["run_wall_s"].median()
    bare = _bare_step_s()
    physics = runs * round(10.0 / 0.0005) * bare / 2  # the same mj_step calls on 2 workers
    print(f"{runs} cart rollouts of 10 s (cart_ism_mpc), one campaign after the other")
    print(f"  local, 1 worker   {one:7.1f} s")
    print(f"  local, 2 workers  {two:7.1f} s   scaling {one / two:.2f}x (target >= 1.7x)")
    print(
        f"  local, 2 workers, --batch {batch}  {batched:7.1f} s   {two / batched:.2f}x faster; "
        f"{batched / physics:.2f}x the bare mj_step calls on 2 workers ({physics:.1f} s; "
        f"unbatched {two / physics:.2f}x)"
    )
    print(f"  Dask, 2 workers   {dask:7.1f} s   {dask / two:.2f}x the local pool (target <= 1.2x)")
    print(f"  tables identical (timing columns aside): {same}")
    outside = whole - loop
    print(
        f"  per run (median, 1 worker): whole run {whole * 1e3:.0f} ms, loop {loop * 1e3:.0f} "
        f"ms, outside the loop {outside * 1e3:.0f} ms ({outside / loop:.2f}x the loop)"
    )


if __name__ == "__main__":
    sys.exit(main())
