"""Controller files: TOML in, validated frozen dataclasses out.

A controller file describes one controller stack and one scenario. Every key is checked
where it enters: unknown keys, wrong types and out-of-range values raise ``ConfigError``
with the dotted key in the message. ``--set KEY=VALUE`` overrides are applied to the raw
tables before validation, so they are checked exactly like the file.
"""

from __future__ import annotations

import dataclasses
import functools
import math
import tomllib
import types
import typing
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

from mpcism_mj.errors import ConfigError
from mpcism_mj.registry import SCENARIOS
from mpcism_mj.registry import SCHEMES as SCHEME_REGISTRY
from mpcism_mj.resources import controller_path

# Sections only one scheme reads; setting them for another scheme is an error.
SCHEME_SECTIONS = {
    "discrete_ism": "multirate",
    "allocation": "multirate",
    "trigger": "event_triggered",
    "network": "event_triggered",
    "tube": "tube_mpc",
    "nmpc": "nmpc",  # nonlinear MPC on the arm (issue 17)
}
ISM_VARIANTS = ("sign", "boundary", "filtered")
TERMINAL_SETS = ("polytope", "ellipsoid", "none")
DESIGNS = ("robust", "nominal")
TIGHTENINGS = ("ball", "box")
ALLOCATION_RULES = ("feasibility", "threshold")
NOMINAL_INPUTS = ("total", "mpc")
DELAY_KINDS = ("fixed", "uniform")
QP_SOLVERS = ("daqp", "qrqp", "osqp", "qpoases", "proxqp", "highs")
REFERENCE_KINDS = ("none", "setpoint", "step", "sinusoid", "min_jerk")
# --- manipulator (issue 9, docs/manipulator.md): inner loop and video -------------------------
INNER_LOOP_KINDS = ("none", "inverse_dynamics")
OUTER_LAWS = ("scheme", "pd")
VIDEO_KINDS = ("auto", "mp4", "filmstrip", "none")
MAX_FPS = 240.0  # [1/s] video.fps: beyond a display's rate a replay only costs render time
# --- end manipulator --------------------------------------------------------------------------
NMPC_SOLVERS = ("ipopt", "fatrop")  # nonlinear MPC (issue 17): CasADi nlpsol plugins
# --- sensing and actuation (issue 15, docs/realism.md) ----------------------------------------
NOISE_KINDS = ("gaussian", "uniform")
VELOCITY_ESTIMATES = ("true", "difference", "filtered")
# --- end sensing and actuation ----------------------------------------------------------------


# Keys that moved: what the design assumes is declared in [assume] (the belief), apart from
# the sections that make the plant (the truth).
MOVED = {
    "inner_loop.payload_bound": "assume.payload_mass (the payload the design allows for) [kg]",
    "discrete_ism.matched_bound": "assume.matched_amplitude (the W the design assumes)",
    "discrete_ism.delta": "assume.matched_change (the design bound of w_m's change per ISM step)",
}


def _positive(key: str, value: float) -> None:
    if not value > 0:
        raise ConfigError(f"{key} must be > 0, got {value}")


def _nonnegative(key: str, value: float) -> None:
    if not value >= 0:
        raise ConfigError(f"{key} must be >= 0, got {value}")


def _one_of(key: str, value: str, options: tuple[str, ...]) -> None:
    if value not in options:
        raise ConfigError(f"{key} must be one of {list(options)}, got '{value}'")


ACTUATIONS = ("as_is", "torque")


@dataclass(frozen=True)
class PlantConfig:
    """The MuJoCo plant: ``model`` is a name in ``models/`` or a path to an MJCF file.

    ``payload_mass`` [kg]: a point mass at the model's site ``payload_site`` (default
    ``tip``), added to the plant's MjModel only (the nominal model does not know it); 0 = none.
    ``actuation``: ``as_is`` (the MJCF's actuators, which must be plain motors) or ``torque``
    (position and velocity servos and affine ``<general>`` actuators become torque motors on
    the same joints, their ``forcerange``, else the joint's ``actuatorfrcrange``, the new
    ``ctrlrange``; edited in memory, the file is not touched: ``mpcism_mj.plant.mjcf``).
    """

    model: str = "cart_spring_damper"
    payload_mass: float = 0.0  # manipulator (issue 9)
    payload_site: str = "tip"
    actuation: str = "as_is"

    def __post_init__(self) -> None:
        _nonnegative("plant.payload_mass", self.payload_mass)
        _one_of("plant.actuation", self.actuation, ACTUATIONS)
        if not self.payload_site:
            raise ConfigError("plant.payload_site must name a site of the model, got ''")


@dataclass(frozen=True)
class SimConfig:
    """Run length [s], random seed, initial state x0 (n,) [q, v] and progress display.

    ``x0`` empty: the origin. An x0 outside the true state bounds is refused unless
    ``allow_infeasible_x0`` (a run that starts violating its constraints says nothing about
    the controller).
    """

    duration: float = 10.0
    seed: int = 0
    x0: tuple[float, ...] = ()
    progress: bool = True
    allow_infeasible_x0: bool = False

    def __post_init__(self) -> None:
        _positive("sim.duration", self.duration)
        _nonnegative("sim.seed", self.seed)


