"""Scheme 'nmpc': the nonlinear MPC drives the arm's torques, with or without the ISM below.

The baseline of the 2013 claim (docs/nmpc.md): the nonlinear MPC of
``mpcism_mj.control.nmpc`` on the nominal rigid-body dynamics, every MPC period, no
inverse-dynamics inner loop (the scheme registers with ``drives_torques = True`` and needs
``inner_loop.kind = 'none'``). With ``ism.enabled`` the continuous ISM runs under it, every
ISM period, on the joint velocities:

    Sigma = qd - phi,   phi(t0) = qd(t0),   phi' = a_nom(x, u_NMPC)                (10)-(12)
    v_ISM = -U_max sgn(Sigma) (or the file's variant: filtered, boundary)            (13)
    u = u_NMPC + M_hat(q) v_ISM                                                      (9)

with a_nom(x, u) = M_hat(q)^-1 (u + p_hat(q, qd) - b_hat(q, qd)) the nominal acceleration
under the NMPC's torque (Pinocchio's ``aba``) on the measured x. On the plant, Sigma' =
qdd - a_nom = M^-1 M_hat v_ISM + eta: the ISM rejects the matched eta and the arm follows
the nominal dynamics the NMPC predicts with. U_max [rad/s^2] is ``ism.Umax``, as behind the
inverse-dynamics loop. The torque limits are split: |M_hat(q) v_ISM|_j <= (M_bar U_max)_j
over the joint box (M_bar = max |M_hat(q)| entrywise on the grid of
``mpcism_mj.nominal.inverse_dynamics``, with its neighbour margin), so the NMPC gets
tau_bar - M_bar U_max and the sum keeps the true limits. phi is realigned to the measured
qd at every MPC instant with ``ism.realign`` (the arm's linear stack does the same).

Trace: ``u_mpc``, ``u_ism`` [N m] (u_cmd = u_mpc + u_ism), ``v_ism`` [rad/s^2], ``sigma``
[rad/s], ``update``; ``x_nom`` the nominal under the held u_NMPC from the measured x at each
MPC instant (the NMPC's own one-period prediction, at the physics step); ``eta`` [rad/s^2] =
(qd_{i+1} - qd_i) / dt - a_nom(x_i, u_NMPC) - v_ISM_i, the matched uncertainty as measured.
"""

from __future__ import annotations

from typing import Any

import casadi as ca
import numpy as np
import pinocchio as pin

from mpcism_mj.config import Config, InnerLoopConfig, NMPCConfig
from mpcism_mj.control.base import Controller
from mpcism_mj.control.inner_loop import check_actuators, joint_metrics, torque_saturation
from mpcism_mj.control.ism import ContinuousISM
from mpcism_mj.control.monitor import PeriodMonitor
from mpcism_mj.control.nmpc import NMPCSupervisor, NonlinearMPC, design_nmpc
from mpcism_mj.control.parts import Parts
from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal.inverse_dynamics import (
    DoubleIntegrator,
    InverseDynamics,
    grid_bound,
    joint_grid,
    sample_box,
)
from mpcism_mj.nominal.linear import zoh
from mpcism_mj.nominal.pinocchio_model import NominalModel
from mpcism_mj.nominal.symbolic import SymbolicDynamics, rk4
from mpcism_mj.plant.mjcf import load_mujoco
from mpcism_mj.registry import SCHEMES
from mpcism_mj.schemes.common import ism_umax


