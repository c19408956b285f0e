"""Campaign throughput: 200 cart rollouts of 10 s on 1 and 2 local workers and on a 2-worker
Dask cluster on loopback, and each run's overhead outside its simulation loop.

All three campaigns run the same plan (``cart_ism_mpc``, seed 0, x0 varied), one after the
other in this run; the Dask scheduler and its worker are started here on 127.0.0.1 and
stopped at the end. Per-run overhead: ``run_wall_s`` (the worker's whole run: build,
simulate, metrics) against ``wall_s`` (the simulation loop alone), from the table.

    python benchmarks/bench_campaign.py [--runs 200]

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

from mpcism_mj.cli import main as cli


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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--runs", type=int, default=200)
    args = parser.parse_args()
    with tempfile.TemporaryDirectory() as tmp:
        root = Path(tmp)
        one = campaign(root / "one", args.runs, ["--workers", "1"])
        two = campaign(root / "two", args.runs, ["--workers", "2"])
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
            dask = campaign(root / "dask", args.runs, ["--scheduler", address])
        finally:
            for proc in (worker, scheduler):
                proc.terminate()
                proc.wait(timeout=30)
        frames = {
            name: pd.read_parquet(root / name / "runs.parquet") for name in ("one", "two", "dask")
        }
    timing = ("wall_s", "rtf", "run_wall_s")
    same = all(
        frames["two"]
        .drop(columns=[c for c in frames["two"] if c in timing or c.startswith("mpc_solve_us")])
        .equals(f.drop(columns=[c for c in f if c in timing or c.startswith("mpc_solve_us")]))
        for f in (frames["one"], frames["dask"])
    )
    runs = frames["one"]
    loop, whole = runs["wall_s"].median(), runs["run_wall_s"].median()
    print(f"{args.runs} cart rollouts of 10 s (cart_ism_mpc), one campaign after the other")
    print(f"  local, 1 worker   {one:7.1f} s")
    print(f"  local, 2 workers  {two:7.1f} s   scaling {one / two:.2f}x (target >= 1.7x)")
    print(f"  Dask, 2 workers   {dask:7.1f} s   {dask / two:.2f}x the local pool (target <= 1.2x)")
    print(f"  tables identical (timing columns aside): {same}")
    outside = whole - loop
    print(
        f"  per run (median, 1 worker): whole run {whole * 1e3:.0f} ms, loop {loop * 1e3:.0f} "
        f"ms, outside the loop {outside * 1e3:.0f} ms ({outside / loop:.2f}x the loop)"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
