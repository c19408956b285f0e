"""Speed of the cart testbed, as ratios measured side by side in one run.

1. The cart FHOCP (N = 3), solved in the loop: median and p99 solve time per CasADi QP
   backend, from closed-loop runs (every MPC instant of several seeds), and the same
   states re-solved back to back (warm caches) for a larger sample.
2. do-mpc's ``make_step`` on the identical problem (same A_d, B_d, Q, R, P, tightened
   bounds, terminal polytope; first move checked equal to 1e-4) and the speed ratio.
3. A 10 s rollout of the full stack against a bare loop of the same number of ``mj_step``
   calls on the same model, interleaved, as a ratio.
4. The same ratio for every cart controller file (``cart_event_triggered`` with the trigger
   on and off; ``cart_tube_mpc``, the tube MPC baseline), all cases interleaved within each
   repeat (in a rotating order), each rollout followed by its bare loop: the median and the
   minimum of the per-repeat ratios.
5. The same for the multi-input plant (``models/two_carts.xml``, 2 inputs, 4 states), in the
   same interleaved repeats as 4; reported, no target.
6. The whole process of ``mpcism-mj run cart_ism_mpc --quiet --out <tmp>``: the CLI's wall
   time as a subprocess, and, from a helper subprocess doing the same steps
   (``benchmarks/_process_split.py``), its split into interpreter start-up, import, build,
   loop, write and exit, with the ``scipy.linalg.expm`` calls counted and timed per phase.
   The two subprocesses alternate within each repeat; medians over the repeats.

The in-loop times are the ones that matter for a run: between two solves the loop runs
T / dt = 400 physics steps, which evicts the solver's data from the CPU caches, so they are
several times the back-to-back times.

Run:  python benchmarks/bench_cart.py            (needs the bench extra for do-mpc:
      python -m pip install '.[bench]'); a few minutes
      python benchmarks/bench_cart.py --quick    (fewer seeds and repeats: a smoke run)
Targets (README, Speed): median solve <= 50 us, >= 30x faster than do-mpc, rollout <= 3x bare
(every cart controller file).
"""

from __future__ import annotations

import argparse
import contextlib
import json
import os
import shutil
import subprocess
import sys
import tempfile
import time
import warnings
from pathlib import Path

import mujoco
import numpy as np

from mpcism_mj import config as config_mod
from mpcism_mj.control.mpc import LinearMPC
from mpcism_mj.running.build import build
from mpcism_mj.running.loop import simulate

BACKENDS = ("daqp", "qrqp", "qpoases", "osqp", "proxqp", "highs")
X0 = np.array([-2.2, 1.7])
# (controller file, overrides): every cart file (section 4, target) and the multi-input
# plant's (section 5, reported).
CART_CASES = (
    ("cart_ism_mpc", ()),
    ("cart_multirate", ()),
    ("cart_multirate_friction", ()),
    ("cart_event_triggered", ()),
    ("cart_event_triggered", ("trigger.enabled=false",)),
    ("cart_tube_mpc", ()),  # the tube MPC baseline without ISM (<= 3x, docs/tube.md)
)
MULTI_INPUT_CASES = (
    ("two_carts_ism_mpc", ()),
    ("two_carts_multirate", ()),
    ("two_carts_event_triggered", ()),
    ("two_carts_ism_mpc", ("scheme='tube_mpc'",)),
)
ROLLOUT_TARGET = 3.0  # README, Speed: loop <= 3x the bare mj_step loop
PROCESS_CONFIG = "cart_ism_mpc"
HELPER = Path(__file__).with_name("_process_split.py")
# defaults: (seeds, repeats, rollout repeats, process repeats), full run and --quick
DEFAULTS = {False: (10, 20, 21, 7), True: (2, 3, 3, 2)}


