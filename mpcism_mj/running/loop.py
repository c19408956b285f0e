"""The multirate loop: read the plant, step the controller, record, step physics.

Boring on purpose, and it knows no scheme: it drives any ``Controller``
(``mpcism_mj.control.base``). All rates were checked when the stack was built; here only
step counts are compared. MuJoCo resets itself on a non-finite or exploding state and
reports a warning through its user-warning callback; the loop captures those messages
(nothing is printed or logged to a file), looks at them after every physics step and
stops the run at the step the bad state happened, before MuJoCo's reset state enters the
trace: reported, never hidden.

Sensing and actuation as on hardware (``mpcism_mj.plant.sensing``, ``.actuation``): with a
sensing stage the loop reads the true x into the trace's ``x`` and gives the controller the
measurement, its row of ``x_meas``; with an actuation stage the command reaches the plant
delayed and lagged. Each stage is chosen once, before the loop: without them the loop is the
ideal one, at no extra cost per step.
"""

from __future__ import annotations

import sys
import time
from dataclasses import dataclass, field
from typing import Any

import numpy as np
from tqdm import tqdm

from mpcism_mj._mujoco import mujoco
from mpcism_mj._threads import one_blas_thread
from mpcism_mj.control.base import check_command
from mpcism_mj.control.belief import warn_if_outside_guarantee
from mpcism_mj.plant.mujoco_plant import BAD_STATE_WARNINGS
from mpcism_mj.running import signals as signals_mod
from mpcism_mj.running.stack import Stack


@dataclass
class Result:
    """What a run produced: the per-sample trace and the controller's counters.

    ``trace`` arrays have one row per physics sample i = 0..n_steps (t = 0..duration):
    ``t`` (rows,) [s], ``x`` (rows, n) the true state, ``u_cmd`` (rows, m) the commanded
    input, ``u`` (rows, m) the applied (saturated; delayed and lagged with an actuation stage)
    input, ``w_m`` (rows, m) the true matched disturbance, ``x_ref`` (rows, n) with a
    reference, ``x_meas`` (rows, n) what the controller saw, with a sensing stage only, and
    the controller's own fields.
    """

    trace: dict[str, np.ndarray]
    counters: dict
    solve_us: np.ndarray  # successful MPC solve times [us]
    wall_s: float  # simulation loop only
    sim_s: float
    status: str = "ok"  # or "diverged: ..."
    samples: int = 0  # rows actually simulated (< n_steps + 1 only when diverged)
    state_names: tuple[str, ...] = ()
    state_units: tuple[str, ...] = ()
    input_names: tuple[str, ...] = ()
    input_units: tuple[str, ...] = ()
    warnings: list[str] = field(default_factory=list)  # MuJoCo's, captured
    #: every trace field's channels, unit and meaning (``running.signals``), in trace order
    signals: dict[str, signals_mod.Signal] = field(default_factory=dict)
    #: a run read back from its folder (``mpcism_mj.load``): its metrics.json and config
    metrics: dict[str, Any] | None = None
    config: Any = None
    figure_info: Any = None  # its plots.FigureInfo

    def to_dataframe(self) -> Any:
        """The trace as a pandas DataFrame: one column per channel of every field, its unit
        in the name (``x[slide position] [m]``, ``v[shoulder] [rad/s^2]``, ``t [s]``), from
        ``signals``."""
        import pandas as pd

        described = self.signals
        if set(described) != set(self.trace):  # a Result made by hand: the names it carries
            names = (self.state_names, self.state_units, self.input_names, self.input_units)
            described = signals_mod.describe(self.trace, signals_mod.channels(*names))
        columns: dict[str, np.ndarray] = {}
        for key, value in self.trace.items():
            signal = described[key]
            if value.ndim == 1:
                columns[signal.column()] = value
                continue
            for j in range(value.shape[1]):
                columns[signal.column(j)] = value[:, j]
        return pd.DataFrame(columns)

    def plot(self, info: Any = None) -> list[Any]:
        """The run's figures as open matplotlib figures, for a notebook (states, inputs, and
        where the trace has them tracking, updates and sliding): ``info`` a
        ``plots.FigureInfo`` (the bounds and title), by default the one the run folder stored
        (``mpcism_mj.load``)."""
        from mpcism_mj.running import plots

        info = info if info is not None else self.figure_info
        if info is None:
            raise ValueError("Result.plot: give a plots.FigureInfo (results.figure_info(stack))")
        return plots.figures(self.trace, info)


def channels_of(stack: Stack) -> signals_mod.Channels:
    """The model's names and units the trace's signals take (``running.signals``)."""
    info = stack.info
    return signals_mod.channels(
        info.state_names, info.state_units, info.input_names, info.input_units
    )


def declared_signals(controller: Any) -> dict[str, tuple[str, str]]:
    """The trace fields a controller declared (``Controller.signals``), a wrapper's inner
    controller's included."""
    out: dict[str, tuple[str, str]] = {}
    while controller is not None:
        out = {**getattr(controller, "signals", {}), **out}
        controller = getattr(controller, "inner", None)
    return out


def simulate(stack: Stack, progress: bool = False) -> Result:
    """Run the stack from x0 over sim.duration; return the trace and counters.

    A stack runs once (its controller, network and solvers carry the run's state): build a
    new one for the next run. ``progress``: a bar on stderr for runs longer than a second,
    only when stderr is a terminal (``"always"`` forces it).
    """
    if stack.ran:
        raise RuntimeError("this Stack has already run; build a new one (mpcism_mj.build) per run")
    stack.ran = True
    messages: list[str] = []  # MuJoCo's warnings, kept instead of printed / logged to a file
    previous = mujoco.get_mju_user_warning()
    mujoco.set_mju_user_warning(messages.append)
    try:
        with one_blas_thread():  # small matrices: one thread (README, Speed)
            return _simulate(stack, progress, messages)
    finally:
        mujoco.set_mju_user_warning(previous)


