"""Speed of the manipulator stacks: 10 s runs against a bare mj_step loop, two arms.

The runs: ``arm_tracking`` (models/planar_arm.xml, 2 joints) and ``panda_tracking``
(models/panda.xml, the 7-joint Franka Panda, its servos turned into torque motors), each at
1 ms physics (10,001 samples), inverse dynamics and the continuous ISM every step, MPC at
50 Hz with horizon 10 (501 in-loop solves). Measured in one process, the two arms and their
bare loops interleaved within each repeat, so that the ratios of one run compare:

1. real-time factor of the loop (simulated s / wall s of ``simulate``'s loop);
2. the MPC's in-loop solve times (median, p99 over every solve of every repeat);
3. the rollout against a bare loop of the same number of ``mj_step`` calls on the same
   model (the plant's: friction, damping and payload included), as a ratio;
4. where a step's time goes: the per-step cost of the parts, each timed on its own.

Targets: the planar arm (issue 9) real-time factor >= 20, MPC median <= 100 us, rollout
<= 6x the bare loop; the 7-joint arm (issue 15) >= 10, <= 300 us, <= 8x.

    python benchmarks/bench_arm.py [--repeats 5]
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
# file -> (real-time factor >=, MPC median [us] <=, rollout / bare loop <=)
TARGETS = {"arm_tracking": (20.0, 100.0, 6.0), "panda_tracking": (10.0, 300.0, 8.0)}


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
    m = stack.plant.nu
    v = np.linspace(1.0, -2.0, m)
    out = {}
    law = ctrl.law
    start = time.perf_counter()
    for _ in range(steps):
        law.command(x, v)
    out["inverse dynamics (Pinocchio RNEA)"] = (time.perf_counter() - start) / steps * 1e6
    ism = ctrl.inner.ism
    ism.reset(x)
    u_mpc = np.zeros(m)
    start = time.perf_counter()
    for _ in range(steps):
        ism.update(x, u_mpc)
    out[f"continuous ISM update (m = {m})"] = (time.perf_counter() - start) / steps * 1e6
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
    parser.add_argument("--repeats", type=int, default=5)
    args = parser.parse_args()
    configs = {name: config_mod.load(name, OVERRIDES) for name in TARGETS}
    for cfg in configs.values():
        once(cfg)  # warm-up: imports, CasADi's first build
    runs = {name: {"loop": [], "sim": [], "bare": [], "solve": []} for name in configs}
    steps = {}
    for _ in range(args.repeats):
        for name, cfg in configs.items():  # interleaved: the same machine state for both
            loop_s, sim_s, bare_s, solve_us, steps[name] = once(cfg)
            for key, value in zip(
                ("loop", "sim", "bare", "solve"), (loop_s, sim_s, bare_s, solve_us), strict=True
            ):
                runs[name][key].append(value)
    summary = {}
    for name, cfg in configs.items():
        r = runs[name]
        loops, bares = np.array(r["loop"]), np.array(r["bare"])
        ratios, rtf = loops / bares, np.array(r["sim"]) / loops
        solve = np.concatenate(r["solve"])
        rtf_t, solve_t, ratio_t = TARGETS[name]
        n = steps[name]
        summary[name] = (np.median(rtf), np.median(solve), np.median(ratios))
        print(
            f"{name}, 10 s at 1 ms ({n} steps), MPC every 20 ms, N = {cfg.mpc.horizon}, "
            f"{configs[name].plant.model}; {args.repeats} repeats\n"
        )
        print(
            f"1. real-time factor      median {np.median(rtf):6.1f}   min {rtf.min():6.1f}"
            f"   (target >= {rtf_t:g})"
        )
        print(
            f"2. MPC solve [us]        median {np.median(solve):6.1f}   p99 "
            f"{np.percentile(solve, 99):6.1f}   ({solve.size} in-loop solves; target median "
            f"<= {solve_t:g})"
        )
        print(
            f"3. rollout               loop {np.median(loops) * 1e3:6.1f} ms, bare mj_step loop "
            f"{np.median(bares) * 1e3:5.1f} ms, ratio median {np.median(ratios):.2f}x, min "
            f"{ratios.min():.2f}x   (target <= {ratio_t:g}x)"
        )
        print(
            f"   per step              loop {np.median(loops) / n * 1e6:5.1f} us, bare "
            f"{np.median(bares) / n * 1e6:4.1f} us"
        )
        print("4. parts [us per step, each on its own]")
        for part, us in parts(cfg).items():
            print(f"   {part:<40} {us:7.2f}")
        print()
    names = list(configs)
    print("Side by side (medians of this run)")
    print(f"   {'':<26}" + "".join(f"{name:>18}" for name in names) + "   targets")
    rows = [("real-time factor", 0, ">="), ("MPC solve median [us]", 1, "<=")]
    rows.append(("rollout / bare mj_step", 2, "<="))
    for label, k, sign in rows:
        values = "".join(f"{summary[name][k]:18.2f}" for name in names)
        targets = ", ".join(f"{sign} {TARGETS[name][k]:g}" for name in names)
        print(f"   {label:<26}{values}   {targets}")
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