@dataclass(frozen=True)
class RatesConfig:
    """Periods [s]. ``ism_period`` 0 means every physics step; the physics step is the MJCF's."""

    ism_period: float = 0.0
    mpc_period: float = 0.2

    def __post_init__(self) -> None:
        _nonnegative("rates.ism_period", self.ism_period)
        _positive("rates.mpc_period", self.mpc_period)


@dataclass(frozen=True)
class ConstraintsConfig:
    """True constraints (6)-(7), per state and per input.

    States: ``x_min[j] <= x_j <= x_max[j]``; ``x_max`` empty takes the MJCF's ``jnt_range``
    for the positions (velocities must then be bounded by the file); ``x_min`` empty is
    -x_max. Inputs: ``u_min[j] <= u_j <= u_max[j]`` [N, N m], one value for every input or
    one per input; empty takes the MJCF's ``actuator_ctrlrange``; ``u_min`` empty is
    -u_max. The file may tighten the MJCF's limits, never loosen them.
    """

    x_max: tuple[float, ...] = ()
    x_min: tuple[float, ...] = ()
    u_max: tuple[float, ...] = ()
    u_min: tuple[float, ...] = ()


@dataclass(frozen=True)
class MPCConfig:
    """Discrete FHOCP (28): horizon N, weights Q (n, n) and R (m, m), QP backend, terminal set.

    ``gamma`` is the one-step residual-uncertainty bound used by the tightening (27); a
    negative value means "derive it from the disturbances' bounds". ``design``: 'robust'
    (the guarantees of ``docs/guarantees.md``: gamma with the ISM's re-injection, deficit,
    chattering and integration terms; the terminal set with the shifted-plan margin) or
    'nominal' (the design before: gamma from the unmatched bound on the positions only, the
    nominal terminal set; constraints then kept by margin, not by construction).
    ``intersample`` (robust design): the box is tightened by the residual's sup over a period
    plus the hold's excursion (T^2/8) sup |x''|, so the constraints hold between the sampling
    instants too (docs/guarantees.md); false keeps them at the instants only.
    ``tightening``: 'ball' (15), every bound moved in by the Euclidean radius r_k, or 'box':
    the residual bounded per state component and the radii propagated componentwise
    (r_{k+1} = r_k + |A_d^k| gamma), for states of different units and scales (the arm's
    joint angles and velocities).
    """

    horizon: int = 3
    Q: tuple[tuple[float, ...], ...] = ()  # empty: identity (n, n)
    R: tuple[tuple[float, ...], ...] = ()  # empty: identity (m, m)
    solver: str = "daqp"
    terminal: str = "polytope"
    tighten: bool = True
    gamma: float = -1.0
    design: str = "robust"
    intersample: bool = True
    tightening: str = "ball"

    def select_gamma(self, derived: Callable[[], float]) -> float:
        """gamma for the tightening: 0 without tightening, else ``gamma`` if >= 0, else the
        scheme's derived bound (``derived()``, evaluated only then)."""
        if not self.tighten:
            return 0.0
        return self.gamma if self.gamma >= 0 else derived()

    def __post_init__(self) -> None:
        if self.horizon < 1:
            raise ConfigError(f"mpc.horizon must be >= 1, got {self.horizon}")
        _one_of("mpc.solver", self.solver, QP_SOLVERS)
        _one_of("mpc.terminal", self.terminal, TERMINAL_SETS)
        _one_of("mpc.design", self.design, DESIGNS)
        _one_of("mpc.tightening", self.tightening, TIGHTENINGS)
        for key, matrix in (("mpc.Q", self.Q), ("mpc.R", self.R)):
            if matrix and any(len(row) != len(matrix) for row in matrix):
                raise ConfigError(f"{key} must be a square matrix (list of rows), got {matrix}")


@dataclass(frozen=True)
class ISMConfig:
    """Continuous-time ISM (10)-(13): u_ISM = -Umax sgn((G B)^-1 Sigma), Sigma = G x - phi.

    ``Umax`` [N, N m]: one value for every input or one per input. ``G`` (m, n): the sliding
    rows, a list of m rows (or, for one input, one row as a flat list); empty: G = B' (the
    choice that does not amplify unmatched terms). ``variant``: 'sign' (13), 'boundary'
    (sat(Sigma/delta)), 'filtered' (first-order filter of the sign with time constant
    ``filter_tau`` [s], the equivalent control). ``realign``: with ``mpc.design = 'robust'``,
    phi <- G x at every MPC instant (Sigma restarts from 0 there; docs/guarantees.md).
    """

    enabled: bool = True
    Umax: tuple[float, ...] = (1.0,)
    G: tuple[Any, ...] = ()
    variant: str = "sign"
    delta: float = 0.01
    filter_tau: float = 0.005
    realign: bool = True

    def __post_init__(self) -> None:
        for j, value in enumerate(self.Umax):
            _positive(f"ism.Umax[{j}]" if len(self.Umax) > 1 else "ism.Umax", value)
        if not self.Umax:
            raise ConfigError("ism.Umax must be a number or a list of numbers, got []")
        _one_of("ism.variant", self.variant, ISM_VARIANTS)
        _positive("ism.delta", self.delta)
        _positive("ism.filter_tau", self.filter_tau)