def bad_state(data: mujoco.MjData, messages: list[str]) -> str | None:
    """The reason if one of MuJoCo's bad-state warnings was raised on ``data``, else None."""
    counts = data.warning.number
    if any(counts[w] for w in BAD_STATE_WARNINGS):
        return messages[-1]
    return None


def diverged(i: int, dt: float, reason: str) -> str:
    """The status of a run whose physics step i (dt [s]) ended in MuJoCo's bad state."""
    return f"diverged before t = {(i + 1) * dt:.4f} s: MuJoCo: {reason}"


def _simulate(stack: Stack, progress: bool | str, messages: list[str]) -> Result:
    plant, ctrl, sched = stack.plant, stack.controller, stack.schedule
    n_steps, m = sched.n_steps, plant.nu
    rows = n_steps + 1
    trace = {
        "t": np.arange(rows) * sched.dt,
        "x": np.zeros((rows, plant.n)),
        "u_cmd": np.zeros((rows, m)),
    }
    tx, tu = trace["x"], trace["u_cmd"]
    read, control, actuate = plant.recorder(tx), ctrl.step, plant.step  # the hot path
    # Sensing and actuation as on hardware (issue 15): a stage only when the stack has one,
    # chosen here once; without them the loop below is the ideal one, the controller gets
    # the trace's own x row.
    seen, x_start = tx, stack.x0
    if stack.sensing is not None:
        seen = trace["x_meas"] = np.zeros_like(tx)
        read = stack.sensing.bind(tx, read, seen)
        x_start = stack.sensing.start(stack.x0)
    if stack.actuation is not None:
        actuate = stack.actuation.bind(tu, plant.step)
    if stack.belief is not None and stack.design_bounds is not None:  # a designed stack
        warn_if_outside_guarantee(stack.belief)
    # The controller reads x through a second, read-only view of the trace: a controller
    # that writes into its x (or x0) gets NumPy's "read-only" error instead of rewriting
    # the recorded history.
    seen_x = seen.view()
    seen_x.flags.writeable = False
    x0 = x_start.view()
    x0.flags.writeable = False
    plant.reset(stack.x0)
    ctrl.reset(x0, trace)
    status, samples = "ok", rows
    show = progress == "always" or (progress and sys.stderr.isatty())
    bar = tqdm(total=n_steps, unit="step", delay=1.0, disable=not show, leave=False)
    chunk = max(1, n_steps // 100)
    said = 0  # MuJoCo messages already looked at
    name = type(ctrl).__name__
    start = time.perf_counter()
    try:  # a signal or an error inside the loop: the bar is cleared before anything is said
        for i in range(rows):
            read(i)  # the plant is read straight into the trace's row i (and x_meas's)
            u = control(i, seen_x[i])
            if i == 0:  # the command's shape and type, once
                check_command(u, m, f"{name}.step(i, x)")
            tu[i] = u
            if i < n_steps:
                actuate(u)
                if len(messages) > said:  # MuJoCo said something during this step
                    said = len(messages)
                    reason = bad_state(stack.plant.data, messages)
                    if reason is not None:
                        status = diverged(i, sched.dt, reason)
                        samples = i + 1  # the state after this step is MuJoCo's reset: drop it
                        break
            if show and i % chunk == 0:
                bar.n = i
                bar.refresh()
    finally:
        bar.close()
    wall = time.perf_counter() - start
    ctrl.finish(samples)
    return finished(stack, trace, Ending(status, samples, wall, messages))


@dataclass(frozen=True)
class Ending:
    """How a run's loop ended: its status, the rows it simulated, the loop's wall time [s]
    and MuJoCo's messages during it."""

    status: str
    samples: int
    wall_s: float
    messages: list[str]


def finished(stack: Stack, trace: dict[str, np.ndarray], end: Ending) -> Result:
    """The ``Result`` of a run whose loop ended as ``end`` says, its controller finished:
    the trace cut to the simulated rows, with the applied input, w_m and x_ref (also the
    batched loop's, ``running.batch``)."""
    sched, plant, ctrl = stack.schedule, stack.plant, stack.controller
    samples, status, wall, messages = end.samples, end.status, end.wall_s, end.messages
    if samples < sched.n_steps + 1:
        trace = {k: v[:samples] for k, v in trace.items()}
    # The applied input: the command saturated at the true bounds, as MuJoCo's ctrlrange does
    # (delayed and lagged as the actuators did, with an actuation stage).
    if stack.actuation is not None:
        trace["u"] = stack.actuation.applied(trace["u_cmd"], stack.u_bounds)
    else:
        trace["u"] = np.clip(trace["u_cmd"], stack.u_bounds[:, 0], stack.u_bounds[:, 1])
    trace["w_m"] = plant.matched_trace(trace["x"])
    if not stack.reference.is_zero:
        trace["x_ref"] = stack.reference.states(trace["t"])
    info = stack.info
    return Result(
        trace=trace,
        counters=ctrl.counters(),
        solve_us=np.array(ctrl.solve_us),
        wall_s=wall,
        sim_s=max(samples - 1, 0) * sched.dt,
        status=status,
        samples=samples,
        state_names=info.state_names,
        state_units=info.state_units,
        input_names=info.input_names,
        input_units=info.input_units,
        warnings=list(messages),
        signals=signals_mod.describe(trace, channels_of(stack), declared_signals(ctrl)),
    )
