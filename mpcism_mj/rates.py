"""Multirate schedule: physics step <= ISM period <= MPC period, each an integer multiple.

Checked once, where the run is built (as dm_control's ``compute_n_steps``), so the loop can
count physics steps and never compare floating-point times.
"""

from __future__ import annotations

from dataclasses import dataclass

from mpcism_mj.errors import ConfigError


def whole_steps(key: str, period: float, base: float, base_name: str, minimum: int = 1) -> int:
    """period / base as an integer >= ``minimum``, or ConfigError naming ``key``."""
    steps = round(period / base)
    if steps < minimum or abs(steps * base - period) > 1e-9 * max(1.0, period):
        raise ConfigError(
            f"{key} = {period:g} s must be a whole multiple of the {base_name} ({base:g} s)"
        )
    return steps


@dataclass(frozen=True)
class Schedule:
    """Integer step counts of one run: physics step dt [s], ISM and MPC periods in steps."""

    dt: float
    n_steps: int  # physics steps; samples are 0..n_steps (t = 0..duration inclusive)
    ism_every: int  # physics steps per ISM period
    mpc_every: int  # physics steps per MPC period

    @property
    def ism_period(self) -> float:
        return self.ism_every * self.dt

    @property
    def mpc_period(self) -> float:
        return self.mpc_every * self.dt


def make_schedule(dt: float, duration: float, ism_period: float, mpc_period: float) -> Schedule:
    """Check the rate ratios; ``ism_period`` 0 means every physics step."""
    ism_steps = whole_steps("rates.ism_period", ism_period, dt, "physics step") if ism_period else 1
    mpc_per_ism = whole_steps("rates.mpc_period", mpc_period, ism_steps * dt, "ISM period")
    n_steps = whole_steps("sim.duration", duration, dt, "physics step")
    return Schedule(dt=dt, n_steps=n_steps, ism_every=ism_steps, mpc_every=ism_steps * mpc_per_ism)
