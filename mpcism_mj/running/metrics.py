"""Performance indices of Sec. 7 and the checks a regression run needs.

x_RMS = sqrt(1/n_s sum_{i=1..n_s} sum_j x_ji^2), Sigma_RMS = sqrt(1/n_s sum_{i=1..n_s}
Sigma_i^2) over the physics samples i = 1..n_s (the paper's formulas; sample 0 is
excluded as there), n_up = number of state transmissions / MPC updates, t = 0 included.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpcism_mj.control.inner_loop import box_excess
from mpcism_mj.control.mpc import MPCDesign
from mpcism_mj.control.reference import continuation_margins, reference_key
from mpcism_mj.running import assumption, provenance
from mpcism_mj.running.loop import Result
from mpcism_mj.running.stack import Stack


def _percentiles(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"median": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "median": float(np.median(values)),
        "p99": float(np.percentile(values, 99)),
        "max": float(np.max(values)),
    }


def chattering(u: np.ndarray, duration: float) -> float:
    """Total variation of the applied input per second, sum_i |u_{i+1} - u_i| / duration,
    summed over the inputs [N/s]."""
    return float(np.abs(np.diff(u, axis=0)).sum() / duration) if duration > 0 else float("nan")


def _rms(values: np.ndarray) -> float:
    """sqrt(mean_i sum_j v_ij^2) over the rows (NaN for none)."""
    if not len(values):
        return float("nan")
    return float(np.sqrt(np.mean(np.sum(values.reshape(len(values), -1) ** 2, axis=1))))


def compute(stack: Stack, result: Result) -> dict[str, Any]:
    """The run's metrics as a flat, JSON-able dict (docs/api.md, "The metrics"; the README's
    run folder).

    ``status`` is the run's ('ok', 'diverged ...') unless a true constraint was violated:
    then 'constraint_violated'; a run whose truth lay outside the design's assumption adds
    'assumption_violated' ('constraint_violated+assumption_violated' when both hold; a
    diverged run stays 'diverged ...'). ``within_assumption`` and ``assumption_report``:
    ``mpcism_mj.running.assumption``.
    """
    # A diverged run's last states can be huge: their squares overflow to inf, which is what
    # its RMS and deviations are (said by the status), not a RuntimeWarning to print.
    with np.errstate(over="ignore"):
        return _compute(stack, result)


def _compute(stack: Stack, result: Result) -> dict[str, Any]:
    tr = result.trace
    x_all, u = tr["x"], tr["u"]
    x = x_all[1:]
    state_excess = box_excess(x_all, stack.x_bounds)
    input_excess = box_excess(u, stack.u_bounds)
    x_ref = tr.get("x_ref")
    error_all = x_all - x_ref if x_ref is not None else x_all
    error = error_all[1:]  # the RMS over i = 1..n_s, as x_RMS
    status = result.status
    state_steps = int(np.count_nonzero((state_excess > 0).any(axis=1)))
    input_steps = int(np.count_nonzero((input_excess > 0).any(axis=1)))
    if status == "ok" and (state_steps or input_steps):
        status = "constraint_violated"
    out: dict[str, Any] = {
        "status": status,
        "x_rms": _rms(x),
        "sigma_rms": _rms(tr["sigma"][1:]) if "sigma" in tr else float("nan"),
        "tracking_rms": _rms(error),
        "max_tracking_error": float(np.linalg.norm(error_all, axis=1).max(initial=0.0)),
        **result.counters,
        "max_state_violation": float(max(0.0, state_excess.max(initial=0.0))),
        "max_input_violation": float(max(0.0, input_excess.max(initial=0.0))),
        "state_violation_steps": state_steps,
        "input_violation_steps": input_steps,
        "min_state_margin": float(-state_excess.max(initial=-np.inf)),
        "max_abs_u": float(np.abs(u).max(initial=0.0)),
        "min_input_margin": float(-input_excess.max(initial=-np.inf)),
        "u_tv_per_s": chattering(u, result.sim_s),
        "mpc_solve_us": _percentiles(result.solve_us),
        "wall_s": float(result.wall_s),
        "sim_s": float(result.sim_s),
        "rtf": float(result.sim_s / result.wall_s) if result.wall_s > 0 else float("nan"),
        "samples": int(result.samples),
        "physics_dt": stack.schedule.dt,
        "ism_period": stack.schedule.ism_period,
        "mpc_period": stack.schedule.mpc_period,
    }
    if "x_nom" in tr:
        out["max_dev_nominal"] = float(np.abs(tr["x"] - tr["x_nom"]).max(initial=0.0))
    out.update(stack.controller.design_metrics())
    out.update(_continuation(stack))
    # --- sensing and actuation (issue 15): only for a plant with a sensing or actuation stage
    if stack.sensing is not None:
        out.update(stack.sensing.metrics(tr))
    if stack.actuation is not None:
        out.update(stack.actuation.metrics(tr, result.sim_s))
    # --- end sensing and actuation
    # The controller's own (the manipulator's joint metrics with an inner loop or the
    # nonlinear MPC, docs/manipulator.md)
    out.update(stack.controller.run_metrics(tr))
    out.update(assumption.report(stack, result, out))
    if out["within_assumption"] is False and not status.startswith("diverged"):
        out["status"] = "+".join([*([status] if status != "ok" else []), ASSUMPTION_VIOLATED])
    out["provenance"] = provenance.record(stack.config, stack.model_path)
    return out


ASSUMPTION_VIOLATED = "assumption_violated"


def _continuation(stack: Stack) -> dict[str, Any]:
    """A tracking MPC without a terminal set: whether following the reference is a feasible
    continuation of every plan (``control.reference.continuation_margins``, docs/guarantees.md
    section 8), for periods starting at every physics step; {} for regulation, without an
    MPC or with a terminal set."""
    design = stack.design
    if stack.reference.is_zero or not isinstance(design, MPCDesign) or design.terminal != "none":
        return {}  # (the nonlinear MPC has no (A_d, B_d): docs/nmpc.md)
    sched = stack.schedule
    # every period a plan may append: from t = 0 to the last MPC instant's horizon
    times = np.arange(sched.n_steps + design.horizon * sched.mpc_every + 1) * sched.dt
    reference = stack.reference
    state, inputs = continuation_margins(reference, design, times)
    out: dict[str, Any] = {
        "reference_state_margin": state.tolist(),
        "reference_input_margin": inputs.tolist(),
        "reference_feasible_continuation": bool(np.all(state >= 0) and np.all(inputs >= 0)),
    }
    if not out["reference_feasible_continuation"]:  # the key that sets the worst value
        j = int(np.argmin(state))
        out["reference_continuation_key"] = (
            reference_key(reference.kind, j < reference.nq)
            if state[j] < 0
            else reference_key(reference.kind, False)  # the feedforward: its accelerations
        )
    return out


def status_flags(status: str) -> set[str]:
    """The parts of a run's status: ``constraint_violated+assumption_violated`` -> both."""
    return set(status.split("+"))


