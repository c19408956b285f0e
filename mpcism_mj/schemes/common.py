"""What every MPC/ISM scheme builds the same way: gamma, the MPC and the ISM.

A scheme's builder (registered in ``mpcism_mj.schemes``) turns the run's ``Parts``
(``mpcism_mj.control.parts``, built by ``mpcism_mj.running.build``; re-exported here) into
a controller.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from mpcism_mj.config import Config
from mpcism_mj.control.base import mpc_design_metrics
from mpcism_mj.control.guarantees import (
    ISMResidual,
    ResidualProblem,
    ism_residual,
    open_loop_bound,
    open_loop_residual,
    residual_bound,
)
from mpcism_mj.control.ism import ContinuousISM, sliding_rows
from mpcism_mj.control.monitor import band_check
from mpcism_mj.control.mpc import LinearMPC, MPCProblem, design_mpc, make_mpc
from mpcism_mj.control.parts import Parts
from mpcism_mj.errors import ConfigError, DesignWarning, how_many, warn


def ism_umax(config: Config, m: int) -> np.ndarray:
    """``ism.Umax`` per input (m,), or a ConfigError naming the key."""
    values = config.ism.Umax
    if len(values) not in (1, m):
        raise ConfigError(f"ism.Umax must have {how_many(m, 'input')}, got {len(values)}")
    return np.full(m, values[0]) if len(values) == 1 else np.array(values, dtype=float)


def mpc_input_bounds(u_bounds: np.ndarray, U: np.ndarray, key: str) -> np.ndarray:
    """The MPC's share of the input box (18): [lo + U, hi - U]; must keep 0 inside."""
    lo, hi = u_bounds[:, 0] + U, u_bounds[:, 1] - U
    if np.any(lo >= 0) or np.any(hi <= 0):
        j = int(np.flatnonzero((lo >= 0) | (hi <= 0))[0])
        # the side that runs out: the lower one of an asymmetric box is u_min's
        if hi[j] <= 0:
            side, bound = "constraints.u_max", u_bounds[j, 1]
        else:
            side, bound = "-constraints.u_min", -u_bounds[j, 0]
        raise ConfigError(
            f"{key} must be < {side} ({bound:g}), got {U[j]:g}: the MPC would have no input "
            f"left (18)"
        )
    return np.column_stack([lo, hi])


def design_gamma(config: Config, parts: Parts, period: float) -> float | np.ndarray:
    """gamma for the tightening: the robust design's (``control.guarantees``) or, with
    ``mpc.design = 'nominal'``, the derivation before issue 8 (``nominal_gamma``). With
    ``mpc.tightening = 'box'`` an (n,) array: the robust bound per component, or a scalar
    (stated, nominal) for every component."""
    if config.mpc.design == "nominal":
        return per_component(config, parts, nominal_gamma(config, parts, period))
    if config.mpc.tightening == "box":
        return per_component(
            config, parts, config.mpc.select_gamma(lambda: ism_guarantee(config, parts, period))
        )
    return config.mpc.select_gamma(lambda: ism_guarantee(config, parts, period).gamma)


def per_component(config: Config, parts: Parts, gamma) -> float | np.ndarray:
    """gamma as the tightening takes it: unchanged for a ball; (n,) for a box, from a
    derived bound's components or a scalar for every component."""
    if config.mpc.tightening != "box":
        return gamma
    if isinstance(gamma, (ISMResidual, _OpenLoop)):
        return np.asarray(gamma.bound, dtype=float)
    return np.full(parts.nominal.n, float(gamma))


def ism_guarantee(config: Config, parts: Parts, period: float) -> ISMResidual | float:
    """The continuous ISM's residual bound with its parts, or (ISM off) the open-loop one."""
    nominal = parts.nominal
    m = nominal.nu
    problem = residual_problem(parts)
    if not config.ism.enabled:
        return _OpenLoop(open_loop_residual(problem, period), open_loop_bound(problem, period))
    G = sliding_rows(np.array(config.ism.G, dtype=float), nominal.B0)
    return ism_residual(
        problem,
        period,
        G=G,
        Umax=ism_umax(config, m),
        ism_period=parts.schedule.ism_period,
        variant=config.ism.variant,
        delta=config.ism.delta,
    )


