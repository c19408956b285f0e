"""Is the truth inside the belief? Every run says: ``within_assumption``, ``assumption_report``.

The design read ``[assume]`` only (``mpcism_mj.control.belief``); here the run's truth, the
plant as built from ``[plant]`` and ``[disturbance]``, is held against it. Each comparison is
``{"true", "bound", "ratio", "within"}`` per channel (ratio = true / bound: <= 1 inside).

What decides ``within_assumption`` is what the design's guarantee rests on, computed the same
way on both sides (``design_bounds`` on the truth's parameters and on the declared ones):

* ``matched`` (m,): the bound of the matched force, W + friction + damping |v|max through the
  inputs [input units] (not on a manipulator, whose matched term is eta);
* ``eta`` (manipulators): eta's bound over the box on the true plant (its payload, friction
  and damping) at the design's v box, against the design's eta bound [rad/s^2];
* ``unmatched`` (nq,): the bound of w_u on the position derivatives;
* ``matched_felt``: the largest matched force the run met (the trace's ``w_m``) against the
  design's bound: a user's disturbance that exceeds its own bounds shows here;
* ``network`` (event-triggered only): [state loss, plan loss, largest state delay [s],
  largest plan delay [s]] against 0: the guarantee assumes an ideal network (A4 of
  docs/guarantees.md), so a run with losses or delays lies outside it;
* ``residual_alarms``: MPC periods and ISM steps whose measured residual exceeded the design's
  bound (the monitors' counts): evidence that the truth left the belief, whatever the
  parameters say;
* ``ism_band`` (m,): the continuous ISM's measured sliding variable against the band the
  robust design's gamma rests on (``ism_band_worst_ratio``, ``control.monitor.band_check``):
  derived for the sign law, a stated assumption for the filtered law (z_bar + ``ism.delta``),
  which a reversal of the disturbance can break; a run whose ratio exceeds 1 is outside.

``parameters`` gives, beside them, each declared ``assume.*`` key against the plant's value
(the friction is the plant model's own ``dof_frictionloss``, whatever set it; the damping the
extra damping the file adds): an adversary that puts the friction's bound into a constant
torque shows there as a parameter outside its key, while the bound it shares is held.

Sensing and actuation (``[sensing]``, ``[actuation]``; rows only when the plant has one of
them or ``[assume]`` declares noise or delay, so an ideal run's report is unchanged):

* ``noise`` (n,): the measurement error the sensors allow on each state, a priori
  (``Sensor.error_bound``: the noise bound, Gaussian as 3 sigma, plus res / 2 on a quantized
  position; an estimated velocity 2 e_q / dt plus its truncation and filter lag), against
  ``assume.noise`` [state units];
* ``delay`` [s]: sensing + actuation delay plus the largest actuator lag (a first-order lag
  of time constant tau delays a slow signal by tau: its phase at low frequency), against
  ``assume.delay``.

``ism_dominates_true``: the sliding condition U_max >= W + |(G B)^-1 G B_perp| w_u on the
true bounds (U_max >= eta's true bound on a manipulator), beside the design's
``ism_dominates``. A run without a design (a user's own controller) reports
``within_assumption = None``.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpcism_mj import config as config_mod
from mpcism_mj.config.fields import per_channel
from mpcism_mj.control.belief import Belief, design_bounds
from mpcism_mj.control.guarantees import sliding_margin
from mpcism_mj.control.ism import sliding_rows
from mpcism_mj.plant.disturbances import CoulombFriction
from mpcism_mj.running.loop import Result
from mpcism_mj.running.stack import Stack

RTOL = 1e-9  # a true value at its bound is inside (round-off of the record's arithmetic)
ALARMS = ("mpc_residual_periods_above", "residual_steps_above")


def entry(true: Any, bound: Any) -> dict[str, Any]:
    """One comparison, per channel: true value, bound, their ratio and whether it is inside."""
    t = np.atleast_1d(np.asarray(true, dtype=float))
    b = np.broadcast_to(np.atleast_1d(np.asarray(bound, dtype=float)), t.shape)
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(b > 0, t / np.where(b > 0, b, 1.0), np.where(t > 0, np.inf, 0.0))
    within = bool(np.all(t <= b * (1.0 + RTOL) + 1e-300))
    scalar = np.ndim(true) == 0

    def out(a: np.ndarray) -> Any:
        return float(a[0]) if scalar else a.tolist()

    return {"true": out(t), "bound": out(np.asarray(b)), "ratio": out(ratio), "within": within}


def truth_belief(stack: Stack) -> Belief:
    """The plant's own uncertainty, in the shape of a ``Belief``: the same computation
    (``design_bounds``) then gives the truth's bounds beside the design's."""
    plant, info, cfg = stack.plant, stack.info, stack.config
    m, nq = info.nu, info.nq
    matched, unmatched = np.zeros(m), np.zeros(nq)
    for item in plant.disturbances.items:
        bounds = item.bounds()
        unmatched = unmatched + bounds.unmatched
        if not isinstance(item, CoulombFriction):  # the friction is read off the model below
            matched = matched + bounds.matched
    damping = per_channel("disturbance.damping", cfg.disturbance.damping, info.nv, "joint")
    return Belief(
        assume=stack.belief.assume,
        matched_amplitude=matched,
        unmatched=unmatched,
        frictionloss=np.array(plant.model.dof_frictionloss, dtype=float),
        damping=damping,
        payload_mass=cfg.plant.payload_mass,
        noise=stack.belief.noise,  # the sensing truth needs the run: ``sensing_truth``
        delay=stack.belief.delay,
    )


def sensing_truth(stack: Stack, result: Result) -> tuple[np.ndarray, float] | None:
    """(the measurement error bound (n,), the total delay [s]) of the plant's sensors and
    actuators, or None when it has neither (the exact, undelayed state)."""
    sensor, actuator = stack.sensing, stack.actuation
    if sensor is None and actuator is None:
        return None
    info, dt = stack.info, stack.schedule.dt
    noise, delay = np.zeros(info.n), 0.0
    if sensor is not None:
        v = result.trace["x"][:, info.nq :]
        accel = np.abs(np.diff(v, axis=0)).max(axis=0, initial=0.0) / dt
        noise = sensor.error_bound(accel)
        delay += sensor.delay * dt
    if actuator is not None:
        delay += actuator.delay_s + float(actuator.lag.max(initial=0.0))
    return noise, delay


def report(stack: Stack, result: Result, metrics: dict[str, Any]) -> dict[str, Any]:
    """``within_assumption``, ``assumption_report`` and ``ism_dominates_true`` of a run."""
    if stack.belief is None or stack.design_bounds is None:
        return {"within_assumption": None, "assumption_report": {}}
    b, t, info = stack.belief, truth_belief(stack), stack.info
    params: dict[str, dict[str, Any]] = {
        "matched_amplitude": entry(t.matched_amplitude, b.matched_amplitude),
        "unmatched_bound": entry(t.unmatched, b.unmatched),
        "frictionloss": entry(t.frictionloss, b.frictionloss),
        "damping": entry(t.damping, b.damping),
    }
    if b.payload_mass is not None or t.payload_mass > 0:
        params["payload_mass"] = entry(t.payload_mass, b.payload_mass or 0.0)
    inner = stack.inner is not None
    true_bounds = design_bounds(t, info, stack.x_bounds, inner_loop=inner)
    rows: dict[str, dict[str, Any]] = {}
    out: dict[str, Any] = {}
    umax = _ism_umax(stack)
    if inner:
        friction = t.frictionloss.copy()
        dofs = [int(np.flatnonzero(info.S[:, a])[0]) for a in range(info.nu)]
        friction[dofs] += np.abs(info.S[dofs, np.arange(info.nu)]) * t.matched_amplitude
        eta_true = stack.inner.eta_for(t.payload_mass, friction, t.damping)
        rows["eta"] = entry(eta_true, stack.inner.eta_bound)
        if umax is not None:
            out["ism_dominates_true"] = bool(np.all(umax >= eta_true))
            out["ism_margin_true"] = (umax - eta_true).tolist()
    else:
        rows["matched"] = entry(true_bounds.matched, stack.design_bounds.matched)
        felt = np.abs(result.trace["w_m"]).max(axis=0) if result.samples else np.zeros(info.nu)
        rows["matched_felt"] = entry(felt, stack.design_bounds.matched)
        if umax is not None and stack.nominal is not None and stack.nominal.is_linear:
            B = stack.nominal.B0
            G = sliding_rows(np.array(stack.config.ism.G, dtype=float), B)
            margin, _ = sliding_margin(
                B, G, umax, true_bounds.matched, true_bounds.unmatched, info.nq
            )
            out["ism_dominates_true"] = bool(np.all(margin >= 0))
            out["ism_margin_true"] = margin.tolist() if margin.size > 1 else float(margin[0])
    rows["unmatched"] = entry(true_bounds.unmatched, stack.design_bounds.unmatched)
    truth = sensing_truth(stack, result)
    if truth is not None or np.any(b.noise > 0) or b.delay > 0:
        noise, delay = truth if truth is not None else (np.zeros(info.n), 0.0)
        rows["noise"] = params["noise"] = entry(noise, b.noise)
        rows["delay"] = params["delay"] = entry(delay, b.delay)
    network = network_truth(stack)
    if network is not None:
        rows["network"] = entry(network, 0.0)
    alarms = sum(int(metrics.get(key, 0) or 0) for key in ALARMS)
    rows["residual_alarms"] = entry(alarms, 0)
    band = metrics.get("ism_band_worst_ratio")
    if band is not None:  # the continuous ISM's sliding variable against gamma's band
        rows["ism_band"] = entry(band, 1.0)
    within = all(row["within"] for row in rows.values())
    return {"within_assumption": within, "assumption_report": {**rows, "parameters": params}, **out}


def network_truth(stack: Stack) -> list[float] | None:
    """The event-triggered scheme's network against A4's ideal one (docs/guarantees.md):
    [state loss, plan loss, largest state delay [s], largest plan delay [s]], each of which
    the guarantee takes as 0; None for a scheme without a network."""
    if "network" not in config_mod.sections_of(stack.config.scheme):
        return None
    net = stack.config.network
    uniform = net.delay == "uniform"
    state = max(net.state_delay, net.state_delay_max) if uniform else net.state_delay
    plan = max(net.plan_delay, net.plan_delay_max) if uniform else net.plan_delay
    return [float(net.state_loss), float(net.plan_loss), float(state), float(plan)]


def _ism_umax(stack: Stack) -> np.ndarray | None:
    """The continuous ISM's U_max per input (m,) when the scheme has one on, else None."""
    cfg = stack.config
    if cfg.scheme == "tube_mpc":  # no ISM, whatever [ism] says
        return None
    if cfg.scheme == "multirate" or not cfg.ism.enabled or cfg.inner_loop.outer == "pd":
        return None  # the bounded discrete ISM has its own residual monitor instead
    if _custom(stack):
        return None
    m = stack.design_bounds.matched.size
    return per_channel("ism.Umax", cfg.ism.Umax, m, "input")


def _custom(stack: Stack) -> bool:
    controller = getattr(stack.controller, "inner", stack.controller)
    return type(controller).__module__.split(".")[0] != "mpcism_mj"


def violated_line(report: dict[str, Any]) -> str:
    """One line naming what lay outside the assumption, for stderr."""
    parts = []
    for key, row in report.items():
        if key == "parameters" or row["within"]:
            continue
        ratio = np.atleast_1d(np.asarray(row["ratio"], dtype=float))
        worst = float(np.max(ratio))
        parts.append(f"{key} {worst:.3g}x its bound" if np.isfinite(worst) else f"{key} > 0")
    over = [k for k, row in report.get("parameters", {}).items() if not row["within"]]
    why = f" ({', '.join(f'plant {k} above assume.{k}' for k in over)})" if over else ""
    return "outside the design's assumption: " + ", ".join(parts) + why


__all__ = ["entry", "network_truth", "report", "sensing_truth", "truth_belief", "violated_line"]
