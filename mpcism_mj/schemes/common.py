"""What every MPC/ISM scheme builds the same way: the parts, gamma, the MPC and the ISM.

``Parts`` is built once per run from the common sections (``mpcism_mj.running.build``);
a scheme's builder (registered in ``mpcism_mj.schemes``) turns it into a controller.
"""

from __future__ import annotations

import warnings
from dataclasses import dataclass
from pathlib import Path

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
from mpcism_mj.control.mpc import LinearMPC, MPCProblem, design_mpc, make_mpc
from mpcism_mj.control.reference import Reference
from mpcism_mj.errors import ConfigError, how_many
from mpcism_mj.nominal import NominalModel
from mpcism_mj.plant.disturbances import Bounds
from mpcism_mj.plant.mjcf import ModelInfo
from mpcism_mj.rates import Schedule


@dataclass(frozen=True)
class Parts:
    """What every scheme shares, built from the common sections before the controller."""

    path: Path  # the MJCF file
    info: ModelInfo  # limits, names and units from the MJCF
    schedule: Schedule
    nominal: NominalModel
    Q: np.ndarray  # (n, n) MPC state weight
    R: np.ndarray  # (m, m) MPC input weight
    x_bounds: np.ndarray  # (n, 2) true state bounds [lo, hi]
    u_bounds: np.ndarray  # (m, 2) true input bounds [lo, hi]
    disturbance: Bounds  # what the disturbances promise, per channel
    reference: Reference

    @property
    def x_max(self) -> np.ndarray:
        """(n,) largest |x_j| inside the box."""
        return np.max(np.abs(self.x_bounds), axis=1)

    @property
    def u_bar(self) -> np.ndarray:
        """(m,) largest |u_j| inside the box."""
        return np.max(np.abs(self.u_bounds), axis=1)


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


def warn_if_not_dominating(residual, names: tuple[str, ...]) -> None:
    """Say once, when the run starts, that the ISM cannot enforce the sliding mode
    everywhere (not at build: a bad input found later must be the only message)."""
    if isinstance(residual, ISMResidual) and not residual.dominates:
        j = int(np.argmin(residual.margin))
        warnings.warn(
            f"the ISM does not dominate the matched disturbance on '{names[j]}': U_max - "
            f"(W + |(G B)^-1 G B_perp| w_u) = {residual.margin[j]:.4g}; the deficit is "
            f"counted in gamma (docs/guarantees.md)",
            RuntimeWarning,
            stacklevel=3,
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
            nominal.A, nominal.B0, np.array(config.ism.G, dtype=float), Umax,
            schedule.ism_period, config.ism.variant, config.ism.delta, config.ism.filter_tau,
        )  # fmt: skip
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
    """x_ref at t0, t0 + first, t0 + first + T, ... (N + 1, n) and u_ref (N, m).

    The input reference is the one the QP's own (zero-order-hold) model needs to go from
    r_k to r_{k+1}: v_k = B_k^+ (r_{k+1} - A_k r_k), least squares. Exact for a reference
    the nominal model can follow, and the steady input for a setpoint (against the cart's
    spring, for instance); the continuous u_ref = B^+ (r' - A r) would leave a sampling
    error that the cost then trades against the input.

    Called at every MPC instant: the time offsets and the maps are cached per (MPC, first
    interval) on the reference, and so is the whole window when it lies in one constant
    piece of the reference (``Reference.held``: the same r, hence the same v). Where it
    moves, instants on the physics grid (t0 = i dt) that come at a steady stride (the
    periodic schemes) take r from a block of the next 32 such windows evaluated in one call:
    the reference is evaluated entry by entry, so each window holds the values a call of its
    own gives. Cached windows and blocks are returned read-only.
    """
    ref = parts.reference
    key = (mpc, first_period)
    entry = ref.window_cache.get(key)
    if entry is None:
        d = mpc.design
        N, T = d.horizon, d.period
        offsets = np.concatenate([[0.0], first_period + T * np.arange(N)])
        A0 = mpc.first_step_map(first_period)[0]
        maps = (A0, mpc.input_inverse(first_period), d.A_d.T, mpc.input_inverse().T)
        grid = [None, 0, 0, 0, None]  # last i and stride; the block's first i, stride, values
        entry = (offsets, float(offsets[-1]), maps, N, d.B_d.shape[1], {}, grid)
        ref.window_cache[key] = entry
    offsets, last, (A0, B0_inv, A_T, B_inv_T), N, m, pieces, grid = entry
    # The first and last of times = t0 + offsets, in floats (the same sums)
    piece = ref.held(t0 + 0.0, t0 + last)
    if piece is not None and piece in pieces:
        return pieces[piece]
    dt = parts.schedule.dt
    i = round(t0 / dt)
    r = None
    if i * dt == t0:
        previous, last_stride, start, stride, block = grid
        step = i - previous if previous is not None else 0
        grid[:2] = i, step
        if block is not None and i >= start and (i - start) % stride == 0:
            j = (i - start) // stride
            r = block[j] if j < len(block) else None
        if r is None and step > 0 and step == last_stride:  # a steady stride: the next 32
            starts = (i + step * np.arange(32)) * dt  # i dt, as the schemes form t0
            block = ref.states((starts[:, None] + offsets).ravel()).reshape(32, N + 1, -1)
            block.flags.writeable = False
            grid[2:] = i, step, block
            r = block[0]
    if r is None:
        r = ref.states(t0 + offsets)
    v = np.empty((N, m))
    v[0] = B0_inv @ (r[1] - A0 @ r[0])
    if N > 1:
        v[1:] = (r[2:] - r[1:-1] @ A_T) @ B_inv_T
    if piece is not None:
        r.flags.writeable = v.flags.writeable = False
        pieces[piece] = (r, v)
    return r, v
