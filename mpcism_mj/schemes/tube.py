"""Tube MPC without an ISM (Mayne, Seron & Rakovic 2005, rigid tube): scheme 'tube_mpc'.

The baseline (docs/tube.md) against which the ISM's claim is measured: the whole uncertainty the
ISM would cancel stays in the tube's disturbance set W (``control.tube``, docs/tube.md).

At every MPC instant t_k, from the measured x_k: the nominal FHOCP from z_k (z_0 = x_0)
gives v_k; the plant gets u_k = v_k - K (x_k - z_k), held over the period; the nominal moves
to z_{k+1} = A_d z_k + B_d v_k. Nothing is computed between two instants (the input is
held), so a physics step costs one modulo and a return. ``monitor`` holds the one-period
residual x_{k+1} - (A_d x_k + B_d u_k) to W, per component.

Trace fields: ``u_mpc`` (rows, m) the nominal input v_k, ``u_tube`` (rows, m) the feedback
-K (x_k - z_k), both held over each period (u = u_mpc + u_tube); ``x_nom`` (rows, n) the
nominal under the held v_k from z_k (z_k itself at the sampling rows, so x - x_nom there is
the error e_k); ``update`` (1 at an MPC instant).
"""

from __future__ import annotations

import numpy as np

from mpcism_mj.config import Config, TubeConfig
from mpcism_mj.control.base import (
    Controller,
    MPCSupervisor,
    NominalPropagator,
    mpc_design_metrics,
)
from mpcism_mj.control.guarantees import open_loop_bound
from mpcism_mj.control.monitor import PeriodMonitor, bound_ratio
from mpcism_mj.control.mpc import LinearMPC, dlqr
from mpcism_mj.control.parts import Parts
from mpcism_mj.control.region import Region, region_of_attraction
from mpcism_mj.control.tube import TubeDesign, design_tube
from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal.linear import zoh
from mpcism_mj.registry import SCHEMES
from mpcism_mj.schemes.common import check_terminal, reference_window, residual_problem

TOLERANCE = 1e-9  # round-off allowed on the error's box check


class TubeController(Controller):
    """Nominal MPC on the tightened sets + u = v - K (x - z), updated at the MPC instants."""

    def __init__(self, mpc: LinearMPC, tube: TubeDesign, parts: Parts) -> None:
        d = mpc.design
        self.m, self.n = d.B_d.shape[1], d.A_d.shape[0]
        self.supervisor = MPCSupervisor(mpc)
        self.tube = tube
        self.parts = parts
        self.schedule = parts.schedule
        self._every = parts.schedule.mpc_every
        self.nominal = NominalPropagator(d.A_c, d.B_c, parts.schedule.dt, self._every)
        self.monitor = PeriodMonitor()
        self.n_up = 0
        self.error_worst_ratio = 0.0  # max_k max_j |e_j| / h_F(e_j)
        self.error_outside_box = 0  # instants with e outside F's box (never, by design)
        self._u = np.zeros(self.m)
        self._z = np.zeros(self.n)
        self._x_pred = np.zeros(self.n)
        self._F = tube.rpi.box.tolist()

    def reset(self, x0: np.ndarray, trace: dict[str, np.ndarray]) -> None:
        """Start from x0 (n,) with z_0 = x_0; adds this scheme's fields to ``trace``."""
        rows, m = len(trace["t"]), self.m
        trace["u_mpc"] = np.zeros((rows, m))
        trace["u_tube"] = np.zeros((rows, m))
        trace["x_nom"] = np.zeros_like(trace["x"])
        trace["update"] = np.zeros(rows, dtype=np.int8)
        self.trace = trace
        self._z = np.array(x0, dtype=float)
        self._u[:] = 0.0

    def step(self, i: int, x: np.ndarray) -> np.ndarray:
        """The command u (m,) for physics step i: new at an MPC instant, else held."""
        if i % self._every == 0:
            self._mpc_instant(i, x)
        return self._u

    def _mpc_instant(self, i: int, x: np.ndarray) -> None:
        sup, d, z = self.supervisor, self.supervisor.mpc.design, self._z
        if i:
            self.monitor.observe_box(x - self._x_pred, d.gamma)
        e = x - z
        worst = max(bound_ratio(abs(ej), fj) for ej, fj in zip(e.tolist(), self._F, strict=True))
        self.error_worst_ratio = max(self.error_worst_ratio, worst)
        if worst > 1.0 + TOLERANCE:
            self.error_outside_box += 1
        if sup.mpc.tracking:
            t0 = i * self.schedule.dt
            sup.mpc.set_reference(*reference_window(self.parts, sup.mpc, t0, d.period))
        v = sup.plan(z)[0]
        feedback = -(self.tube.K @ e)
        np.add(v, feedback, out=self._u)
        self._x_pred = d.A_d @ x + d.B_d @ self._u
        every, tr = self._every, self.trace
        block = self.nominal.block(z, v, every)
        rows = tr["x_nom"][i : i + every]
        rows[:] = block[: len(rows)]
        tr["u_mpc"][i : i + every] = v
        tr["u_tube"][i : i + every] = feedback
        tr["update"][i] = 1
        self.n_up += 1
        self._z = d.A_d @ z + d.B_d @ v

    def counters(self) -> dict:
        return {
            "n_up": self.n_up,
            **self.supervisor.counters(),
            **self.monitor.counters(),
            "tube_error_worst_ratio": self.error_worst_ratio,
            "tube_error_outside_box": self.error_outside_box,
        }

    def design_metrics(self) -> dict:
        return {**mpc_design_metrics(self.supervisor.mpc.design), **self.tube.metrics()}

    def region_of_attraction(self, grid: np.ndarray) -> Region:
        """The starts of ``grid`` (k, n) whose first nominal FHOCP is feasible."""
        return region_of_attraction(self, grid)

    @property
    def solve_us(self) -> list[float]:
        return self.supervisor.solve_us


