"""The sections only one scheme reads; each scheme declares its own when it registers.

``[discrete_ism]`` and ``[allocation]`` (scheme 'multirate', docs/multirate.md), ``[trigger]``
and ``[network]`` ('event_triggered', docs/event_triggered.md), ``[tube]`` ('tube_mpc',
docs/tube.md) and ``[nmpc]`` ('nmpc', docs/nmpc.md). The scheme's registration
(``@SCHEMES.add(name, sections={...})``) says which it reads; setting one for another scheme
is an error (``mpcism_mj.config.schema``).
"""

from __future__ import annotations

from dataclasses import dataclass

from mpcism_mj.config.fields import nonnegative, one_of, positive, square
from mpcism_mj.errors import ConfigError

ALLOCATION_RULES = ("feasibility", "threshold")
NOMINAL_INPUTS = ("total", "mpc")
DELAY_KINDS = ("fixed", "uniform")
NMPC_SOLVERS = ("ipopt", "fatrop")  # nonlinear MPC (issue 17): CasADi nlpsol plugins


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
        one_of("allocation.rule", self.rule, ALLOCATION_RULES)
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
    copies, 'total' (u_MPC + u_ISM, as applied) or 'mpc' (u_MPC only),
    docs/event_triggered.md.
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
        nonnegative("trigger.check_period", self.check_period)
        one_of("trigger.nominal_input", self.nominal_input, NOMINAL_INPUTS)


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
        one_of("network.delay", self.delay, DELAY_KINDS)
        for link in ("state", "plan"):
            low, high = getattr(self, f"{link}_delay"), getattr(self, f"{link}_delay_max")
            nonnegative(f"network.{link}_delay", low)
            nonnegative(f"network.{link}_delay_max", high)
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
        positive("tube.epsilon", self.epsilon)
        if self.s_max < 1:
            raise ConfigError(f"tube.s_max must be >= 1, got {self.s_max}")
        square("tube.Q", self.Q)
        square("tube.R", self.R)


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
        one_of("nmpc.solver", self.solver, NMPC_SOLVERS)
        if self.substeps < 1:
            raise ConfigError(f"nmpc.substeps must be >= 1, got {self.substeps}")
        if self.max_iter < 1:
            raise ConfigError(f"nmpc.max_iter must be >= 1, got {self.max_iter}")
        positive("nmpc.tol", self.tol)
