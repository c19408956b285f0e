"""Build a run from a validated ``Config``: plant, nominal model, limits, controller, schedule.

This is the one place where configuration turns into objects; everything downstream (the
loop, metrics, plots) gets objects, not config tables. The scheme comes from the registry
(``mpcism_mj.registry.SCHEMES``), so a new scheme is a module and a TOML file.

Limits: the MJCF's ``actuator_ctrlrange`` and ``jnt_range`` are the defaults of the true
input and position bounds; the controller file may tighten them, never loosen them.
Velocity bounds come from the file. Build-time numerics (matrix exponentials, DARE, LPs on
2x2 to 10x10 matrices) run with one BLAS thread: on these 2-core machines OpenBLAS's
threads make a 2x2 ``expm`` cost 8 ms instead of 15 us (the README's Speed section,
``benchmarks/bench_cart.py`` section 6).
"""

from __future__ import annotations

import contextlib
import os
from collections.abc import Iterator
from pathlib import Path

import numpy as np

from mpcism_mj._threads import one_blas_thread
from mpcism_mj.config import Config
from mpcism_mj.config.fields import per_channel
from mpcism_mj.control import inner_loop_design
from mpcism_mj.control.base import Controller, SimpleController, check_controller
from mpcism_mj.control.belief import belief, design_bounds
from mpcism_mj.control.inner_loop import ComputedTorquePD, InverseDynamicsLoop
from mpcism_mj.control.parts import Parts
from mpcism_mj.control.reference import Reference, check_reference
from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal import parity
from mpcism_mj.plant.actuation import actuation_stage, check_lag, lagged_model
from mpcism_mj.plant.disturbances import Disturbance, WorstMargin, from_section
from mpcism_mj.plant.mjcf import ModelInfo, load_mujoco, model_info
from mpcism_mj.plant.mujoco_plant import Plant, add_payload
from mpcism_mj.plant.sensing import Sensor
from mpcism_mj.rates import make_schedule
from mpcism_mj.registry import SCHEMES
from mpcism_mj.resources import model_path
from mpcism_mj.running.stack import Stack

# Beyond this many trace samples (about 1 GB of trace for the cart) a run is refused.
MAX_SAMPLES = 20_000_000
# A value beyond this is one whose square overflows a float (sqrt of 1.8e308 is 1.3e154):
# the design's arithmetic cannot hold it.
HUGE = 1e150
# A run's trace may take at most this share of the machine's memory: writing the run folder
# and computing the metrics make copies of whole fields.
MEMORY_SHARE = 0.5


def memory_bytes() -> int | None:
    """The memory this process can have [bytes]: the physical memory, or the cgroup's
    limit when lower (a container); None when the system does not say."""
    try:
        total = os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE")
    except (AttributeError, OSError, ValueError):  # no sysconf (Windows) or no such name
        return None
    try:
        limit = Path("/sys/fs/cgroup/memory.max").read_text().strip()
    except OSError:
        return total
    return min(total, int(limit)) if limit.isdigit() else total


