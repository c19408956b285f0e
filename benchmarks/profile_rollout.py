"""Where a 10 s rollout's per-step time goes, in ns per physics step, by subtraction.

For each controller file, every repeat builds fresh stacks and times, interleaved:

* ``bare``: ``mj_step`` alone, the same number of steps on the same model;
* ``plant``: ``Plant.step(u)`` with a constant u (adds the disturbance hooks and the call);
* ``skeleton``: the loop of ``mpcism_mj.running.loop._simulate`` with the controller replaced
  by a constant u (adds ``Plant.read``, the two trace stores and the warning check);
* ``loop``: ``simulate`` itself (``Result.wall_s``);
* ``replay``: the controller alone, ``Controller.step(i, x)`` fed the states of a run, no
  physics in between (warm caches, so a lower bound of its in-loop cost), and its parts the
  same way: ``sensor.check``, ``ism.update`` (the MPC solves from ``Result.solve_us``).

Then ``simulate`` itself with its callees wrapped in timers (``Plant.read``/``step``, the
disturbance hooks, ``mj_step``, ``Controller.step`` and the parts it calls): self time per
physics step [ns], each wrapper's own cost (calibrated on a no-op in the same process)
taken out of its parent. Last a cProfile of ``simulate`` (tottime per step; cProfile's own
per-call overhead inflates small Python functions, so read it for the ranking only).

    python benchmarks/profile_rollout.py cart_event_triggered --repeats 15
    python benchmarks/profile_rollout.py cart_event_triggered --set trigger.enabled=false
"""

from __future__ import annotations

import argparse
import cProfile
import io
import pstats
import sys
import time

import mujoco
import numpy as np

from mpcism_mj import config as config_mod
from mpcism_mj.running.build import build
from mpcism_mj.running.loop import simulate


def _bare(stack) -> float:
    m, d = stack.plant.model, stack.plant.data
    mujoco.mj_resetData(m, d)
    start = time.perf_counter_ns()
    for _ in range(stack.schedule.n_steps):
        mujoco.mj_step(m, d)
    return time.perf_counter_ns() - start


def _plant(stack) -> float:
    plant = stack.plant
    plant.reset(stack.x0)
    u = np.zeros(plant.nu)
    step = plant.step
    start = time.perf_counter_ns()
    for _ in range(stack.schedule.n_steps):
        step(u)
    return time.perf_counter_ns() - start