@dataclass(frozen=True)
class DisturbanceConfig:
    """What the controller does not know (``mpcism_mj.plant.disturbances``).

    ``kind``: a registered disturbance kind ('paper': matched w_m_j = matched_amplitude_j *
    sin(v_j) as a generalized force through the actuation; 'friction': MuJoCo Coulomb
    friction ``frictionloss`` [N, N m] per joint as the matched disturbance; 'constant': a
    constant matched force w_m = matched_amplitude; 'none'). Every kind but 'none' adds the
    unmatched |w_u| <= unmatched_bound [m/s, rad/s] on each position derivative, uniform
    random per physics step from ``sim.seed``. ``damping`` [N s/m, N m s/rad] is extra
    viscous damping on the joints, in the plant only. Each value: one for every channel or
    one per channel. Adversarial kinds, at the declared bounds matched_amplitude and
    unmatched_bound (``docs/guarantees.md``): 'constant_sign' (both constant, sign
    ``sign``), 'aligned' (w_m with the velocity, w_u outward from the origin), 'switching'
    (bang-bang every ``switch_period`` [s], first with ``sign``), 'worst_margin' (both push
    the state with the smallest constraint margin towards its bound). A kind that does not
    read ``sign`` refuses sign = -1 when the disturbances are built.
    """

    kind: str = "paper"
    matched_amplitude: tuple[float, ...] = (1.0,)
    unmatched_bound: tuple[float, ...] = (0.02,)
    frictionloss: tuple[float, ...] = (0.3,)
    damping: tuple[float, ...] = (0.0,)
    sign: float = 1.0
    switch_period: float = 0.5

    def __post_init__(self) -> None:
        if self.sign not in (1.0, -1.0):
            raise ConfigError(f"disturbance.sign must be 1 or -1, got {self.sign}")
        _positive("disturbance.switch_period", self.switch_period)
        for key in ("matched_amplitude", "unmatched_bound", "frictionloss", "damping"):
            values = getattr(self, key)
            if not values:
                raise ConfigError(f"disturbance.{key} must be a number or a list, got []")
            for value in values:
                _nonnegative(f"disturbance.{key}", value)


MATCHED_KINDS = ("any", "paper", "constant", "switching")


@dataclass(frozen=True)
class AssumeConfig:
    """What the design may know of the uncertainty: the belief, apart from the truth.

    The design (gamma, the radii, the tightening, the terminal set, the v box and eta's bound,
    the U_max checks) reads this section and the nominal model only; ``[plant]``,
    ``[disturbance]`` (and ``[sensing]``, ``[actuation]``) make the plant and nothing else.
    Every run measures whether the truth lay inside this belief (``within_assumption``).

    Per-channel values, one for every channel or one per channel; empty (or < 0 for a
    scalar) means undeclared, and a design that needs an undeclared bound is refused:

    * ``matched_amplitude`` (m,) [N, N m]: |w_m_j| <= W_j, the matched force besides friction
      and damping (the paper's W_m);
    * ``unmatched_bound`` (nq,) [m/s, rad/s]: |w_u_i| on the position derivatives;
    * ``frictionloss`` (nv,) [N, N m]: Coulomb friction on each joint (matched through the
      actuation; an unactuated joint must have none);
    * ``damping`` (nv,) [N s/m, N m s/rad]: extra viscous damping on each joint, a matched
      force of at most damping_j |v_j|max;
    * ``payload_mass`` [kg]: the largest payload at the model's payload site (manipulators);
    * ``matched_kind``: what is known of w_m's shape, for the multirate design's bound of its
      change between two ISM steps: 'any' (nothing: a reversal every step, 2 W), 'paper'
      (W sin(v): its rate follows from the dynamics), 'constant' (no change), 'switching'
      (piecewise constant, reversals at least ``reversal_interval`` [s] apart);
    * ``matched_change`` (m,) [N, N m]: that change bound given directly (empty: from the kind);
    * ``noise`` (n,): the measurement error bound on each state, and ``delay`` [s] the
      sensing-to-actuation delay; the guarantee of ``docs/guarantees.md`` is derived for exact,
      undelayed measurement (0, the default), so a value > 0 is held against the sensors and
      actuators of the run (``[sensing]``, ``[actuation]``: Gaussian noise as 3 sigma, a lag
      as its time constant) and the run warns once that the guarantee does not cover it.
    """

    matched_amplitude: tuple[float, ...] = ()
    unmatched_bound: tuple[float, ...] = ()
    frictionloss: tuple[float, ...] = ()
    damping: tuple[float, ...] = ()
    payload_mass: float = -1.0
    matched_kind: str = "any"
    matched_change: tuple[float, ...] = ()
    reversal_interval: float = 0.0
    noise: tuple[float, ...] = (0.0,)
    delay: float = 0.0

    def __post_init__(self) -> None:
        _one_of("assume.matched_kind", self.matched_kind, MATCHED_KINDS)
        for key in (
            "matched_amplitude",
            "unmatched_bound",
            "frictionloss",
            "damping",
            "matched_change",
            "noise",
        ):
            for value in getattr(self, key):
                _nonnegative(f"assume.{key}", value)
        _nonnegative("assume.reversal_interval", self.reversal_interval)
        _nonnegative("assume.delay", self.delay)
        if self.matched_kind == "switching" and not self.reversal_interval > 0:
            raise ConfigError(
                "assume.reversal_interval must be > 0 with assume.matched_kind = 'switching' "
                "(the shortest time between two reversals of w_m) [s]"
            )