@contextlib.contextmanager
def _quiet_stdout():
    """Silence C-level stdout (qpOASES prints its licence banner when it starts)."""
    sys.stdout.flush()
    saved = os.dup(1)
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), 1)
        try:
            yield
        finally:
            os.dup2(saved, 1)
            os.close(saved)


def _stats(values_us: np.ndarray) -> tuple[float, float]:
    return float(np.median(values_us)), float(np.percentile(values_us, 99))


def closed_loop_states(seeds: int) -> tuple[list[np.ndarray], dict[str, np.ndarray]]:
    """MPC states of the paper run over ``seeds`` seeds, and in-loop solve times per backend.

    Backends are interleaved seed by seed, so a slow spell of the machine hits them all.
    """
    states: list[np.ndarray] = []
    in_loop: dict[str, list[float]] = {b: [] for b in BACKENDS}
    for seed in range(seeds):
        for backend in BACKENDS:
            overrides = [f"sim.seed={seed}", f"mpc.solver='{backend}'"]
            result = simulate(build(config_mod.load("cart_ism_mpc", overrides)))
            in_loop[backend].extend(result.solve_us.tolist())
            if backend == BACKENDS[0]:
                tr = result.trace
                states.extend(tr["x"][tr["update"] > 0])
    return states, {b: np.array(v) for b, v in in_loop.items()}


def back_to_back(design, backend: str, states: list[np.ndarray], repeats: int) -> np.ndarray:
    mpc = LinearMPC(design, backend)
    times = []
    for _ in range(repeats):
        for x in states:
            times.append(mpc.solve(x).solve_us)
    return np.array(times)


def do_mpc_times(design, repeats: int) -> tuple[np.ndarray, float] | None:
    sys.path.insert(0, str(Path(__file__).parent))
    try:
        from do_mpc_reference import build_do_mpc
    except ImportError as exc:
        print(f"do-mpc: not installed ({exc}); python -m pip install '.[bench]'")
        return None
    N = design.horizon
    reference = build_do_mpc(
        design.A_d, design.B_d, design.Q, design.R, design.P, N, design.u_bounds[0, 1],
        [design.x_box(k)[1] for k in range(1, N + 1)], design.terminal_H, design.terminal_h,
        design.period,
    )  # fmt: skip
    first = float(np.asarray(reference.make_step(X0.reshape(-1, 1))).ravel()[0])
    for _ in range(10):
        reference.make_step(X0.reshape(-1, 1))
    times = []
    for _ in range(repeats):
        start = time.perf_counter()
        reference.make_step(X0.reshape(-1, 1))
        times.append((time.perf_counter() - start) * 1e6)
    return np.array(times), first


def rollout_ratio(repeats: int) -> tuple[float, float, float]:
    """Median wall time of the simulation loop vs a bare mj_step loop, interleaved."""
    stack_cfg = config_mod.load("cart_ism_mpc")
    loops, bares = [], []
    for _ in range(repeats):
        stack = build(stack_cfg)
        loops.append(simulate(stack).wall_s)
        m, d = stack.plant.model, stack.plant.data
        mujoco.mj_resetData(m, d)
        n = stack.schedule.n_steps
        start = time.perf_counter()
        for _ in range(n):
            mujoco.mj_step(m, d)
        bares.append(time.perf_counter() - start)
    loop_s, bare_s = float(np.median(loops)), float(np.median(bares))
    return loop_s, bare_s, loop_s / bare_s


