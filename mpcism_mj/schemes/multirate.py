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

import numpy as np

from mpcism_mj.config import AllocationConfig, Config, DiscreteISMConfig
from mpcism_mj.config.fields import per_channel
from mpcism_mj.control.allocation import (
    AllocatedMPC,
    AllocationLevel,
    ResidualBound,
    derived_delta,
    residual_design,
)
from mpcism_mj.control.base import (
    Controller,
    MPCSupervisor,
    NominalPropagator,
    mpc_design_metrics,
)
from mpcism_mj.control.discrete_ism import DiscreteISM, LinearNominalMap
from mpcism_mj.control.discrete_ism_box import residual_box
from mpcism_mj.control.monitor import TOLERANCE, PeriodMonitor, bound_ratio
from mpcism_mj.control.mpc import MPCDesign, design_mpc, make_mpc
from mpcism_mj.control.parts import Parts
from mpcism_mj.errors import ConfigError, how_many
from mpcism_mj.rates import Schedule
from mpcism_mj.registry import SCHEMES
from mpcism_mj.schemes.common import (
    check_terminal,
    intersample,
    ism_umax,
    mpc_input_bounds,
    mpc_problem,
    per_component,
    reference_window,
    residual_problem,
)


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
        self.worst_ratio = max(self.worst_ratio, bound_ratio(value, bound))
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

    Trace fields it writes: ``u_mpc`` (rows, m), ``u_ism`` and ``sigma`` (s of (24)) (rows, m)
    when the ISM is on, ``update``, ``x_nom`` (x_hat, reset at every MPC instant),
    ``residual`` (observed |d - d_hat| per ISM step, recorded at the step it is observed and
    held over the ISM period; 0 before the first), ``residual_bound`` (its design bound),
    ``u_ism_bound`` (rows, m) (U_ism, held over the MPC period).

    ``first_level``: the allocation level selected at x0 (its design is ``design_metrics``).
    """

    def __init__(
        self,
        mpc: AllocatedMPC,
        ism: DiscreteISM | None,
        schedule: Schedule,
        n: int,
        residual: ResidualBound,
        parts: Parts | None = None,
        first_level: int = 0,
    ) -> None:
        self.supervisor = MPCSupervisor(mpc)
        self.mpc = mpc
        self.ism = ism
        self.schedule = schedule
        self.parts = parts
        d = mpc.design
        self.m = m = d.B_d.shape[1]
        self.nominal = NominalPropagator(d.A_c, d.B_c, schedule.dt, schedule.mpc_every)
        if ism is not None:
            self.monitor = ResidualMonitor(residual.step_bound, residual.first_step)
        else:
            self.monitor = ResidualMonitor(math.nan, math.nan)
        self.n_up = 0
        self._x_end = np.zeros(n)
        self.U_ism = np.zeros(m)
        self.u_mpc = np.zeros(m)
        self._u = np.zeros(m)
        self._gamma = 0.0
        self._scalar = m == 1
        self._first_level = first_level
        # one input: the upper input bound [N], as a float for the per-instant clip
        self._u_hi = float(parts.u_bounds[0, 1]) if parts is not None else math.inf

    def reset(self, x0: np.ndarray, trace: dict[str, np.ndarray]) -> None:
        """Start from x0 (n,); adds this scheme's fields to ``trace``."""
        rows, m = len(trace["t"]), self.m
        trace["u_mpc"] = np.zeros((rows, m))
        trace["x_nom"] = np.zeros_like(trace["x"])
        trace["update"] = np.zeros(rows, dtype=np.int8)
        trace["u_ism_bound"] = np.zeros((rows, m))
        if self.ism is not None:
            trace["u_ism"] = np.zeros((rows, m))
            trace["sigma"] = np.zeros((rows, m))
            trace["residual"] = np.zeros(rows)
            trace["residual_bound"] = np.full(rows, self.monitor.bound)
            trace["residual_bound"][: 2 * self.schedule.ism_every] = self.monitor.first_bound
            self.ism.reset(x0)
        self.trace = trace
        self._tui, self._ts = trace.get("u_ism"), trace.get("sigma")
        self._u_ism0 = self._sigma0 = 0.0
        self._ui_list: list[float] = []  # one input: per-step records in floats (finish)
        self._s_list: list[float] = []

    def step(self, i: int, x: np.ndarray) -> np.ndarray:
        """Run what is due at physics step i for the measured x (n,); the command u (m,)."""
        if i % self.schedule.mpc_every == 0:
            self._mpc_instant(i, x)
        ism = self.ism
        if ism is None:
            self._u[:] = self.u_mpc
            return self._u
        if i % self.schedule.ism_every == 0:
            ism.update(x, self.u_mpc, self.U_ism)
            if self._scalar:
                self._u_ism0, self._sigma0 = float(ism.u_ism[0]), float(ism.s[0])
            error = ism.estimate_error
            if error == error:  # not NaN: a residual has been observed
                self.monitor.ism_step(error)
                self.trace["residual"][i : i + self.schedule.ism_every] = error
        if self._scalar:
            self._ui_list.append(self._u_ism0)
            self._s_list.append(self._sigma0)
            self._u[0] = self._u_mpc0 + self._u_ism0
        else:
            self._tui[i] = ism.u_ism
            self._ts[i] = ism.s
            np.add(self.u_mpc, ism.u_ism, out=self._u)
        return self._u

    def _mpc_instant(self, i: int, x: np.ndarray) -> None:
        every = self.schedule.mpc_every
        if i > 0:
            dev = x - self._x_end
            if np.ndim(self._gamma):  # per component (mpc.tightening = 'box')
                self.monitor.period.observe_box(dev, self._gamma)
            else:
                self.monitor.mpc_period(float(math.sqrt(dev.dot(dev))), self._gamma)
        self.trace["update"][i] = 1
        self.n_up += 1
        self.mpc.select(x)
        if self.mpc.tracking:
            lv = self.mpc.levels[self.mpc.selected]
            self.mpc.set_reference(
                *reference_window(self.parts, lv.mpc, i * self.schedule.dt, lv.design.period)
            )
        u = self.supervisor.plan(x)[0]
        level = self.mpc.levels[self.mpc.used]
        self.U_ism = level.U_ism if self.ism is not None else np.zeros(self.m)
        self._gamma = level.gamma
        # a shifted fallback plan may be from a wider level: clip to this level's share
        bounds = self.parts.u_bounds if self.parts is not None else None
        if self._scalar:
            u0 = float(u[0])
            hi = self._u_hi - float(self.U_ism[0])
            lo = -hi if bounds is None else float(bounds[0, 0]) + float(self.U_ism[0])
            self.u_mpc[0] = hi if u0 > hi else (lo if u0 < lo else u0)
            self._u_mpc0 = float(self.u_mpc[0])
        else:
            lo = bounds[:, 0] + self.U_ism
            hi = bounds[:, 1] - self.U_ism
            self.u_mpc[:] = np.clip(u, lo, hi)
        block = self.nominal.block(x, self.u_mpc, every)
        rows = self.trace["x_nom"][i : i + every]  # shorter at the last sample
        rows[:] = block[: len(rows)]
        self.trace["u_mpc"][i : i + every] = self.u_mpc
        self.trace["u_ism_bound"][i : i + every] = self.U_ism
        self._x_end = block[every]
        if self.ism is not None:
            self.ism.reset_prediction(x)

    def finish(self, samples: int) -> None:
        """One input: move the per-step float records into the trace."""
        if self.ism is not None and self._scalar:
            self._tui[: len(self._ui_list), 0] = self._ui_list
            self._ts[: len(self._s_list), 0] = self._s_list

    def counters(self) -> dict:
        return {
            "n_up": self.n_up,
            **self.supervisor.counters(),
            "allocation_retries": self.mpc.retries,
            "allocation_probes": self.mpc.probes,
            "allocation_levels": self.mpc.describe(),
            **self.monitor.counters(),
        }

    def design_metrics(self) -> dict:
        """The level selected at the start (every level is in ``allocation_levels``)."""
        return mpc_design_metrics(self.mpc.levels[self._first_level].design)

    @property
    def solve_us(self) -> list[float]:
        return self.supervisor.solve_us