def residual_problem(parts: Parts) -> ResidualProblem:
    """What the run's residual bounds are taken over: the nominal model, the design's
    disturbance bounds, the physics step and the boxes of ``parts``."""
    nominal, bounds = parts.nominal, parts.disturbance
    return ResidualProblem(
        A=nominal.A,
        B=nominal.B0,
        W=bounds.matched,
        w_u=bounds.unmatched,
        nq=nominal.nq,
        physics_dt=parts.schedule.dt,
        x_max=parts.x_max,
        u_bar=parts.u_bar,
    )


@dataclass(frozen=True)
class _OpenLoop:
    gamma: float
    bound: np.ndarray  # (n,) per component


def guarantee_metrics(residual) -> dict:
    """What metrics.json reports of the design's residual bound (robust design only)."""
    if not isinstance(residual, ISMResidual):
        return {"gamma_open_loop": residual.gamma}
    margin = residual.margin
    return {
        "ism_dominates": residual.dominates,
        "ism_margin": float(margin[0]) if margin.size == 1 else margin.tolist(),
        "gamma_unmatched": residual.unmatched,
        "gamma_deficit": residual.deficit,
        "gamma_chattering": residual.chattering,
        "gamma_integration": residual.integration,
    }


def attach_guarantee(controller, config: Config, parts: Parts):
    """The robust design's residual bound (reported) and phi's realignment, on a controller
    of the continuous ISM (periodic and event-triggered schemes); returns the controller."""
    if config.mpc.design == "robust":
        controller.guarantee = ism_guarantee(config, parts, parts.schedule.mpc_period)
        controller.realign = config.ism.realign
    return controller


def design_metrics_with_guarantee(controller) -> dict:
    """The MPC design's metrics, and the robust design's residual bound when there is one."""
    out = mpc_design_metrics(controller.supervisor.mpc.design)
    if controller.guarantee is not None:
        out.update(guarantee_metrics(controller.guarantee))
    return out


def band_metrics(controller, trace: dict[str, np.ndarray]) -> dict:
    """``ism_band_worst_ratio`` (a float for one input, else (m,)): the measured sliding
    variable against the band the robust design's gamma rests on (``control.monitor.
    band_check``); {} without a continuous ISM or its robust bound."""
    residual, ism = controller.guarantee, controller.ism
    if not isinstance(residual, ISMResidual) or ism is None or "sigma" not in trace:
        return {}
    schedule = controller.schedule
    every = (schedule.ism_every, schedule.mpc_every)
    ratio = band_check(trace["sigma"], ism.GB, residual.band, residual.drift, every, schedule.dt)
    return {"ism_band_worst_ratio": float(ratio[0]) if ratio.size == 1 else ratio.tolist()}


def warn_if_not_dominating(residual, names: tuple[str, ...]) -> None:
    """Say once, when the run starts, that the ISM cannot enforce the sliding mode
    everywhere (not at build: a bad input found later must be the only message)."""
    if isinstance(residual, ISMResidual) and not residual.dominates:
        j = int(np.argmin(residual.margin))
        warn(
            f"the ISM does not dominate the matched disturbance on '{names[j]}': U_max - "
            f"(W + |(G B)^-1 G B_perp| w_u) = {residual.margin[j]:.4g}; the deficit is "
            f"counted in gamma (docs/guarantees.md)",
            DesignWarning,
        )


def nominal_gamma(config: Config, parts: Parts, period: float) -> float:
    """The residual bound of the design before issue 8 (``mpc.design = 'nominal'``).

    ``MPCConfig.select_gamma``: 0 without tightening, ``mpc.gamma`` if given (>= 0).
    Otherwise derived from the disturbances' bounds: the unmatched |w_u_i| <= bound_i on
    each position derivative always remains; the matched |w_m_j| <= W_j (through B)
    remains too unless the ISM is on with U_max_j >= W_j, in which case the ISM rejects it
    (22); with U_max = W the sliding condition U_max > |w_m(t)| fails only at isolated
    instants (|sin x2| = 1). The sampled ISM's own chattering residual (about
    U_max * T_ism in G x) is not included.
    """
    nominal, bounds = parts.nominal, parts.disturbance

    def derived() -> float:
        rate = np.zeros(nominal.n)
        rate[: nominal.nq] = bounds.unmatched
        W = bounds.matched
        rejected = config.ism.enabled & (ism_umax(config, nominal.nu) >= W)
        unrejected = np.where(rejected, 0.0, W)
        if nominal.nu == 1:
            rate[nominal.nq :] += np.abs(nominal.B0[nominal.nq :, 0]) * float(unrejected[0])
        else:
            rate[nominal.nq :] += np.abs(nominal.B0[nominal.nq :, :]) @ unrejected
        return residual_bound(nominal.A, rate, period)

    return config.mpc.select_gamma(derived)