def rollout_ratios(cases, repeats: int) -> list[dict]:
    """Per case: loop and bare mj_step medians [s], median and min of the per-repeat ratios.

    Every repeat builds each case afresh, runs its loop, then a bare loop of the same number
    of ``mj_step`` calls on the same model; the cases are interleaved within each repeat and
    the order rotates from one repeat to the next, so a slow spell of the machine hits them
    all and no case always follows the same one.
    """
    configs = [config_mod.load(name, list(overrides)) for name, overrides in cases]
    loops: list[list[float]] = [[] for _ in cases]
    bares: list[list[float]] = [[] for _ in cases]
    info: list[dict] = [{} for _ in cases]
    for r in range(repeats):
        for j in range(len(cases)):
            k = (j + r) % len(cases)
            stack = build(configs[k])
            result = simulate(stack)
            m, d = stack.plant.model, stack.plant.data
            mujoco.mj_resetData(m, d)
            n = stack.schedule.n_steps
            start = time.perf_counter()
            for _ in range(n):
                mujoco.mj_step(m, d)
            bares[k].append(time.perf_counter() - start)
            loops[k].append(result.wall_s)
            info[k] = {"steps": n, "n": stack.plant.n, "m": stack.plant.nu,
                       "status": result.status, "solves": len(result.solve_us)}  # fmt: skip
    rows = []
    for (name, overrides), lp, bp, extra in zip(cases, loops, bares, info, strict=True):
        ratios = np.array(lp) / np.array(bp)
        rows.append({
            "label": " ".join([name, *overrides]), "loop_s": float(np.median(lp)),
            "bare_s": float(np.median(bp)), "ratio": float(np.median(ratios)),
            "ratio_min": float(np.min(ratios)), **extra,
        })  # fmt: skip
    return rows


def print_rollouts(rows: list[dict], target: float | None) -> None:
    head = f"   {'controller file':<44} {'steps':>6} {'solves':>6} {'loop [ms]':>10}"
    head += f" {'bare [ms]':>10} {'ratio':>7} {'min':>7}"
    print(head + ("   target" if target is not None else ""))
    for row in rows:
        line = (f"   {row['label']:<44} {row['steps']:>6} {row['solves']:>6} "
                f"{row['loop_s'] * 1e3:>10.1f} {row['bare_s'] * 1e3:>10.1f} "
                f"{row['ratio']:>6.2f}x {row['ratio_min']:>6.2f}x")  # fmt: skip
        if target is not None:
            verdict = "PASS" if row["ratio"] <= target else "ABOVE"
            line += f"   <= {target:g}x {verdict}"
        if row["status"] != "ok":
            line += f"   (run {row['status']})"
        print(line)


def _run_cli(out: Path) -> float:
    """Wall time [s] of the real command ``mpcism-mj run PROCESS_CONFIG --quiet --out out``."""
    cmd = [sys.executable, "-m", "mpcism_mj", "run", PROCESS_CONFIG, "--quiet", "--out", str(out)]
    start = time.perf_counter()
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    wall = time.perf_counter() - start
    if done.returncode != 0:
        raise RuntimeError(f"{' '.join(cmd[2:])} exited {done.returncode}: {done.stderr.strip()}")
    return wall


def _run_helper(out: Path) -> dict:
    """The helper's JSON, plus its wall time and start-up / exit as seen from here [s]."""
    cmd = [sys.executable, str(HELPER), PROCESS_CONFIG, "--out", str(out)]
    launched = time.monotonic()
    done = subprocess.run(cmd, capture_output=True, text=True, check=False)
    finished = time.monotonic()
    if done.returncode != 0:
        raise RuntimeError(f"{HELPER.name} exited {done.returncode}: {done.stderr.strip()}")
    data = json.loads(done.stdout.strip().splitlines()[-1])
    data["total_s"] = finished - launched
    # time.monotonic() is one system-wide clock, so the two processes' stamps compare.
    data["startup_s"] = data["start"] - launched
    data["exit_s"] = finished - data["end"]
    return data


def process_split(repeats: int) -> tuple[np.ndarray, list[dict]]:
    """CLI wall times [s] and the helper's splits, the two alternating within each repeat."""
    tmp = Path(tempfile.mkdtemp(prefix="bench_cart_"))
    cli_s, splits = [], []
    try:
        for r in range(repeats):
            if r % 2:
                splits.append(_run_helper(tmp / f"helper{r}"))
                cli_s.append(_run_cli(tmp / f"cli{r}"))
            else:
                cli_s.append(_run_cli(tmp / f"cli{r}"))
                splits.append(_run_helper(tmp / f"helper{r}"))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)
    return np.array(cli_s), splits


