"""Campaign throughput: 200 cart rollouts of 10 s on 1 and 2 local workers, batched
(``--batch``) on 2 workers and on a 2-worker Dask cluster on loopback, and each run's overhead
outside its simulation loop; then the batched loop's cost model (issue 19): the per run-step
cost of the single loop (``simulate``) and of the batched loop (``simulate_batch``) against a
bare ``mj_step`` of the cart (or of another file's plant, ``--config``), for batches of 1, 10,
100 (and 1000 with ``--sizes``) runs.

All three campaigns run the same plan (``cart_ism_mpc``, seed 0, x0 varied), one after the
other in this run; the Dask scheduler and its worker are started here on 127.0.0.1 and
stopped at the end. Per-run overhead: ``run_wall_s`` (the worker's whole run: build,
simulate, metrics) against ``wall_s`` (the simulation loop alone), from the table.

    python benchmarks/bench_campaign.py [--runs 200] [--batch 100] [--sizes 1,10,100]
        [--duration 2.0] [--no-campaigns] [--config cart_ism_mpc]

Targets (README, Speed): 1 -> 2 local workers >= 1.7x; Dask on loopback <= 1.2x the local pool's
time; per-run overhead outside the loop below the loop's own time.
"""

from __future__ import annotations

import argparse
import socket
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import pandas as pd

import mpcism_mj
from mpcism_mj._mujoco import mujoco
from mpcism_mj.cli import main as cli
from mpcism_mj.running.batch import simulate_batch


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def campaign(out: Path, runs: int, backend: list[str]) -> float:
    argv = ["campaign", "cart_ism_mpc", "--runs", str(runs), "--seed", "0", "--quiet",
            "--vary", "sim.x0[0]=uniform(-2.4,-2.0)", "--out", str(out), *backend]  # fmt: skip
    start = time.perf_counter()
    assert cli(argv) == 0, argv
    return time.perf_counter() - start


def _stacks(runs: int, duration: float, name: str = "cart_ism_mpc") -> list:
    """``runs`` stacks of the controller file ``name``, seeds 0..; the cart's x0[0] spread over
    [-2.4, -2.0] (another file: its own x0)."""

    def overrides(j: int) -> list[str]:
        ov = [f"sim.seed={j}", f"sim.duration={duration}"]
        if name == "cart_ism_mpc":
            ov.append(f"sim.x0=[{-2.4 + 0.4 * j / max(runs - 1, 1)!r},1.7]")
        return ov

    return [mpcism_mj.build(mpcism_mj.load_config(name, overrides(j))) for j in range(runs)]


def _bare_step_s(steps: int = 200_000, name: str = "cart_ism_mpc") -> float:
    """One bare ``mj_step`` of the file's plant model [s] (its payload and friction included):
    a tight loop over one MjData from the file's x0."""
    stack = _stacks(1, 0.1, name)[0]
    model = stack.plant.model
    data = mujoco.MjData(model)
    data.qpos[:] = stack.x0[: model.nq]
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(model, data)
    return (time.perf_counter() - start) / steps


def cost_model(sizes: list[int], duration: float, name: str = "cart_ism_mpc") -> None:
    """Per run-step cost of the single and the batched loop against a bare mj_step of the
    file's plant: the whole ``simulate`` / ``simulate_batch`` (the loop, each run's
    ``finish`` and metrics-free result), and in parentheses the loop alone (``wall_s``)."""
    bare = _bare_step_s(name=name)
    steps = _stacks(1, duration, name)[0].schedule.n_steps
    print(f"cost model: {name}, {duration:g} s runs ({steps} steps), loop only (no build)")
    print(f"  bare mj_step {bare * 1e6:.2f} us")
    for size in sizes:
        alone = _stacks(size, duration, name)
        start = time.perf_counter()
        loop = sum(mpcism_mj.simulate(stack).wall_s for stack in alone) / (size * steps)
        single = (time.perf_counter() - start) / (size * steps)
        together = _stacks(size, duration, name)
        start = time.perf_counter()
        loop_b = sum(r.wall_s for r in simulate_batch(together)) / (size * steps)
        batched = (time.perf_counter() - start) / (size * steps)
        print(
            f"  batch of {size:5d}: single {single * 1e6:5.2f} us = {single / bare:4.2f}x, "
            f"batched {batched * 1e6:5.2f} us = {batched / bare:4.2f}x bare mj_step per run-step "
            f"(loop alone {loop / bare:4.2f}x, {loop_b / bare:4.2f}x)"
        )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    parser.add_argument("--batch", type=int, default=100, help="--batch of the batched campaign")
    parser.add_argument("--sizes", default="1,10,100", help="batch sizes of the cost model")
    parser.add_argument("--duration", type=float, default=2.0, help="cost model runs [s]")
    parser.add_argument("--no-campaigns", action="store_true", help="the cost model only")
    parser.add_argument("--config", default="cart_ism_mpc", help="the cost model's controller file")
    args = parser.parse_args()
    if not args.no_campaigns:
        campaigns(args.runs, args.batch)
    cost_model([int(v) for v in args.sizes.split(",")], args.duration, args.config)
    return 0


def campaigns(runs: int, batch: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        one = campaign(root / "one", runs, ["--workers", "1"])
        two = campaign(root / "two", runs, ["--workers", "2"])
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
            dask = campaign(root / "dask", runs, ["--scheduler", address])
        finally:
            for proc in (worker, scheduler):
                proc.terminate()
                proc.wait(timeout=30)
        names = ("one", "two", "batched", "dask")
        frames = {name: pd.read_parquet(root / name / "runs.parquet") for name in names}
    timing = ("wall_s", "rtf", "run_wall_s")

    def fixed(f: pd.DataFrame) -> pd.DataFrame:
        return f.drop(columns=[c for c in f if c in timing or c.startswith("mpc_solve_us")])

    same = all(fixed(frames["two"]).equals(fixed(frames[n])) for n in ("one", "batched", "dask"))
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
