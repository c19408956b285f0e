"""The sections of a controller file that the controller's design reads.

``[mpc]`` (the FHOCP (28) and its tightening), ``[ism]`` (the ISM (10)-(13)), ``[assume]``
(what the design may know of the uncertainty: the belief, apart from the truth) and
``[inner_loop]`` (a manipulator's inverse dynamics, docs/manipulator.md). Each is a frozen
dataclass checked in ``__post_init__`` (``mpcism_mj.config.fields``).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Callable
from dataclasses import dataclass
from typing import Any

from mpcism_mj.config.fields import nonnegative, one_of, positive, square
from mpcism_mj.errors import ConfigError

ISM_VARIANTS = ("sign", "boundary", "filtered")
TERMINAL_SETS = ("polytope", "ellipsoid", "none")
DESIGNS = ("robust", "nominal")
TIGHTENINGS = ("ball", "box")
QP_SOLVERS = ("daqp", "qrqp", "osqp", "qpoases", "proxqp", "highs")
INNER_LOOP_KINDS = ("none", "inverse_dynamics")
OUTER_LAWS = ("scheme", "pd")
MATCHED_KINDS = ("any", "paper", "constant", "switching")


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
        one_of("mpc.solver", self.solver, QP_SOLVERS)
        one_of("mpc.terminal", self.terminal, TERMINAL_SETS)
        one_of("mpc.design", self.design, DESIGNS)
        one_of("mpc.tightening", self.tightening, TIGHTENINGS)
        square("mpc.Q", self.Q)
        square("mpc.R", self.R)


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
            positive(f"ism.Umax[{j}]" if len(self.Umax) > 1 else "ism.Umax", value)
        if not self.Umax:
            raise ConfigError("ism.Umax must be a number or a list of numbers, got []")
        one_of("ism.variant", self.variant, ISM_VARIANTS)
        positive("ism.delta", self.delta)
        positive("ism.filter_tau", self.filter_tau)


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
        one_of("assume.matched_kind", self.matched_kind, MATCHED_KINDS)
        for key in (
            "matched_amplitude",
            "unmatched_bound",
            "frictionloss",
            "damping",
            "matched_change",
            "noise",
        ):
            for value in getattr(self, key):
                nonnegative(f"assume.{key}", value)
        nonnegative("assume.reversal_interval", self.reversal_interval)
        nonnegative("assume.delay", self.delay)
        if self.matched_kind == "switching" and not self.reversal_interval > 0:
            raise ConfigError(
                "assume.reversal_interval must be > 0 with assume.matched_kind = 'switching' "
                "(the shortest time between two reversals of w_m) [s]"
            )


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
        one_of("inner_loop.kind", self.kind, INNER_LOOP_KINDS)
        one_of("inner_loop.outer", self.outer, OUTER_LAWS)
        for j, value in enumerate(self.v_max):
            key = f"inner_loop.v_max[{j}]" if len(self.v_max) > 1 else "inner_loop.v_max"
            positive(key, value)
        for key in ("pd_kp", "pd_kd"):
            if not getattr(self, key):
                raise ConfigError(f"inner_loop.{key} must be a number or a list, got []")
            for value in getattr(self, key):
                nonnegative(f"inner_loop.{key}", value)
        if self.grid < 2:
            raise ConfigError(f"inner_loop.grid must be >= 2, got {self.grid}")
        if self.kind == "none":  # field defaults (an instance here would recurse)
            for f in dataclasses.fields(self):
                if getattr(self, f.name) != f.default:
                    raise ConfigError(
                        f"inner_loop.{f.name} applies to inner_loop.kind = 'inverse_dynamics' "
                        f"only, not 'none'"
                    )