# --- sensing and actuation (issue 15, docs/realism.md) ----------------------------------------
def _nonnegative_channels(key: str, values: tuple[float, ...]) -> None:
    if not values:
        raise ConfigError(f"{key} must be a number or a list of numbers, got []")
    for value in values:
        _nonnegative(key, value)


def _whole_steps(key: str, value: int) -> None:
    if value < 0:
        raise ConfigError(f"{key} must be a whole number of physics steps >= 0, got {value}")


@dataclass(frozen=True)
class SensingConfig:
    """How the controller measures the state: the truth of the sensors, never the design's.

    ``noise``: white noise on each measured state, per state (n,) or one for all [m, rad,
    m/s, rad/s]: the standard deviation (``noise_kind = 'gaussian'``) or the half-width of a
    uniform (``'uniform'``); with an estimated velocity only the positions are measured, so
    the noise is on them. ``quantization`` (nq,) [m, rad]: encoder resolution, q_meas = res
    round(q / res) (0: none). ``velocity``: 'true' (measured with the noise), 'difference'
    (backward difference of the measured positions over one physics step) or 'filtered' (its
    first-order low-pass, time constant ``velocity_tau`` [s]). ``delay``: whole physics steps
    between measuring and the controller seeing it. Own random stream from ``sim.seed``.
    Default: the exact, undelayed state (``mpcism_mj.plant.sensing``).
    """

    noise: tuple[float, ...] = (0.0,)
    noise_kind: str = "gaussian"
    quantization: tuple[float, ...] = (0.0,)
    velocity: str = "true"
    velocity_tau: float = 0.01
    delay: int = 0

    @property
    def on(self) -> bool:
        """Whether any non-ideality is set (the loop then has a sensing stage)."""
        return (
            any(self.noise) or any(self.quantization) or self.velocity != "true" or self.delay > 0
        )

    def __post_init__(self) -> None:
        _nonnegative_channels("sensing.noise", self.noise)
        _one_of("sensing.noise_kind", self.noise_kind, NOISE_KINDS)
        _nonnegative_channels("sensing.quantization", self.quantization)
        _one_of("sensing.velocity", self.velocity, VELOCITY_ESTIMATES)
        _positive("sensing.velocity_tau", self.velocity_tau)
        if self.velocity != "filtered" and self.velocity_tau != 0.01:
            raise ConfigError(
                f"sensing.velocity_tau applies to sensing.velocity = 'filtered' only, not "
                f"'{self.velocity}'"
            )
        _whole_steps("sensing.delay", self.delay)


@dataclass(frozen=True)
class ActuationConfig:
    """How the command reaches the plant: the truth of the actuators, never the design's.

    ``delay``: whole physics steps between the command and the plant (the actuator applies 0
    until the first command arrives). ``lag`` (m,) [s]: a first-order actuator time constant
    per input, or one for all (0: none), MuJoCo's own actuator dynamics on the plant's model
    (``mpcism_mj.plant.actuation``). Default: the command acts at once.
    """

    delay: int = 0
    lag: tuple[float, ...] = (0.0,)

    @property
    def on(self) -> bool:
        """Whether any non-ideality is set (the loop then has an actuation stage)."""
        return self.delay > 0 or any(self.lag)

    def __post_init__(self) -> None:
        _whole_steps("actuation.delay", self.delay)
        _nonnegative_channels("actuation.lag", self.lag)


# --- end sensing and actuation ----------------------------------------------------------------


@dataclass(frozen=True)
class ReferenceConfig:
    """The reference the MPC tracks (regulation to the origin when ``kind = 'none'``).

    Values are per state (n entries) or per position (nq entries, velocities then follow):
    'setpoint': x_ref = ``value``; 'step': ``initial`` (default 0) until ``start`` [s], then
    ``value``; 'sinusoid': q_ref = ``offset`` + ``amplitude`` sin(2 pi ``frequency`` t +
    ``phase``) per position (frequency [Hz], phase [rad]), v_ref its derivative;
    'min_jerk': point to point from ``initial`` (default: the positions of sim.x0) to ``value``
    over [``start``, ``start`` + ``duration``], q = q0 + (q1 - q0)(10 s^3 - 15 s^4 + 6 s^5),
    v_ref its derivative. The MPC's input reference is the nominal input that holds x_ref.
    """

    kind: str = "none"
    value: tuple[float, ...] = ()
    initial: tuple[float, ...] = ()
    start: float = 0.0
    duration: float = 1.0
    amplitude: tuple[float, ...] = ()
    frequency: tuple[float, ...] = ()
    phase: tuple[float, ...] = ()
    offset: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        _one_of("reference.kind", self.kind, REFERENCE_KINDS)
        _nonnegative("reference.start", self.start)
        _positive("reference.duration", self.duration)
        for j, f in enumerate(self.frequency):
            _nonnegative(f"reference.frequency[{j}]", f)