def print_process_split(cli_s: np.ndarray, splits: list[dict]) -> None:
    def med(key: str) -> float:
        return float(np.median([s[key] for s in splits]))

    def expm(phase: str, key: str) -> float:
        return float(np.median([s["expm"][phase][key] for s in splits]))

    total = med("total_s")
    cli_ms = cli_s * 1e3
    print(f"   CLI command (python -m mpcism_mj run ...): wall {np.median(cli_ms):.0f} ms "
          f"(min {np.min(cli_ms):.0f}, max {np.max(cli_ms):.0f})")  # fmt: skip
    print(f"   the same steps timed inside one process ({HELPER.name}), wall "
          f"{total * 1e3:.0f} ms:")  # fmt: skip
    phases = (
        ("interpreter start", "startup_s", "launch to the helper's first line"),
        ("import", "import_s", "import mpcism_mj.cli"),
        ("build", "build_s", f"config.load + build ({med('limits_s') * 1e3:.1f} ms of it "
                             f"entering/leaving threadpool_limits(1))"),
        ("loop", "loop_s", f"simulate (its own wall_s {med('loop_wall_s') * 1e3:.0f} ms)"),
        ("write", "write_s", "metrics.compute + results.write (npz, json, figures)"),
        ("exit", "exit_s", "expm probe, JSON, interpreter shut-down"),
    )  # fmt: skip
    for label, key, what in phases:
        value = med(key)
        print(f"     {label:<18} {value * 1e3:>7.1f} ms {100 * value / total:>5.1f} %   {what}")
    calls = {p: expm(p, "calls") for p in ("build", "loop", "write")}
    spent = {p: expm(p, "s") for p in ("build", "loop", "write")}
    all_s = sum(spent.values())
    per_call = all_s / max(sum(calls.values()), 1) * 1e6
    verdict = "no longer a cost" if all_s <= 0.01 * total else "STILL A COST"
    where = ", ".join(f"{calls[p]:.0f} in {p} ({spent[p] * 1e3:.1f} ms)" for p in calls)
    print(f"   scipy.linalg.expm calls (median per process): {where}")
    print(f"   {per_call:.1f} us per call, {100 * all_s / total:.2f} % of the process: {verdict}")
    probes = [s["probe"] for s in splits if s["probe"]]
    if probes:
        shape = "x".join(str(v) for v in probes[0]["shape"])
        default = np.median([p["default_threads"] for p in probes])
        one = np.median([p["one_thread"] for p in probes])
        print(f"   the build's first expm matrix ({shape}) again after the run: {default:.1f} us "
              f"per call with the default BLAS threads, {one:.1f} us under "
              f"threadpool_limits(1)")  # fmt: skip
    print(f"   before: about 4 s for a 0.13 s loop, 1.6 s of it in 202 expm calls; now "
          f"{np.median(cli_s):.2f} s for a {med('loop_wall_s'):.2f} s loop")  # fmt: skip


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, help="closed-loop runs per backend (10; quick 2)")
    parser.add_argument("--repeats", type=int,
                        help="back-to-back passes / section 3 rollouts (20; quick 3)")  # fmt: skip
    parser.add_argument("--rollout-repeats", type=int,
                        help="rollouts per file, sections 4-5 (21; quick 3)")  # fmt: skip
    parser.add_argument("--process-repeats", type=int,
                        help="whole-process runs, section 6 (7; quick 2)")  # fmt: skip
    parser.add_argument("--quick", action="store_true",
                        help="fewer seeds and repeats: a smoke run in under a minute")  # fmt: skip
    args = parser.parse_args()
    defaults = DEFAULTS[args.quick]
    for key, value in zip(("seeds", "repeats", "rollout_repeats", "process_repeats"), defaults,
                          strict=True):  # fmt: skip
        if getattr(args, key) is None:
            setattr(args, key, value)
    warnings.simplefilter("ignore", RuntimeWarning)

    stack = build(config_mod.load("cart_ism_mpc"))
    design = stack.design
    ours = LinearMPC(design, "daqp").solve(X0).plan[0, 0]
    print(f"cart FHOCP: N = {design.horizon}, {design.terminal_H.shape[0]} terminal rows, "
          f"first move at x0 = {ours:.6f} N")  # fmt: skip

    with _quiet_stdout():
        states, in_loop = closed_loop_states(args.seeds)
        back = {b: back_to_back(design, b, states, args.repeats) for b in BACKENDS}
    print(f"\n1. MPC solve time [us] ({len(in_loop['daqp'])} in-loop solves per backend, "
          f"{len(states) * args.repeats} back to back)")  # fmt: skip
    header = f"{'in-loop median':>15} {'p99':>8} {'back-to-back median':>21} {'p99':>8}"
    print(f"   {'backend':<9} {header}")
    medians = {}
    for backend in BACKENDS:
        med, p99 = _stats(in_loop[backend])
        bmed, bp99 = _stats(back[backend])
        medians[backend] = med
        print(f"   {backend:<9} {med:>15.1f} {p99:>8.1f} {bmed:>21.1f} {bp99:>8.1f}")
    fastest = min(medians, key=medians.get)
    print(f"   fastest in the loop: {fastest}")

    reference = do_mpc_times(design, repeats=max(50, 5 * args.repeats))
    if reference is not None:
        times, first = reference
        med, p99 = _stats(times)
        same = abs(first - ours) <= 1e-4
        verdict = "same to 1e-4" if same else "DIFFERENT"
        print(f"\n2. do-mpc make_step: median {med:.0f} us, p99 {p99:.0f} us; first move "
              f"{first:.6f} vs ours {ours:.6f} ({verdict})")  # fmt: skip
        default = stack.config.mpc.solver
        print(f"   ratio do-mpc / {default} (the default backend, in-loop median): "
              f"{med / medians[default]:.1f}x")  # fmt: skip

    loop_s, bare_s, ratio = rollout_ratio(args.repeats)
    print(f"\n3. 10 s rollout ({stack.schedule.n_steps} steps): loop {loop_s * 1e3:.1f} ms, bare "
          f"mj_step loop {bare_s * 1e3:.1f} ms, ratio {ratio:.2f}x")  # fmt: skip

    rows = rollout_ratios(CART_CASES + MULTI_INPUT_CASES, args.rollout_repeats)
    cart_rows, multi_rows = rows[: len(CART_CASES)], rows[len(CART_CASES) :]
    print(f"\n4. 10 s rollout of every cart controller file vs a bare mj_step loop "
          f"({args.rollout_repeats} repeats, the files of 4. and 5. interleaved; median "
          f"and min of the per-repeat ratios)")  # fmt: skip
    print_rollouts(cart_rows, ROLLOUT_TARGET)
    above = [row["label"] for row in cart_rows if row["ratio"] > ROLLOUT_TARGET]
    print(f"   above {ROLLOUT_TARGET:g}x: {', '.join(above) if above else 'none'}")

    shape = multi_rows[0]
    print(f"\n5. The same for the multi-input plant (models/two_carts.xml, {shape['m']} inputs, "
          f"{shape['n']} states; no target)")  # fmt: skip
    print_rollouts(multi_rows, None)

    print(f"\n6. Whole process: mpcism-mj run {PROCESS_CONFIG} --quiet --out <tmp> "
          f"({args.process_repeats} repeats, CLI and helper alternating; medians)")  # fmt: skip
    print_process_split(*process_split(args.process_repeats))
    return 0


if __name__ == "__main__":
    sys.exit(main())