class NMPCController(Controller):
    """The nonlinear MPC every MPC period, the continuous ISM (or none) every ISM period.

    ``mpc``: the ``NonlinearMPC``; ``ism``: a ``ContinuousISM`` on the double integrators
    (G = B', so Sigma = qd - phi) fed with a_nom as its u_MPC, or None; ``nominal``: the
    Pinocchio model (a_nom, M_hat). Shapes: x (n,) = [q, qd], u (m,) [N m], m = nq.
    """

    drives_joint_torques = True

    def __init__(
        self,
        mpc: NonlinearMPC,
        ism: ContinuousISM | None,
        parts: Parts,
        nominal: NominalModel,
        realign: bool,
        mass_bound: np.ndarray,
        umax: np.ndarray,
    ) -> None:
        self.supervisor = NMPCSupervisor(mpc)
        self.mpc, self.ism, self.parts = mpc, ism, parts
        self.schedule = parts.schedule
        self.m, self.nq, self.n = mpc.m, mpc.nq, mpc.n
        self.realign = realign and ism is not None
        self.mass_bound, self.umax = mass_bound, umax
        self.law = InverseDynamics(nominal)
        self._model = nominal.pin_model
        self._data = nominal.pin_model.createData()
        self._actuation = nominal.actuation
        self._damping, self._stiffness = nominal.damping, nominal.stiffness
        self._springref = nominal.springref
        self.monitor = PeriodMonitor()
        d = mpc.design
        self._offsets = d.period * np.arange(d.horizon + 1)
        A_d, B_d = zoh(DoubleIntegrator(self.nq).A, DoubleIntegrator(self.nq).B0, d.period)
        self._A_T, self._B_inv_T = A_d.T, np.linalg.pinv(B_d).T
        x, u = ca.SX.sym("x", self.n), ca.SX.sym("u", self.m)
        self._step_dt = ca.Function(
            "F_dt", [x, u], [rk4(mpc.dynamics.dynamics_function, x, u, self.schedule.dt, 1)]
        )
        self.n_up = 0
        self.iterations: list[int] = []
        self.gaps: list[float] = []

    def reset(self, x0: np.ndarray, trace: dict[str, np.ndarray]) -> None:
        rows, m = len(trace["t"]), self.m
        trace["u_mpc"] = np.zeros((rows, m))
        trace["update"] = np.zeros(rows, dtype=np.int8)
        if self.ism is not None:
            for key in ("u_ism", "v_ism", "sigma"):
                trace[key] = np.zeros((rows, m))
            self.ism.reset(x0)
        self.trace = trace
        self.mpc.reset_warm_start()
        self.u_mpc = np.zeros(m)
        self._u = np.zeros(m)
        self._tau_ism = np.zeros(m)
        self._x_pred: np.ndarray | None = None
        self.n_up = 0
        self.iterations, self.gaps = [], []
        self.saturation_steps, self.demand_ratio = 0, 0.0

    def acceleration(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """a_nom (nq,) [rad/s^2]: the nominal qdd at x (n,) under the torques u (m,)."""
        q, qd = x[: self.nq], x[self.nq :]
        force = self._actuation @ u - self._damping * qd
        if np.any(self._stiffness):
            force -= self._stiffness * (q - self._springref)
        return pin.aba(self._model, self._data, q, qd, force)

    def step(self, i: int, x: np.ndarray) -> np.ndarray:
        """The torques (m,) for physics step i at the measured x (n,)."""
        sched = self.schedule
        if i % sched.mpc_every == 0:
            self._mpc_instant(i, x)
            if self.realign:
                self.ism.realign(x)
        ism = self.ism
        if ism is None:
            return self.u_mpc
        if i % sched.ism_every == 0:
            v_ism = ism.update(x, self.acceleration(x, self.u_mpc))
            self._tau_ism = self.law.mass_matrix(x[: self.nq]) @ v_ism
            self.trace["v_ism"][i] = v_ism
            self.trace["sigma"][i] = ism.sigma
        else:
            self.trace["v_ism"][i] = self.trace["v_ism"][i - 1]
            self.trace["sigma"][i] = self.trace["sigma"][i - 1]
        self.trace["u_ism"][i] = self._tau_ism
        np.add(self.u_mpc, self._tau_ism, out=self._u)
        return self._u

    def reference_window(self, t0: float) -> tuple[np.ndarray, np.ndarray]:
        """x_ref at t0, t0 + T, ..., t0 + N T (N + 1, n) and the double integrators' input
        v_k = B_d^+ (r_{k+1} - A_d r_k) (N, nq), as ``schemes.common.reference_window``."""
        r = self.parts.reference.states(t0 + self._offsets)
        return r, (r[1:] - r[:-1] @ self._A_T) @ self._B_inv_T

    def _mpc_instant(self, i: int, x: np.ndarray) -> None:
        if self._x_pred is not None:
            gap = x - self._x_pred
            self.monitor.observe(float(np.sqrt(gap @ gap)), 0.0)  # no design bound: measured
        self.trace["update"][i] = 1
        self.n_up += 1
        self.mpc.set_reference(*self.reference_window(i * self.schedule.dt))
        sup = self.supervisor
        fallbacks = sup.fallbacks
        plan = sup.plan(x)
        if sup.fallbacks == fallbacks:
            self.iterations.append(self.mpc.last_iterations)
            self.gaps.append(self.mpc.last_gap)
        self.u_mpc = plan[0].copy()
        self._x_pred = np.asarray(self.mpc.step_function(x, self.u_mpc)).ravel()
        every = self.schedule.mpc_every
        self.trace["u_mpc"][i : i + every] = self.u_mpc

    def finish(self, samples: int) -> None:
        """x_nom, eta and the torque checks over the ``samples`` rows simulated."""
        tr, nq = self.trace, self.nq
        x, u_mpc = tr["x"][:samples], tr["u_mpc"][:samples]
        # x_nom: from the measured x at each MPC instant, the nominal under the held u_NMPC
        x_nom = np.zeros_like(tr["x"])
        starts = np.flatnonzero(tr["update"][:samples])
        every = self.schedule.mpc_every
        if starts.size:
            state = x[starts].T.copy()
            mapped = self._step_dt.map(starts.size)
            for j in range(every):
                rows = starts + j
                keep = rows < samples
                x_nom[rows[keep]] = state.T[keep]
                state = np.asarray(mapped(state, u_mpc[np.minimum(rows, samples - 1)].T))
        tr["x_nom"] = x_nom
        eta = np.zeros((len(tr["x"]), nq))
        if samples > 1:
            dt = float(tr["t"][1] - tr["t"][0])
            accel = np.array([self.acceleration(x[k], u_mpc[k]) for k in range(samples - 1)])
            v_ism = tr["v_ism"][: samples - 1] if "v_ism" in tr else 0.0
            eta[: samples - 1] = np.diff(x[:, nq:], axis=0) / dt - accel - v_ism
        tr["eta"] = eta
        tau = tr["u_cmd"][:samples]
        self.saturation_steps, self.demand_ratio = torque_saturation(tau, self.parts.u_bounds)

    def counters(self) -> dict[str, Any]:
        its = np.asarray(self.iterations, dtype=float)
        return {
            "n_up": self.n_up,
            **self.supervisor.counters(),
            **self.monitor.counters(),
            "nmpc_iterations_median": float(np.median(its)) if its.size else float("nan"),
            "nmpc_iterations_max": int(its.max()) if its.size else 0,
            "nmpc_shooting_gap_max": float(max(self.gaps, default=0.0)),
            "torque_saturation_steps": self.saturation_steps,
            "max_torque_demand_ratio": self.demand_ratio,
        }

    def design_metrics(self) -> dict[str, Any]:
        d = self.mpc.design
        return {
            "nmpc_solver": d.solver,
            "nmpc_substeps": d.substeps,
            "nmpc_horizon": d.horizon,
            "nmpc_u_bounds": d.u_bounds.tolist(),
            "nmpc_ism_torque_share": (self.mass_bound @ self.umax).tolist(),
            "nmpc_mass_bound": self.mass_bound.tolist(),
            "K": d.K.tolist(),
            "P": d.P.tolist(),
        }

    def run_metrics(self, trace: dict[str, np.ndarray]) -> dict[str, Any]:
        """The manipulator's metrics (``control.inner_loop.joint_metrics``): it drives the
        joint torques itself."""
        return joint_metrics(trace, self.parts.x_bounds, self.nq)

    @property
    def solve_us(self) -> list[float]:
        return self.supervisor.solve_us


def mass_bound(parts: Parts) -> np.ndarray:
    """M_bar (nv, nv): the largest |M_hat(q)| entries over the joint box, a bound of the
    continuous maximum (the inner loop's grid, ``inner_loop.grid``'s default points)."""
    nq = parts.nominal.nq
    grid = joint_grid(parts.x_bounds[:nq], InnerLoopConfig.grid)
    samples = sample_box(load_mujoco(parts.path), grid)
    return grid_bound(np.abs(samples.M), nq)


def torque_split(
    parts: Parts, M_bar: np.ndarray, umax: np.ndarray, names: tuple[str, ...]
) -> np.ndarray:
    """The NMPC's torque box (m, 2): the true limits less the ISM's share M_bar U_max."""
    share = M_bar @ umax
    lo, hi = parts.u_bounds[:, 0] + share, parts.u_bounds[:, 1] - share
    if np.any(lo >= 0) or np.any(hi <= 0):
        j = int(np.flatnonzero((lo >= 0) | (hi <= 0))[0])
        limit = min(-parts.u_bounds[j, 0], parts.u_bounds[j, 1])
        raise ConfigError(
            f"ism.Umax: the ISM's torque share |M_hat| U_max = {share[j]:.4g} N m on joint "
            f"'{names[j]}' leaves the nonlinear MPC nothing of the limit {limit:g} N m; lower "
            f"ism.Umax"
        )
    return np.column_stack([lo, hi])


@SCHEMES.add("nmpc", drives_torques=True, sections={"nmpc": NMPCConfig})
def build_nmpc(config: Config, parts: Parts) -> NMPCController:
    """The nonlinear MPC on the nominal dynamics, the continuous ISM below it if enabled."""
    nominal = parts.nominal
    if not isinstance(nominal, NominalModel):
        raise ConfigError(
            "scheme 'nmpc' drives the joint torques itself; set inner_loop.kind = 'none'"
        )
    check_actuators(parts.info, parts.path)
    if config.mpc.terminal != "none":
        raise ConfigError(
            f"mpc.terminal: scheme 'nmpc' has no terminal set; set mpc.terminal = 'none', got "
            f"'{config.mpc.terminal}'"
        )
    if config.ism.G:
        raise ConfigError(
            "ism.G: scheme 'nmpc' slides on Sigma = qdot - phi (G = B' of the joint "
            "integrators); leave ism.G empty"
        )
    nq = nominal.nq
    joints = tuple(name.split()[0] for name in parts.info.state_names[:nq])
    umax = ism_umax(config, nq) if config.ism.enabled else np.zeros(nq)
    M_bar = mass_bound(parts) if config.ism.enabled else np.zeros((nq, nq))
    u_bounds = torque_split(parts, M_bar, umax, joints) if config.ism.enabled else parts.u_bounds
    c = config.nmpc
    design = design_nmpc(
        parts.schedule.mpc_period,
        config.mpc.horizon,
        parts.Q,
        parts.R,
        parts.x_bounds,
        u_bounds,
        solver=c.solver,
        substeps=c.substeps,
        max_iter=c.max_iter,
        tol=c.tol,
        warm_start=c.warm_start,
    )
    mpc = NonlinearMPC(design, SymbolicDynamics(nominal), InverseDynamics(nominal))
    ism = None
    if config.ism.enabled:
        di = DoubleIntegrator(nq)
        ism = ContinuousISM(
            di.A,
            di.B0,
            np.zeros((0,)),
            umax,
            parts.schedule.ism_period,
            config.ism.variant,
            config.ism.delta,
            config.ism.filter_tau,
        )
    return NMPCController(mpc, ism, parts, nominal, config.ism.realign, M_bar, umax)
