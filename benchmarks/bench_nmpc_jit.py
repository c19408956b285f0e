"""The nonlinear MPC with its functions compiled (CasADi's JIT) against the interpreted ones.

An experiment for docs/nmpc.md, not an option of the package: CasADi evaluates the NLP's
functions (the Hessian of the Lagrangian through RK4 of the rigid-body dynamics dominates)
in its SX virtual machine; ``jit`` compiles them with the system's C compiler (here gcc
-O1 through CasADi's 'shell' importer), which takes minutes for the two solvers (cold and
warm) of one build. Same file, same run (``arm_tracking`` under scheme 'nmpc' with the ISM,
``--duration`` s), first interpreted then compiled; per solve the wall and CPU time
(``thread_time``) and the build time.

    python benchmarks/bench_nmpc_jit.py [--duration 2.0] [--solver fatrop] [--flags -O1]
"""

from __future__ import annotations

import argparse
import shutil
import time

import numpy as np
from bench_arm import _CpuTimed

import mpcism_mj.control.nmpc as nmpc
from mpcism_mj import config as config_mod
from mpcism_mj.running.build import build
from mpcism_mj.running.loop import simulate


def case(overrides: list[str], jit_flags: str | None) -> tuple[float, np.ndarray, np.ndarray]:
    """(build [s], wall [us], CPU [us]) of one run; ``jit_flags`` None: interpreted."""
    plain = nmpc._solver_options

    def compiled(design, n_gaps, warm):
        options = plain(design, n_gaps, warm)
        if jit_flags is not None:
            options.update(
                {
                    "jit": True,
                    "compiler": "shell",
                    "jit_cleanup": True,
                    "jit_options": {"flags": [jit_flags], "verbose": False},
                }
            )
        return options

    nmpc._solver_options = compiled
    try:
        start = time.perf_counter()
        stack = build(config_mod.load("arm_tracking", overrides))
        built = time.perf_counter() - start
    finally:
        nmpc._solver_options = plain
    mpc, cpu = stack.controller.mpc, []
    mpc._cold = _CpuTimed(mpc._cold, cpu)
    if mpc._warm is not None:
        mpc._warm = _CpuTimed(mpc._warm, cpu)
    result = simulate(stack)
    return built, np.asarray(result.solve_us), np.asarray(cpu)


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("--duration", type=float, default=2.0)
    parser.add_argument("--solver", default="fatrop", choices=("fatrop", "ipopt"))
    parser.add_argument("--flags", default="-O1")
    args = parser.parse_args()
    if shutil.which("gcc") is None:
        print("no gcc on PATH: CasADi's 'shell' JIT needs a C compiler")
        return 1
    overrides = [
        "scheme='nmpc'",
        "inner_loop.kind='none'",
        f"sim.duration={args.duration}",
        "sim.progress=false",
        f"nmpc.solver='{args.solver}'",
    ]
    print(f"arm_tracking, scheme nmpc with the ISM, {args.solver}, {args.duration:g} s\n")
    print(
        f"   {'functions':<22} {'build [s]':>9} {'wall median':>11} {'p99':>8} "
        f"{'CPU median':>10} {'p99':>8}"
    )
    for label, flags in (
        ("interpreted (SX VM)", None),
        (f"compiled (gcc {args.flags})", args.flags),
    ):
        built, wall, cpu = case(overrides, flags)
        print(
            f"   {label:<22} {built:9.1f} {np.median(wall):9.0f}us {np.percentile(wall, 99):8.0f}"
            f" {np.median(cpu):8.0f}us {np.percentile(cpu, 99):8.0f}"
        )
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
