"""Actuation as it is on hardware: a transport delay and a first-order lag per input.

Truth-side (``[actuation]``): it makes the plant, never the design. The loop gets an
actuation stage only when the plant has one of these (``actuation_stage``); the ideal loop
hands the command straight to ``Plant.step``.

* ``delay`` k whole physics steps: over step i the plant gets the command of step i - k
  (``u_cmd`` of the trace), and 0 for i < k (nothing has arrived yet).
* ``lag`` tau per input: the actuator y' = (sat(u) - y) / tau, MuJoCo's own actuator
  dynamics on the plant's copy of the model (``lagged_model``: ``dyntype = filterexact``,
  ``dynprm[0] = tau``, ``actearly``), so that over step i the force is

      y_i+1 = y_i + (1 - exp(-dt / tau)) (sat(u_i) - y_i),   y_0 = 0

  the exact sampled first-order response to the saturated command held over the step.
  **Decision** (MuJoCo's filter, not a filter in ``Plant.step``): the activation is part of
  MuJoCo's state, integrated by ``mj_step`` and reset with the rest; one mechanism serves the
  configured lag and a user's MJCF whose actuators already have ``dyntype = "filter"`` or
  ``"filterexact"`` (accepted by ``plant.mjcf``, read as lag the nominal model does not
  know); the filter costs no Python on the hot path. The model is recompiled through
  ``MjSpec`` because a compiled model's activation count is fixed. ``actearly``: the step's
  force is the activation at its end, so tau -> 0 is the ideal actuator, not one step of
  delay.

With actuator dynamics the trace's applied ``u`` is what the actuators really did: their
force per unit gain (``actuator_force / gainprm``) recorded at every step; the last row,
after which no step follows, repeats the one before. With a delay only it is the saturated
command shifted by k steps.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from mpcism_mj._mujoco import mujoco
from mpcism_mj.errors import ConfigError

FILTERS = (int(mujoco.mjtDyn.mjDYN_FILTER), int(mujoco.mjtDyn.mjDYN_FILTEREXACT))


def model_lag(model: mujoco.MjModel) -> np.ndarray:
    """(nu,) the first-order time constant [s] of each actuator's own dynamics (0: none)."""
    return np.array(
        [
            float(model.actuator_dynprm[a, 0]) if int(model.actuator_dyntype[a]) in FILTERS else 0.0
            for a in range(model.nu)
        ]
    )


def lagged_model(path: Path, lag: np.ndarray) -> mujoco.MjModel:
    """The MJCF at ``path`` compiled with a first-order lag ``lag`` (nu,) [s] on each
    actuator with lag > 0 (module docstring); everything else as the file has it."""
    spec = mujoco.MjSpec.from_file(str(path))
    for a, actuator in enumerate(spec.actuators):
        if lag[a] > 0:
            actuator.dyntype = mujoco.mjtDyn.mjDYN_FILTEREXACT
            actuator.dynprm[0] = float(lag[a])
            actuator.actearly = True
    return spec.compile()


def check_lag(config_lag: tuple[float, ...], model: mujoco.MjModel, path: Path) -> np.ndarray:
    """``actuation.lag`` per input (nu,) [s], checked against the model's own dynamics."""
    nu = model.nu
    if len(config_lag) not in (1, nu):
        entries = "1 entry" if nu == 1 else f"1 or {nu} entries"
        got = len(config_lag)
        raise ConfigError(f"actuation.lag must have {entries} (one per input), got {got}")
    lag = np.full(nu, float(config_lag[0])) if len(config_lag) == 1 else np.array(config_lag)
    own = model_lag(model)
    if np.any(lag > 0) and np.any(own > 0):
        raise ConfigError(
            f"actuation.lag: {path.name}'s actuators already have first-order dynamics (tau = "
            f"{own.tolist()} s, dyntype filter); leave actuation.lag at 0 or remove them"
        )
    return lag


class Actuator:
    """The actuation stage between the controller and the plant (module docstring).

    ``delay`` physics steps; ``lag`` (m,) [s] the actuators' time constants (the configured
    one or the MJCF's own; 0: none); ``model``, ``data``: the plant's; ``rows`` samples.
    """

    def __init__(
        self,
        delay: int,
        lag: np.ndarray,
        model: mujoco.MjModel,
        data: mujoco.MjData,
        rows: int,
    ) -> None:
        self.delay = delay
        self.lag = np.asarray(lag, dtype=float)
        self.dt = float(model.opt.timestep)
        self._dynamics = bool(np.any(model.actuator_dyntype != int(mujoco.mjtDyn.mjDYN_NONE)))
        self._force = data.actuator_force
        self._gain = np.array(model.actuator_gainprm[:, 0], dtype=float)
        self._record = np.zeros((rows, model.nu)) if self._dynamics else None

    @property
    def delay_s(self) -> float:
        """The transport delay [s]."""
        return self.delay * self.dt

    def bind(
        self, commands: np.ndarray, step: Callable[[np.ndarray], None]
    ) -> Callable[[np.ndarray], None]:
        """The loop's actuate: the command of step i - k (``commands`` (rows, m), the trace's
        ``u_cmd``, written before) to the plant's ``step``; the actuators' force recorded."""
        k, record, force = self.delay, self._record, self._force
        zero = np.zeros(commands.shape[1])
        counter = [0]

        def actuate(u: np.ndarray) -> None:
            i = counter[0]
            counter[0] = i + 1
            step(commands[i - k] if i >= k else zero)
            if record is not None:
                record[i] = force

        return actuate

    def applied(self, commands: np.ndarray, u_bounds: np.ndarray) -> np.ndarray:
        """(rows, m) the input the plant got over each step, ``commands`` the trace's
        ``u_cmd`` (rows, m) of the samples simulated."""
        rows = len(commands)
        if self._record is not None:
            out = self._record[:rows] / self._gain
            if rows > 1:
                out[-1] = out[-2]
            return out
        out = np.zeros_like(commands)
        k = self.delay
        if k < rows:
            out[k:] = np.clip(commands[: rows - k], u_bounds[:, 0], u_bounds[:, 1])
        return out

    def metrics(self, trace: dict[str, np.ndarray], duration: float) -> dict[str, Any]:
        """``u_cmd_tv_per_s``: the chattering of the command (``u_tv_per_s`` is the applied
        input's, which the lag smooths) [input units / s]; ``actuation_delay_s``,
        ``actuation_lag_s`` (m,)."""
        u = trace["u_cmd"]
        tv = float(np.abs(np.diff(u, axis=0)).sum() / duration) if duration > 0 else math.nan
        return {
            "u_cmd_tv_per_s": tv,
            "actuation_delay_s": self.delay_s,
            "actuation_lag_s": self.lag.tolist(),
        }


def actuation_stage(config, model: mujoco.MjModel, data: mujoco.MjData, rows: int):
    """The ``Actuator`` of a plant with a delay or actuator dynamics, else None (the ideal
    loop). ``config``: the ``[actuation]`` section (the lag is already on ``model``)."""
    lag = model_lag(model)
    if config.delay == 0 and not np.any(lag > 0):
        return None
    return Actuator(config.delay, lag, model, data, rows)


__all__ = ["Actuator", "actuation_stage", "check_lag", "lagged_model", "model_lag"]
