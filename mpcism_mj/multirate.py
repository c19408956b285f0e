"""The multirate scheme of Sec. 5: MPC every T, bounded discrete ISM every T_ism = T / M.

At each MPC instant: the allocation picks U_ism from |x| (``mpcism_mj.allocation``), the
FHOCP with input bound u_bar - U_ism and the radii of gamma(U_ism) is solved, the nominal
prediction x_hat restarts from the measured x. At each ISM instant the discrete ISM (24)-(26)
computes u_ISM, clipped to U_ism. The residual monitor compares what the ISM left with the
bounds the MPC was designed for. ``x_nom`` in the trace is x_hat, reset at every MPC
instant (unlike the continuous scheme's never-reset nominal).
"""

from __future__ import annotations

import math
from typing import TYPE_CHECKING

import numpy as np

from mpcism_mj.allocation import (
    AllocatedMPC,
    AllocationLevel,
    ResidualBound,
    derived_delta,
    residual_design,
)
from mpcism_mj.controller import Controller, MPCSupervisor, NominalPropagator
from mpcism_mj.discrete_ism import DiscreteISM, LinearNominalMap
from mpcism_mj.errors import ConfigError
from mpcism_mj.monitor import TOLERANCE, PeriodMonitor, ratio
from mpcism_mj.mpc import LinearMPC, MPCDesign, design_mpc
from mpcism_mj.rates import Schedule

if TYPE_CHECKING:
    from mpcism_mj.config import Config
    from mpcism_mj.stack import Parts


class ResidualMonitor:
    """Observed residuals against the design bounds: the assumption check of the tightening.

    Per ISM step: |d_{t-1} - d_hat_{t-1}| against Delta_d (the first against Delta_0, as
    d_hat_0 = 0). Per MPC period: |x - x_hat| at
    the next MPC instant against the gamma(U_ism) the period's FHOCP was tightened with
    (``mpcism_mj.monitor.PeriodMonitor``, shared with the continuous scheme).
    """

    def __init__(self, bound: float, first_bound: float) -> None:
        self.bound = bound
        self.first_bound = first_bound
        self.steps = self.above = 0
        self.max = 0.0
        self.worst_ratio = 0.0
        self.period = PeriodMonitor()

    def ism_step(self, value: float) -> None:
        bound = self.bound if self.steps else self.first_bound  # no estimate before step 1
        self.steps += 1
        self.max = max(self.max, value)
        self.worst_ratio = max(self.worst_ratio, ratio(value, bound))
        if value > bound + TOLERANCE:
            self.above += 1

    def mpc_period(self, value: float, gamma: float) -> None:
        self.period.observe(value, gamma)

    def counters(self) -> dict:
        return {
            "residual_bound": self.bound,
            "residual_max": self.max,
            "residual_worst_ratio": self.worst_ratio,
            "residual_steps_above": self.above,
            "residual_steps": self.steps,
            **self.period.counters(),
        }


class MultirateController(Controller):
    """Periodic MPC with dynamic allocation + bounded discrete ISM, stepped per physics step.

    Extra trace fields it writes: ``residual`` (observed |d - d_hat| per ISM step, recorded
    at the step it is observed and held over the ISM period; 0 before the first),
    ``residual_bound`` (its design bound), ``u_ism_bound`` (U_ism, held over the MPC period).
    """

    def __init__(
        self,
        mpc: AllocatedMPC,
        ism: DiscreteISM | None,
        schedule: Schedule,
        n: int,
        u_bar: float,
        residual: ResidualBound,
    ) -> None:
        self.supervisor = MPCSupervisor(mpc)
        self.mpc = mpc
        self.ism = ism
        self.schedule = schedule
        self.u_bar = u_bar
        self.nominal = NominalPropagator(
            mpc.design.A_c, mpc.design.B_c, schedule.dt, schedule.mpc_every
        )
        if ism is not None:
            self.monitor = ResidualMonitor(residual.estimate_error, residual.first_step)
        else:
            self.monitor = ResidualMonitor(math.nan, math.nan)
        self._x_end = np.zeros(n)
        self._trace: dict[str, np.ndarray] = {}
        self.U_ism = 0.0
        self._gamma = 0.0

    def reset(self, x0: np.ndarray, trace: dict[str, np.ndarray]) -> None:
        """Start from x0 (n,); adds ``residual`` and ``u_ism_bound`` to ``trace``."""
        rows = len(trace["t"])
        trace.setdefault("residual", np.zeros(rows))
        trace.setdefault("u_ism_bound", np.zeros(rows))
        trace.setdefault("residual_bound", np.full(rows, self.monitor.bound))
        if self.ism is not None:
            trace["residual_bound"][: 2 * self.schedule.ism_every] = self.monitor.first_bound
        self._trace = trace
        if self.ism is not None:
            self.ism.reset(x0)

    def step(self, i: int, x: np.ndarray) -> None:
        """Run what is due at physics step i for the measured x (n,)."""
        every = self.schedule.mpc_every
        if i % every == 0:
            if i > 0:
                dev = x - self._x_end
                self.monitor.mpc_period(float(math.sqrt(dev.dot(dev))), self._gamma)
            self.update = 1
            self.n_up += 1
            self.mpc.select(x)
            u = float(self.supervisor.plan(x)[0, 0])
            level = self.mpc.levels[self.mpc.used]
            self.U_ism = level.U_ism if self.ism is not None else 0.0
            self._gamma = level.gamma
            limit = self.u_bar - self.U_ism  # a shifted fallback plan may be from a wider level
            self.u_mpc = limit if u > limit else (-limit if u < -limit else u)
            block = self.nominal.block(x, self.u_mpc, every)
            rows = self._trace["x_nom"][i : i + every]  # shorter at the last sample
            rows[:] = block[: len(rows)]
            self._trace["u_ism_bound"][i : i + every] = self.U_ism
            self._x_end = block[every]
            if self.ism is not None:
                self.ism.reset_prediction(x)
        else:
            self.update = 0
        if self.ism is not None and i % self.schedule.ism_every == 0:
            self.u_ism = self.ism.update(x, self.u_mpc, self.U_ism)
            self.sigma = self.ism.s
            error = self.ism.estimate_error
            if error == error:  # not NaN: a residual has been observed
                self.monitor.ism_step(error)
                self._trace["residual"][i : i + self.schedule.ism_every] = error

    def counters(self) -> dict:
        return {
            "n_up": self.n_up,
            **self.supervisor.counters(),
            "allocation_retries": self.mpc.retries,
            "allocation_levels": self.mpc.describe(),
            **self.monitor.counters(),
        }


