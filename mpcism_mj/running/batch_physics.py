"""The physics of a batch of runs (``running.batch``): B plants stepped with their commands.

Three paths, chosen per batch (``physics_for``): the paper's cart through one ``mujoco.rollout``
call per physics step (``_CartRollout``) or a Python loop over its runs' datas with
``Plant.step``'s arithmetic inlined (``_CartPhysics``); the manipulator's loop with its
friction record and unmatched increments inlined (``_ArmPhysics``); each run's own
``Plant.step`` for any other plant (``_PlantPhysics``). Each has ``read(X)`` (every run's
state into X (B, n)), ``step(i, U, active, check, said)`` (the active runs' physics step i
with their commands U (B, m); ``check(b, i, data)`` where MuJoCo said something, and at the
first step) and ``finish(b, steps)``. ``Messages`` hands MuJoCo's messages to the run that
caused them. Exactness: the very operations of ``Plant.step`` run by run (bit for bit,
``tests/test_batch.py``).
"""

from __future__ import annotations

import math

import numpy as np

from mpcism_mj._mujoco import mujoco, rollout
from mpcism_mj.plant.disturbances import CoulombFriction, UnmatchedNoise
from mpcism_mj.plant.mujoco_plant import Plant


def cart_physics(plant: Plant) -> tuple | None:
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


class Messages:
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
    """The physics of B one-joint, one-input plants (``cart_physics``): each run's MuJoCo step
    in a Python loop over its own ``MjData`` with ``Plant.step``'s disturbance arithmetic,
    the cart's W sin(v) before the step, its Coulomb friction record and unmatched position
    increment after it; the states after the step kept as Python floats."""

    def __init__(self, plants: list[Plant]) -> None:
        self.steps = []
        for p in plants:
            w0, record, noise = cart_physics(p)  # type: ignore[misc]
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

    def step(self, i: int, U: np.ndarray, active: list[int], check, said: Messages) -> None:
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


def _shared_models(models: list[mujoco.MjModel]) -> list[mujoco.MjModel]:
    """``models`` with each model replaced by the first one of the same content (its saved
    bytes): the rollout steps runs of one model through one ``MjModel`` (fewer cache misses
    than one per run; the same computation, the models being equal)."""
    first: dict[bytes, mujoco.MjModel] = {}
    out = []
    for model in models:
        buffer = np.empty(mujoco.mj_sizeModel(model), dtype=np.uint8)
        mujoco.mj_saveModel(model, None, buffer)
        out.append(first.setdefault(buffer.tobytes(), model))
    return out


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
        self.loop = _CartPhysics(plants)
        self.models = [p.model for p in plants]
        self.stepped = _shared_models(self.models)
        B = len(plants)
        self.w0 = [e[7] for e in self.loop.steps]
        self.noise = np.stack([e[9] for e in self.loop.steps], axis=1)  # (n_steps, B)
        # all runs active: the rollout reads one buffer and writes the other, which becomes
        # the state once the unmatched increments are added (no copies)
        self._buffers = [np.zeros((B, 1, 3)), np.zeros((B, 1, 3))]
        self.state = self._buffers[0][:, 0]  # (B, 3): time, qpos, qvel of every run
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
            w0, record, noise = cart_physics(p)  # type: ignore[misc]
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
        self._models = [self.stepped[b] for b in active]
        self._w0 = np.array([self.w0[b] for b in active])
        self._controls = np.zeros((A, 1, 2))
        self._initial = np.zeros((A, 3))
        self._out = np.zeros((A, 1, 3))
        self._sensors = np.zeros((A, 1, 0))
        self._all = len(self.models) == A

    def step(self, i: int, U: np.ndarray, active: list[int], check, said: Messages) -> None:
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
            out = self._buffers[1] if state.base is self._buffers[0] else self._buffers[0]
            controls[:, 0, 0] = U[:, 0]
            noise = self.noise[i]
        else:
            initial[:] = state[active]
            controls[:, 0, 0] = U[active, 0]
            noise = self.noise[i, active]
        sin = math.sin
        # W sin(v): math.sin per run (NumPy's sin may round otherwise), then the products as
        # one array multiply (the same IEEE products as w0 * math.sin(v))
        np.multiply(self._w0, list(map(sin, initial[:, 2].tolist())), out=controls[:, 0, 1])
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
            np.add(new[:, 1], noise, out=new[:, 1])
            self.state = new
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


def arm_physics(plant: Plant) -> bool:
    """Whether ``Plant.step`` of this plant is its manipulator's fused path (Coulomb friction
    on more than one joint, then the unmatched noise on every position), which ``_ArmPhysics``
    inlines."""
    return plant._fused is None and plant._fused_arm is not None


class _ArmPhysics:
    """The physics of B manipulators (``arm_physics``): each run's MuJoCo step in a Python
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

    def step(self, i: int, U: np.ndarray, active: list[int], check, said: Messages) -> None:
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

    def step(self, i: int, U: np.ndarray, active: list[int], check, said: Messages) -> None:
        for b in active:
            self.plants[b].step(U[b])
            check(b, i, self.plants[b].data)


def physics_for(plants: list[Plant]):
    """The physics path of one batch's plants (the module docstring)."""
    if cart_physics(plants[0]) is not None:
        return _CartRollout(plants) if _CartRollout.usable(plants) else _CartPhysics(plants)
    if arm_physics(plants[0]):
        return _ArmPhysics(plants)
    return _PlantPhysics(plants)


__all__ = ["Messages", "arm_physics", "cart_physics", "never_constrained", "physics_for"]