SUMMARY_KEYS = (
    "status",
    "within_assumption",
    "x_rms",
    "sigma_rms",
    "tracking_rms",
    "n_up",
    "n_mpc_solves",
    "mpc_fallbacks",
    "max_state_violation",
    "max_input_violation",
    "state_violation_steps",
    "input_violation_steps",
    "min_state_margin",
    "max_dev_nominal",
    "mpc_solve_us",
    "tightening_radii",
    "intersample_margin",
    "terminal_rho_f",
    "wall_s",
    "rtf",
    "u_tv_per_s",
)
# Printed only when a scheme reports them: the multirate scheme's allocation and residual
# monitor, the event-triggered scheme's network counters.
OPTIONAL_KEYS = (
    "ism_dominates",
    "ism_dominates_true",
    "allocation_retries",
    "residual_bound",
    "residual_worst_ratio",
    "residual_steps_above",
    "mpc_residual_worst_ratio",
    "mpc_residual_periods_above",
    "state_packets_sent",
    "state_packets_lost",
    "state_packets_delivered",
    "plan_packets_sent",
    "plan_packets_lost",
    "plan_packets_delivered",
    "sensor_timeouts",
    "measurement_error_max",
    "sensing_delay_s",
    "u_cmd_tv_per_s",
    "actuation_delay_s",
    "actuation_lag_s",
)


# --- manipulator metrics (issue 9): printed only for a run with an inner loop
ARM_KEYS = (
    "tracking_rms_joints",
    "max_tracking_error_joints",
    "max_joint_limit_violation",
    "max_velocity_violation",
    "torque_saturation_steps",
    "max_torque_demand_ratio",
    "peak_torque",
    "inner_loop_v_max",
    "inner_loop_eta_bound",
    "eta_max",
)
# --- end manipulator metrics


def format_table(metrics: dict[str, Any]) -> str:
    """A two-column text table of the headline metrics."""
    lines = []
    for key in (*SUMMARY_KEYS, *OPTIONAL_KEYS, *ARM_KEYS):
        if key not in metrics:
            continue
        value = metrics[key]
        if isinstance(value, dict):
            text = ", ".join(f"{k} {v:.1f}" for k, v in value.items())
            key = f"{key} [us]" if key.endswith("_us") else key
        elif isinstance(value, list) and value and isinstance(value[-1], list):
            key, text = f"{key} (r_N)", "[" + ", ".join(f"{v:.4g}" for v in value[-1]) + "]"
        elif isinstance(value, list):
            text = "[" + ", ".join(f"{v:.4g}" for v in value) + "]"
        elif isinstance(value, float):
            text = f"{value:.6g}"
        else:
            text = str(value)
        lines.append(f"  {key:<26} {text}")
    return "\n".join(lines)
