"""The unit of every metric a campaign shows, declared once (``metrics.compute``'s names,
nested dicts flattened with a dot: ``mpc_solve_us.median``), and of the config keys a
campaign or a margin search usually varies.

A unit is a template: ``{x}`` the state's units, ``{u}`` the input's, ``{q}`` the joint
positions', ``{a}`` the joint accelerations' (``signals.accel_units``); ``unit`` fills it
in from the plant's units, a list of one unit where they agree (``rad``), else
``state units (m, m/s)``. ``1``: dimensionless (a ratio); ``count``: a number of steps,
periods, solves or packets; ``true/false``: a check. A name declared nowhere has no unit
(``unit`` returns None, shown as '-'): nothing is guessed from a name.

``MEASURED``: metrics of what happened in the run, outcomes even when every run of a
campaign has the same value (``max_state_violation`` = 0 everywhere); the others are the
design's (periods, gamma, radii, bounds), read from the configuration.
"""

from __future__ import annotations

from collections.abc import Sequence

from mpcism_mj.running.signals import accel_units

METRIC_UNITS: dict[str, str] = {
    # the paper's indices and the true boxes (metrics.compute)
    "x_rms": "{x}",
    "sigma_rms": "units of G x",
    "tracking_rms": "{x}",
    "max_tracking_error": "{x}",
    "max_state_violation": "{x}",
    "min_state_margin": "{x}",
    "max_input_violation": "{u}",
    "min_input_margin": "{u}",
    "max_abs_u": "{u}",
    "u_tv_per_s": "{u}/s",
    "u_cmd_tv_per_s": "{u}/s",
    "max_dev_nominal": "{x}",
    "state_violation_steps": "count",
    "input_violation_steps": "count",
    # timing and schedule
    "wall_s": "s",
    "run_wall_s": "s",
    "sim_s": "s",
    "rtf": "1",
    "samples": "count",
    "physics_dt": "s",
    "ism_period": "s",
    "mpc_period": "s",
    "sensing_delay_s": "s",
    "actuation_delay_s": "s",
    "actuation_lag_s": "s",
    # the controllers' counters
    "n_up": "count",
    "n_mpc_solves": "count",
    "mpc_fallbacks": "count",
    "mpc_residual_max": "{x}",
    "mpc_residual_worst_ratio": "1",
    "mpc_residual_periods_above": "count",
    "mpc_residual_periods": "count",
    "residual_bound": "{x}",
    "residual_max": "{x}",
    "residual_worst_ratio": "1",
    "residual_steps_above": "count",
    "residual_steps": "count",
    "allocation_retries": "count",
    "allocation_probes": "count",
    "state_packets_sent": "count",
    "state_packets_lost": "count",
    "state_packets_delivered": "count",
    "plan_packets_sent": "count",
    "plan_packets_lost": "count",
    "plan_packets_delivered": "count",
    "stale_plans": "count",
    "sensor_timeouts": "count",
    "sensor_suppressed": "count",
    "sensor_refreshes": "count",
    "aux_law_evaluations": "count",
    "measurement_error_max": "{x}",
    # the MPC's design (design_metrics) and its guarantee
    "mpc_u_bar": "{u}",
    "tightening_gamma": "{x}",
    "tightening_lipschitz": "1",
    "tightening_radii_aux_sup": "{x}",
    "terminal_polytope_rows": "count",
    "gamma_open_loop": "{x}",
    "gamma_unmatched": "{x}",
    "gamma_deficit": "{x}",
    "gamma_chattering": "{x}",
    "gamma_integration": "{x}",
    "ism_dominates": "true/false",
    "ism_dominates_true": "true/false",
    "ism_margin": "{u}",
    "ism_margin_true": "{u}",
    "within_assumption": "true/false",
    "tube_error_worst_ratio": "1",
    "tube_error_outside_box": "count",
    "tube_rpi_s": "count",
    "tube_rpi_alpha": "1",
    "tube_rpi_epsilon": "1",
    # the manipulator's inner loop (docs/manipulator.md)
    "torque_saturation_steps": "count",
    "max_torque_demand_ratio": "1",
    "peak_torque": "{u}",
    "max_joint_limit_violation": "{q}",
    "joint_limit_margin": "{q}",
    "max_velocity_violation": "{q}/s",
    "velocity_limit_margin": "{q}/s",
    "inner_loop_payload_bound": "kg",
    "inner_loop_sign_ism_gamma": "{x}",
    "inner_loop_open_loop_gamma": "{x}",
    "inner_loop_v_max": "{a}",
    "inner_loop_eta_bound": "{a}",
    "eta_max": "{a}",
    "assumption_report.parameters.payload_mass.true": "kg",
    "assumption_report.parameters.payload_mass.bound": "kg",
    "assumption_report.parameters.payload_mass.ratio": "1",
}
# flattened families: a name that starts (ends) with one of these
PREFIX_UNITS = {"mpc_solve_us.": "us", "mpc_fallback_reasons.": "count"}
SUFFIX_UNITS = {".within": "true/false"}

