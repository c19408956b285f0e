"""The multirate loop: read the plant, step the controller, saturate, record, step physics.

Boring on purpose. All rates were checked when the stack was built; here only step counts
are compared. A non-finite state stops the run and is reported, never hidden.
"""

from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
from tqdm import tqdm

from mpcism_mj.stack import Stack

TRACE_FIELDS = ("t", "x", "x_nom", "u", "u_mpc", "u_ism", "sigma", "update", "w_m")


@dataclass
class Result:
    """What a run produced: the per-sample trace and the run's counters.

    ``trace`` arrays have one row per physics sample i = 0..n_steps (t = 0..duration).
    """

    trace: dict[str, np.ndarray]
    n_up: int
    n_mpc_solves: int
    mpc_fallbacks: int
    fallback_reasons: dict[str, int]
    solve_us: np.ndarray
    wall_s: float
    sim_s: float
    status: str = "ok"  # or "diverged: ..."
    samples: int = 0  # rows actually simulated (< n_steps + 1 only when diverged)
    info: dict = field(default_factory=dict)


def _allocate(n_rows: int, n: int) -> dict[str, np.ndarray]:
    shapes = {"x": (n_rows, n), "x_nom": (n_rows, n)}
    trace = {name: np.zeros(shapes.get(name, (n_rows,))) for name in TRACE_FIELDS}
    trace["update"] = np.zeros(n_rows, dtype=np.int8)
    return trace


def simulate(stack: Stack, progress: bool = False) -> Result:
    """Run the stack from x0 over sim.duration; return the trace and counters."""
    plant, ctrl, sched = stack.plant, stack.controller, stack.schedule
    n_steps = sched.n_steps
    trace = _allocate(n_steps + 1, plant.n)
    trace["t"][:] = np.arange(n_steps + 1) * sched.dt
    tx, txn, tu, tum, tui, ts, tup, tw = (
        trace[k] for k in ("x", "x_nom", "u", "u_mpc", "u_ism", "sigma", "update", "w_m")
    )
    plant.reset(stack.x0)
    ctrl.reset(stack.x0)
    x = np.zeros(plant.n)
    u = np.zeros(plant.nu)
    u_max = stack.u_max
    status = "ok"
    samples = n_steps + 1
    bar = tqdm(total=n_steps, unit="step", delay=1.0, disable=not progress, leave=False)
    chunk = max(1, n_steps // 100)
    start = time.perf_counter()
    for i in range(n_steps + 1):
        plant.read(x)
        if not np.isfinite(x).all():
            status = f"diverged: non-finite state at t = {i * sched.dt:.4f} s"
            samples = i
            break
        ctrl.step(i, x)
        total = ctrl.u_mpc + ctrl.u_ism
        u[0] = u_max if total > u_max else (-u_max if total < -u_max else total)
        tx[i] = x
        txn[i] = ctrl.x_nom
        tu[i] = u[0]
        tum[i] = ctrl.u_mpc
        tui[i] = ctrl.u_ism
        ts[i] = ctrl.sigma
        tup[i] = ctrl.update
        if i < n_steps:
            plant.step(u)
            tw[i] = plant.w_m[0]
            if i % chunk == 0:
                bar.update(chunk)
    wall = time.perf_counter() - start
    bar.close()
    if samples <= n_steps:
        trace = {k: v[:samples] for k, v in trace.items()}
    sup = ctrl.supervisor
    return Result(
        trace=trace,
        n_up=ctrl.n_up,
        n_mpc_solves=sup.n_solves,
        mpc_fallbacks=sup.fallbacks,
        fallback_reasons=dict(sup.fallback_reasons),
        solve_us=np.array(sup.solve_us),
        wall_s=wall,
        sim_s=max(samples - 1, 0) * sched.dt,
        status=status,
        samples=samples,
    )
