"""The manipulator's inner loop at run time: the inverse dynamics under the scheme's v.

Ferrara, Incremona & Magni (2013), docs/manipulator.md. The scheme's controller (periodic
MPC/ISM, multirate, event-triggered, or the computed-torque PD baseline) is designed on the
decoupled double integrators qddot = v and returns v (m,) [rad/s^2]; ``InverseDynamicsLoop``
turns it into the motor torques

    tau = M_hat(q) v + n_hat(q, qdot)                                    (nominal, Pinocchio)

every physics step. Its design (eta's bound, the v box, the U_max checks) is
``mpcism_mj.control.inner_loop_design`` (re-exported here); ``joint_metrics`` are the
manipulator's metrics of a run (``Controller.run_metrics``).
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Any

import numpy as np

from mpcism_mj.control.base import Controller, MPCSupervisor, check_command
from mpcism_mj.control.inner_loop_design import (
    PAYLOAD_FRACTIONS,
    EtaBound,
    InnerLoopDesign,
    PlantModel,
    check_actuators,
    design,
    fully_actuated,
    one_line,
)
from mpcism_mj.control.reference import Reference
from mpcism_mj.errors import warn
from mpcism_mj.nominal.inverse_dynamics import InverseDynamics

if TYPE_CHECKING:
    from mpcism_mj.control.mpc import MPCDesign


class InverseDynamicsLoop(Controller):
    """tau = M_hat(q) v + n_hat(q, qdot) around a controller that returns v (m,) [rad/s^2].

    ``step`` calls the inner controller (the scheme's, designed on the double integrators)
    for v and returns the motor torques (m,) [N m]. The run's other hooks go to the inner
    controller. Trace fields: ``v`` (rows, m) the outer command; after the run the scheme's
    ``u_mpc``, ``u_ism`` (and ``u_ism_bound``) are given in motor units [N m] (see
    ``_torque_fields``; their v values [rad/s^2] are kept as ``v_mpc``, ``v_ism``,
    ``v_ism_bound``), and ``eta`` (rows, m) [rad/s^2] is the matched uncertainty as measured,
    (qdot_{i+1} - qdot_i) / dt - v_i (it includes the effect of any torque saturation; 0 in
    the last row). The commanded torque is checked against the true limits on every step's
    record after the run (``u_cmd``, the loop's record of what ``step`` returned):
    ``torque_saturation_steps`` counts the steps where the plant had to clip it, and a
    warning says so; ``max_torque_demand_ratio`` is the peak |tau| / limit (<= 1: held).
    """

    def __init__(self, inner: Controller, design: InnerLoopDesign) -> None:
        self.inner = inner
        self.design = design
        self.law = InverseDynamics(design.nominal)
        self.m = design.model.nu
        self.nq = design.model.nq
        self.saturation_steps = 0
        self.demand_ratio = 0.0

    @property
    def supervisor(self) -> MPCSupervisor | None:
        """The inner controller's MPC supervisor (None without an MPC)."""
        return self.inner.supervisor

    def mpc_design(self) -> MPCDesign | None:
        """The inner controller's MPC design (on the double integrators), or None."""
        return self.inner.mpc_design()

    def reset(self, x0: np.ndarray, trace: dict[str, np.ndarray]) -> None:
        self.inner.reset(x0, trace)
        trace["v"] = np.zeros((len(trace["t"]), self.m))
        self.trace = trace
        self._tv = trace["v"]
        self.saturation_steps = 0
        self.demand_ratio = 0.0

    def step(self, i: int, x: np.ndarray) -> np.ndarray:
        """v from the inner controller at step i, then the torques (m,) for the measured x (n,)."""
        v = self.inner.step(i, x)
        if i == 0:  # the inner controller's command, once (the loop checks the torques)
            check_command(v, self.m, f"{type(self.inner).__name__}.step(i, x)", "v", "[rad/s^2]")
        self._tv[i] = v
        return self.law.command(x, v)

    def finish(self, samples: int) -> None:
        self.inner.finish(samples)
        self._torque_fields(samples)
        tr, nq = self.trace, self.nq
        dt = float(tr["t"][1] - tr["t"][0]) if len(tr["t"]) > 1 else 1.0
        qd = tr["x"][:samples, nq:]
        eta = np.zeros_like(tr["v"])
        if samples > 1:
            eta[: samples - 1] = np.diff(qd, axis=0) / dt - tr["v"][: samples - 1]
        tr["eta"] = eta
        tau = tr["u_cmd"][:samples]
        self.saturation_steps, self.demand_ratio = torque_saturation(tau, self.design.u_bounds)

    def _torque_fields(self, samples: int) -> None:
        """The scheme's input fields in motor units, so that u = u_mpc + u_ism as for any
        plant: u_mpc = M_hat v_MPC + n_hat (the MPC's part with the nominal bias forces),
        u_ism = M_hat v_ISM, u_ism_bound = |M_hat| U_ism (multirate), u_tube = M_hat v_tube (the
        tube's feedback); the scheme's own values [rad/s^2] move to v_mpc, v_ism, v_ism_bound,
        v_tube."""
        tr, law = self.trace, self.law
        x = tr.get("x_meas", tr["x"])[:samples]  # the state the law was evaluated at
        for key in ("u_mpc", "u_ism", "u_ism_bound", "u_tube"):
            if key in tr:
                tr["v" + key[1:]] = tr[key].copy()
        if "u_mpc" in tr:
            tr["u_mpc"][:samples] = law.commands(x, tr["v_mpc"][:samples])
        M = None
        for key in ("u_ism", "u_ism_bound", "u_tube"):
            if key in tr:
                if M is None:  # M_hat of every row, once
                    M = law.mass_matrices(x[:, : self.nq])
                values = tr["v" + key[1:]][:samples, :, None]
                # np.matmul over the stacked rows: one gemv per row, as M @ values[i] is
                tr[key][:samples] = np.matmul(np.abs(M) if key == "u_ism_bound" else M, values)[
                    :, :, 0
                ]

    def counters(self) -> dict[str, Any]:
        return {
            **self.inner.counters(),
            "torque_saturation_steps": self.saturation_steps,
            "max_torque_demand_ratio": self.demand_ratio,
        }

    def design_metrics(self) -> dict[str, Any]:
        return {**self.inner.design_metrics(), **self.design.describe()}

    def run_metrics(self, trace: dict[str, np.ndarray]) -> dict[str, Any]:
        """The inner controller's own, then the manipulator's (``joint_metrics``)."""
        return {
            **self.inner.run_metrics(trace),
            **joint_metrics(trace, self.design.x_bounds, self.nq),
        }

    @property
    def solve_us(self) -> list[float]:
        return self.inner.solve_us


class ComputedTorquePD(Controller):
    """v = qdd_ref + K_d (qd_ref - qd) + K_p (q_ref - q): the computed-torque PD baseline.

    No MPC, no ISM, no constraint handling: under the inverse dynamics it is the classical
    computed-torque controller. ``kp`` (nq,) [1/s^2], ``kd`` (nq,) [1/s]. The reference and
    its acceleration are evaluated for the whole run at ``reset``.
    """

    def __init__(self, reference: Reference, kp: np.ndarray, kd: np.ndarray) -> None:
        self.reference = reference
        self.kp, self.kd = np.asarray(kp, dtype=float), np.asarray(kd, dtype=float)
        self.nq = reference.nq
        self.m = reference.nq
        self._v = np.zeros(self.m)

    def reset(self, x0: np.ndarray, trace: dict[str, np.ndarray]) -> None:
        self.trace = trace
        t, nq = trace["t"], self.nq
        x_ref, rates = self.reference.states(t), self.reference.rates(t)
        # v = ff - K_d qd - K_p q, the reference part evaluated once.
        self._ff = rates[:, nq:] + self.kd * x_ref[:, nq:] + self.kp * x_ref[:, :nq]

    def step(self, i: int, x: np.ndarray) -> np.ndarray:
        nq = self.nq
        np.subtract(self._ff[i], self.kd * x[nq:] + self.kp * x[:nq], out=self._v)
        return self._v

    def design_metrics(self) -> dict[str, Any]:
        return {"pd_kp": self.kp.tolist(), "pd_kd": self.kd.tolist()}


def torque_saturation(tau: np.ndarray, u_bounds: np.ndarray) -> tuple[int, float]:
    """(steps, peak demand) of the commanded torques ``tau`` (rows, m) [N m] against the
    limits ``u_bounds`` (m, 2): how many steps asked for more than a limit, and the largest
    |tau| / limit on its side; a RuntimeWarning when any step did (the plant saturated it)."""
    lo, hi = u_bounds[:, 0], u_bounds[:, 1]
    steps = int(np.count_nonzero(((tau > hi) | (tau < lo)).any(axis=1)))
    demand = float(np.where(tau >= 0, tau / hi, tau / lo).max(initial=0.0))
    if steps:
        warn(
            f"commanded torque beyond the limits in {steps} step(s) (peak "
            f"{demand:.3g} x the limit): the plant saturated it",
            RuntimeWarning,
        )
    return steps, demand


def box_excess(values: np.ndarray, bounds: np.ndarray) -> np.ndarray:
    """(rows, k) excess over [lo, hi] per entry, <= 0 inside."""
    return np.maximum(values - bounds[:, 1], bounds[:, 0] - values)


def joint_metrics(trace: dict[str, np.ndarray], x_bounds: np.ndarray, nq: int) -> dict[str, Any]:
    """The manipulator's metrics of a run: ``trace`` the run's (``x`` (rows, n), the applied
    ``u`` (rows, m), ``x_ref`` and the measured ``eta`` when there), ``x_bounds`` (n, 2) the
    true state bounds, ``nq`` the joints (x = [q, qdot]).

    Per joint: ``tracking_rms_joints`` [rad] (RMS of q - q_ref over samples 1..n_s, as
    x_RMS), ``max_tracking_error_joints`` [rad], ``peak_torque`` and ``rms_torque`` [N m] (the
    applied torque), ``eta_max`` [rad/s^2] (measured). Limits: ``max_joint_limit_violation``
    [rad] and ``max_velocity_violation`` [rad/s] (0 when held), ``joint_limit_margin`` [rad]
    and ``velocity_limit_margin`` [rad/s] (smallest distance to the bound; < 0 violated).
    Reported by the inverse-dynamics loop and by a controller that drives the joint torques
    itself (the nonlinear MPC), through ``Controller.run_metrics``.
    """
    tr = trace
    x = tr["x"]
    q_excess = box_excess(x[:, :nq], x_bounds[:nq])
    qd_excess = box_excess(x[:, nq:], x_bounds[nq:])
    x_ref = tr.get("x_ref")
    error = x[:, :nq] - (x_ref[:, :nq] if x_ref is not None else 0.0)
    u = tr["u"]
    rows = max(len(x) - 1, 1)
    return {
        "tracking_rms_joints": np.sqrt(np.sum(error[1:] ** 2, axis=0) / rows).tolist(),
        "max_tracking_error_joints": np.abs(error).max(axis=0).tolist(),
        "max_joint_limit_violation": float(max(0.0, q_excess.max(initial=0.0))),
        "max_velocity_violation": float(max(0.0, qd_excess.max(initial=0.0))),
        "joint_limit_margin": float(-q_excess.max(initial=-np.inf)),
        "velocity_limit_margin": float(-qd_excess.max(initial=-np.inf)),
        "peak_torque": np.abs(u).max(axis=0).tolist(),
        "rms_torque": np.sqrt(np.mean(u**2, axis=0)).tolist(),
        "eta_max": np.abs(tr["eta"]).max(axis=0).tolist() if "eta" in tr else [],
    }


__all__ = [
    "PAYLOAD_FRACTIONS",
    "ComputedTorquePD",
    "EtaBound",
    "InnerLoopDesign",
    "InverseDynamicsLoop",
    "PlantModel",
    "box_excess",
    "check_actuators",
    "design",
    "fully_actuated",
    "joint_metrics",
    "one_line",
]
