"""The controller protocol of the loop, and the blocks the MPC-based schemes share.

``Controller`` is the declared base (dm_control's ``Environment`` calls hooks on an ABC,
never ``getattr``). The loop (``mpcism_mj.running.loop``) calls, in order:

* ``reset(x0, trace)`` once: x0 (n,) the initial state; ``trace`` the run's preallocated
  per-sample arrays (``t`` (rows,), ``x`` (rows, n), ``u_cmd`` (rows, m)). A controller
  adds the fields it records itself (``u_mpc``, ``u_ism``, ``sigma``, ``update``, ...).
* ``step(i, x) -> u`` at every physics sample i = 0..n_steps with the measured x (n,), a
  read-only view of the trace's row i (a controller cannot rewrite the history it is
  given): returns the command u (m,) [N, N m] held over the next physics step. The plant
  saturates it at the true input bounds; the loop records it in ``u_cmd``. Its shape and
  type are checked once, at i = 0 (``check_command``: a ``ControllerError`` naming it).
* ``finish(samples)`` after the loop (``samples`` rows were simulated): move bulk records
  into the trace.
* ``counters()``: JSON-able counts of the run (MPC solves, fallbacks, monitors, ...);
  ``design_metrics()``: what the controller was designed with (K, P, radii; empty for a
  controller without an MPC); ``solve_us``: the MPC solve times [us] (empty without one).

The run's metrics (``mpcism_mj.running.metrics``) then ask, without reaching inside:

* ``mpc_design()``: the MPC design the controller has (its ``supervisor``'s), or None;
* ``run_metrics(trace)``: the controller's own metrics of the finished run's trace (the
  manipulator's inner loop reports its joint tracking and torques), {} by default.

``SimpleController`` is the short way for a user's own law ``u = law(t, x)``.
"""

from __future__ import annotations

from abc import ABC, abstractmethod
from typing import TYPE_CHECKING, Any, ClassVar, Protocol

import numpy as np

from mpcism_mj._memo import design_memo
from mpcism_mj.errors import ControllerError, SolverError, warn
from mpcism_mj.nominal.linear import zoh

if TYPE_CHECKING:
    from mpcism_mj.control.mpc import MPCDesign, MPCSolution


class Controller(ABC):
    """The loop's controller protocol (see the module docstring)."""

    #: inputs (m): set by the subclass (``build`` refuses a controller without it)
    m: int
    #: True for a controller that commands a manipulator's joint torques itself, without the
    #: inverse-dynamics loop (the nonlinear MPC, which reports the manipulator's metrics in
    #: its ``run_metrics``).
    drives_joint_torques: bool = False
    #: the MPC supervisor of an MPC-based controller (None: no MPC); its MPC's design is
    #: ``mpc_design()``
    supervisor: MPCSupervisor | None = None
    #: the trace fields of its own, key -> (kind, meaning), for their channels and units
    #: (``mpcism_mj.running.signals``: kinds "state", "input", "accel", "sliding",
    #: "state_norm", "flag", "index", "time"); the package's own fields are declared there
    signals: ClassVar[dict[str, tuple[str, str]]] = {}

    def reset(self, x0: np.ndarray, trace: dict[str, np.ndarray]) -> None:
        """Start a run from x0 (n,); keep ``trace`` to record into."""
        self.trace = trace

    @abstractmethod
    def step(self, i: int, x: np.ndarray) -> np.ndarray:
        """The command u (m,) for physics step i, from the measured x (n,)."""

    def finish(self, samples: int) -> None:  # noqa: B027 (optional hook, default: nothing)
        """After the loop: ``samples`` rows were simulated."""

    def counters(self) -> dict[str, Any]:
        return {}

    def design_metrics(self) -> dict[str, Any]:
        return {}

    def mpc_design(self) -> MPCDesign | None:
        """The MPC design of an MPC-based controller (its supervisor's), None without one."""
        return self.supervisor.mpc.design if self.supervisor is not None else None

    def run_metrics(self, trace: dict[str, np.ndarray]) -> dict[str, Any]:
        """The controller's own JSON-able metrics of a finished run, from its ``trace`` (the
        run's, with the applied ``u`` and ``x_ref``: ``Result.trace``); {} by default."""
        return {}

    @property
    def solve_us(self) -> list[float]:
        return []


class SimpleController(Controller):
    """A user's law u = ``law(t, x)`` (m,), evaluated at every physics step.

    Subclass and implement ``law``; ``dt`` [s] is the physics step (set by ``build``).
    """

    dt: float = 0.0

    def __init__(self, m: int) -> None:
        self.m = m
        self._u = np.zeros(m)

    @abstractmethod
    def law(self, t: float, x: np.ndarray) -> np.ndarray:
        """The input (m,) [N, N m] at time t [s] for the state x (n,)."""

    def step(self, i: int, x: np.ndarray) -> np.ndarray:
        u = self.law(i * self.dt, x)
        if i == 0:  # once, at the first sample: the law's output
            check_command(u, self.m, f"{type(self).__name__}.law(t, x)")
        self._u[:] = u
        return self._u


