"""Assumption checks: what the plant really did against the bound the MPC was designed for.

The tightening (15)/(27) is only as good as gamma, the one-step bound of the residual left
after the ISM. ``PeriodMonitor`` measures that residual on the run: at every MPC instant
t_{k+1}, |x(t_{k+1}) - x_hat(t_{k+1} | t_k)|, the gap between the measured state and the
nominal one-period prediction from the measured x(t_k) under the applied u_MPC, against
the gamma of the FHOCP solved at t_k. A ratio above 1 means the design assumption did not
hold on this plant (the constraints may still have been kept, by margin or by luck). A
gamma of 0 means no design bound (no tightening): there is nothing to hold the residual
to, so no alarm is raised and the ratio is reported as NaN (null in metrics.json). With a
per-component bound (``mpc.tightening = 'box'``) the ratio is the worst component's.

``band_check`` holds the continuous ISM's sliding variable to the band its gamma rests on
(``control.guarantees.ISMResidual``: |z_j(s)| <= band_j + drift_j s, z = (G B)^-1 Sigma, s
the time since the MPC instant), from the run's trace: derived for the sign law, a stated
assumption for the filtered law (z_bar + ``ism.delta``), so measured on every run.
"""

from __future__ import annotations

import math

import numpy as np

TOLERANCE = 1e-9  # absorbs round-off when a bound is 0


def bound_ratio(value: float, bound: float) -> float:
    """value / bound, with 0/0 = 0 and x/0 = inf."""
    if bound > 0:
        return value / bound
    return 0.0 if value <= TOLERANCE else math.inf


class PeriodMonitor:
    """Per-MPC-period residual against gamma; reports the worst ratio and the count above."""

    def __init__(self) -> None:
        self.periods = self.periods_above = 0
        self.max = 0.0
        self.worst_ratio = 0.0
        self.unbounded = False
        self._box, self._bounds = None, []  # observe_box: the last bound array and its floats

    def observe(self, value: float, gamma: float) -> None:
        """One MPC period: the residual ``value`` [state norm] against its ``gamma``."""
        self.periods += 1
        self.max = max(self.max, value)
        if gamma <= 0:  # no design bound: nothing to check against
            self.unbounded = True
            return
        self.worst_ratio = max(self.worst_ratio, bound_ratio(value, gamma))
        if value > gamma + TOLERANCE:
            self.periods_above += 1

    def observe_box(self, gap: np.ndarray, gamma: np.ndarray) -> None:
        """One MPC period against a per-component bound (``mpc.tightening = 'box'``): the
        the ratio is max_j |gap_j| / gamma_j, above when any component exceeds its bound;
        ``mpc_residual_max`` stays the Euclidean norm of the gap."""
        self.periods += 1
        if gamma is not self._box:  # the design's array: its floats once per design
            self._box, self._bounds = gamma, gamma.tolist()
        bounds = self._bounds
        if not any(b > 0 for b in bounds):
            self.max = max(self.max, math.sqrt(float(gap @ gap)))
            self.unbounded = True
            return
        total, worst, above = 0.0, 0.0, False
        for j, g in enumerate(gap.tolist()):  # floats: a few components, once a period
            total += g * g
            size, b = abs(g), bounds[j]
            r = bound_ratio(size, b)
            if r > worst:
                worst = r
            if size > b + TOLERANCE:
                above = True
        self.max = max(self.max, math.sqrt(total))
        self.worst_ratio = max(self.worst_ratio, worst)
        if above:
            self.periods_above += 1

    def counters(self) -> dict:
        return {
            "mpc_residual_max": self.max,
            "mpc_residual_worst_ratio": math.nan if self.unbounded else self.worst_ratio,
            "mpc_residual_periods_above": self.periods_above,
            "mpc_residual_periods": self.periods,
        }


def band_check(
    sigma: np.ndarray,
    GB: np.ndarray,
    band: np.ndarray,
    drift: np.ndarray,
    every: tuple[int, int],
    dt: float,
) -> np.ndarray:
    """max over the run of |z_j| / (band_j + drift_j s) per input (m,), z = (G B)^-1 Sigma.

    ``sigma`` (rows, m): the trace's Sigma, row i the one the ISM computed at its last sample
    u <= i (``every`` = (ism_every, mpc_every) physics steps of ``dt`` [s]); at an MPC instant
    the ISM reads Sigma before phi's realignment, the end of the previous period. So s of a
    row is the time from the MPC instant strictly before its sample u to u (s = T at an MPC
    instant; s = 0 at u = 0, Sigma(0) = 0). GB (m, m); band, drift (m,) as ``ISMResidual``
    has them.
    """
    ism_every, mpc_every = every
    rows = sigma.shape[0]
    z = np.abs(sigma @ np.linalg.inv(GB).T)
    sample = ism_every * (np.arange(rows) // ism_every)
    steps = np.where(sample > 0, sample - mpc_every * ((sample - 1) // mpc_every), 0)
    allowed = band[None, :] + drift[None, :] * (dt * steps)[:, None]
    with np.errstate(divide="ignore", invalid="ignore"):
        ratio = np.where(allowed > 0, z / np.where(allowed > 0, allowed, 1.0), 0.0)
    ratio = np.where((allowed <= 0) & (z > TOLERANCE), np.inf, ratio)
    return ratio.max(axis=0, initial=0.0)
