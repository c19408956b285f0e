"""Sensing as it is on hardware: noise, encoder quantization, estimated velocity, delay.

Truth-side (``[sensing]``): it makes the measurement the controller sees, never the design.
The loop gets a sensing stage only when one of these is on (``SensingConfig.on``); the ideal
loop reads the plant straight into the trace's ``x`` and hands that to the controller. With
the stage, the loop reads the true x into ``x`` and the controller gets the row of
``x_meas`` (the trace keeps both), computed at every physics sample i as

    q_m,i = res * round((q_i + n_q,i) / res)           positions (res = 0: not quantized)
    v_m,i = v_i + n_v,i                                  ``velocity = "true"``
          = d_i = (q_m,i - q_m,i-1) / dt                 ``"difference"``
          = f_i = f_i-1 + a (d_i - f_i-1)                ``"filtered"``, a = 1 - exp(-dt / tau)
    x_meas,i = [q_m, v_m] measured at sample i - k      k = ``sensing.delay`` steps

The noise n,i is white, per state: Gaussian with standard deviation ``sensing.noise`` or
uniform in [-h, h] with h = ``sensing.noise``, drawn up front (rows, n) from its own stream
of ``sim.seed`` (``SEED_STREAM``), so the disturbances' and the network's streams draw
exactly as without it. It is added before the quantization (analog noise, then the
converter), so quantized positions are whole multiples of res. With an estimated velocity
only positions are measured: the noise is on them (a per-state value for a velocity must be
0) and the velocity inherits it through the difference. **Decision:** the estimator has run
before t0: its first estimate is the initial velocity, d_0 = f_0 = v_0; for i < k the
controller sees the first measurement.

``error_bound`` is the measurement error the truth allows a priori, per state, for the
assumption report (``mpcism_mj.running.assumption``): noise bound (Gaussian: 3 sigma) plus
res / 2 on a position; a difference velocity 2 e_q / dt from its two positions plus its
truncation dt/2 max|v'| (and the filter's lag tau max|v'|), with max|v'| the run's own.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from typing import TYPE_CHECKING, Any

import numpy as np

from mpcism_mj.config.fields import per_channel
from mpcism_mj.errors import ConfigError

if TYPE_CHECKING:  # the section is read duck-typed: the plant layer imports no config
    from mpcism_mj.config import SensingConfig

SEED_STREAM = 2  # np.random.default_rng([sim.seed, 2]); the network's links use [seed, 1, k]
GAUSSIAN_BOUND = 3.0  # the bound compared with assume.noise: 3 sigma (docs/realism.md)


class Sensor:
    """The sensing stage between the plant and the controller (see the module docstring).

    ``config``: the ``[sensing]`` section; ``nq`` positions, ``nv`` velocities; ``dt`` the
    physics step [s]; ``rows`` samples of the run; ``seed``: ``sim.seed``.
    """

    def __init__(
        self, config: SensingConfig, nq: int, nv: int, dt: float, rows: int, seed: int
    ) -> None:
        n = nq + nv
        self.config = config
        self.nq, self.n, self.dt = nq, n, dt
        self.delay = config.delay
        self.velocity = config.velocity
        derived = config.velocity != "true"
        if derived and len(config.noise) == 1:
            sigma = np.concatenate([np.full(nq, config.noise[0]), np.zeros(nv)])
        else:
            sigma = per_channel("sensing.noise", config.noise, n, "state")
        if derived and np.any(sigma[nq:] > 0):
            raise ConfigError(
                f"sensing.noise: with sensing.velocity = '{config.velocity}' the velocities "
                f"are estimated from the positions, not measured; give 0 for them, got "
                f"{sigma[nq:].tolist()}"
            )
        self.sigma = sigma  # (n,) standard deviation or half-width
        self.resolution = per_channel("sensing.quantization", config.quantization, nq, "position")
        self.alpha = 1.0 - math.exp(-dt / config.velocity_tau)
        self._noise = None
        if np.any(sigma > 0):
            rng = np.random.default_rng([seed, SEED_STREAM])
            if config.noise_kind == "gaussian":
                self._noise = rng.standard_normal((rows, n)) * sigma
            else:
                self._noise = rng.uniform(-1.0, 1.0, (rows, n)) * sigma
        self._quantized = np.flatnonzero(self.resolution > 0)
        self._res = self.resolution[self._quantized]
        self._measured = np.zeros((rows, n)) if self.delay else None  # undelayed, with k > 0
        self._reset(np.zeros(n))  # ``start`` resets from the run's x0

    @property
    def noise_bound(self) -> np.ndarray:
        """(n,) the bound of the noise on each measured state (Gaussian: 3 sigma)."""
        scale = GAUSSIAN_BOUND if self.config.noise_kind == "gaussian" else 1.0
        return scale * self.sigma

    def error_bound(self, accel_max: np.ndarray) -> np.ndarray:
        """(n,) the measurement error the truth allows on each state (module docstring);
        ``accel_max`` (nv,) the largest |v'| of the run [m/s^2, rad/s^2]."""
        nq = self.nq
        out = self.noise_bound.copy()
        out[:nq] += self.resolution / 2.0
        if self.velocity != "true":
            lag = self.dt / 2.0 + (self.config.velocity_tau if self.velocity == "filtered" else 0)
            out[nq:] = 2.0 * out[:nq] / self.dt + lag * accel_max
        return out

    def _reset(self, x0: np.ndarray) -> None:
        self._q_prev = None  # set from the first measurement and v_0
        self._v0 = np.array(x0[self.nq :], dtype=float)
        self._v_filtered = self._v0.copy()

    def _measure(self, i: int, x: np.ndarray, out: np.ndarray) -> None:
        """The undelayed measurement of the true x (n,) at sample i into ``out`` (n,)."""
        nq = self.nq
        out[:] = x
        if self._noise is not None:
            out += self._noise[i]
        if self._quantized.size:
            q = out[self._quantized]
            out[self._quantized] = self._res * np.round(q / self._res)
        if self.velocity == "true":
            return
        q = out[:nq].copy()
        d = self._v0 if self._q_prev is None else (q - self._q_prev) / self.dt
        self._q_prev = q
        if self.velocity == "filtered":
            self._v_filtered += self.alpha * (d - self._v_filtered)
            out[nq:] = self._v_filtered
        else:
            out[nq:] = d

    def start(self, x0: np.ndarray) -> np.ndarray:
        """The first measurement (n,) of x0, for the controller's reset; the loop's first
        read gives it again (the estimator's state is reset after it)."""
        self._reset(x0)
        first = np.empty(self.n)
        self._measure(0, np.asarray(x0, dtype=float), first)
        self._reset(x0)
        return first

    def bind(
        self, truth: np.ndarray, record: Callable[[int], None], seen: np.ndarray
    ) -> Callable[[int], None]:
        """The loop's read of sample i: ``record(i)`` writes the plant's true x into
        ``truth[i]`` (rows, n), then the measurement the controller sees goes into
        ``seen[i]`` (its ``x_meas`` row)."""
        measure, k, measured = self._measure, self.delay, self._measured

        def sensed(i: int) -> None:
            record(i)
            x = truth[i]
            if measured is None:
                measure(i, x, seen[i])
                return
            measure(i, x, measured[i])
            seen[i] = measured[i - k if i >= k else 0]

        return sensed

    def metrics(self, trace: dict[str, np.ndarray]) -> dict[str, Any]:
        """``measurement_error_max`` (n,): max_i |x_meas - x| of the undelayed measurement
        (what the sensors got wrong, the delay apart) [state units]; ``sensing_delay_s``."""
        x, seen, k = trace["x"], trace["x_meas"], self.delay
        rows = len(x) - k
        error = np.abs(seen[k:] - x[:rows]).max(axis=0) if rows > 0 else np.zeros(self.n)
        return {"measurement_error_max": error.tolist(), "sensing_delay_s": k * self.dt}


__all__ = ["GAUSSIAN_BOUND", "SEED_STREAM", "Sensor"]
