"""Speed of the manipulator stack: a 10 s ``arm_tracking`` run against a bare mj_step loop.

The run: models/planar_arm.xml at 1 ms physics (10,001 samples), inverse dynamics and the
continuous ISM every step, MPC at 50 Hz with horizon 10 (501 in-loop solves). Measured in
one process, the cases interleaved within each repeat:

1. real-time factor of the loop (simulated s / wall s of ``simulate``'s loop);
2. the MPC's in-loop solve times (median, p99 over every solve of every repeat);
3. the rollout against a bare loop of the same number of ``mj_step`` calls on the same
   model (the plant's: friction, damping and payload included), as a ratio;
4. where a step's time goes: the per-step cost of the parts, each timed on its own.

Targets (issue 9): real-time factor >= 20, MPC median <= 100 us, rollout <= 6x the bare loop.

    python benchmarks/bench_arm.py [--repeats 7]
"""

from __future__ import annotations

import argparse
import time

import mujoco
import numpy as np

from mpcism_mj import config as config_mod
from mpcism_mj.running.build import build
from mpcism_mj.running.loop import simulate
from mpcism_mj.schemes.common import reference_window

OVERRIDES = ["sim.duration=10.0", "sim.progress=false"]


def once(cfg: config_mod.Config) -> tuple[float, float, float, np.ndarray, int]:
    """(loop wall [s], simulated [s], bare mj_step loop [s], solve times [us], steps) for one
    fresh stack; the bare loop steps the same model from the same initial state."""
    stack = build(cfg)
    result = simulate(stack)
    m, d = stack.plant.model, stack.plant.data
    mujoco.mj_resetData(m, d)
    d.qpos[:] = stack.x0[: m.nq]
    steps = stack.schedule.n_steps
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(m, d)
    bare = time.perf_counter() - start
    return result.wall_s, result.sim_s, bare, np.asarray(result.solve_us), steps


def parts(cfg: config_mod.Config, steps: int = 5000) -> dict[str, float]:
    """Per-step cost [us] of the pieces of the loop, each in a tight loop of its own."""
    stack = build(cfg)
    ctrl = stack.controller
    x = np.array(stack.x0, dtype=float)
    v = np.array([1.0, -2.0])
    out = {}
    law = ctrl.law
    start = time.perf_counter()
    for _ in range(steps):
        law.command(x, v)
    out["inverse dynamics (Pinocchio RNEA)"] = (time.perf_counter() - start) / steps * 1e6
    ism = ctrl.inner.ism
    ism.reset(x)
    u_mpc = np.zeros(2)
    start = time.perf_counter()
    for _ in range(steps):
        ism.update(x, u_mpc)
    out["continuous ISM update (m = 2)"] = (time.perf_counter() - start) / steps * 1e6
    m, d = stack.plant.model, stack.plant.data
    start = time.perf_counter()
    for _ in range(steps):
        mujoco.mj_step(m, d)
    out["mj_step"] = (time.perf_counter() - start) / steps * 1e6
    parts_, mpc = ctrl.inner.parts, ctrl.supervisor.mpc
    every = stack.schedule.mpc_every
    instants = steps // every
    start = time.perf_counter()
    for k in range(instants):
        reference_window(parts_, mpc, k * mpc.design.period, mpc.design.period)
    out["reference window (per MPC instant / 20)"] = (
        (time.perf_counter() - start) / instants / every * 1e6
    )
    out.update(_scheme_step(cfg, steps))
    return out


def _scheme_step(cfg: config_mod.Config, steps: int) -> dict[str, float]:
    """The scheme's ``step`` (v, before the inverse dynamics) at a fixed x [us per step]: its
    MPC instants (the solve, the reference window, the nominal block; timed inside) and the
    rest (the ISM and the bookkeeping of every step)."""
    stack = build(cfg)
    ctrl = stack.controller
    rows, n, m = steps + 1, stack.plant.n, stack.plant.nu
    trace = {"t": np.arange(rows) * stack.schedule.dt, "x": np.zeros((rows, n)),
             "u_cmd": np.zeros((rows, m))}  # fmt: skip
    ctrl.reset(stack.x0, trace)
    scheme, x = ctrl.inner, np.array(stack.x0, dtype=float)
    instant, spent = scheme._mpc_instant, [0.0]

    def timed_instant(i: int, x: np.ndarray) -> None:
        start = time.perf_counter()
        instant(i, x)
        spent[0] += time.perf_counter() - start

    scheme._mpc_instant = timed_instant
    step = scheme.step
    start = time.perf_counter()
    for i in range(steps):
        step(i, x)
    total = time.perf_counter() - start
    return {
        "scheme step between MPC instants": (total - spent[0]) / steps * 1e6,
        "MPC instants (per instant / 20)": spent[0] / steps * 1e6,
    }


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=7)
    args = parser.parse_args()
    cfg = config_mod.load("arm_tracking", OVERRIDES)
    once(cfg)  # warm-up: imports, CasADi's first build
    loops, sims, bares, solves = [], [], [], []
    for _ in range(args.repeats):
        loop_s, sim_s, bare_s, solve_us, steps = once(cfg)
        loops.append(loop_s)
        sims.append(sim_s)
        bares.append(bare_s)
        solves.append(solve_us)
    loops, bares = np.array(loops), np.array(bares)
    ratios = loops / bares
    rtf = np.array(sims) / loops
    solve = np.concatenate(solves)
    print(
        f"arm_tracking, 10 s at 1 ms ({steps} steps), MPC every 20 ms, N = "
        f"{cfg.mpc.horizon}; {args.repeats} repeats\n"
    )
    print(
        f"1. real-time factor      median {np.median(rtf):6.1f}   min {rtf.min():6.1f}"
        f"   (target >= 20)"
    )
    print(
        f"2. MPC solve [us]        median {np.median(solve):6.1f}   p99 "
        f"{np.percentile(solve, 99):6.1f}   ({solve.size} in-loop solves; target median "
        f"<= 100)"
    )
    print(
        f"3. rollout               loop {np.median(loops) * 1e3:6.1f} ms, bare mj_step loop "
        f"{np.median(bares) * 1e3:5.1f} ms, ratio median {np.median(ratios):.2f}x, min "
        f"{ratios.min():.2f}x   (target <= 6x)"
    )
    print(
        f"   per step              loop {np.median(loops) / steps * 1e6:5.1f} us, bare "
        f"{np.median(bares) / steps * 1e6:4.1f} us"
    )
    print("4. parts [us per step, each on its own]")
    for name, us in parts(cfg).items():
        print(f"   {name:<36} {us:6.2f}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
