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

5. the nonlinear MPC (issue 17, docs/nmpc.md) beside the linear one, the same 10 s run of
   the same file, every case once per repeat in turn (interleaved): the linear ID + MPC/ISM,
   the NMPC without and with the ISM, on fatrop and on IPOPT. Per in-loop solve: the wall
   time (what ``mpc_solve_us`` reports) and the solver call's CPU time (``thread_time``: on
   a machine shared with other jobs the wall time also counts the time the process waited),
   the iterations, the run's real-time factor and its tracking RMS; the ratio of each median
   to the linear MPC's; then every MPC instant of each run solved again, in order, from the
   loop's warm start, the fastest of ``--replays`` tries per instant (what a solve costs with
   the CPU to itself). issue 17: "the nonlinear MPC's solve time reported beside the linear
   one's", the measured half of the 2013 "at lower cost" claim.

    python benchmarks/bench_arm.py [--repeats 5] [--nmpc-repeats 2] [--replays 3] [--no-nmpc]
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
NMPC = ["scheme='nmpc'", "inner_loop.kind='none'"]
NMPC_CASES = (
    ("ID + MPC/ISM (linear, DAQP)", []),
    ("NMPC, no ISM (fatrop)", [*NMPC, "ism.enabled=false", "nmpc.solver='fatrop'"]),
    ("NMPC/ISM (fatrop)", [*NMPC, "nmpc.solver='fatrop'"]),
    ("NMPC, no ISM (IPOPT)", [*NMPC, "ism.enabled=false", "nmpc.solver='ipopt'"]),
    ("NMPC/ISM (IPOPT)", [*NMPC, "nmpc.solver='ipopt'"]),
)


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


class _CpuTimed:
    """A solver call with its CPU time (``time.thread_time``) recorded in ``spent`` [us]."""

    def __init__(self, call, spent: list[float]) -> None:
        self.call, self.spent = call, spent

    def __call__(self, *args, **kwargs):
        start = time.thread_time()
        out = self.call(*args, **kwargs)
        self.spent.append((time.thread_time() - start) * 1e6)
        return out

    def stats(self):
        return self.call.stats()


def _timed_stack(overrides: list[str]):
    """A fresh stack of ``arm_tracking`` whose MPC solver calls record their CPU time."""
    from mpcism_mj.control.nmpc import NonlinearMPC

    stack = build(config_mod.load("arm_tracking", [*OVERRIDES, *overrides]))
    mpc, cpu = stack.controller.supervisor.mpc, []
    if isinstance(mpc, NonlinearMPC):
        mpc._cold = _CpuTimed(mpc._cold, cpu)
        if mpc._warm is not None:
            mpc._warm = _CpuTimed(mpc._warm, cpu)
    else:
        mpc._evaluate = _CpuTimed(mpc._evaluate, cpu)
        if mpc._fixed is not None:  # the periodic MPC's solves go through its fixed-T function
            buffer, evaluate = mpc._fixed
            mpc._fixed = (buffer, _CpuTimed(evaluate, cpu))
    return stack, cpu


def replay(stack, result, cpu: list[float], repeats: int) -> tuple[np.ndarray, np.ndarray]:
    """Each MPC instant of the run solved again, in order, ``repeats`` times from the same
    solver state (the warm start the loop had): the fastest wall and CPU time of each [us]
    (``cpu``: the stack's record of its solver calls' CPU times). The minimum of a few tries
    leaves out what other processes cost a solve, as far as a solve can escape them."""
    from mpcism_mj.control.nmpc import NonlinearMPC

    ctrl = stack.controller
    scheme = getattr(ctrl, "inner", ctrl)
    mpc = scheme.supervisor.mpc
    nonlinear = isinstance(mpc, NonlinearMPC)
    every, dt = stack.schedule.mpc_every, stack.schedule.dt
    if nonlinear:
        mpc.reset_warm_start()
    else:
        mpc._warm[:] = 0.0
    best, best_cpu = [], []
    for k, x_k in enumerate(result.trace["x"][::every]):
        t0 = k * every * dt
        if nonlinear:
            mpc.set_reference(*scheme.reference_window(t0))
            saved = (mpc._guess, mpc._lam_x, mpc._lam_g)
        else:
            mpc.set_reference(*reference_window(scheme.parts, mpc, t0, mpc.design.period))
            saved = mpc._warm.copy()
        times, cpus = [], []
        for _ in range(repeats):
            if nonlinear:
                mpc._guess, mpc._lam_x, mpc._lam_g = saved
            else:
                mpc._warm[:] = saved
            times.append(mpc.solve(x_k).solve_us)
            cpus.append(cpu[-1])
        best.append(min(times))
        best_cpu.append(min(cpus))
    return np.asarray(best), np.asarray(best_cpu)


