"""Build a run from a validated ``Config``: plant, nominal model, limits, controller, schedule.

This is the one place where configuration turns into objects; everything downstream (the
loop, metrics, plots) gets objects, not config tables. The scheme comes from the registry
(``mpcism_mj.registry.SCHEMES``), so a new scheme is a module and a TOML file.

Limits: the MJCF's ``actuator_ctrlrange`` and ``jnt_range`` are the defaults of the true
input and position bounds; the controller file may tighten them, never loosen them.
Velocity bounds come from the file. Build-time numerics (matrix exponentials, DARE, LPs on
2x2 to 10x10 matrices) run with one BLAS thread: on these 2-core machines OpenBLAS's
threads make a 2x2 ``expm`` cost 8 ms instead of 15 us (SPEC 6).
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
from threadpoolctl import threadpool_limits

from mpcism_mj.config import Config
from mpcism_mj.control import inner_loop
from mpcism_mj.control.base import Controller, SimpleController
from mpcism_mj.control.belief import belief, design_bounds
from mpcism_mj.control.reference import Reference, check_reference
from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal import NominalModel, parity
from mpcism_mj.plant.disturbances import Disturbance, WorstMargin, _per_channel, from_section
from mpcism_mj.plant.mjcf import ModelInfo, load_mujoco, model_info
from mpcism_mj.plant.mujoco_plant import Plant, add_payload
from mpcism_mj.registry import SCHEMES
from mpcism_mj.resources import model_path
from mpcism_mj.running.rates import make_schedule
from mpcism_mj.running.stack import Stack
from mpcism_mj.schemes.common import Parts

# Beyond this many trace samples (about 1 GB of trace for the cart) a run is refused.
MAX_SAMPLES = 20_000_000


def state_bounds(config: Config, info: ModelInfo) -> np.ndarray:
    """(n, 2) true state bounds: the file's, inside the MJCF's joint ranges."""
    c, n = config.constraints, info.n
    model = np.vstack([info.q_range, np.tile([-np.inf, np.inf], (info.nv, 1))])
    if c.x_max:
        if len(c.x_max) != n:
            raise ConfigError(
                f"constraints.x_max must have {n} entries for {info.path.name} (nq + nv), "
                f"got {len(c.x_max)}"
            )
        hi = np.array(c.x_max, dtype=float)
        lo = -hi if not c.x_min else np.array(c.x_min, dtype=float)
        if len(lo) != n:
            raise ConfigError(f"constraints.x_min must have {n} entries, got {len(lo)}")
        for j in range(n):
            if not hi[j] > 0 or not lo[j] < 0:
                raise ConfigError(
                    f"constraints.x_max[{j}] must be > 0 and constraints.x_min[{j}] < 0 (the "
                    f"origin inside the box), got [{lo[j]:g}, {hi[j]:g}]"
                )
            if hi[j] > model[j, 1] or lo[j] < model[j, 0]:
                raise ConfigError(
                    f"constraints.x_max[{j}]: [{lo[j]:g}, {hi[j]:g}] is looser than the MJCF's "
                    f"jnt_range [{model[j, 0]:g}, {model[j, 1]:g}] of {info.state_names[j]}; "
                    f"the file may tighten the model's limits, never loosen them"
                )
        bounds = np.column_stack([lo, hi])
    else:
        if c.x_min:
            raise ConfigError("constraints.x_min needs constraints.x_max")
        bounds = model
    missing = [j for j in range(n) if not np.all(np.isfinite(bounds[j]))]
    if missing:
        names = [info.state_names[j] for j in missing]
        raise ConfigError(
            f"constraints.x_max: no bound for {names} (the MJCF has no range for it); give "
            f"constraints.x_max with {n} entries"
        )
    return bounds


def input_bounds(config: Config, info: ModelInfo) -> np.ndarray:
    """(m, 2) true input bounds: the file's, inside the MJCF's ``actuator_ctrlrange``."""
    c, m = config.constraints, info.nu
    model = info.u_range
    if not c.u_max:
        if c.u_min:
            raise ConfigError("constraints.u_min needs constraints.u_max")
        bounds = model.copy()
    else:
        hi = _per_channel("constraints.u_max", c.u_max, m, "input")
        lo = -hi if not c.u_min else _per_channel("constraints.u_min", c.u_min, m, "input")
        for j in range(m):
            key = "constraints.u_max" if m == 1 else f"constraints.u_max[{j}]"
            if not hi[j] > 0 or not lo[j] < 0:
                raise ConfigError(f"{key} must be > 0 (and u_min < 0), got [{lo[j]:g}, {hi[j]:g}]")
            if hi[j] > model[j, 1] or lo[j] < model[j, 0]:
                raise ConfigError(
                    f"{key}: [{lo[j]:g}, {hi[j]:g}] is looser than the MJCF's actuator_ctrlrange "
                    f"[{model[j, 0]:g}, {model[j, 1]:g}] of '{info.input_names[j]}'; the file "
                    f"may tighten the model's limits, never loosen them"
                )
        bounds = np.column_stack([lo, hi])
    if not np.all(np.isfinite(bounds)):
        raise ConfigError(
            "constraints.u_max: the MJCF's actuators have no ctrlrange; give constraints.u_max"
        )
    return bounds


def _weights(config: Config, n: int, m: int) -> tuple[np.ndarray, np.ndarray]:
    Q = np.array(config.mpc.Q, dtype=float) if config.mpc.Q else np.eye(n)
    R = np.array(config.mpc.R, dtype=float) if config.mpc.R else np.eye(m)
    if Q.shape != (n, n):
        raise ConfigError(f"mpc.Q must be {n}x{n}, got {Q.shape[0]} rows")
    if R.shape != (m, m):
        raise ConfigError(
            f"mpc.R must be {m}x{m}, got {R.shape[0]}x{R.shape[1] if R.ndim > 1 else 0}"
        )
    for key, W in (("mpc.Q", Q), ("mpc.R", R)):
        if not np.allclose(W, W.T) or np.min(np.linalg.eigvalsh(W)) <= 0:
            raise ConfigError(f"{key} must be symmetric positive definite, got {W.tolist()}")
    return Q, R


def build(
    config: Config,
    controller: Controller | None = None,
    extra_disturbances: list[Disturbance] | None = None,
) -> Stack:
    """Turn a validated config into a ready-to-run stack (raises ConfigError on bad input).

    ``controller``: a user's ``Controller`` to run instead of the file's scheme (its
    ``[mpc]``/``[ism]`` sections are then unused); ``extra_disturbances``: a user's
    ``Disturbance`` objects, added to the file's.
    """
    with threadpool_limits(limits=1, user_api="blas"):
        return _build(config, controller, extra_disturbances)


def _build(config: Config, controller: Controller | None, extra: list[Disturbance] | None) -> Stack:
    relative = config.source.parent if config.source else None
    path = model_path(config.plant.model, relative_to=relative)
    mj = load_mujoco(path, config.plant.actuation)  # servos -> torque motors with "torque"
    info = model_info(mj, path)
    n, m = info.n, info.nu
    if config.inner_loop.kind == "inverse_dynamics":  # manipulator (issue 9): fail fast
        inner_loop.check_actuators(info, path)
    schedule = make_schedule(
        info.dt, config.sim.duration, config.rates.ism_period, config.rates.mpc_period
    )
    if schedule.n_steps + 1 > MAX_SAMPLES:
        raise ConfigError(
            f"sim.duration = {config.sim.duration:g} s is {schedule.n_steps + 1:.3g} physics "
            f"samples, more than the {MAX_SAMPLES:.3g} a run keeps in memory; shorten the run"
        )
    if config.sim.x0 and len(config.sim.x0) != n:
        raise ConfigError(f"sim.x0 must have {n} entries (one per state), got {len(config.sim.x0)}")
    x0 = np.array(config.sim.x0, dtype=float) if config.sim.x0 else np.zeros(n)
    x_bounds = state_bounds(config, info)
    u_bounds = input_bounds(config, info)
    _check_x0(config, x0, x_bounds, info)
    try:
        nominal = NominalModel(path, mj)  # before the plant's own changes to the model
    except ConfigError as exc:  # manipulator (issue 9): Pinocchio's parser errors span lines
        raise ConfigError(inner_loop.one_line(str(exc))) from None
    parity.check(nominal, mj, path, x_bounds)  # every plant: the nominal must be the plant's
    if np.any(nominal.springref != 0):
        raise ConfigError(
            f"plant.model: {path.name} has a joint springref != 0; the MPC and the ISM "
            f"regulate the nominal model about the origin, which must be its equilibrium"
        )
    reference = Reference(config.reference, info.nq, n, x0)
    check_reference(
        reference, x_bounds, np.arange(schedule.n_steps + 1) * schedule.dt, info.state_names
    )
    Q, R = _weights(config, n, m) if controller is None else (np.eye(n), np.eye(m))
    _plant_changes(config, mj, info)
    disturbances = from_section(config.disturbance, extra)
    for item in disturbances.items:  # the adversary that aims at the tightest constraint
        if isinstance(item, WorstMargin):
            item.x_max = np.max(np.abs(x_bounds), axis=1)
    plant = Plant(path, disturbances, u_bounds, schedule.n_steps, config.sim.seed, model=mj)
    # The design reads the belief only ([assume] and the nominal model), never the truth.
    assumed = belief(config.assume, info)
    inner_loop_on = config.inner_loop.kind == "inverse_dynamics"
    designed = controller is None or inner_loop_on  # a user's own law needs no design
    design_w = design_bounds(assumed, info, x_bounds, inner_loop_on) if designed else None
    design_nominal, design_u = nominal, u_bounds
    # --- manipulator inner loop (issue 9, docs/manipulator.md): the scheme sees the double
    # integrators qddot = v, the v box and eta's bounds; the stack keeps the true torque limits.
    inner = None
    if config.inner_loop.kind == "inverse_dynamics":
        inner = inner_loop.design(
            config,
            path,
            info,
            nominal,
            x_bounds,
            u_bounds,
            reference,
            design_w,
            schedule,
            assumed,
        )
        design_nominal, design_u, design_w = inner.model, inner.v_bounds, inner.bounds
    # --- end manipulator inner loop
    parts = Parts(
        path=path, info=info, schedule=schedule, nominal=design_nominal, Q=Q, R=R,
        x_bounds=x_bounds, u_bounds=design_u, disturbance=design_w, reference=reference,
    )  # fmt: skip
    if controller is None and inner is not None and inner.outer == "pd":  # manipulator
        controller = inner.pd(reference)
    elif controller is None:
        if not design_nominal.is_linear:
            raise ConfigError(_nonlinear_refusal(config, info, path))
        controller = SCHEMES.get(config.scheme)(config, parts)
    if isinstance(controller, SimpleController):  # a user's law needs the clock
        controller.dt = schedule.dt
    if getattr(controller, "m", m) != m:
        raise ConfigError(f"controller: it has {controller.m} inputs, {path.name} has {m}")
    if inner is not None:  # manipulator: v from the controller, torques to the plant
        controller = inner.wrap(controller)
    return Stack(
        config=config, plant=plant, controller=controller, schedule=schedule, x0=x0,
        x_bounds=x_bounds, u_bounds=u_bounds, info=info, reference=reference, nominal=nominal,
        model_path=path, belief=assumed, design_bounds=design_w, inner=inner,
    )  # fmt: skip


def _check_x0(config: Config, x0: np.ndarray, x_bounds: np.ndarray, info: ModelInfo) -> None:
    outside = (x0 < x_bounds[:, 0]) | (x0 > x_bounds[:, 1])
    if outside.any() and not config.sim.allow_infeasible_x0:
        j = int(np.flatnonzero(outside)[0])
        raise ConfigError(
            f"sim.x0[{j}] = {x0[j]:g} is outside the state bounds [{x_bounds[j, 0]:g}, "
            f"{x_bounds[j, 1]:g}] of {info.state_names[j]}; set sim.allow_infeasible_x0 = true "
            f"to run from it anyway"
        )


def _plant_changes(config: Config, mj, info: ModelInfo) -> None:
    """What the file adds to the real plant only: extra viscous damping, a payload."""
    damping = config.disturbance.damping
    values = _per_channel("disturbance.damping", damping, info.nv, "joint")
    if np.any(values):
        mj.dof_damping[:] += values
    # manipulator (issue 9); 0: nothing
    add_payload(mj, config.plant.payload_mass, info.path, config.plant.payload_site)


def _nonlinear_refusal(config: Config, info: ModelInfo, path: Path) -> str:
    """Why a nonlinear plant without the inner loop cannot run the file's scheme."""
    why = (
        f"plant.model: {path.name} has a nonlinear nominal model; the QP MPC of scheme "
        f"'{config.scheme}' needs a linear one"
    )
    if inner_loop.fully_actuated(info):
        return (
            f"{why}; set inner_loop.kind = 'inverse_dynamics' (one motor per joint: the "
            f"inverse dynamics make it joint double integrators)"
        )
    return (
        f"{why}, and it is not fully actuated ({info.nu} motor(s) for {info.nv} joint(s)), so "
        f"the inverse-dynamics inner loop, which needs one motor per joint, cannot make it one"
    )


__all__ = ["MAX_SAMPLES", "Path", "build", "input_bounds", "state_bounds"]
