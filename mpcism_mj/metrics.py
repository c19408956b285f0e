"""Performance indices of Sec. 7 and the checks a regression run needs.

x_RMS = sqrt(1/n_s sum_{i=1..n_s} sum_j x_ji^2), Sigma_RMS = sqrt(1/n_s sum_{i=1..n_s}
Sigma_i^2) over the physics samples i = 1..n_s (the paper's formulas; sample 0 is
excluded as there), n_up = number of state transmissions / MPC updates, t = 0 included.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpcism_mj.loop import Result
from mpcism_mj.stack import Stack


def _percentiles(values: np.ndarray) -> dict[str, float]:
    if values.size == 0:
        return {"median": float("nan"), "p99": float("nan"), "max": float("nan")}
    return {
        "median": float(np.median(values)),
        "p99": float(np.percentile(values, 99)),
        "max": float(np.max(values)),
    }


def chattering(u: np.ndarray, duration: float) -> float:
    """Total variation of the applied input per second, sum_i |u_{i+1} - u_i| / duration [N/s]."""
    return float(np.abs(np.diff(u)).sum() / duration) if duration > 0 else float("nan")


def compute(stack: Stack, result: Result) -> dict[str, Any]:
    """The run's metrics as a flat, JSON-able dict (see SPEC 5, run folder)."""
    tr = result.trace
    x, sigma, u = tr["x"][1:], tr["sigma"][1:], tr["u"]
    d = stack.design
    state_excess = np.abs(tr["x"]) - stack.x_max
    input_excess = np.abs(u) - stack.u_max
    return {
        "status": result.status,
        "x_rms": float(np.sqrt(np.mean(np.sum(x**2, axis=1)))) if len(x) else float("nan"),
        "sigma_rms": float(np.sqrt(np.mean(sigma**2))) if len(sigma) else float("nan"),
        **result.counters,
        "max_state_violation": float(max(0.0, state_excess.max(initial=0.0))),
        "max_input_violation": float(max(0.0, input_excess.max(initial=0.0))),
        "min_state_margin": float(-state_excess.max(initial=-np.inf)),
        "max_abs_u": float(np.abs(u).max(initial=0.0)),
        "min_input_margin": float(stack.u_max - np.abs(u).max(initial=0.0)),
        "u_tv_per_s": chattering(u, result.sim_s),
        "max_dev_nominal": float(np.abs(tr["x"] - tr["x_nom"]).max(initial=0.0)),
        "mpc_solve_us": _percentiles(result.solve_us),
        "wall_s": float(result.wall_s),
        "sim_s": float(result.sim_s),
        "rtf": float(result.sim_s / result.wall_s) if result.wall_s > 0 else float("nan"),
        "samples": int(result.samples),
        "physics_dt": stack.schedule.dt,
        "ism_period": stack.schedule.ism_period,
        "mpc_period": stack.schedule.mpc_period,
        "mpc_u_bar": d.u_bar,
        "tightening_gamma": d.gamma,
        "tightening_lipschitz": d.lipschitz,
        "tightening_radii": [float(r) for r in d.radii],
        "terminal_rho_f": d.rho_f,
        "terminal_polytope_rows": int(d.terminal_H.shape[0]),
        "K": d.K.tolist(),
        "P": d.P.tolist(),
    }


SUMMARY_KEYS = (
    "status", "x_rms", "sigma_rms", "n_up", "n_mpc_solves", "mpc_fallbacks",
    "max_state_violation", "max_input_violation", "min_state_margin", "max_dev_nominal",
    "mpc_solve_us", "tightening_radii", "terminal_rho_f", "wall_s", "rtf",
    "u_tv_per_s",
)  # fmt: skip
# Printed only when a scheme reports them: the multirate scheme's allocation and residual
# monitor, the event-triggered scheme's network counters.
OPTIONAL_KEYS = (
    "allocation_retries", "residual_bound", "residual_worst_ratio",
    "residual_steps_above", "mpc_residual_worst_ratio", "mpc_residual_periods_above",
    "state_packets_sent", "state_packets_lost", "state_packets_delivered",
    "plan_packets_sent", "plan_packets_lost", "plan_packets_delivered", "sensor_timeouts",
)  # fmt: skip


def format_table(metrics: dict[str, Any]) -> str:
    """A two-column text table of the headline metrics."""
    lines = []
    for key in (*SUMMARY_KEYS, *(k for k in OPTIONAL_KEYS if k in metrics)):
        value = metrics.get(key)
        if isinstance(value, dict):
            text = ", ".join(f"{k} {v:.1f}" for k, v in value.items())
            key = f"{key} [us]" if key.endswith("_us") else key
        elif isinstance(value, list):
            text = "[" + ", ".join(f"{v:.4g}" for v in value) + "]"
        elif isinstance(value, float):
            text = f"{value:.6g}"
        else:
            text = str(value)
        lines.append(f"  {key:<26} {text}")
    return "\n".join(lines)
