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
* the physics: for the paper's cart (its W sin(v) and unmatched noise, a model with no
  constraint row ever), one single-threaded ``mujoco.rollout`` call per physics step over all
  active runs (``_CartRollout``); else each run's MuJoCo step in a Python loop over its own
  ``MjData`` (one ``MjModel`` per run: a run may change its model): the cart's fast path with
  the disturbance's arithmetic of ``Plant.step`` inlined (``_CartPhysics``), the
  manipulator's with its friction record and unmatched increments inlined
  (``_ArmPhysics``), or each run's own ``Plant.step`` for any other plant
  (``_PlantPhysics``).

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

import math
import time
from collections import defaultdict
from typing import Protocol

import numpy as np

from mpcism_mj._mujoco import mujoco
from mpcism_mj._threads import one_blas_thread
from mpcism_mj.control.belief import warn_if_outside_guarantee
from mpcism_mj.plant.disturbances import CoulombFriction, UnmatchedNoise
from mpcism_mj.plant.mujoco_plant import Plant
from mpcism_mj.running.loop import Ending, Result, bad_state, diverged, finished, simulate
from mpcism_mj.running.stack import Stack
from mpcism_mj.schemes import arm_batch, event_triggered_batch, multirate_batch, periodic_batch

#: the smallest batch worth its loop: measured on the cart (benchmarks/bench_campaign.py,
#: 1 s runs), per run-step 3.7-4.2x a bare mj_step alone against 5.9x batched for 2 runs,
#: 4.4x for 3, 3.3x for 5 and 2.6x for 8
MIN_SIZE = 4