# --- manipulator (issue 9, docs/manipulator.md) -----------------------------------------------
@dataclass(frozen=True)
class InnerLoopConfig:
    """Inverse-dynamics inner loop of a manipulator (``mpcism_mj.control.inner_loop``).

    ``kind = 'inverse_dynamics'``: tau = M_hat(q) v + n_hat(q, qdot) from the nominal model,
    and the scheme (or ``outer = 'pd'``: the computed-torque PD v = qdd_ref + pd_kd (qd_ref -
    qd) + pd_kp (q_ref - q), no MPC, no ISM) is designed on the decoupled double integrators
    qddot = v. ``v_max`` [rad/s^2]: the box |v_j| <= v_max_j for v = v_MPC + v_ISM, one value or
    one per joint; empty: derived from the torque limits over the joint and velocity box
    (checked when given). ``grid``: samples per joint of the joint box for the bounds on M and
    n. The payload, friction and damping the design allows for are declared in ``[assume]``.
    """

    kind: str = "none"
    v_max: tuple[float, ...] = ()
    grid: int = 13
    outer: str = "scheme"
    pd_kp: tuple[float, ...] = (100.0,)
    pd_kd: tuple[float, ...] = (20.0,)

    def __post_init__(self) -> None:
        _one_of("inner_loop.kind", self.kind, INNER_LOOP_KINDS)
        _one_of("inner_loop.outer", self.outer, OUTER_LAWS)
        for j, value in enumerate(self.v_max):
            key = f"inner_loop.v_max[{j}]" if len(self.v_max) > 1 else "inner_loop.v_max"
            _positive(key, value)
        for key in ("pd_kp", "pd_kd"):
            if not getattr(self, key):
                raise ConfigError(f"inner_loop.{key} must be a number or a list, got []")
            for value in getattr(self, key):
                _nonnegative(f"inner_loop.{key}", value)
        if self.grid < 2:
            raise ConfigError(f"inner_loop.grid must be >= 2, got {self.grid}")
        if self.kind == "none":  # field defaults (an instance here would recurse)
            for f in dataclasses.fields(self):
                if getattr(self, f.name) != f.default:
                    raise ConfigError(
                        f"inner_loop.{f.name} applies to inner_loop.kind = 'inverse_dynamics' "
                        f"only, not 'none'"
                    )


@dataclass(frozen=True)
class VideoConfig:
    """The run's video from MuJoCo's offscreen renderer (``mpcism_mj.running.video``).

        ``kind``: 'mp4' (imageio-ffmpeg), 'filmstrip' (one PNG of frames side by side), 'none',
        or 'auto' (mp4 if imageio-ffmpeg is installed, else a filmstrip, for a run with an inner
        loop; none otherwise). ``fps`` frames per second of the replay, in (0, ``MAX_FPS``];
    ``width``, ``height`` [px].
    """

    kind: str = "auto"
    fps: float = 30.0
    width: int = 480
    height: int = 360

    def __post_init__(self) -> None:
        _one_of("video.kind", self.kind, VIDEO_KINDS)
        if not 0 < self.fps <= MAX_FPS:
            raise ConfigError(
                f"video.fps must be in (0, {MAX_FPS:g}] frames per second, got {self.fps}"
            )
        for key in ("width", "height"):
            if not 16 <= getattr(self, key) <= 4096:
                raise ConfigError(f"video.{key} must be in [16, 4096], got {getattr(self, key)}")


# --- end manipulator --------------------------------------------------------------------------


# --- nonlinear MPC (issue 17, docs/nmpc.md) ---------------------------------------------------
@dataclass(frozen=True)
class NMPCConfig:
    """The nonlinear MPC of scheme 'nmpc' (``mpcism_mj.control.nmpc``): multiple shooting on
    the nominal (Pinocchio) dynamics, torques straight to the plant.

    ``solver``: the CasADi nlpsol plugin, 'fatrop' (structure-exploiting) or 'ipopt'.
    ``substeps``: Runge-Kutta 4 steps per MPC period in the prediction. ``max_iter``: the
    solver's iteration cap (a solve that reaches it falls back). ``tol``: its convergence
    tolerance. ``warm_start``: start each solve from the previous solution shifted by one
    period (and, with IPOPT, its multipliers); false: from the reference (a cold start).
    """

    solver: str = "fatrop"
    substeps: int = 1
    max_iter: int = 100
    tol: float = 1e-8
    warm_start: bool = True

    def __post_init__(self) -> None:
        _one_of("nmpc.solver", self.solver, NMPC_SOLVERS)
        if self.substeps < 1:
            raise ConfigError(f"nmpc.substeps must be >= 1, got {self.substeps}")
        if self.max_iter < 1:
            raise ConfigError(f"nmpc.max_iter must be >= 1, got {self.max_iter}")
        _positive("nmpc.tol", self.tol)


# --- end nonlinear MPC ------------------------------------------------------------------------


@dataclass(frozen=True)
class DiscreteISMConfig:
    """Discrete-time ISM of scheme 'multirate' (Sec. 5, (24)-(26)), run every rates.ism_period.

    ``C`` (n,) sliding row of s = C (x - x_hat) (24); empty means C = B' (the nominal input
    column, which does not amplify unmatched terms). ``estimate``: use d_hat = d_{t-1}, the
    residual observed one ISM step before (false: d_hat = 0). What the design assumes of the
    matched force (its bound W, its change between two ISM steps) is declared in ``[assume]``
    (``assume.matched_amplitude``, ``assume.matched_change``, ``assume.matched_kind``).
    """

    C: tuple[float, ...] = ()
    estimate: bool = True


