"""Runs simulated as a batch: B built stacks of one schedule stepped together (issue 19).

``simulate_batch(stacks)`` returns one ``Result`` per stack, the same as ``simulate(stack)``
gives (trace, counters, status, samples, signals, MuJoCo's messages; the wall time is the
batch loop's divided among its runs). Stacks that ``batchable`` accepts and that share a
schedule (dt, n_steps, ISM and MPC periods) and a ``periodic_batch.group_key`` form one
batch; every other stack runs alone through ``simulate``, so any mix gives the same results.

One batch's loop, per physics sample i (the single loop's order, run by run):

* every run's state x (B, n) is in one array, recorded into each run's trace row i;
* at an MPC instant each run's own ``Controller.step`` (its MPC solve, as today); between
  instants the ISM of all runs as NumPy expressions over the batch (``periodic_batch``);
* every run's MuJoCo step in a Python loop over its own ``MjData`` (one ``MjModel`` per
  run: a run may change its model), with the disturbance's arithmetic of ``Plant.step``:
  the cart's W sin(v) before the step, its Coulomb friction record and unmatched position
  increment after it.

A run whose step raises one of MuJoCo's bad-state warnings leaves the batch at that step with
the single path's status (``loop.diverged``); the others go on unaffected (their data are
their own). Exactness: bit for bit, the reason in ``periodic_batch`` (tested for every
shipped controller file in ``tests/test_batch.py``).

Decision: the per-data loop, not ``mujoco.rollout``. The command of step i depends on the
state after step i - 1, so a rollout would be one call per physics step and run, setting and
reading the whole state each time; and a campaign's workers already use the cores.
"""

from __future__ import annotations

import math
import time
from collections import defaultdict

import numpy as np
from threadpoolctl import threadpool_limits

from mpcism_mj._mujoco import mujoco
from mpcism_mj.control.base import check_command
from mpcism_mj.control.belief import warn_if_outside_guarantee
from mpcism_mj.plant.disturbances import CoulombFriction, UnmatchedNoise
from mpcism_mj.plant.mujoco_plant import Plant
from mpcism_mj.running.loop import Ending, Result, bad_state, diverged, finished, simulate
from mpcism_mj.running.stack import Stack
from mpcism_mj.schemes import periodic_batch

#: the smallest batch worth its loop: measured on the cart (benchmarks/bench_campaign.py,
#: 1 s runs), per run-step 3.7-4.2x a bare mj_step alone against 5.9x batched for 2 runs,
#: 4.4x for 3, 3.3x for 5 and 2.6x for 8
MIN_SIZE = 4


def _physics(plant: Plant) -> tuple | None:
    """(W or None, friction record or None, unmatched increments or None) of a one-joint,
    one-input plant whose disturbances the batch steps as ``Plant.step`` does; None for any
    other (an adversary, a user's disturbance, more joints)."""
    if not (plant._one_joint and plant._scalar_input):
        return None
    if plant._fused is not None:  # the paper's W sin(v) and the unmatched noise
        w0, noise = plant._fused
        return w0, None, noise
    if plant._before:
        return None
    record = noise = None
    for hook in plant._after:  # in the plant's order: the friction record, then the noise
        item = hook.__self__
        if type(item) is CoulombFriction and item._scalar and noise is None and record is None:
            record = item._record
        elif type(item) is UnmatchedNoise and item._scalar is not None and noise is None:
            noise = item._scalar
        else:
            return None
    return None, record, noise


def batchable(stack: Stack) -> bool:
    """Whether the batched loop runs this stack (else ``simulate_batch`` runs it alone): the
    periodic scheme with the continuous ISM on one input (``periodic_batch.batchable``) on a
    one-joint plant, no sensing or actuation stage, and a disturbance of the kinds
    ``paper``, ``constant``, ``friction`` or ``none`` (with their unmatched noise)."""
    return (
        not stack.ran
        and stack.sensing is None
        and stack.actuation is None
        and periodic_batch.batchable(stack.controller)
        and _physics(stack.plant) is not None
    )


def _key(stack: Stack) -> tuple:
    s = stack.schedule
    return (s.dt, s.n_steps, s.ism_every, s.mpc_every, *periodic_batch.group_key(stack.controller))


def simulate_batch(stacks: list[Stack], min_size: int = MIN_SIZE) -> list[Result]:
    """One ``Result`` per stack, in order, each equal to ``simulate(stack)``'s (timing aside).

    Batchable stacks of one key form a batch when there are at least ``min_size`` of them;
    fewer run alone (the batched loop's fixed cost per physics step, about 15 us, is more
    than the single loop costs for one to three runs: ``MIN_SIZE``)."""
    results: list[Result | None] = [None] * len(stacks)
    groups: dict[tuple, list[int]] = defaultdict(list)
    for j, stack in enumerate(stacks):
        if batchable(stack):
            groups[_key(stack)].append(j)
    for members in list(groups.values()):
        if len(members) < min_size:
            del groups[_key(stacks[members[0]])]
    batched = {j for members in groups.values() for j in members}
    for j, stack in enumerate(stacks):
        if j not in batched:
            results[j] = simulate(stack)
    for members in groups.values():
        for j, result in zip(members, _simulate_group([stacks[j] for j in members]), strict=True):
            results[j] = result
    return results  # type: ignore[return-value]


def _simulate_group(stacks: list[Stack]) -> list[Result]:
    for stack in stacks:
        if stack.ran:
            raise RuntimeError("this Stack has already run; build a new one per run")
        stack.ran = True
    messages: list[str] = []
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        with threadpool_limits(limits=1, user_api="blas"), np.errstate(all="ignore"):
            # errstate: a diverging run's stale state may overflow in the batch's ISM
            # arithmetic; its rows after the divergence are dropped, the others are finite
            return _loop(stacks, messages)
    finally:
        mujoco.set_mju_user_warning(previous)