def _skeleton(stack) -> float:
    """loop._simulate's loop body with a constant input instead of the controller."""
    plant, n_steps = stack.plant, stack.schedule.n_steps
    rows = n_steps + 1
    tx, tu = np.zeros((rows, plant.n)), np.zeros((rows, plant.nu))
    messages: list[str] = []
    plant.reset(stack.x0)
    x, u = np.zeros(plant.n), np.zeros(plant.nu)
    seen, chunk, show = 0, max(1, n_steps // 100), False
    start = time.perf_counter_ns()
    for i in range(rows):
        plant.read(x)
        tx[i] = x
        tu[i] = u
        if i < n_steps:
            plant.step(u)
            if len(messages) > seen:
                seen = len(messages)
        if i % chunk == 0 and show:
            pass
    return time.perf_counter_ns() - start


def _fresh_controller(cfg):
    stack = build(cfg)
    ctrl, rows = stack.controller, stack.schedule.n_steps + 1
    trace = {
        "t": np.arange(rows) * stack.schedule.dt,
        "x": np.zeros((rows, stack.plant.n)),
        "u_cmd": np.zeros((rows, stack.plant.nu)),
    }
    ctrl.reset(stack.x0, trace)
    return stack, ctrl


def _replays(cfg, states: np.ndarray) -> dict[str, float]:
    """Controller.step and its parts fed the run's states, no physics in between [ns].

    ``sensor.check`` twice: with the sensor's input ``u`` a NumPy float64 (what the loop
    leaves there: u_ISM is read back from a NumPy array) and a Python float.
    """
    rows = [x.copy() for x in states]  # separate (n,) arrays, as the loop's x
    out = {}
    _, ctrl = _fresh_controller(cfg)
    step = ctrl.step
    start = time.perf_counter_ns()
    for i, x in enumerate(rows):
        step(i, x)
    out["replay: Controller.step"] = time.perf_counter_ns() - start
    if getattr(ctrl, "sensor", None) is not None:
        for label, u in (("u float64", np.float64(0.1)), ("u float", 0.1)):
            _, ctrl = _fresh_controller(cfg)
            sensor = ctrl.sensor
            if np.ndim(sensor.u) == 0:
                sensor.u = u
            check = sensor.check
            start = time.perf_counter_ns()
            for i, x in enumerate(rows):
                check(i, x)
            out[f"replay:   sensor.check ({label})"] = time.perf_counter_ns() - start
    if getattr(ctrl, "ism", None) is not None:
        every = ctrl.schedule.ism_every
        _, ctrl = _fresh_controller(cfg)
        update, u_mpc = ctrl.ism.update, np.full(ctrl.m, 0.1)
        start = time.perf_counter_ns()
        for x in rows[::every]:
            update(x, u_mpc)
        out["replay:   ism.update"] = time.perf_counter_ns() - start
    return out


def _timed(func, node: list):
    """``func`` wrapped: adds its inclusive time [ns] to node[0] and its calls to node[1]."""
    clock = time.perf_counter_ns

    def timed(*args):
        start = clock()
        out = func(*args)
        node[0] += clock() - start
        node[1] += 1
        return out

    return timed


def _calibrate() -> tuple[float, float]:
    """(timer cost inside a wrapper, extra cost a wrapper adds to its caller) [ns]."""

    def noop(*_args):
        return None

    node = [0, 0]
    timed = _timed(noop, node)
    n = 200_000
    best_bare = best_wrapped = float("inf")
    for _ in range(5):
        start = time.perf_counter_ns()
        for _ in range(n):
            noop(1, 2)
        best_bare = min(best_bare, (time.perf_counter_ns() - start) / n)
        node[0] = node[1] = 0
        start = time.perf_counter_ns()
        for _ in range(n):
            timed(1, 2)
        best_wrapped = min(best_wrapped, (time.perf_counter_ns() - start) / n)
    inner = node[0] / node[1] - best_bare  # the timer pair, seen from inside
    return max(inner, 0.0), best_wrapped - best_bare


def instrumented(cfg) -> tuple[int, float, list[tuple[str, str, list]]]:
    """One simulate with its callees timed: (steps, loop wall [ns], [(name, parent, node)])."""
    stack = build(cfg)
    plant, ctrl = stack.plant, stack.controller
    nodes: list[tuple[str, str, list]] = []

    def wrap(owner, attr: str, name: str, parent: str) -> None:
        node = [0, 0]
        setattr(owner, attr, _timed(getattr(owner, attr), node))
        nodes.append((name, parent, node))

    wrap(plant, "read", "Plant.read", "loop")
    wrap(plant, "step", "Plant.step", "loop")
    for hooks in (plant._before, plant._after):
        for k, hook in enumerate(hooks):
            node = [0, 0]
            hooks[k] = _timed(hook, node)
            nodes.append((hook.__qualname__, "Plant.step", node))
    wrap(ctrl, "step", f"{type(ctrl).__name__}.step", "loop")
    step_name = nodes[-1][0]
    for owner_name, attr in (("sensor", "check"), ("ism", "update")):
        owner = getattr(ctrl, owner_name, None)
        if owner is not None:
            wrap(owner, attr, f"{type(owner).__name__}.{attr}", step_name)
    for attr in ("_events", "_mpc_instant"):
        if hasattr(ctrl, attr):
            wrap(ctrl, attr, f"{type(ctrl).__name__}.{attr}", step_name)
    mj_node = [0, 0]
    real_step = mujoco.mj_step
    mujoco.mj_step = _timed(real_step, mj_node)
    try:
        result = simulate(stack)
    finally:
        mujoco.mj_step = real_step
    nodes.append(("mujoco.mj_step", "Plant.step", mj_node))
    return stack.schedule.n_steps, result.wall_s * 1e9, nodes


def self_times(wall_ns: float, nodes, inner: float, extra: float) -> dict[str, float]:
    """Self time [ns] per node and for 'loop': inclusive less timer cost less children."""
    inclusive = {"loop": wall_ns}
    for name, _parent, (ns, calls) in nodes:
        inclusive[name] = ns - inner * calls
    selfs = dict(inclusive)
    for name, parent, (_ns, calls) in nodes:
        selfs[parent] -= inclusive[name] + extra * calls
    return selfs


def main() -> int:
    parser = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    parser.add_argument("config")
    parser.add_argument("--set", dest="overrides", action="append", default=[])
    parser.add_argument("--repeats", type=int, default=15)
    parser.add_argument("--profile-runs", type=int, default=5)
    parser.add_argument("--top", type=int, default=18)
    args = parser.parse_args()
    cfg = config_mod.load(args.config, args.overrides)

    times: dict[str, list[float]] = {}
    solve_ns: list[float] = []
    n = 0
    for _ in range(args.repeats):
        stack = build(cfg)
        n = stack.schedule.n_steps
        result = simulate(stack)
        sample = {"loop": result.wall_s * 1e9, "bare": _bare(stack)}
        solve_ns.append(float(np.sum(result.solve_us)) * 1e3)
        sample["plant"] = _plant(build(cfg))
        sample["skeleton"] = _skeleton(build(cfg))
        sample.update(_replays(cfg, result.trace["x"]))
        for key, value in sample.items():
            times.setdefault(key, []).append(value / n)
    arr = {k: np.array(v) for k, v in times.items()}
    solve = float(np.median(solve_ns)) / n

    def stat(values: np.ndarray) -> str:
        return f"{np.median(values):>7.0f} {np.min(values):>7.0f}"

    label = " ".join([args.config, *args.overrides])
    print(f"{label}: {n} steps, {args.repeats} repeats [ns per physics step]")
    ratio = arr["loop"] / arr["bare"]
    used = arr["loop"] - arr["bare"]
    print(f"  loop {np.median(arr['loop']):.0f}, bare mj_step {np.median(arr['bare']):.0f}: ratio "
          f"{np.median(ratio):.2f}x (min {np.min(ratio):.2f}x); non-physics time "
          f"{np.median(used):.0f} against {2 * np.median(arr['bare']):.0f} allowed at "
          f"3x")  # fmt: skip
    print(f"  {'':<52} {'median':>7} {'min':>7}")
    rows = [
        ("mj_step (bare)", arr["bare"]),
        ("Plant.step overhead (call, disturbance hooks)", arr["plant"] - arr["bare"]),
        ("loop bookkeeping (read, 2 trace stores, checks)", arr["skeleton"] - arr["plant"]),
        ("controller in the loop (loop - skeleton)", arr["loop"] - arr["skeleton"]),
    ]
    for name, values in rows:
        print(f"  {name:<52} {stat(values)}")
    print(f"  {'  MPC solves (sum of solve_us / steps)':<52} {solve:>7.0f}")
    for key in sorted(k for k in arr if k.startswith("replay")):
        print(f"  {key:<52} {stat(arr[key])}")

    inner, extra = _calibrate()
    runs = [instrumented(cfg) for _ in range(args.repeats)]
    parents = {name: parent for name, parent, _ in runs[0][2]}
    calls = {name: node[1] / n for name, _, node in runs[0][2]}
    per_run = [
        {k: v / n for k, v in self_times(wall, nodes, inner, extra).items()}
        for _, wall, nodes in runs
    ]
    print(f"\n  simulate with its callees timed ({args.repeats} runs; a wrapper costs "
          f"{extra:.0f} ns, taken out): self time [ns per physics step] median, min, calls "
          f"per step")  # fmt: skip
    print(f"  {'loop itself (trace stores, checks, for)':<52} "
          f"{stat(np.array([r['loop'] for r in per_run]))}")  # fmt: skip

    def show(parent: str, depth: int) -> None:
        for name, par in parents.items():
            if par == parent:
                label = "  " * depth + name
                print(f"  {label:<52} {stat(np.array([r[name] for r in per_run]))} "
                      f"{calls[name]:>6.3f}")  # fmt: skip
                show(name, depth + 1)

    show("loop", 0)

    profiler = cProfile.Profile()
    for _ in range(args.profile_runs):
        stack = build(cfg)
        profiler.enable()
        simulate(stack)
        profiler.disable()
    stream = io.StringIO()
    stats = pstats.Stats(profiler, stream=stream)
    stats.sort_stats("tottime")
    steps = n * args.profile_runs
    print(f"\n  cProfile of simulate, {args.profile_runs} runs: tottime per physics step [ns] "
          f"(inflated by cProfile), calls per step")  # fmt: skip
    entries = sorted(stats.stats.items(), key=lambda kv: kv[1][2], reverse=True)
    for (path, line, func), (_cc, nc, tt, _ct, _callers) in entries[: args.top]:
        where = f"{path.split('mpcism_mj/')[-1]}:{line}({func})"
        print(f"  {tt / steps * 1e9:>8.0f} {nc / steps:>6.2f}  {where}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
