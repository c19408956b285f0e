"""Runs simulated as a batch: B built stacks of one schedule stepped together (issue 19).

``simulate_batch(stacks)`` returns one ``Result`` per stack, the same as ``simulate(stack)``
gives (trace, counters, status, samples, signals, MuJoCo's messages; the wall time is the
batch loop's divided among its runs). Stacks that ``batchable`` accepts and that share a
schedule (dt, n_steps, ISM and MPC periods), a controller kind and its ``group_key`` form
one batch; every other stack runs alone through ``simulate``, so any mix gives the same
results.

One batch's loop, per physics sample i (the single loop's order, run by run):

* every run's state x (B, n) is in one array, recorded into each run's trace row i;
* the controllers of all runs step at once (a ``ControllerBatch`` of one of ``KINDS``): each
  run's own solve at its own MPC instants, the fast laws between them as NumPy expressions
  over the batch (``schemes/periodic_batch.py``, ``schemes/multirate_batch.py``;
  ``schemes/event_triggered_batch.py``: the smart sensor's copies and trigger test too,
  each run's events and solves at its own transmissions; the manipulator's
  inverse-dynamics loop, ``schemes/arm_batch.py``);
* the physics (``running/batch_physics.py``): for the paper's cart (its W sin(v) and
  unmatched noise, a model with no constraint row ever), one single-threaded
  ``mujoco.rollout`` call per physics step over all active runs (``_CartRollout``); else
  each run's MuJoCo step in a Python loop over its own ``MjData`` (one ``MjModel`` per run:
  a run may change its model): the cart's fast path with the disturbance's arithmetic of
  ``Plant.step`` inlined (``_CartPhysics``), the manipulator's with its friction record and
  unmatched increments inlined (``_ArmPhysics``), or each run's own ``Plant.step`` for any
  other plant (``_PlantPhysics``).

A run whose step raises one of MuJoCo's bad-state warnings leaves the batch at that step with
the single path's status (``loop.diverged``); the others go on unaffected (their data are
their own). Exactness: bit for bit, the reason in each kind's module (tested for every
shipped controller file in ``tests/test_batch.py``).

Decision: ``mujoco.rollout`` where it is exact and the per-data loop elsewhere. The command of
step i depends on the state after step i - 1, so a rollout is one call per physics step
(nstep = 1), setting and reading each run's state; for the cart that still costs less than
the Python loop over the datas (per run-step 1.45x a bare ``mj_step`` against 1.87x for the
whole batched loop of ``cart_ism_mpc``, 100 runs: ``benchmarks/bench_campaign.py``, cost
model). It is not used where the rollout would differ or cannot say enough: a constraint
(friction, a limit: the rollout does not carry the solver's warm start from call to call, and
the friction record needs ``qfrc_constraint``), the manipulator, a disturbance hook. Threads:
none; a campaign's workers already use the cores.
"""

from __future__ import annotations

import time
from collections import defaultdict
from typing import Protocol

import numpy as np

from mpcism_mj._mujoco import mujoco
from mpcism_mj._threads import one_blas_thread
from mpcism_mj.control.belief import warn_if_outside_guarantee
from mpcism_mj.running.batch_physics import (
    Messages,
    arm_physics,
    cart_physics,
    physics_for,
)
from mpcism_mj.running.loop import Ending, Result, bad_state, diverged, finished, simulate
from mpcism_mj.running.stack import Stack
from mpcism_mj.schemes import arm_batch, event_triggered_batch, multirate_batch, periodic_batch

#: the smallest batch worth its loop: measured on the cart (benchmarks/bench_campaign.py,
#: 1 s runs), per run-step 3.7-4.2x a bare mj_step alone against 5.9x batched for 2 runs,
#: 4.4x for 3, 3.3x for 5 and 2.6x for 8
MIN_SIZE = 4


class ControllerBatch(Protocol):
    """The controllers of B runs of one batch, stepped together (a ``KINDS`` module's
    ``make(controllers, rows)``; the controllers already ``reset``)."""

    def step(self, i: int, X: np.ndarray, active: list[int]) -> np.ndarray:
        """Physics sample i at the states X (B, n) (read-only, C-contiguous): the commands
        (B, m) of every run; only the rows of ``active`` (the runs not diverged) are used.
        At i = 0 each run's command is checked as the single loop checks it."""

    def finish(self, b: int, samples: int) -> None:
        """Run b's ``Controller.finish(samples)``, with whatever of its trace the batch kept."""


#: the controller batches, each a module with ``batchable(controller) -> bool``,
#: ``group_key(controller) -> tuple`` (what runs of one batch share besides the schedule)
#: and ``make(controllers, rows) -> ControllerBatch``; the first that accepts a controller
#: batches it
KINDS: tuple = (periodic_batch, multirate_batch, event_triggered_batch, arm_batch)


