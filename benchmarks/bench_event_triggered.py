"""Rollout cost of the event-triggered stack against a bare mj_step loop (README, Speed).

A 10 s cart rollout at 0.5 ms (20,001 samples) of ``cart_event_triggered`` (trigger on and
off) and of ``cart_ism_mpc``, each followed by a bare loop of the same number of
``mj_step`` calls on the same model; the cases are interleaved within each repeat. Prints
the median and the minimum (the least disturbed by other processes) of the ratio.

    PYTHONPATH=. python benchmarks/bench_event_triggered.py --repeats 15
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from mpcism_mj import config as config_mod
from mpcism_mj.running.build import build
from mpcism_mj.running.loop import simulate

CASES = (
    ("cart_event_triggered", []),
    ("cart_event_triggered", ["trigger.enabled=false"]),
    ("cart_ism_mpc", []),
)


def once(cfg: config_mod.Config) -> tuple[float, float]:
    """(loop wall time [s], bare mj_step loop [s]) for one freshly built stack."""
    stack = build(cfg)
    loop_s = simulate(stack).wall_s
    m, d = stack.plant.model, stack.plant.data
    mujoco.mj_resetData(m, d)
    start = time.perf_counter()
    for _ in range(stack.schedule.n_steps):
        mujoco.mj_step(m, d)
    return loop_s, time.perf_counter() - start


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=15)
    args = parser.parse_args()
    configs = [config_mod.load(name, overrides) for name, overrides in CASES]
    ratios: list[list[float]] = [[] for _ in CASES]
    loops: list[list[float]] = [[] for _ in CASES]
    for _ in range(args.repeats):
        for k, cfg in enumerate(configs):
            loop_s, bare_s = once(cfg)
            ratios[k].append(loop_s / bare_s)
            loops[k].append(loop_s)
    for (name, overrides), r, lp in zip(CASES, ratios, loops, strict=True):
        label = " ".join([name, *overrides])
        print(f"{label:<45} loop median {np.median(lp) * 1e3:6.1f} ms   ratio median "
              f"{np.median(r):.2f}x  min {np.min(r):.2f}x")  # fmt: skip
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