def _level_design(config: Config, parts: Parts, U_ism: float, gamma: float, key: str) -> MPCDesign:
    nominal, schedule = parts.nominal, parts.schedule
    try:
        return design_mpc(
            nominal.A, nominal.B0, schedule.mpc_period, parts.Q, parts.R, config.mpc.horizon,
            config.constraints.u_max - U_ism, parts.x_max, gamma, config.mpc.terminal,
        )  # fmt: skip
    except ConfigError as exc:
        raise ConfigError(f"{key} (U_ism = {U_ism:g}, gamma = {gamma:.4g}): {exc}") from None


def build_multirate(config: Config, parts: Parts) -> tuple[MultirateController, MPCDesign]:
    """Sec. 5: multirate MPC + bounded discrete ISM with dynamic allocation.

    Returns the controller and the design of the level selected at sim.x0 (reported in the
    metrics; every level is in ``allocation_levels``).
    """
    nominal, schedule = parts.nominal, parts.schedule
    cfg, dist = config.discrete_ism, config.disturbance
    C = np.array(cfg.C, dtype=float) if cfg.C else nominal.B0[:, 0].copy()
    tau = schedule.ism_period
    W = cfg.matched_bound if cfg.matched_bound >= 0 else dist.matched_bound
    if cfg.delta >= 0:
        delta_m = cfg.delta
    else:
        delta_m = derived_delta(
            dist.kind, W, nominal.A, nominal.B0, nominal.nq, parts.x_max,
            config.constraints.u_max, tau,
        )  # fmt: skip
    ism_on = config.ism.enabled
    nominal_map = LinearNominalMap(nominal.A, nominal.B0, tau)
    ism = None
    if ism_on:
        ism = DiscreteISM(nominal_map, C, cfg.estimate, config.constraints.u_max)
    residual = residual_design(
        nominal.A, nominal.B0, C, nominal.nq, tau, schedule.mpc_every // schedule.ism_every,
        W, delta_m, dist.unmatched, cfg.estimate, schedule.dt, parts.x_max,
        config.constraints.u_max, ism=ism_on,
    )  # fmt: skip
    if not ism_on:
        rows: tuple[tuple[float, ...], ...] = ((0.0, 0.0),)
        key = "ism.enabled"
    elif config.allocation.table:
        # ism.Umax caps every level, so the common key keeps its meaning (largest ISM bound)
        rows = tuple((r, min(U, config.ism.Umax)) for r, U in config.allocation.table)
        key = "allocation.table"
    else:
        rows = ((0.0, config.ism.Umax),)
        key = "ism.Umax"
    levels = []
    for j, (threshold, U_ism) in enumerate(rows):
        gamma = config.mpc.select_gamma(lambda U=U_ism: residual.gamma(U))
        name = f"{key}[{j}]" if key == "allocation.table" else key
        design = _level_design(config, parts, U_ism, gamma, name)
        mpc = LinearMPC(design, config.mpc.solver)
        levels.append(AllocationLevel(threshold, U_ism, gamma, design, mpc))
    allocated = AllocatedMPC(levels)
    controller = MultirateController(
        allocated, ism, schedule, nominal.n, config.constraints.u_max, residual
    )
    x0 = np.array(config.sim.x0, dtype=float)
    return controller, levels[allocated.level_of(x0)].design