def nmpc_section(repeats: int, replays: int) -> None:
    """Section 5 of the module docstring."""
    runs = {
        label: {
            "wall": [],
            "cpu": [],
            "iterations": [],
            "rtf": [],
            "rms": [],
            "best": [],
            "best_cpu": [],
        }
        for label, _ in NMPC_CASES
    }
    for _ in range(repeats):
        for label, overrides in NMPC_CASES:
            stack, cpu = _timed_stack(overrides)
            result = simulate(stack)
            row = runs[label]
            row["wall"].extend(result.solve_us)
            row["cpu"].extend(cpu)
            row["iterations"].extend(getattr(stack.controller.supervisor.mpc, "iterations", []))
            row["rtf"].append(result.sim_s / result.wall_s)
            tr = result.trace
            error = tr["x"][1:, :2] - tr["x_ref"][1:, :2]
            row["rms"].append(np.sqrt(np.mean(error**2, axis=0)) * 1e3)
            if replays:
                best, best_cpu = replay(stack, result, cpu, replays)
                row["best"].extend(best)
                row["best_cpu"].extend(best_cpu)
    print(
        f"\n5. nonlinear MPC beside the linear one: arm_tracking, 10 s, N = 10 at 50 Hz; "
        f"{repeats} repeats, interleaved\n"
    )
    head = (
        f"   {'case':<28} {'solves':>6} {'wall median':>11} {'p99':>8} {'CPU median':>10} "
        f"{'p99':>8} {'iters':>5} {'RTF':>6} {'x linear (wall, CPU)':>21}  tracking RMS [mrad]"
    )
    print(head)
    base = runs[NMPC_CASES[0][0]]
    base_wall, base_cpu = np.median(base["wall"]), np.median(base["cpu"])
    for label, _ in NMPC_CASES:
        row = runs[label]
        wall, cpu = np.asarray(row["wall"]), np.asarray(row["cpu"])
        its = f"{np.median(row['iterations']):5.0f}" if row["iterations"] else "    -"
        rms = np.median(row["rms"], axis=0)
        print(
            f"   {label:<28} {wall.size:6d} {np.median(wall):9.0f}us {np.percentile(wall, 99):7.0f}"
            f" {np.median(cpu):8.0f}us {np.percentile(cpu, 99):8.0f} {its} "
            f"{np.median(row['rtf']):6.2f} {np.median(wall) / base_wall:9.0f}x "
            f"{np.median(cpu) / base_cpu:9.0f}x  {rms[0]:.2f} / {rms[1]:.2f}"
        )
    if replays:
        print(
            f"\n   the run's MPC instants solved again, in order from the loop's warm start, "
            f"the fastest of {replays} per instant [us]:"
        )
        base_best, base_best_cpu = np.median(base["best"]), np.median(base["best_cpu"])
        for label, _ in NMPC_CASES:
            best, best_cpu = np.asarray(runs[label]["best"]), np.asarray(runs[label]["best_cpu"])
            print(
                f"   {label:<28} wall median {np.median(best):8.0f} p99 "
                f"{np.percentile(best, 99):8.0f}  CPU median {np.median(best_cpu):8.0f} p99 "
                f"{np.percentile(best_cpu, 99):8.0f}  x linear {np.median(best) / base_best:5.0f}"
                f" (wall), {np.median(best_cpu) / base_best_cpu:5.0f} (CPU)"
            )


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--nmpc-repeats", type=int, default=2)
    parser.add_argument("--no-nmpc", action="store_true", help="skip section 5")
    parser.add_argument("--replays", type=int, default=3, help="section 5's re-solves (0: none)")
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
    if not args.no_nmpc:
        nmpc_section(args.nmpc_repeats, args.replays)
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