def _kind(controller: object):
    return next((k for k in KINDS if k.batchable(controller)), None)


def batchable(stack: Stack) -> bool:
    """Whether the batched loop runs this stack (else ``simulate_batch`` runs it alone): a
    controller one of ``KINDS`` batches (the periodic scheme with the continuous ISM on one
    input, ``periodic_batch``; the multirate scheme on one input, with its discrete ISM or
    without ISM, ``multirate_batch``; the event-triggered scheme on two states and one
    input, any network, ``event_triggered_batch``; the inverse-dynamics loop around the
    periodic scheme with decoupled channels, ``arm_batch``), and no sensing or actuation
    stage. Any plant: a one-joint, one-input plant with a disturbance of the kinds
    ``paper``, ``constant``, ``friction`` or ``none`` through the cart's fast path
    (``batch_physics.cart_physics``), a manipulator with the ``friction`` kind through its own
    (``batch_physics.arm_physics``), any other through its own ``Plant.step``."""
    return (
        not stack.ran
        and stack.sensing is None
        and stack.actuation is None
        and _kind(stack.controller) is not None
    )


def _key(stack: Stack) -> tuple:
    s, kind = stack.schedule, _kind(stack.controller)
    fast = (cart_physics(stack.plant) is not None, arm_physics(stack.plant))
    return (s.dt, s.n_steps, s.ism_every, s.mpc_every, kind.__name__, fast, stack.plant.n,
            stack.plant.nu, *kind.group_key(stack.controller))  # fmt: skip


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
        with one_blas_thread(), np.errstate(all="ignore"):
            # errstate: a diverging run's stale state may overflow in the batch's ISM
            # arithmetic; its rows after the divergence are dropped, the others are finite
            return _loop(stacks, messages)
    finally:
        mujoco.set_mju_user_warning(previous)


def _loop(stacks: list[Stack], messages: list[str]) -> list[Result]:
    first = stacks[0]
    sched = first.schedule
    n_steps, dt = sched.n_steps, sched.dt
    rows, B, n, m = n_steps + 1, len(stacks), first.plant.n, first.plant.nu
    # Every run's x and u_cmd, one row per sample (each row written at once); each run's
    # trace gets its own contiguous copy at the end.
    xs = np.zeros((rows, B, n))
    us = np.zeros((rows, B, m))
    said = Messages(messages, B)
    traces = []
    for b, stack in enumerate(stacks):
        trace = {"t": np.arange(rows) * dt, "x": xs[:, b], "u_cmd": us[:, b]}
        if stack.belief is not None and stack.design_bounds is not None:
            warn_if_outside_guarantee(stack.belief)
        x0 = stack.x0.view()
        x0.flags.writeable = False
        stack.plant.reset(stack.x0)
        stack.controller.reset(x0, trace)
        said.claim(b)
        said.said[b] = 0  # the single loop looks at messages from its first step on
        traces.append(trace)
    controllers = _kind(first.controller).make([s.controller for s in stacks], rows)
    plants = [s.plant for s in stacks]
    physics = physics_for(plants)
    status, samples = ["ok"] * B, [rows] * B
    active = list(range(B))
    gone: list[int] = []

    def check(b: int, i: int, d: mujoco.MjData) -> None:
        if said.claim(b):
            reason = bad_state(d, said.own[b])
            if reason is not None:
                status[b] = diverged(i, dt, reason)
                samples[b] = i + 1  # the state after this step is MuJoCo's reset: drop it
                gone.append(b)

    start = time.perf_counter()
    for i in range(rows):
        physics.read(xs[i])  # (B, n), C-contiguous: every run's state of sample i
        X = xs[i].view()
        X.flags.writeable = False  # as the single loop's view of its trace row
        U = controllers.step(i, X, active)
        us[i] = U
        if i == n_steps:
            break
        physics.step(i, U, active, check, said)
        if gone:
            active = [b for b in active if b not in gone]
            gone.clear()
    wall = (time.perf_counter() - start) / B
    results = []
    for b, stack in enumerate(stacks):
        controllers.finish(b, samples[b])
        physics.finish(b, samples[b] - (status[b] == "ok"))  # a diverged run's last step too
        trace = traces[b]
        trace["x"] = np.ascontiguousarray(xs[:, b])
        trace["u_cmd"] = np.ascontiguousarray(us[:, b])
        end = Ending(status[b], samples[b], wall, said.own[b])
        results.append(finished(stack, trace, end))
    return results


__all__ = ["KINDS", "ControllerBatch", "batchable", "simulate_batch"]