def command_problem(u: Any, m: int) -> str | None:
    """What is wrong with a command u for m inputs (None: it is an (m,) array of numbers)."""
    if u is None or isinstance(u, str | bytes):
        return repr(u) if u is None or len(u) < 40 else f"a {type(u).__name__}"
    try:
        array = np.asarray(u)
    except (TypeError, ValueError):  # a ragged list, an object NumPy cannot take
        return f"a {type(u).__name__} that is not an array"
    if array.dtype.kind not in "biuf":
        return f"an array of {array.dtype} ({type(u).__name__})"
    if array.shape != (m,):
        what = "a scalar" if array.ndim == 0 else f"shape {array.shape}"
        return f"{what} ({type(u).__name__})"
    return None


def check_command(u: Any, m: int, source: str, name: str = "u", units: str = "[N, N m]") -> None:
    """Raise a one-line ``ControllerError`` unless u is a command (m,) of numbers; ``source``
    names what returned it (``PD.step(i, x)``), ``name`` and ``units`` what it stands for."""
    problem = command_problem(u, m)
    if problem is not None:
        raise ControllerError(
            f"controller: {source} returned {problem}; it must return {name} of shape ({m},), "
            f"one number per input {units}"
        )


def check_controller(controller: Any, source: str) -> int:
    """The number of inputs m of a controller object, or a one-line ``ControllerError``
    saying what it is instead (a function, a class, an object without ``m``, a
    ``SimpleController`` whose ``__init__`` did not call ``super().__init__(m)``).
    ``source``: how the message names where it came from (``controller``, ``scheme 'lqr'``).
    """
    if not isinstance(controller, Controller):
        if isinstance(controller, type):
            what = f"the class {controller.__name__}; pass an instance, {controller.__name__}(...)"
        elif callable(controller):
            name = getattr(controller, "__name__", type(controller).__name__)
            what = (
                f"the function {name}; a controller is a mpcism_mj.Controller (for a law "
                f"u = f(t, x), subclass mpcism_mj.SimpleController and return it from law)"
            )
        else:
            what = f"a {type(controller).__name__}; expected a mpcism_mj.Controller"
        raise ControllerError(f"{source}: got {what}")
    name = type(controller).__name__
    if isinstance(controller, SimpleController) and not hasattr(controller, "_u"):
        raise ControllerError(
            f"{source}: {name}.__init__ must call super().__init__(m) (SimpleController sets "
            f"its number of inputs m there)"
        )
    m = getattr(controller, "m", None)
    if m is None:
        raise ControllerError(
            f"{source}: {name} has no m (its number of inputs); set self.m in its __init__"
        )
    if isinstance(m, bool) or not isinstance(m, int | np.integer) or m < 1:
        raise ControllerError(f"{source}: {name}.m must be a whole number >= 1, got {m!r}")
    return int(m)


class SupervisedMPC(Protocol):
    """What ``MPCSupervisor`` drives: an MPC with a design and a solve (``LinearMPC``,
    ``AllocatedMPC``, ``NonlinearMPC``).

    ``design``: its ``MPCDesign`` (horizon N, ``K`` (m, n), ``A_d`` (n, n), ``B_d`` (n, m),
    ``clip_input``); ``tracking``: whether it takes a reference window, then ``x_ref``
    ((N + 1) n,) and ``u_ref`` (N m,) hold the one of the next solve.
    """

    design: MPCDesign
    tracking: bool
    x_ref: np.ndarray
    u_ref: np.ndarray

    def solve(self, x0: np.ndarray, first_period: float | None = None) -> MPCSolution:
        """The FHOCP at the state x0 (n,): a solution with ``plan`` (N, m) and ``solve_us``;
        raises ``SolverError`` when it fails."""
        ...