def _level_design(
    config: Config,
    parts: Parts,
    U_ism: np.ndarray,
    gamma: float,
    key: str,
    gamma_sup: float | None = None,
) -> MPCDesign:
    u_bounds = mpc_input_bounds(parts.u_bounds, U_ism, key)
    try:
        return design_mpc(mpc_problem(config, parts, u_bounds, gamma, gamma_sup=gamma_sup))
    except ConfigError as exc:
        text = ", ".join(f"{u:g}" for u in U_ism)
        raise ConfigError(f"{key} (U_ism = {text}, gamma = {np.max(gamma):.4g}): {exc}") from None


def _levels(
    config: Config, m: int, u_bounds: np.ndarray
) -> tuple[list[tuple[float, np.ndarray]], str]:
    """(threshold, U_ism (m,)) rows and the key that sets them."""
    if not config.ism.enabled:
        return [(0.0, np.zeros(m))], "ism.enabled"
    cap = ism_umax(config, m)
    if config.allocation.table:
        rows = []
        for j, row in enumerate(config.allocation.table):
            U = np.array(row[1:], dtype=float)
            if U.size not in (1, m):
                raise ConfigError(
                    f"allocation.table[{j}] must give "
                    f"{how_many(m, 'input', 'U_ism value', 'U_ism values')}, got {U.size}"
                )
            # U_ism takes from both sides of the input box: the nearer one limits it
            room = np.minimum(-u_bounds[:, 0], u_bounds[:, 1])
            too_big = np.broadcast_to(U, (m,)) >= room
            if too_big.any():
                k = int(np.flatnonzero(too_big)[0])
                got = float(np.broadcast_to(U, (m,))[k])
                upper = u_bounds[k, 1] <= -u_bounds[k, 0]
                side = "constraints.u_max" if upper else "-constraints.u_min"
                raise ConfigError(
                    f"allocation.table[{j}]: U_ism must be in [0, {side}) = "
                    f"[0, {float(room[k])}), got {got}: the MPC would have no input left"
                )
            # ism.Umax caps every level, so the common key keeps its meaning (largest bound)
            rows.append((float(row[0]), np.minimum(np.broadcast_to(U, (m,)), cap)))
        return rows, "allocation.table"
    return [(0.0, cap)], "ism.Umax"