# config keys (a --vary / --grid / --margin key): the full key, else its last part
CONFIG_UNITS: dict[str, str] = {
    "plant.payload_mass": "kg",
    "matched_amplitude": "{u}",
    "frictionloss": "{u}",
    "damping": "{u} s/{q}",
    "unmatched_bound": "{q}/s",
    "sensing.delay": "physics steps",
    "actuation.delay": "physics steps",
    "actuation.lag": "s",
    "assume.delay": "s",
    "assume.payload_mass": "kg",
    "sensing.quantization": "{q}",
    "rates.mpc_period": "s",
    "rates.ism_period": "s",
    "sim.duration": "s",
}

MEASURED = frozenset(
    {
        "x_rms", "sigma_rms", "tracking_rms", "max_tracking_error", "max_state_violation",
        "min_state_margin", "max_input_violation", "min_input_margin", "max_abs_u",
        "u_tv_per_s", "u_cmd_tv_per_s", "max_dev_nominal", "state_violation_steps",
        "input_violation_steps", "wall_s", "run_wall_s", "rtf", "n_up", "n_mpc_solves",
        "mpc_fallbacks", "mpc_residual_max", "mpc_residual_worst_ratio",
        "mpc_residual_periods_above", "residual_max", "residual_worst_ratio",
        "residual_steps_above", "allocation_retries", "allocation_probes",
        "state_packets_sent", "state_packets_lost", "state_packets_delivered",
        "plan_packets_sent", "plan_packets_lost", "plan_packets_delivered", "stale_plans",
        "sensor_timeouts", "sensor_suppressed", "sensor_refreshes", "aux_law_evaluations",
        "measurement_error_max", "within_assumption", "tube_error_worst_ratio",
        "tube_error_outside_box", "torque_saturation_steps", "max_torque_demand_ratio",
        "peak_torque", "max_joint_limit_violation", "joint_limit_margin",
        "max_velocity_violation", "velocity_limit_margin", "eta_max",
    }
)  # fmt: skip


def measured(name: str) -> bool:
    """Whether metric ``name`` is an outcome of the run (``MEASURED``, timings, checks)."""
    return (
        name in MEASURED
        or name.startswith(("mpc_solve_us.", "mpc_fallback_reasons."))
        or (name.startswith("assumption_report.") and name.endswith((".within", ".true")))
    )


def _joined(units: Sequence[str], what: str) -> str:
    unique = list(dict.fromkeys(u for u in units if u))
    if len(unique) == 1:
        return unique[0]
    return f"{what} ({', '.join(unique)})" if unique else what


def fill(template: str, state_units: Sequence[str], input_units: Sequence[str] = ()) -> str:
    """``template`` with the plant's units: ``{x}`` ``(n,)`` state units, ``{u}`` ``(m,)``
    input units, ``{q}`` the positions' (the first half of the state), ``{a}`` the joint
    accelerations'."""
    positions = list(state_units[: len(state_units) // 2]) or list(state_units)
    return template.format(
        x=_joined(state_units, "state units"),
        u=_joined(input_units, "input units"),
        q=_joined(positions, "position units"),
        a=_joined(accel_units(tuple(input_units)), "acceleration units"),
    )


def unit(name: str, state_units: Sequence[str], input_units: Sequence[str] = ()) -> str | None:
    """The unit of metric ``name`` for this plant, or None where none is declared."""
    template = METRIC_UNITS.get(name)
    if template is None:
        template = next((u for p, u in PREFIX_UNITS.items() if name.startswith(p)), None)
    if template is None:
        template = next((u for s, u in SUFFIX_UNITS.items() if name.endswith(s)), None)
    return None if template is None else fill(template, state_units, input_units)


def config_unit(
    key: str, state_units: Sequence[str], input_units: Sequence[str] = ()
) -> str | None:
    """The unit of config key ``key`` (``CONFIG_UNITS``: the key, else its last part)."""
    dotted = key.partition("[")[0]
    template = CONFIG_UNITS.get(dotted) or CONFIG_UNITS.get(dotted.rpartition(".")[2])
    if dotted.startswith("sensing.") and dotted not in CONFIG_UNITS:
        template = None
    return None if template is None else fill(template, state_units, input_units)


__all__ = [
    "CONFIG_UNITS",
    "MEASURED",
    "METRIC_UNITS",
    "config_unit",
    "fill",
    "measured",
    "unit",
]
