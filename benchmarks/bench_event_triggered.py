"""Rollout cost of the event-triggered stack against a bare mj_step loop (SPEC 6).

A 10 s cart rollout at 0.5 ms (20,001 samples) of ``cart_event_triggered`` (trigger on and
off) and of ``cart_ism_mpc``, each against a bare loop of the same number of ``mj_step``
calls on the same model, interleaved; medians over ``--repeats`` and their ratio.

    PYTHONPATH=. python benchmarks/bench_event_triggered.py --repeats 15
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from mpcism_mj import config as config_mod
from mpcism_mj.loop import simulate
from mpcism_mj.stack import build


def ratio(name: str, overrides: list[str], repeats: int) -> tuple[float, float, float]:
    """(median loop [s], median bare mj_step loop [s], ratio) for one controller file."""
    cfg = config_mod.load(name, overrides)
    loops, bares = [], []
    for _ in range(repeats):
        stack = build(cfg)
        loops.append(simulate(stack).wall_s)
        m, d = stack.plant.model, stack.plant.data
        mujoco.mj_resetData(m, d)
        start = time.perf_counter()
        for _ in range(stack.schedule.n_steps):
            mujoco.mj_step(m, d)
        bares.append(time.perf_counter() - start)
    loop_s, bare_s = float(np.median(loops)), float(np.median(bares))
    return loop_s, bare_s, loop_s / bare_s


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=11)
    args = parser.parse_args()
    cases = [
        ("cart_event_triggered", []),
        ("cart_event_triggered", ["trigger.enabled=false"]),
        ("cart_ism_mpc", []),
    ]
    for name, overrides in cases:
        loop_s, bare_s, r = ratio(name, overrides, args.repeats)
        label = " ".join([name, *overrides])
        print(f"{label:<50} loop {loop_s * 1e3:6.1f} ms  mj_step {bare_s * 1e3:5.1f} ms  {r:.2f}x")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