def trace_bytes(rows: int, n: int, m: int) -> int:
    """A generous estimate of a run's trace [bytes]: rows x columns x 8, with the loop's t,
    x, u_cmd, the controllers' fields (x_nom, u_mpc, u_ism, sigma, residuals, ...), the
    applied u, w_m and a reference: about 1 + 4 n + 8 m float columns."""
    return rows * (1 + 4 * n + 8 * m) * 8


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
        hi = per_channel("constraints.u_max", c.u_max, m, "input")
        lo = -hi if not c.u_min else per_channel("constraints.u_min", c.u_min, m, "input")
        for j in range(m):
            index = "" if m == 1 else f"[{j}]"
            # the side at fault: u_min is -u_max when the file does not give it
            key_hi = f"constraints.u_max{index}"
            key_lo = f"constraints.u_min{index}" + ("" if c.u_min else f" (not given: -{key_hi})")
            if not hi[j] > 0:
                raise ConfigError(f"{key_hi} must be > 0, got {hi[j]:g}")
            if not lo[j] < 0:
                raise ConfigError(f"{key_lo} must be < 0, got {lo[j]:g}")
            if hi[j] > model[j, 1] or lo[j] < model[j, 0]:
                key = key_hi if hi[j] > model[j, 1] else key_lo
                hint = "" if key != key_lo or c.u_min else "; give constraints.u_min for it"
                raise ConfigError(
                    f"{key}: [{lo[j]:g}, {hi[j]:g}] is looser than the MJCF's actuator_ctrlrange "
                    f"[{model[j, 0]:g}, {model[j, 1]:g}] of '{info.input_names[j]}'; the file "
                    f"may tighten the model's limits, never loosen them{hint}"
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
    with one_blas_thread():
        return _build(config, controller, extra_disturbances)


def _build(config: Config, controller: Controller | None, extra: list[Disturbance] | None) -> Stack:
    if controller is not None:  # a user's object: what it is, before any work
        check_controller(controller, "controller")
    relative = config.source.parent if config.source else None
    path = model_path(config.plant.model, relative_to=relative)
    mj = load_mujoco(path, config.plant.actuation)  # servos -> torque motors with "torque"
    info = model_info(mj, path)
    n, m = info.n, info.nu
    if config.inner_loop.kind == "inverse_dynamics":  # manipulator (issue 9): fail fast
        inner_loop_design.check_actuators(info, path)
    # --- nonlinear MPC (issue 17): a scheme that drives the torques itself has no inner loop
    drives_torques = controller is None and SCHEMES.traits(config.scheme).get("drives_torques")
    if drives_torques and config.inner_loop.kind != "none":
        raise ConfigError(
            f"scheme '{config.scheme}' drives the joint torques itself; set inner_loop.kind = "
            f"'none' (got '{config.inner_loop.kind}')"
        )
    # --- end nonlinear MPC
    schedule = make_schedule(
        info.dt, config.sim.duration, config.rates.ism_period, config.rates.mpc_period
    )
    if schedule.n_steps + 1 > MAX_SAMPLES:
        raise ConfigError(
            f"sim.duration = {config.sim.duration:g} s is {schedule.n_steps + 1:.3g} physics "
            f"samples, more than the {MAX_SAMPLES:.3g} a run keeps in memory; shorten the run"
        )
    _check_memory(config.sim.duration, schedule.n_steps + 1, n, m)
    if config.sim.x0 and len(config.sim.x0) != n:
        raise ConfigError(f"sim.x0 must have {n} entries (one per state), got {len(config.sim.x0)}")
    x0 = np.array(config.sim.x0, dtype=float) if config.sim.x0 else np.zeros(n)
    x_bounds = state_bounds(config, info)
    u_bounds = input_bounds(config, info)
    _check_x0(config, x0, x_bounds, info)
    try:  # before the plant's own changes to the model; every plant: it must be the plant's
        nominal = parity.checked_nominal(path, mj, x_bounds)
    except ConfigError as exc:  # manipulator (issue 9): Pinocchio's parser errors span lines
        raise ConfigError(inner_loop_design.one_line(str(exc))) from None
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
    mj = _lagged(config, mj, path)  # issue 15: the actuators' lag, on the plant's copy only
    _plant_changes(config, mj, info)
    disturbances = from_section(config.disturbance, extra)
    for item in disturbances.items:  # the adversary that aims at the tightest constraint
        if isinstance(item, WorstMargin):
            item.x_max = np.max(np.abs(x_bounds), axis=1)
    plant = Plant(path, disturbances, u_bounds, schedule.n_steps, config.sim.seed, model=mj)
    # Sensing and actuation as on hardware (issue 15, truth-side): a stage only when one is on.
    rows = schedule.n_steps + 1
    sensor = None
    if config.sensing.on:
        sensor = Sensor(config.sensing, info.nq, info.nv, info.dt, rows, config.sim.seed)
    actuator = actuation_stage(config.actuation, plant.model, plant.data, rows)
    # The design reads the belief only ([assume] and the nominal model), never the truth.
    assumed = belief(config.assume, info)
    inner_loop_on = config.inner_loop.kind == "inverse_dynamics"
    designed = controller is None or inner_loop_on  # a user's own law needs no design
    with _design_arithmetic(config):
        design_w = design_bounds(assumed, info, x_bounds, inner_loop_on) if designed else None
    design_nominal, design_u = nominal, u_bounds
    # --- manipulator inner loop (issue 9, docs/manipulator.md): the scheme sees the double
    # integrators qddot = v, the v box and eta's bounds; the stack keeps the true torque limits.
    inner = None
    if config.inner_loop.kind == "inverse_dynamics":
        with _design_arithmetic(config):
            inner = inner_loop_design.design(
                config=config,
                path=path,
                info=info,
                nominal=nominal,
                x_bounds=x_bounds,
                u_bounds=u_bounds,
                reference=reference,
                torque_bounds=design_w,
                schedule=schedule,
                belief=assumed,
            )
        design_nominal, design_u, design_w = inner.model, inner.v_bounds, inner.bounds
    # --- end manipulator inner loop
    parts = Parts(
        path=path,
        info=info,
        schedule=schedule,
        nominal=design_nominal,
        Q=Q,
        R=R,
        x_bounds=x_bounds,
        u_bounds=design_u,
        disturbance=design_w,
        reference=reference,
    )
    if controller is None and inner is not None and inner.outer == "pd":  # manipulator
        # the computed-torque PD baseline on the double integrators (no MPC, no ISM)
        controller = ComputedTorquePD(reference, inner.pd_kp, inner.pd_kd)
    elif controller is None:
        if not design_nominal.is_linear and not drives_torques:
            raise ConfigError(_nonlinear_refusal(config, info, path))
        with _design_arithmetic(config):
            controller = SCHEMES.get(config.scheme)(config, parts)
        check_controller(controller, f"scheme '{config.scheme}'")
    if isinstance(controller, SimpleController):  # a user's law needs the clock
        controller.dt = schedule.dt
    if controller.m != m:
        inputs = f"{controller.m} input" + ("s" if controller.m != 1 else "")
        raise ConfigError(f"controller: it has {inputs}, {path.name} has {m}")
    if inner is not None:  # manipulator: v from the controller, torques to the plant
        controller = InverseDynamicsLoop(controller, inner)
    return Stack(
        config=config,
        plant=plant,
        controller=controller,
        schedule=schedule,
        x0=x0,
        x_bounds=x_bounds,
        u_bounds=u_bounds,
        info=info,
        reference=reference,
        nominal=nominal,
        model_path=path,
        belief=assumed,
        design_bounds=design_w,
        inner=inner,
        sensing=sensor,
        actuation=actuator,
    )


# The sections that make the plant: the design never reads them (control/belief.py).
TRUTH_SECTIONS = ("plant", "disturbance", "sensing", "actuation")


@contextlib.contextmanager
def _design_arithmetic(config: Config) -> Iterator[None]:
    """The design's floating point (gamma, radii, DARE, terminal set): an overflow, a
    division by zero or an invalid operation is a one-line ConfigError naming the largest
    value given (a bound beyond a float's range), raised where it happens, instead of
    NumPy's RuntimeWarnings printed before an error about an infinite radius."""
    try:
        with np.errstate(over="raise", divide="raise", invalid="raise"):
            yield
    except FloatingPointError as exc:
        design = {k: v for k, v in config.to_dict().items() if k not in TRUTH_SECTIONS}
        key, value = _largest_value(design)
        cause = (
            f"the largest value given is {key} = {value:g}, too large for a float"
            if abs(value) > HUGE
            else "the model or the values given make it degenerate (a zero gain or bound?)"
        )
        raise ConfigError(
            f"scheme '{config.scheme}': the design's arithmetic failed ({exc}); {cause}"
        ) from None


def _largest_value(tables: dict, prefix: str = "") -> tuple[str, float]:
    """(dotted key, value) of the float of largest magnitude in the config's tables."""
    best = ("", 0.0)
    for name, value in tables.items():
        key = f"{prefix}{name}"
        if isinstance(value, dict):
            found = _largest_value(value, f"{key}.")
        elif isinstance(value, list):
            flat = np.ravel(np.array(value, dtype=object)) if value else []
            floats = [float(v) for v in flat if isinstance(v, float)]
            found = (key, max(floats, key=abs)) if floats else best
        else:
            found = (key, value) if isinstance(value, float) else best
        if abs(found[1]) > abs(best[1]):
            best = found
    return best


def _check_memory(duration: float, rows: int, n: int, m: int) -> None:
    """Refuse a run whose trace cannot fit in memory, before anything is allocated."""
    memory = memory_bytes()
    need = trace_bytes(rows, n, m)
    if memory is not None and need > MEMORY_SHARE * memory:
        raise ConfigError(
            f"sim.duration = {duration:g} s is {rows:.3g} physics samples, a trace of about "
            f"{need / 1e9:.3g} GB, more than the {MEMORY_SHARE * memory / 1e9:.3g} GB a run may "
            f"take here ({MEMORY_SHARE:.0%} of {memory / 1e9:.3g} GB of memory); shorten the run"
        )


def _check_x0(config: Config, x0: np.ndarray, x_bounds: np.ndarray, info: ModelInfo) -> None:
    outside = (x0 < x_bounds[:, 0]) | (x0 > x_bounds[:, 1])
    if outside.any() and not config.sim.allow_infeasible_x0:
        j = int(np.flatnonzero(outside)[0])
        raise ConfigError(
            f"sim.x0[{j}] = {x0[j]:g} is outside the state bounds [{x_bounds[j, 0]:g}, "
            f"{x_bounds[j, 1]:g}] of {info.state_names[j]}; set sim.allow_infeasible_x0 = true "
            f"to run from it anyway"
        )


def _lagged(config: Config, mj, path: Path):
    """The plant's model with ``actuation.lag`` on its actuators (recompiled), or ``mj``."""
    lag = check_lag(config.actuation.lag, mj, path)
    return lagged_model(path, lag) if np.any(lag > 0) else mj


def _plant_changes(config: Config, mj, info: ModelInfo) -> None:
    """What the file adds to the real plant only: extra viscous damping, a payload."""
    damping = config.disturbance.damping
    values = per_channel("disturbance.damping", damping, info.nv, "joint")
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
    if inner_loop_design.fully_actuated(info):
        return (
            f"{why}; set inner_loop.kind = 'inverse_dynamics' (one motor per joint: the "
            f"inverse dynamics make it joint double integrators)"
        )
    return (
        f"{why}, and it is not fully actuated ({info.nu} motor(s) for {info.nv} joint(s)), so "
        f"the inverse-dynamics inner loop, which needs one motor per joint, cannot make it one"
    )


__all__ = ["MAX_SAMPLES", "Path", "build", "input_bounds", "memory_bytes", "state_bounds"]