class _Messages:
    """MuJoCo's messages of one process-wide callback list, given to the run that caused
    them (the single loop's own list per run)."""

    def __init__(self, messages: list[str], runs: int) -> None:
        self.all = messages
        self.seen = 0
        self.own: list[list[str]] = [[] for _ in range(runs)]
        self.said = [0] * runs

    def claim(self, b: int) -> bool:
        """Give the new messages to run b; whether b has messages not looked at yet."""
        if len(self.all) > self.seen:
            self.own[b].extend(self.all[self.seen :])
            self.seen = len(self.all)
        if len(self.own[b]) > self.said[b]:
            self.said[b] = len(self.own[b])
            return True
        return False


def _loop(stacks: list[Stack], messages: list[str]) -> list[Result]:
    first = stacks[0]
    sched = first.schedule
    n_steps, every, dt = sched.n_steps, sched.mpc_every, sched.dt
    rows, B, n = n_steps + 1, len(stacks), first.plant.n
    # Every run's x and u_cmd, one row per sample (each row written at once); each run's
    # trace gets its own contiguous copy at the end.
    xs = np.zeros((rows, B, n))
    us = np.zeros((rows, B))
    said = _Messages(messages, B)
    traces = []
    for b, stack in enumerate(stacks):
        trace = {"t": np.arange(rows) * dt, "x": xs[:, b], "u_cmd": us[:, b, None]}
        if stack.belief is not None and stack.design_bounds is not None:
            warn_if_outside_guarantee(stack.belief)
        x0 = stack.x0.view()
        x0.flags.writeable = False
        stack.plant.reset(stack.x0)
        stack.controller.reset(x0, trace)
        said.claim(b)
        said.said[b] = 0  # the single loop looks at messages from its first step on
        traces.append(trace)
    batch = periodic_batch.PeriodicISMBatch([s.controller for s in stacks], rows)
    plants = [s.plant for s in stacks]
    steps = []
    for p in plants:
        w0, record, noise = _physics(p)  # type: ignore[misc]
        d = p.data
        # memoryviews: a Python float in or out costs a third less than a NumPy scalar's
        views = [memoryview(a) for a in (d.qpos, d.qvel, d.ctrl, d.qfrc_applied, d.qfrc_constraint)]
        steps.append((p.model, d, *views, w0, record, noise))
    qs = [float(p.data.qpos[0]) for p in plants]  # the states after the last step
    vs = [float(p.data.qvel[0]) for p in plants]
    U = np.zeros(B)
    status, samples = ["ok"] * B, [rows] * B
    active = list(range(B))
    name = type(first.controller).__name__
    step, sin = mujoco.mj_step, math.sin
    fused = all(e[7] is not None and e[8] is None and e[9] is not None for e in steps)

    def _check(b: int, i: int, d: mujoco.MjData) -> None:
        reason = bad_state(d, said.own[b])
        if reason is not None:
            status[b] = diverged(i, dt, reason)
            samples[b] = i + 1  # the state after this step is MuJoCo's reset: drop it
            gone.append(b)

    start = time.perf_counter()
    for i in range(rows):
        X = xs[i]  # (B, n), C-contiguous: every run's state of sample i
        X[:, 0] = qs
        X[:, 1] = vs
        if i % every == 0:
            for b in active:
                x = xs[i, b]  # read-only, as the single loop's view of its trace row
                x.flags.writeable = False
                u = batch.instant(b, i, x)
                if i == 0:
                    check_command(u, 1, f"{name}.step(i, x)")
                U[b] = u[0]
        else:
            U = batch.between(i, X)
        us[i] = U
        if i == n_steps:
            break
        commands = U.tolist()
        gone = []
        first_step = i == 0
        if fused:  # every run the paper's cart: Plant.step's fused arithmetic, no branches
            for b in active:
                model, d, qpos, qvel, ctrl, qfrc, _, w0, _, noise = steps[b]
                qfrc[0] = w0 * sin(vs[b])
                ctrl[0] = commands[b]
                step(model, d)
                q = qpos[0] + noise[i]  # qpos += dt w_u, as ``qpos[0] += noise[i]``
                qpos[0] = q
                qs[b] = q
                vs[b] = qvel[0]
                if (len(messages) > said.seen or first_step) and said.claim(b):
                    _check(b, i, d)
        else:
            for b in active:
                model, d, qpos, qvel, ctrl, qfrc, qfrc_c, w0, record, noise = steps[b]
                if w0 is not None:
                    qfrc[0] = w0 * sin(vs[b])
                ctrl[0] = commands[b]
                step(model, d)
                if record is not None:
                    record[i, 0] = qfrc_c[0]
                if noise is not None:
                    q = qpos[0] + noise[i]
                    qpos[0] = q
                    qs[b] = q
                else:
                    qs[b] = qpos[0]
                vs[b] = qvel[0]
                if (len(messages) > said.seen or first_step) and said.claim(b):
                    _check(b, i, d)
        if gone:
            active = [b for b in active if b not in gone]
    wall = (time.perf_counter() - start) / B
    results = []
    for b, stack in enumerate(stacks):
        batch.finish(b, samples[b])
        stack.plant._step_index = samples[b] - 1
        trace = traces[b]
        trace["x"] = np.ascontiguousarray(xs[:, b])
        trace["u_cmd"] = np.ascontiguousarray(us[:, b, None])
        end = Ending(status[b], samples[b], wall, said.own[b])
        results.append(finished(stack, trace, end))
    return results


__all__ = ["batchable", "simulate_batch"]