def intersample(config: Config) -> bool:
    """Whether the design bounds the intersample excursion (robust design with tightening,
    on by default)."""
    return config.mpc.design == "robust" and config.mpc.tighten and config.mpc.intersample


def check_terminal(config: Config, parts: Parts) -> None:
    if not parts.reference.is_zero and config.mpc.terminal != "none":
        raise ConfigError(
            f"mpc.terminal = '{config.mpc.terminal}' is a set around the origin; a tracking MPC "
            f"(reference.kind = '{parts.reference.kind}') needs mpc.terminal = 'none'"
        )


def mpc_and_ism(
    config: Config, parts: Parts, aux_steps: int = 0
) -> tuple[LinearMPC, ContinuousISM | None]:
    """Robust MPC with the input bounds less U_max (18) and the continuous ISM.

    ``aux_steps``: periods the auxiliary law may act after the horizon ((30), the
    asynchronous MPC); the robust terminal set then keeps those states in their radii.
    """
    nominal, schedule = parts.nominal, parts.schedule
    m = nominal.nu
    Umax = ism_umax(config, m) if config.ism.enabled else np.zeros(m)
    u_bounds = mpc_input_bounds(parts.u_bounds, Umax, "ism.Umax")
    check_terminal(config, parts)
    robust = config.mpc.design == "robust"
    gamma = design_gamma(config, parts, schedule.mpc_period)
    # The continuous ISM's bound grows with the time since the MPC instant: gamma is its sup.
    problem = mpc_problem(
        config,
        parts,
        u_bounds,
        gamma,
        aux_steps=aux_steps if robust else 0,
        gamma_sup=gamma if intersample(config) else None,
    )
    design = design_mpc(problem)
    ism = None
    if config.ism.enabled:
        ism = ContinuousISM(
            A=nominal.A,
            B=nominal.B0,
            G=np.array(config.ism.G, dtype=float),
            Umax=Umax,
            period=schedule.ism_period,
            variant=config.ism.variant,
            delta=config.ism.delta,
            filter_tau=config.ism.filter_tau,
        )
    mpc = make_mpc(design, config.mpc.solver, reference=not parts.reference.is_zero)
    return mpc, ism


def mpc_problem(
    config: Config,
    parts: Parts,
    u_bounds: np.ndarray,
    gamma: float | np.ndarray,
    *,
    aux_steps: int = 0,
    gamma_sup: float | np.ndarray | None = None,
) -> MPCProblem:
    """The run's FHOCP inputs (``control.mpc.MPCProblem``): the nominal linearisation at the
    MPC period, the weights, horizon, terminal set and design of ``config.mpc``, the true
    state box of ``parts``; ``u_bounds`` (m, 2) the MPC's input box (18), ``gamma`` the
    one-step residual bound (a ball radius or (n,)), ``aux_steps`` and ``gamma_sup`` as
    ``MPCProblem`` takes them."""
    return MPCProblem(
        A_c=parts.nominal.A,
        B_c=parts.nominal.B0,
        period=parts.schedule.mpc_period,
        Q=parts.Q,
        R=parts.R,
        horizon=config.mpc.horizon,
        u_bounds=u_bounds,
        x_bounds=parts.x_bounds,
        gamma=gamma,
        terminal=config.mpc.terminal,
        robust=config.mpc.design == "robust",
        aux_steps=aux_steps,
        gamma_sup=gamma_sup,
    )


def reference_window(
    parts: Parts, mpc: LinearMPC, t0: float, first_period: float
) -> tuple[np.ndarray, np.ndarray]:
    """x_ref at t0, t0 + first, t0 + first + T, ... (N + 1, n) and u_ref (N, m) for ``mpc``
    at the MPC instant t0 [s] with the first interval ``first_period`` [s]: the run's
    ``control.reference.ReferenceWindow`` (made once per MPC and first interval)."""
    return parts.reference.window(mpc, first_period, parts.schedule.dt).at(t0)