@dataclass(frozen=True)
class AllocationConfig:
    """Dynamic input allocation between MPC and bounded ISM (scheme 'multirate').

    ``table``: rows [r, U_ism] (or [r, U_1..U_m]), thresholds r [state norm] strictly
    increasing from 0, U_ism non-increasing; the MPC gets u_bar - U_ism. ``rule``:
    'feasibility' (the level is chosen by feasibility, by design: the run starts at the
    level with the most ISM authority whose FHOCP is feasible, and moves to a level with
    more authority only when that level's FHOCP is feasible; it never moves back, so the
    level in use stays recursively feasible; thresholds are not used) or 'threshold' (U_ism
    = the U of the last row with r <= |x| at each MPC instant, the rule before).
    ``ism.Umax`` caps every level. Empty: U_ism = ism.Umax at every instant.
    """

    table: tuple[tuple[float, ...], ...] = ()
    rule: str = "feasibility"

    def __post_init__(self) -> None:
        _one_of("allocation.rule", self.rule, ALLOCATION_RULES)
        for j, row in enumerate(self.table):
            if len(row) < 2 or (j and len(row) != len(self.table[0])):
                raise ConfigError(
                    f"allocation.table[{j}] must be [threshold, U_ism] or [threshold, U_1, ..., "
                    f"U_m] like the other rows, got {list(row)}"
                )
            r, levels = row[0], row[1:]
            if min(levels) < 0:
                raise ConfigError(f"allocation.table[{j}]: U_ism must be >= 0, got {min(levels)}")
            if j == 0 and r != 0:
                raise ConfigError(f"allocation.table[0]: the first threshold must be 0, got {r}")
            if j > 0:
                r_prev, prev = self.table[j - 1][0], self.table[j - 1][1:]
                if r <= r_prev:
                    raise ConfigError(
                        f"allocation.table[{j}]: thresholds must increase, got {r} after {r_prev}"
                    )
                for u_ism, u_prev in zip(levels, prev, strict=True):
                    if u_ism > u_prev:
                        raise ConfigError(
                            f"allocation.table[{j}]: U_ism must not increase with |x| (monotone "
                            f"non-increasing), got {u_ism} after {u_prev}"
                        )


@dataclass(frozen=True)
class TriggerConfig:
    """Smart sensor of the event-triggered scheme (Sec. 6.1), triggering condition (29).

    The sensor transmits x when |x_hat - x| > max(eps1 |x|, eps2), 0 < eps2 < eps1 < 1,
    checked every ``check_period`` [s] (0: every physics step). ``enabled = false``:
    periodic transmission at every MPC instant. ``nominal_input``: what drives the nominal
    copies, 'total' (u_MPC + u_ISM, as applied) or 'mpc' (u_MPC only), SPEC 4.4.
    """

    enabled: bool = True
    eps1: float = 0.5
    eps2: float = 0.05
    check_period: float = 0.0
    nominal_input: str = "total"

    def __post_init__(self) -> None:
        for key, value in (("trigger.eps1", self.eps1), ("trigger.eps2", self.eps2)):
            if not 0.0 < value < 1.0:
                raise ConfigError(f"{key} must be in (0, 1), got {value}")
        if not self.eps2 < self.eps1:
            raise ConfigError(
                f"trigger.eps2 must be < trigger.eps1 ({self.eps1}), got {self.eps2} (29)"
            )
        _nonnegative("trigger.check_period", self.check_period)
        _one_of("trigger.nominal_input", self.nominal_input, NOMINAL_INPUTS)


@dataclass(frozen=True)
class NetworkConfig:
    """The links sensor -> controller ('state') and controller -> actuator ('plan').

    Delays [s] must be whole multiples of the physics step. ``delay = 'fixed'``: every packet
    takes ``*_delay``; 'uniform': a whole number of physics steps drawn uniformly in
    [``*_delay``, ``*_delay_max``]. Each packet is lost with probability ``*_loss``. Random
    draws come from their own stream of ``sim.seed``. Defaults: an ideal network.
    """

    delay: str = "fixed"
    state_delay: float = 0.0
    state_delay_max: float = 0.0
    state_loss: float = 0.0
    plan_delay: float = 0.0
    plan_delay_max: float = 0.0
    plan_loss: float = 0.0

    def __post_init__(self) -> None:
        _one_of("network.delay", self.delay, DELAY_KINDS)
        for link in ("state", "plan"):
            low, high = getattr(self, f"{link}_delay"), getattr(self, f"{link}_delay_max")
            _nonnegative(f"network.{link}_delay", low)
            _nonnegative(f"network.{link}_delay_max", high)
            if self.delay == "uniform" and high < low:
                raise ConfigError(
                    f"network.{link}_delay_max must be >= network.{link}_delay ({low}), got {high}"
                )
            loss = getattr(self, f"{link}_loss")
            if not 0.0 <= loss <= 1.0:
                raise ConfigError(f"network.{link}_loss must be in [0, 1], got {loss}")


@dataclass(frozen=True)
class TubeConfig:
    """Scheme 'tube_mpc' (``mpcism_mj.control.tube``, docs/tube.md): the error's invariant set.

    ``epsilon`` > 0: the accuracy of the outer approximation of the minimal RPI set in the
    infinity norm [state units] (Rakovic et al. 2005); ``s_max``: the most terms of its
    Minkowski sum tried. ``Q`` (n, n), ``R`` (m, m): the weights of the tube's LQR gain K in
    u = v - K (x - z); empty: mpc.Q, mpc.R (K is then the nominal's terminal law).
    """

    epsilon: float = 1e-4
    s_max: int = 1000
    Q: tuple[tuple[float, ...], ...] = ()
    R: tuple[tuple[float, ...], ...] = ()

    def __post_init__(self) -> None:
        _positive("tube.epsilon", self.epsilon)
        if self.s_max < 1:
            raise ConfigError(f"tube.s_max must be >= 1, got {self.s_max}")
        for key, matrix in (("tube.Q", self.Q), ("tube.R", self.R)):
            if matrix and any(len(row) != len(matrix) for row in matrix):
                raise ConfigError(f"{key} must be a square matrix (list of rows), got {matrix}")