def _tube_weights(config: Config, n: int, m: int) -> tuple[np.ndarray, np.ndarray] | None:
    """tube.Q (n, n), tube.R (m, m), symmetric positive definite; None when both are empty."""
    t = config.tube
    if not t.Q and not t.R:
        return None
    mpc_Q = np.array(config.mpc.Q, dtype=float) if config.mpc.Q else np.eye(n)
    mpc_R = np.array(config.mpc.R, dtype=float) if config.mpc.R else np.eye(m)
    Q = np.array(t.Q, dtype=float) if t.Q else mpc_Q
    R = np.array(t.R, dtype=float) if t.R else mpc_R
    for key, M, size in (("tube.Q", Q, n), ("tube.R", R, m)):
        if M.shape != (size, size):
            raise ConfigError(f"{key} must be {size}x{size}, got {M.shape[0]} rows")
        if not np.allclose(M, M.T) or np.min(np.linalg.eigvalsh(M)) <= 0:
            raise ConfigError(f"{key} must be symmetric positive definite, got {M.tolist()}")
    return Q, R


def one_period_disturbance(parts: Parts, period: float) -> np.ndarray:
    """W (n,): the box of the one-period effect of the design's ``Bounds`` without an ISM
    (the matched bound through B, the unmatched one on the positions, the integrator's
    error; ``control.guarantees.open_loop_bound``)."""
    return open_loop_bound(residual_problem(parts), period)


@SCHEMES.add("tube_mpc", sections={"tube": TubeConfig})
def build_tube_mpc(config: Config, parts: Parts) -> TubeController:
    """Tube MPC (docs/tube.md): [mpc] for the nominal FHOCP, [tube] for the error's set."""
    if config.mpc.gamma >= 0:
        raise ConfigError(
            "mpc.gamma does not apply to scheme 'tube_mpc': its tightening is the error set F "
            "of the declared [assume] bounds (tube.epsilon, tube.Q, tube.R)"
        )
    if not config.mpc.tighten:
        raise ConfigError("mpc.tighten = false does not apply to scheme 'tube_mpc' (it tightens)")
    check_terminal(config, parts)
    nominal, schedule = parts.nominal, parts.schedule
    period = schedule.mpc_period
    weights = _tube_weights(config, nominal.n, nominal.nu)
    K = None
    if weights is not None:
        A_d, B_d = zoh(nominal.A, nominal.B0, period)
        K = dlqr(A_d, B_d, *weights)[1]
    tube = design_tube(
        A_c=nominal.A,
        B_c=nominal.B0,
        period=period,
        Q=parts.Q,
        R=parts.R,
        horizon=config.mpc.horizon,
        u_bounds=parts.u_bounds,
        x_bounds=parts.x_bounds,
        W=one_period_disturbance(parts, period),
        K=K,
        epsilon=config.tube.epsilon,
        s_max=config.tube.s_max,
        terminal=config.mpc.terminal,
        intersample=config.mpc.intersample,
        names=parts.info.state_names + parts.info.input_names,
    )
    mpc = LinearMPC(tube.mpc, config.mpc.solver, reference=not parts.reference.is_zero)
    return TubeController(mpc, tube, parts)
