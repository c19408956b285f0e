"""The multirate loop: read the plant, step the controller, saturate, record, step physics.

Boring on purpose. All rates were checked when the stack was built; here only step counts
are compared. MuJoCo resets itself on a non-finite or exploding state and raises a warning
flag; the loop looks at the acceleration flag every step (and at all of them once per MPC
period) and stops the run before the reset state enters the trace: reported, never hidden.
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import mujoco
import numpy as np
from tqdm import tqdm

from mpcism_mj.plant import BAD_QACC
from mpcism_mj.stack import Stack

TRACE_FIELDS = ("t", "x", "x_nom", "u", "u_mpc", "u_ism", "sigma", "update", "w_m")


@dataclass
class Result:
    """What a run produced: the per-sample trace and the controller's counters.

    ``trace`` arrays have one row per physics sample i = 0..n_steps (t = 0..duration).
    """

    trace: dict[str, np.ndarray]
    counters: dict
    solve_us: np.ndarray  # successful MPC solve times [us]
    wall_s: float  # simulation loop only
    sim_s: float
    status: str = "ok"  # or "diverged: ..."
    samples: int = 0  # rows actually simulated (< n_steps + 1 only when diverged)


def allocate_trace(n_rows: int, n: int) -> dict[str, np.ndarray]:
    """Zeroed per-sample arrays for the standard trace fields."""
    shapes = {"x": (n_rows, n), "x_nom": (n_rows, n)}
    trace = {name: np.zeros(shapes.get(name, (n_rows,))) for name in TRACE_FIELDS}
    trace["update"] = np.zeros(n_rows, dtype=np.int8)
    return trace


def simulate(stack: Stack, progress: bool = False) -> Result:
    """Run the stack from x0 over sim.duration; return the trace and counters.

    A stack runs once (its controller, network and solvers carry the run's state): build a
    new one for the next run.
    """
    if stack.ran:
        raise RuntimeError("this Stack has already run; build a new one (stack.build) per run")
    stack.ran = True
    messages: list[str] = []  # MuJoCo's warnings, kept instead of printed / logged to a file
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        return _simulate(stack, progress, messages)
    finally:
        mujoco.set_mju_user_warning(previous)


def _simulate(stack: Stack, progress: bool, messages: list[str]) -> Result:
    plant, ctrl, sched = stack.plant, stack.controller, stack.schedule
    n_steps = sched.n_steps
    trace = allocate_trace(n_steps + 1, plant.n)
    trace["t"][:] = np.arange(n_steps + 1) * sched.dt
    tx, tum, tui, ts, tup = (trace[k] for k in ("x", "u_mpc", "u_ism", "sigma", "update"))
    plant.reset(stack.x0)
    ctrl.reset(stack.x0, trace)
    x = np.zeros(plant.n)
    u_max = stack.u_max
    check_every = sched.mpc_every
    status, samples = "ok", n_steps + 1
    bar = tqdm(total=n_steps, unit="step", delay=1.0, disable=not progress, leave=False)
    chunk = max(1, n_steps // 100)
    start = time.perf_counter()
    counts, bad_qacc = plant.warning_counts, BAD_QACC  # live: MuJoCo resets on a bad state
    for i in range(n_steps + 1):
        plant.read(x)
        bad = counts[bad_qacc]
        if i % check_every == 0:
            bad = bad or plant.unstable()
            if i % chunk < check_every:
                bar.n = i
                bar.refresh()
        if bad:
            reason = messages[0] if messages else "a bad state"
            status = f"diverged before t = {i * sched.dt:.4f} s: MuJoCo: {reason}"
            samples = i  # the state read now is MuJoCo's reset, not the plant's: drop it
            break
        ctrl.step(i, x)
        total = ctrl.u_mpc + ctrl.u_ism
        u = u_max if total > u_max else (-u_max if total < -u_max else total)
        tx[i] = x
        tum[i] = ctrl.u_mpc
        tui[i] = ctrl.u_ism
        ts[i] = ctrl.sigma
        if ctrl.update:
            tup[i] = 1
        if i < n_steps:
            plant.step(u)
    wall = time.perf_counter() - start
    bar.close()
    finish = getattr(ctrl, "finish", None)  # a controller that records per step in bulk
    if finish is not None:
        finish(samples)
    if samples <= n_steps:
        trace = {k: v[:samples] for k, v in trace.items()}
    # u = sat(u_MPC + u_ISM) as applied in the loop, recomputed in one vector operation.
    trace["u"] = np.clip(trace["u_mpc"] + trace["u_ism"], -u_max, u_max)
    trace["w_m"] = plant.matched_trace(trace["x"])
    sup = ctrl.supervisor
    return Result(
        trace=trace,
        counters=ctrl.counters(),
        solve_us=np.array(sup.solve_us),
        wall_s=wall,
        sim_s=max(samples - 1, 0) * sched.dt,
        status=status,
        samples=samples,
    )