@SCHEMES.add(
    "multirate", sections={"discrete_ism": DiscreteISMConfig, "allocation": AllocationConfig}
)
def build_multirate(config: Config, parts: Parts) -> MultirateController:
    """Sec. 5: multirate MPC + bounded discrete ISM with dynamic allocation."""
    nominal, schedule = parts.nominal, parts.schedule
    cfg, bounds = config.discrete_ism, parts.disturbance
    m = nominal.nu
    tau = schedule.ism_period
    nominal_map = LinearNominalMap(nominal.A, nominal.B0, tau)
    C = np.array(cfg.C, dtype=float) if cfg.C else nominal.B0.T.copy()
    ism = DiscreteISM(nominal_map, C, cfg.estimate, parts.u_bounds)  # checks C
    C = ism.C
    W = bounds.matched
    jumps, jump = 0, None
    if config.assume.matched_change:
        delta_m = per_channel("assume.matched_change", config.assume.matched_change, m, "input")
    elif bounds.reversal_interval and config.mpc.design == "robust":
        # piecewise constant w_m: no change between reversals, at most J reversals a period
        delta_m = np.zeros(m)
        jumps = int(np.floor(schedule.mpc_period / bounds.reversal_interval + 1e-9)) + 1
        jump = np.asarray(bounds.matched_change, dtype=float)
    elif bounds.matched_change is not None and bounds.kind not in ("paper",):
        delta_m = np.asarray(bounds.matched_change, dtype=float)
    else:
        delta_m = derived_delta(
            bounds.kind, W, nominal.A, nominal.B0, nominal.nq, parts.x_max, parts.u_bar, tau
        )
    ism_on = config.ism.enabled
    check_terminal(config, parts)
    if not ism_on:
        ism = None
    bound_args = {
        "C": C,
        "ism_period": tau,
        "mpc_every_ism": schedule.mpc_every // schedule.ism_every,
        "delta_m": delta_m,
        "estimate": cfg.estimate,
        "ism": ism_on,
        "jumps": jumps,
        "jump": jump,
    }
    residual = residual_design(residual_problem(parts), **bound_args)
    # 'box': the per-component bound (control.discrete_ism_box), unless gamma is stated
    box = None
    if config.mpc.tightening == "box" and config.mpc.gamma < 0 and config.mpc.tighten:
        box = residual_box(residual_problem(parts), **bound_args)
    rows, key = _levels(config, m, parts.u_bounds)
    levels = []
    for j, (threshold, U_ism) in enumerate(rows):
        name = f"{key}[{j}]" if key == "allocation.table" else key
        if box is not None:
            gamma, terms = box.gamma(U_ism), box.terms(U_ism)
            sup = box.gamma_sup(gamma, U_ism) if intersample(config) else None
        else:  # the Euclidean bound (or a stated gamma): a box takes it for every component
            gamma, terms = config.mpc.select_gamma(lambda U=U_ism: residual.gamma(U)), None
            sup = residual.gamma_sup(gamma, U_ism) if intersample(config) else None
            gamma = per_component(config, parts, gamma)
        design = _level_design(config, parts, U_ism, gamma, name, sup)
        mpc = make_mpc(design, config.mpc.solver, reference=not parts.reference.is_zero)
        levels.append(AllocationLevel(threshold, U_ism, gamma, design, mpc, terms))
    allocated = AllocatedMPC(levels, config.allocation.rule)
    x0 = np.array(config.sim.x0, dtype=float) if config.sim.x0 else np.zeros(nominal.n)
    return MultirateController(
        allocated,
        ism,
        schedule,
        nominal.n,
        residual,
        parts,
        first_level=allocated.level_of(x0),
    )
