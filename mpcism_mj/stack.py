"""Build a run from a validated ``Config``: plant, nominal model, MPC, ISM, schedule.

This is the one place where configuration turns into objects; everything downstream
(the loop, metrics, plots) gets objects, not config tables.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from mpcism_mj.config import Config
from mpcism_mj.controller import Controller, HierarchicalController
from mpcism_mj.errors import ConfigError
from mpcism_mj.event_triggered import EventTriggeredController, build_event_triggered
from mpcism_mj.ism import ContinuousISM
from mpcism_mj.mjcf import load_mujoco
from mpcism_mj.mpc import LinearMPC, MPCDesign, design_mpc, residual_bound
from mpcism_mj.multirate import build_multirate
from mpcism_mj.nominal import NominalModel
from mpcism_mj.plant import Plant
from mpcism_mj.rates import Schedule, make_schedule
from mpcism_mj.resources import model_path


@dataclass
class Stack:
    """Everything one run needs, built and checked."""

    config: Config
    plant: Plant
    nominal: NominalModel
    design: MPCDesign
    controller: Controller  # HierarchicalController or another scheme's
    schedule: Schedule
    x0: np.ndarray  # (n,) initial state [m, m/s]
    x_max: np.ndarray  # (n,) true state bounds
    u_max: float  # true input bound [N]
    model_path: Path | None = None  # the MJCF file the plant was built from
    ran: bool = False  # set by loop.simulate: a stack runs once


def design_gamma(config: Config, nominal: NominalModel, period: float) -> float:
    """The one-step residual bound gamma the tightening (27) is designed for.

    ``MPCConfig.select_gamma``: 0 without tightening, ``mpc.gamma`` if given (>= 0).
    Otherwise derived from the disturbance bounds: the unmatched
    |w_u| <= bound on each position derivative always remains; the matched |w_m| <= W
    (through B) remains too unless the ISM is on with U_max >= W, in which case the ISM
    rejects it (22); with U_max = W the sliding condition U_max > |w_m(t)| fails only at
    isolated instants (|sin x2| = 1). The sampled ISM's own chattering residual (about
    U_max * T_ism in G x) is not included.
    """

    def derived() -> float:
        dist = config.disturbance
        rate = np.zeros(nominal.n)
        rate[: nominal.nq] = dist.unmatched
        matched = dist.matched_bound
        if not (config.ism.enabled and config.ism.Umax >= matched):
            rate[nominal.nq :] += np.abs(nominal.B0[nominal.nq :, 0]) * matched
        return residual_bound(nominal.A, rate, period)

    return config.mpc.select_gamma(derived)


@dataclass(frozen=True)
class Parts:
    """What every scheme shares, built from the common sections before the controller."""

    path: Path  # the MJCF file
    schedule: Schedule
    nominal: NominalModel
    Q: np.ndarray  # (n, n) MPC state weight
    R: np.ndarray  # (1, 1) MPC input weight
    x_max: np.ndarray  # (n,) true state bounds


def _mpc_and_ism(config: Config, parts: Parts) -> tuple[LinearMPC, ContinuousISM | None]:
    """Robust MPC with u_bar_MPC = u_bar - U_max (18) and the continuous ISM, both schemes."""
    nominal, schedule = parts.nominal, parts.schedule
    Umax = config.ism.Umax if config.ism.enabled else 0.0
    design = design_mpc(
        nominal.A, nominal.B0, schedule.mpc_period, parts.Q, parts.R, config.mpc.horizon,
        config.constraints.u_max - Umax, parts.x_max,
        design_gamma(config, nominal, schedule.mpc_period), config.mpc.terminal,
    )  # fmt: skip
    ism = None
    if config.ism.enabled:
        ism = ContinuousISM(
            nominal.A, nominal.B0, np.array(config.ism.G), config.ism.Umax, schedule.ism_period,
            config.ism.variant, config.ism.delta, config.ism.filter_tau,
        )  # fmt: skip
    return LinearMPC(design, config.mpc.solver), ism


def _build_ism_mpc(config: Config, parts: Parts) -> tuple[HierarchicalController, MPCDesign]:
    """Sec. 4: periodic robust MPC + continuous ISM."""
    mpc, ism = _mpc_and_ism(config, parts)
    return HierarchicalController(mpc, ism, parts.schedule, parts.nominal.n), mpc.design


def _build_event_triggered(
    config: Config, parts: Parts
) -> tuple[EventTriggeredController, MPCDesign]:
    """Sec. 6: smart sensor, network, asynchronous MPC, smart actuator, continuous ISM."""
    controller = build_event_triggered(config, parts.schedule, lambda: _mpc_and_ism(config, parts))
    return controller, controller.supervisor.mpc.design


# scheme name (config key ``scheme``) -> builder of (controller, MPC design)
SCHEME_BUILDERS: dict[str, Callable[[Config, Parts], tuple[Controller, MPCDesign]]] = {
    "ism_mpc": _build_ism_mpc,
    "multirate": build_multirate,
    "event_triggered": _build_event_triggered,
}


def _parts(config: Config) -> Parts:
    relative = config.source.parent if config.source else None
    path = model_path(config.plant.model, relative_to=relative)
    mj = load_mujoco(path)
    n = mj.nq + mj.nv
    if len(config.constraints.x_max) != n:
        raise ConfigError(
            f"constraints.x_max must have {n} entries for {path.name} (nq + nv), "
            f"got {len(config.constraints.x_max)}"
        )
    schedule = make_schedule(
        float(mj.opt.timestep),
        config.sim.duration,
        config.rates.ism_period,
        config.rates.mpc_period,
    )
    nominal = NominalModel(path)
    if np.any(nominal.springref != 0):
        raise ConfigError(
            f"plant.model: {path.name} has a joint springref != 0; the MPC and the ISM "
            f"regulate the nominal model about the origin, which must be its equilibrium"
        )
    if not nominal.is_linear:
        raise ConfigError(
            f"plant.model: {path.name} has a nonlinear nominal model; the QP MPC needs a linear one"
        )
    if nominal.nu != 1:
        raise ConfigError(f"plant.model: {path.name} has {nominal.nu} actuators; one is supported")
    Q = np.array(config.mpc.Q, dtype=float)
    R = np.array(config.mpc.R, dtype=float)
    if R.shape != (nominal.nu, nominal.nu):
        raise ConfigError(f"mpc.R must be {nominal.nu}x{nominal.nu}, got {R.shape[0]}x{R.shape[1]}")
    for key, W in (("mpc.Q", Q), ("mpc.R", R)):
        if not np.allclose(W, W.T) or np.min(np.linalg.eigvalsh(W)) <= 0:
            raise ConfigError(f"{key} must be symmetric positive definite, got {W.tolist()}")
    x_max = np.array(config.constraints.x_max, dtype=float)
    return Parts(path=path, schedule=schedule, nominal=nominal, Q=Q, R=R, x_max=x_max)


def build(config: Config) -> Stack:
    """Turn a validated config into a ready-to-run stack (raises ConfigError on bad input)."""
    parts = _parts(config)
    controller, design = SCHEME_BUILDERS[config.scheme](config, parts)
    plant = Plant(parts.path, config.disturbance, parts.schedule.n_steps, config.sim.seed)
    return Stack(
        config=config, plant=plant, nominal=parts.nominal, design=design, controller=controller,
        schedule=parts.schedule, x0=np.array(config.sim.x0, dtype=float), x_max=parts.x_max,
        u_max=config.constraints.u_max, model_path=parts.path,
    )  # fmt: skip