class MPCSupervisor:
    """Calls the MPC and falls back when it fails: the previous plan shifted, then -K x.

    The shift is one period per failed call, which is right only when calls are one MPC
    period apart; ``shift_plans = False`` (the asynchronous MPC, called at trigger times)
    falls back to the auxiliary law at once. With a reference the auxiliary law is
    u_ref - K (x - x_ref). Counts solves, fallbacks (by reason) and solve times; warns once.
    """

    def __init__(self, mpc: SupervisedMPC, shift_plans: bool = True) -> None:
        self.mpc = mpc
        self.shift_plans = shift_plans
        self.n_solves = 0
        self.fallbacks = 0
        self.fallback_reasons: dict[str, int] = {}
        self.solve_us: list[float] = []
        self._plan: np.ndarray | None = None
        self._age = 0

    def plan(self, x: np.ndarray, first_period: float | None = None) -> np.ndarray:
        """A plan (N, m) for the state x (n,): the FHOCP's, or the fallback's."""
        self.n_solves += 1
        try:
            solution = self.mpc.solve(x, first_period)
        except SolverError as exc:
            return self._fallback(x, str(exc))
        self.solve_us.append(solution.solve_us)
        self._plan, self._age = solution.plan, 0
        return solution.plan

    def _fallback(self, x: np.ndarray, reason: str) -> np.ndarray:
        if self.fallbacks == 0:
            warn(f"MPC solve failed ({reason}); falling back", RuntimeWarning)
        self.fallbacks += 1
        self.fallback_reasons[reason] = self.fallback_reasons.get(reason, 0) + 1
        d = self.mpc.design
        self._age += 1
        if self.shift_plans and self._plan is not None and self._age < d.horizon:
            shifted = self._plan[self._age :]
            return np.vstack([shifted, np.repeat(shifted[-1:], self._age, axis=0)])
        return np.repeat(self.safe_input(x)[None, :], d.horizon, axis=0)

    def safe_input(self, x: np.ndarray) -> np.ndarray:
        """The safe law's input (m,) at the state x (n,): the auxiliary law, clipped to the
        MPC's input box (a nonlinear MPC's supervisor maps it through the inverse dynamics)."""
        d = self.mpc.design
        if self.mpc.tracking:
            n, m = d.A_d.shape[0], d.B_d.shape[1]
            return d.clip_input(self.mpc.u_ref[:m] - d.K @ (x - self.mpc.x_ref[:n]))
        return d.clip_input(-d.K @ x)

    def counters(self) -> dict:
        return {
            "n_mpc_solves": self.n_solves,
            "mpc_fallbacks": self.fallbacks,
            "mpc_fallback_reasons": dict(self.fallback_reasons),
        }


def mpc_design_metrics(design) -> dict[str, Any]:
    """What an MPC design reports in metrics.json (u bounds, tightening, terminal set, K, P)."""
    u_lo, u_hi = design.u_bounds[:, 0], design.u_bounds[:, 1]
    symmetric = np.allclose(-u_lo, u_hi)
    return {
        "mpc_u_bar": float(u_hi[0]) if symmetric and u_hi.size == 1 else design.u_bounds.tolist(),
        "tightening_gamma": design.gamma.tolist() if design.box else design.gamma,
        "tightening_lipschitz": design.lipschitz,
        "tightening_radii": (
            design.radii.tolist() if design.box else [float(r) for r in design.radii]
        ),
        "terminal_rho_f": design.rho_f,
        "terminal_polytope_rows": int(design.terminal_H.shape[0]),
        "K": design.K.tolist(),
        "P": design.P.tolist(),
        **(
            {"tightening_radii_aux_sup": float(design.aux_radii.max())}
            if design.aux_radii.size
            else {}
        ),
        **(
            {"intersample_margin": [float(v) for v in design.x_margin]}
            if design.x_margin.size
            else {}
        ),
    }


class NominalPropagator:
    """The nominal model (2) under a held input, over up to ``max_steps`` physics steps.

    x(j) = A_dt^j x_start + (sum_{l<j} A_dt^l) B_dt u for j = 0..max_steps, precomputed so
    that a whole hold interval costs one vectorised product instead of one per step.
    """

    def __init__(self, A_c: np.ndarray, B_c: np.ndarray, dt: float, max_steps: int) -> None:
        self.m = B_c.shape[1]
        self.powers, self.inputs = _propagation(A_c, B_c, dt, max_steps)

    def block(self, x_start: np.ndarray, u: np.ndarray, steps: int) -> np.ndarray:
        """States x(0..steps) (steps + 1, n) from x_start (n,) under the held input u (m,)."""
        if self.m == 1:
            return self.powers[: steps + 1] @ x_start + self.inputs[: steps + 1] * u[0]
        return self.powers[: steps + 1] @ x_start + self.inputs[: steps + 1] @ u


@design_memo
def _propagation(
    A_c: np.ndarray, B_c: np.ndarray, dt: float, max_steps: int
) -> tuple[np.ndarray, np.ndarray]:
    """A_dt^j (max_steps + 1, n, n) and sum_{l<j} A_dt^l B_dt ((max_steps + 1, n) for one
    input, else (max_steps + 1, n, m)) of ``NominalPropagator``."""
    A_dt, B_dt = zoh(A_c, B_c, dt)
    n, m = B_c.shape
    powers = np.empty((max_steps + 1, n, n))
    powers[0] = np.eye(n)
    for j in range(1, max_steps + 1):
        powers[j] = A_dt @ powers[j - 1]
    if m == 1:  # one input: the vector recursion, as the single-input code had it
        inputs = np.empty((max_steps + 1, n))
        inputs[0] = 0.0
        for j in range(1, max_steps + 1):
            inputs[j] = A_dt @ inputs[j - 1] + B_dt[:, 0]
    else:
        inputs = np.empty((max_steps + 1, n, m))
        inputs[0] = 0.0
        for j in range(1, max_steps + 1):
            inputs[j] = A_dt @ inputs[j - 1] + B_dt
    return powers, inputs