def _physics(plant: Plant) -> tuple | None:
    """(W or None, friction record or None, unmatched increments or None) of a one-joint,
    one-input plant whose disturbances the batch steps as ``Plant.step`` does (the cart's
    fast path); None for any other (an adversary, a user's disturbance, more joints), which
    the batch steps through each run's own ``Plant.step``."""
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
    (``_physics``), a manipulator with the ``friction`` kind through its own
    (``_arm_physics``), any other through its own ``Plant.step``."""
    return (
        not stack.ran
        and stack.sensing is None
        and stack.actuation is None
        and _kind(stack.controller) is not None
    )


def _key(stack: Stack) -> tuple:
    s, kind = stack.schedule, _kind(stack.controller)
    fast = (_physics(stack.plant) is not None, _arm_physics(stack.plant))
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


class _CartPhysics:
    """The physics of B one-joint, one-input plants (``_physics``): each run's MuJoCo step
    in a Python loop over its own ``MjData`` with ``Plant.step``'s disturbance arithmetic,
    the cart's W sin(v) before the step, its Coulomb friction record and unmatched position
    increment after it; the states after the step kept as Python floats."""

    def __init__(self, plants: list[Plant]) -> None:
        self.steps = []
        for p in plants:
            w0, record, noise = _physics(p)  # type: ignore[misc]
            d = p.data
            # memoryviews: a Python float in or out costs a third less than a NumPy scalar's
            arrays = (d.qpos, d.qvel, d.ctrl, d.qfrc_applied, d.qfrc_constraint)
            views = [memoryview(a) for a in arrays]
            self.steps.append((p.model, d, *views, w0, record, noise))
        self.qs = [float(p.data.qpos[0]) for p in plants]  # the states after the last step
        self.vs = [float(p.data.qvel[0]) for p in plants]
        self.fused = all(e[7] is not None and e[8] is None and e[9] is not None for e in self.steps)
        self.plants = plants

    def read(self, X: np.ndarray) -> None:
        X[:, 0] = self.qs
        X[:, 1] = self.vs

    def step(self, i: int, U: np.ndarray, active: list[int], check, said: _Messages) -> None:
        """Step every active run with its command U[b, 0]; ``check(b, i, data)`` after a
        step that made MuJoCo say something (or the first)."""
        commands = U[:, 0].tolist()
        messages, first = said.all, i == 0
        qs, vs, steps, step, sin = self.qs, self.vs, self.steps, mujoco.mj_step, math.sin
        if self.fused:  # every run the paper's cart: Plant.step's fused arithmetic, no branches
            for b in active:
                model, d, qpos, qvel, ctrl, qfrc, _, w0, _, noise = steps[b]
                qfrc[0] = w0 * sin(vs[b])
                ctrl[0] = commands[b]
                step(model, d)
                q = qpos[0] + noise[i]  # qpos += dt w_u, as ``qpos[0] += noise[i]``
                qpos[0] = q
                qs[b] = q
                vs[b] = qvel[0]
                if len(messages) > said.seen or first:
                    check(b, i, d)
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
                if len(messages) > said.seen or first:
                    check(b, i, d)

    def finish(self, b: int, steps: int) -> None:
        self.plants[b]._step_index = steps  # the physics steps run b took, as Plant.step counts


def never_constrained(model: mujoco.MjModel) -> bool:
    """Whether no step of ``model`` can have a constraint row: no joint or tendon limit, no
    dry friction, no equality, no flex, and no geom pair that may collide (contype against
    conaffinity, explicit pairs). Then MuJoCo's constraint solver never runs, and its warm
    start (which ``mujoco.rollout`` does not carry from call to call) changes nothing."""
    contype, conaffinity = model.geom_contype, model.geom_conaffinity
    return not (
        model.jnt_limited.any()
        or model.ntendon
        or model.dof_frictionloss.any()
        or model.neq
        or model.nflex
        or model.npair
        or (contype[:, None] & conaffinity[None, :]).any()
    )


class _CartRollout:
    """The cart's fast path (``_CartPhysics``) with the physics of all active runs in one
    ``mujoco.rollout`` call per physics step, single-threaded (the campaign's workers use
    the cores): the states (time, qpos, qvel) of the batch in one (B, 3) array, the
    command and the W sin(v) force as the rollout's controls (``ctrl``, ``qfrc_applied``),
    the unmatched increment added to the returned qpos as one array sum (the same IEEE
    additions as ``qpos[0] += noise[i]``).

    The same arithmetic as the per-data loop: ``mj_setState`` of the full physics state,
    the controls, one ``mj_step``, the state read back; for models that ``never_constrained``
    accepts (no warm start to carry), with nothing else in the state. Step 0, and any step in
    which MuJoCo said something (a bad state: the rollout's scratch data cannot name the run),
    is (re)done by the per-data loop from the states before it, each run's own ``MjData`` set
    to its state first: the messages, the bad-state check and the status are the loop's.
    Each run's ``MjData`` gets its final state in ``finish``."""

    STATE = mujoco.mjtState.mjSTATE_FULLPHYSICS.value
    CONTROLS = mujoco.mjtState.mjSTATE_CTRL.value | mujoco.mjtState.mjSTATE_QFRC_APPLIED.value

    def __init__(self, plants: list[Plant]) -> None:
        from mujoco import rollout  # here: after mpcism_mj._mujoco's import of MuJoCo

        self.loop = _CartPhysics(plants)
        self.models = [p.model for p in plants]
        B = len(plants)
        self.w0 = [e[7] for e in self.loop.steps]
        self.noise = np.stack([e[9] for e in self.loop.steps], axis=1)  # (n_steps, B)
        self.state = np.zeros((B, 3))
        for b, p in enumerate(plants):
            mujoco.mj_getState(p.model, p.data, self.state[b], self.STATE)
        self._rollout = rollout.Rollout(nthread=0)
        self._scratch = [mujoco.MjData(plants[0].model)]
        self._members: list[int] | None = None  # the active runs the arrays below are for
        self.in_loop = True  # the loop's lists and datas hold the latest state

    @staticmethod
    def usable(plants: list[Plant]) -> bool:
        """Whether every plant is the cart's fused path on a model of state (time, qpos,
        qvel) that ``never_constrained`` accepts."""
        for p in plants:
            w0, record, noise = _physics(p)  # type: ignore[misc]
            m = p.model
            if w0 is None or record is not None or noise is None:
                return False
            if mujoco.mj_stateSize(m, _CartRollout.STATE) != 3 or not never_constrained(m):
                return False
        return True

    def read(self, X: np.ndarray) -> None:
        if self.in_loop:
            self.loop.read(X)
        else:
            X[:] = self.state[:, 1:]

    def _arrays(self, active: list[int]) -> None:
        """The rollout's arrays for the active runs (made again when a run has left)."""
        self._members = list(active)
        A = len(active)
        self._models = [self.models[b] for b in active]
        self._w0 = [self.w0[b] for b in active]
        self._controls = np.zeros((A, 1, 2))
        self._initial = np.zeros((A, 3))
        self._out = np.zeros((A, 1, 3))
        self._sensors = np.zeros((A, 1, 0))
        self._all = len(self.models) == A

    def step(self, i: int, U: np.ndarray, active: list[int], check, said: _Messages) -> None:
        if i == 0:
            self.loop.step(i, U, active, check, said)
            self._from_loop(active)
            return
        if self._members != active:
            self._arrays(active)
        state, controls, initial, out = self.state, self._controls, self._initial, self._out
        before = len(said.all)
        if self._all:
            initial = state  # read by the rollout, not written: its states go to ``out``
            controls[:, 0, 0] = U[:, 0]
            noise = self.noise[i]
        else:
            initial[:] = state[active]
            controls[:, 0, 0] = U[active, 0]
            noise = self.noise[i, active]
        sin = math.sin
        controls[:, 0, 1] = [
            w * sin(v) for w, v in zip(self._w0, initial[:, 2].tolist(), strict=True)
        ]
        self._rollout.rollout(
            self._models, self._scratch, initial, controls, control_spec=self.CONTROLS,
            skip_checks=True, nstep=1, state=out, sensordata=self._sensors,
        )  # fmt: skip
        if len(said.all) > before:  # MuJoCo said something: the loop does this step again
            del said.all[before:]
            self._to_loop(active)
            self.loop.step(i, U, active, check, said)
            self._from_loop(active)
            return
        new = out[:, 0]
        if self._all:
            state[:, 0] = new[:, 0]
            np.add(new[:, 1], noise, out=state[:, 1])
            state[:, 2] = new[:, 2]
        else:
            new[:, 1] += noise
            state[active] = new
        self.in_loop = False

    def _to_loop(self, active: list[int]) -> None:
        """Each active run's MjData and the loop's floats set to the run's state."""
        loop, state = self.loop, self.state
        for b in active:
            d = loop.steps[b][1]
            mujoco.mj_setState(self.models[b], d, state[b], self.STATE)
            loop.qs[b], loop.vs[b] = float(state[b, 1]), float(state[b, 2])

    def _from_loop(self, active: list[int]) -> None:
        loop, state = self.loop, self.state
        for b in active:
            state[b] = (loop.steps[b][1].time, loop.qs[b], loop.vs[b])
        self.in_loop = True

    def finish(self, b: int, steps: int) -> None:
        if not self.in_loop:
            mujoco.mj_setState(self.models[b], self.loop.steps[b][1], self.state[b], self.STATE)
        self.loop.finish(b, steps)


def _arm_physics(plant: Plant) -> bool:
    """Whether ``Plant.step`` of this plant is its manipulator's fused path (Coulomb friction
    on more than one joint, then the unmatched noise on every position), which ``_ArmPhysics``
    inlines."""
    return plant._fused is None and plant._fused_arm is not None


class _ArmPhysics:
    """The physics of B manipulators (``_arm_physics``): each run's MuJoCo step in a Python
    loop over its own ``MjData`` with ``Plant.step``'s fused arm arithmetic inlined: the
    command copied in, the friction record row copied out, then the unmatched increments
    added entry by entry (up to three joints: through memoryviews, in Python floats, the same
    IEEE additions as ``qpos[j] += step``) or as one array sum (more joints, as ``Plant.step``
    does); the states after the step kept as rows of Python floats for ``read``."""

    def __init__(self, plants: list[Plant]) -> None:
        self.steps = []
        for p in plants:
            record, rows = p._fused_arm  # type: ignore[misc]
            d = p.data
            views = [memoryview(a) for a in (d.ctrl, d.qpos, d.qvel, d.qfrc_constraint, record)]
            self.steps.append((p.model, d, *views, rows, p._noise_steps, d.qpos))
        self.states = [p._qpos.tolist() + p._qvel.tolist() for p in plants]
        self.joints = range(plants[0].nv)
        self.two = plants[0].nq == plants[0].nv == 2
        self.plants = plants

    def read(self, X: np.ndarray) -> None:
        X[:] = self.states

    def step(self, i: int, U: np.ndarray, active: list[int], check, said: _Messages) -> None:
        """Step every active run with its command U[b]; ``check(b, i, data)`` after a step
        that made MuJoCo say something (or the first)."""
        messages, first, steps, step = said.all, i == 0, self.steps, mujoco.mj_step
        commands, states, joints = U.tolist(), self.states, self.joints
        if self.two:  # the planar arm: the same operations as below, unrolled
            for b in active:
                model, d, ctrl, qpos, qvel, qfrc_c, record, rows, _, _ = steps[b]
                ctrl[0], ctrl[1] = commands[b]
                step(model, d)
                record[i, 0] = qfrc_c[0]
                record[i, 1] = qfrc_c[1]
                w0, w1 = rows[i]
                q0 = qpos[0] + w0
                q1 = qpos[1] + w1
                qpos[0] = q0
                qpos[1] = q1
                states[b] = [q0, q1, qvel[0], qvel[1]]
                if len(messages) > said.seen or first:
                    check(b, i, d)
            return
        for b in active:
            model, d, ctrl, qpos, qvel, qfrc_c, record, rows, noise_steps, q = steps[b]
            for j, u in enumerate(commands[b]):
                ctrl[j] = u
            step(model, d)
            for j in joints:
                record[i, j] = qfrc_c[j]
            if noise_steps is not None:  # many joints: one array sum, the same sums
                np.add(q, noise_steps[i], out=q)
            else:
                for j, increment in enumerate(rows[i]):
                    qpos[j] = qpos[j] + increment
            states[b] = qpos.tolist() + qvel.tolist()
            if len(messages) > said.seen or first:
                check(b, i, d)

    def finish(self, b: int, steps: int) -> None:
        self.plants[b]._step_index = steps  # the physics steps run b took, as Plant.step counts


class _PlantPhysics:
    """The physics of B plants of any kind: each run's own ``Plant.step`` and its
    ``Plant.recorder`` into a (B, n) row, as the single loop does."""

    def __init__(self, plants: list[Plant]) -> None:
        self.plants = plants

    def read(self, X: np.ndarray) -> None:
        for b, plant in enumerate(self.plants):
            plant.read(X[b])

    def finish(self, b: int, steps: int) -> None:
        pass  # each plant counted its own steps

    def step(self, i: int, U: np.ndarray, active: list[int], check, said: _Messages) -> None:
        for b in active:
            self.plants[b].step(U[b])
            check(b, i, self.plants[b].data)


def _loop(stacks: list[Stack], messages: list[str]) -> list[Result]:
    first = stacks[0]
    sched = first.schedule
    n_steps, dt = sched.n_steps, sched.dt
    rows, B, n, m = n_steps + 1, len(stacks), first.plant.n, first.plant.nu
    # Every run's x and u_cmd, one row per sample (each row written at once); each run's
    # trace gets its own contiguous copy at the end.
    xs = np.zeros((rows, B, n))
    us = np.zeros((rows, B, m))
    said = _Messages(messages, B)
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
    if _physics(first.plant) is not None:
        physics = _CartRollout(plants) if _CartRollout.usable(plants) else _CartPhysics(plants)
    elif _arm_physics(first.plant):
        physics = _ArmPhysics(plants)
    else:
        physics = _PlantPhysics(plants)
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