@dataclass(frozen=True)
class Config:
    """A whole controller file, validated. ``name`` is the file's stem, ``source`` its path."""

    scheme: str = "ism_mpc"
    plant: PlantConfig = field(default_factory=PlantConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    rates: RatesConfig = field(default_factory=RatesConfig)
    constraints: ConstraintsConfig = field(default_factory=ConstraintsConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    ism: ISMConfig = field(default_factory=ISMConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    assume: AssumeConfig = field(default_factory=AssumeConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    discrete_ism: DiscreteISMConfig = field(default_factory=DiscreteISMConfig)
    allocation: AllocationConfig = field(default_factory=AllocationConfig)
    trigger: TriggerConfig = field(default_factory=TriggerConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    tube: TubeConfig = field(default_factory=TubeConfig)
    inner_loop: InnerLoopConfig = field(default_factory=InnerLoopConfig)  # manipulator
    video: VideoConfig = field(default_factory=VideoConfig)  # manipulator
    nmpc: NMPCConfig = field(default_factory=NMPCConfig)  # nonlinear MPC (issue 17)
    sensing: SensingConfig = field(default_factory=SensingConfig)  # issue 15
    actuation: ActuationConfig = field(default_factory=ActuationConfig)  # issue 15
    name: str = field(default="config", compare=False)
    source: Path | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.scheme not in SCHEME_REGISTRY:
            raise ConfigError(
                f"scheme must be one of {SCHEME_REGISTRY.names()}, got '{self.scheme}'"
            )
        for section, scheme in SCHEME_SECTIONS.items():  # settings that would be ignored
            if self.scheme == scheme:
                continue
            table, default = getattr(self, section), type(getattr(self, section))()
            for f in dataclasses.fields(default):
                if getattr(table, f.name) != getattr(default, f.name):
                    raise ConfigError(
                        f"{section}.{f.name} applies to scheme '{scheme}' only, not '{self.scheme}'"
                    )

    def to_dict(self) -> dict[str, Any]:
        """The resolved configuration as plain TOML-able tables (tuples become lists)."""
        out: dict[str, Any] = {"scheme": self.scheme}
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if dataclasses.is_dataclass(value):
                out[f.name] = _plain(dataclasses.asdict(value))
        return out


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value


@functools.cache
def _hints(cls: type) -> dict[str, Any]:
    """``typing.get_type_hints(cls)``, once per class: it evaluates every annotation's text
    again on each call, 4 ms of a config load's 6 ms (a campaign loads every run's)."""
    return typing.get_type_hints(cls)


def _section_classes() -> dict[str, type]:
    hints = _hints(Config)
    return {name: hints[name] for name in hints if dataclasses.is_dataclass(hints[name])}


def _describe(tp: Any) -> str:
    origin = typing.get_origin(tp)
    if origin is tuple:
        inner = typing.get_args(tp)[0]
        return f"a list of {_describe(inner)}" if typing.get_origin(inner) else "a list of numbers"
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(
        tp, str(tp)
    )


def _number(key: str, value: Any) -> float:
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise ConfigError(f"{key} must be a number, got {value!r}")
    return _finite(key, value)


def _finite(key: str, value: int | float) -> float:
    """``value`` as a finite float, or a ConfigError (an int beyond a float's range too)."""
    try:
        number = float(value)
    except OverflowError:  # an int of more than 308 digits (TOML and Python allow them)
        digits = int(value.bit_length() * math.log10(2))
        raise ConfigError(
            f"{key} must be a finite number, got an integer too large for a float (about "
            f"10^{digits})"
        ) from None
    if not math.isfinite(number):
        raise ConfigError(f"{key} must be a finite number, got {value!r}")
    return number


def _coerce(key: str, value: Any, tp: Any) -> Any:
    """Check ``value`` against the annotated type ``tp``; return it in that type.

    A number where a list of numbers is expected is a one-entry list (a per-channel value
    given once for every channel); ``tuple[Any, ...]`` is a matrix given as a list of rows,
    or as one row.
    """
    origin = typing.get_origin(tp)
    if origin is tuple:
        inner = typing.get_args(tp)[0]
        if inner is Any:
            if not isinstance(value, list):
                raise ConfigError(f"{key} must be a list of numbers or of rows, got {value!r}")
            if all(isinstance(v, list) for v in value) and value:
                return tuple(
                    tuple(_number(f"{key}[{i}][{j}]", x) for j, x in enumerate(row))
                    for i, row in enumerate(value)
                )
            return tuple(_number(f"{key}[{i}]", v) for i, v in enumerate(value))
        if inner is float and isinstance(value, int | float) and not isinstance(value, bool):
            return (_number(key, value),)
        if not isinstance(value, list):
            raise ConfigError(f"{key} must be {_describe(tp)}, got {value!r}")
        return tuple(_coerce(f"{key}[{i}]", v, inner) for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType):
        raise TypeError(f"unsupported annotation for {key}: {tp}")
    ok = {
        bool: isinstance(value, bool),
        int: isinstance(value, int) and not isinstance(value, bool),
        float: isinstance(value, int | float) and not isinstance(value, bool),
        str: isinstance(value, str),
    }[tp]
    if not ok:
        raise ConfigError(f"{key} must be {_describe(tp)}, got {value!r}")
    return _finite(key, value) if tp is float else value


def _build_section(section: str, cls: type, table: Any) -> Any:
    if not isinstance(table, dict):
        raise ConfigError(f"[{section}] must be a table, got {table!r}")
    hints = _hints(cls)
    unknown = sorted(set(table) - set(hints))
    for key in unknown:
        moved = MOVED.get(f"{section}.{key}")
        if moved:
            raise ConfigError(f"{section}.{key} is now {moved}")
    if unknown:
        raise ConfigError(
            f"unknown key '{section}.{unknown[0]}'. Valid keys in [{section}]: {sorted(hints)}"
        )
    kwargs = {k: _coerce(f"{section}.{k}", v, hints[k]) for k, v in table.items()}
    return cls(**kwargs)


def from_dict(raw: dict[str, Any], name: str = "config", source: Path | None = None) -> Config:
    """Validate raw TOML tables into a ``Config``."""
    sections = _section_classes()
    raw = with_scenario(raw)
    kwargs: dict[str, Any] = {}
    for key, value in raw.items():
        if key == "scheme":
            kwargs["scheme"] = _coerce("scheme", value, str)
        elif key in sections:
            kwargs[key] = _build_section(key, sections[key], value)
        else:
            valid = ["scheme", *sorted(sections)]
            raise ConfigError(f"unknown key '{key}'. Valid top-level keys: {valid}")
    return Config(**kwargs, name=name, source=source)


def with_scenario(raw: dict[str, Any]) -> dict[str, Any]:
    """``raw`` with the plant's default scenario filled in where the file is silent.

    The defaults of a shipped plant (``mpcism_mj.plant.scenarios``: the cart's are the
    paper's Sec. 7 values) are registered by its MJCF name; a file's own values win.
    """
    plant = raw.get("plant", {})
    model = plant.get("model", PlantConfig.model) if isinstance(plant, dict) else None
    if not isinstance(model, str) or model not in SCENARIOS:
        return raw
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    for dotted, value in SCENARIOS.get(model).items():
        section, key = dotted.split(".")
        table = out.setdefault(section, {})
        if isinstance(table, dict):
            table.setdefault(key, value)
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """``KEY=VALUE`` -> (dotted key parts, TOML value). A bare word is taken as a string."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set expects KEY=VALUE with a dotted key, got '{text}'")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        if not value.strip().replace("_", "").replace("-", "").isalnum():
            raise ConfigError(f"--set {key}: '{value}' is not a TOML value") from None
        parsed = value.strip()
    return key.split("."), parsed


def check_overrides(overrides: Any) -> list[str]:
    """``overrides`` as a list of ``KEY=VALUE`` strings (None: none), or a ConfigError
    saying what it is instead (a lone string, a number in the list)."""
    if overrides is None:
        return []
    if isinstance(overrides, str | bytes):
        raise ConfigError(
            f"overrides must be a list of 'KEY=VALUE' strings, got the {type(overrides).__name__} "
            f"{overrides!r:.60}; put it in a list"
        )
    if not isinstance(overrides, list | tuple):
        raise ConfigError(
            f"overrides must be a list of 'KEY=VALUE' strings, got a {type(overrides).__name__}"
        )
    for j, text in enumerate(overrides):
        if not isinstance(text, str):
            raise ConfigError(
                f"overrides[{j}] must be a 'KEY=VALUE' string, got {text!r:.60} "
                f"({type(text).__name__})"
            )
    return list(overrides)


def apply_overrides(raw: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Return a copy of ``raw`` with each ``KEY=VALUE`` override set (sections created)."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    for text in check_overrides(overrides):
        parts, value = parse_override(text)
        table = out
        for part in parts[:-1]:
            nxt = table.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {'.'.join(parts)}: '{part}' is not a table")
            table[part] = nxt = dict(nxt)
            table = nxt
        table[parts[-1]] = value
    return out


def read_toml(path: Path) -> dict[str, Any]:
    """Parse a TOML file; a syntax error becomes a one-line ``ConfigError`` naming the file."""
    try:
        with path.open("rb") as fh:
            return tomllib.load(fh)
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not UTF-8 text (byte {exc.start}): a TOML file is UTF-8"
        ) from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def load(
    name_or_path: str, overrides: list[str] | None = None, scheme: str | None = None
) -> Config:
    """Load a controller file by shipped name or path, apply overrides, validate.

    ``scheme`` runs the file under another scheme: the sections only the file's own scheme
    reads (``SCHEME_SECTIONS``) are dropped first, so one file can be compared across schemes.
    """
    path = controller_path(name_or_path)
    raw = read_toml(path)
    if scheme is not None:
        raw = {k: v for k, v in raw.items() if SCHEME_SECTIONS.get(k, scheme) == scheme}
        raw["scheme"] = scheme
    raw = apply_overrides(raw, overrides or [])
    return from_dict(raw, name=path.stem, source=path)
