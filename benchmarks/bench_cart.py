"""Speed of the cart testbed, as ratios measured side by side in one run.

1. The cart FHOCP (N = 3), solved in the loop: median and p99 solve time per CasADi QP
   backend, from closed-loop runs (every MPC instant of several seeds), and the same
   states re-solved back to back (warm caches) for a larger sample.
2. do-mpc's ``make_step`` on the identical problem (same A_d, B_d, Q, R, P, tightened
   bounds, terminal polytope; first move checked equal to 1e-4) and the speed ratio.
3. A 10 s rollout of the full stack against a bare loop of the same number of ``mj_step``
   calls on the same model, interleaved, as a ratio.

The in-loop times are the ones that matter for a run: between two solves the loop runs
T / dt = 400 physics steps, which evicts the solver's data from the CPU caches, so they are
several times the back-to-back times.

Run:  python benchmarks/bench_cart.py            (needs the bench extra for do-mpc:
      python -m pip install '.[bench]')
Targets (SPEC 6): median solve <= 50 us, >= 30x faster than do-mpc, rollout <= 3x bare.
"""

from __future__ import annotations

import argparse
import contextlib
import os
import sys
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


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--seeds", type=int, default=10, help="closed-loop runs per backend")
    parser.add_argument("--repeats", type=int, default=20, help="back-to-back passes / rollouts")
    args = parser.parse_args()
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
    return 0


if __name__ == "__main__":
    sys.exit(main())
