"""Every trace field's channels, unit and meaning, declared in one place (issue 18).

python-control's ``TimeResponseData`` carries its signals' names; here a run's trace does the
same through ``describe``: each field has a kind that says where its channels and units come
from, and nothing is guessed from an array's shape.

Kinds: ``time`` [s]; ``state`` (n channels: the model's state names and units); ``input``
(m channels: the actuators' names and units, N or N m); ``accel`` (one channel per input's
joint, in that joint's acceleration unit: rad/s^2 or m/s^2: the inner loop's v and eta);
``sliding`` (m channels: the sliding variable, in the units of G x or C x, which mix the
state's: no unit is given); ``state_norm`` (a Euclidean norm over the state's components,
which mixes their units); ``flag`` (0/1) and ``index`` (an integer code). A controller's
own field can be declared with ``Controller.signals`` (key -> (kind, meaning)); a field no
one declared is described as such, with numbered channels and no unit.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

KINDS = ("time", "state", "input", "accel", "sliding", "state_norm", "flag", "index")

# key -> (kind, meaning)
FIELDS: dict[str, tuple[str, str]] = {
    "t": ("time", "simulation time of the physics sample"),
    "x": ("state", "the plant's true state"),
    "x_meas": ("state", "the state the controller saw (the sensing stage's measurement)"),
    "x_nom": (
        "state",
        "the nominal trajectory: the ISM's nominal, x_hat, the tube's z or the sensor's copy",
    ),
    "x_ref": ("state", "the reference"),
    "u_cmd": ("input", "the input the controller commanded"),
    "u": (
        "input",
        "the input the plant received (saturated; delayed and lagged with an actuation stage)",
    ),
    "u_mpc": ("input", "the MPC's share of the command (with an inner loop: M_hat v_MPC + n_hat)"),
    "u_ism": ("input", "the ISM's share of the command (with an inner loop: M_hat v_ISM)"),
    "u_ism_bound": ("input", "the bound U_ism of the discrete ISM set by the allocation"),
    "u_tube": ("input", "the tube's feedback -K (x - z) (with an inner loop: M_hat v_tube)"),
    "w_m": ("input", "the true matched disturbance, in input units"),
    "v": ("accel", "the inner loop's commanded joint acceleration v"),
    "v_mpc": ("accel", "the MPC's share of v"),
    "v_ism": ("accel", "the ISM's share of v"),
    "v_ism_bound": ("accel", "the discrete ISM's bound U_ism on v"),
    "v_tube": ("accel", "the tube's feedback on v"),
    "eta": ("accel", "the matched uncertainty as measured: (qd_{i+1} - qd_i) / dt - v_i"),
    "sigma": (
        "sliding",
        "the sliding variable: G x - phi (10)-(12), or s = C (x - x_hat) (24) "
        "in the multirate scheme",
    ),
    "update": ("flag", "1 where the MPC's plan was updated (delivered to the actuator)"),
    "mpc_source": ("index", "the plan element applied, 0..N-1, or -1 for the auxiliary law"),
    "trigger_error": ("state_norm", "the smart sensor's |e| = |x - x_nom|"),
    "threshold": ("state_norm", "the trigger threshold max(eps1 |x|, eps2)"),
    "residual": ("state_norm", "the observed one-step residual |d - d_hat| of the discrete ISM"),
    "residual_bound": ("state_norm", "the design's bound of the residual"),
}
UNDECLARED = "undeclared: a field of the controller's own, without metadata"


@dataclass(frozen=True)
class Signal:
    """One trace field: ``channels`` its channel names ((): a 1-D field), ``units`` one per
    channel (one for a 1-D field; '' when it has none), ``kind`` and ``meaning``."""

    key: str
    kind: str
    channels: tuple[str, ...]
    units: tuple[str, ...]
    meaning: str

    def column(self, j: int | None = None) -> str:
        """The column name of channel j (None: a 1-D field): ``x[slide position] [m]``."""
        name = self.key if j is None else f"{self.key}[{self.channels[j]}]"
        unit = self.units[0 if j is None else j]
        return f"{name} [{unit}]" if unit else name

    def to_dict(self) -> dict[str, object]:
        return {
            "kind": self.kind,
            "channels": list(self.channels),
            "units": list(self.units),
            "meaning": self.meaning,
        }


@dataclass(frozen=True)
class Channels:
    """The model's names and units the kinds read: states (n,), inputs (m,), and per input
    the acceleration unit of the joint it drives (m,)."""

    state_names: tuple[str, ...]
    state_units: tuple[str, ...]
    input_names: tuple[str, ...]
    input_units: tuple[str, ...]
    accel_units: tuple[str, ...]


def channels(
    state_names: tuple[str, ...],
    state_units: tuple[str, ...],
    input_names: tuple[str, ...],
    input_units: tuple[str, ...],
) -> Channels:
    """The ``Channels`` of a model's names and units, the acceleration units from the
    inputs' (``accel_units``)."""
    return Channels(state_names, state_units, input_names, input_units, accel_units(input_units))


def accel_units(input_units: tuple[str, ...]) -> tuple[str, ...]:
    """A joint's acceleration unit from its actuator's: N m (a hinge) -> rad/s^2, N (a
    slide) -> m/s^2."""
    return tuple("rad/s^2" if unit == "N m" else "m/s^2" for unit in input_units)


def _signal(key: str, kind: str, meaning: str, width: int, ch: Channels) -> Signal:
    if kind == "time":
        return Signal(key, kind, (), ("s",), meaning)
    if kind in ("state_norm", "flag", "index"):
        return Signal(key, kind, (), ("",), meaning)
    if kind == "state":
        return Signal(key, kind, ch.state_names, ch.state_units, meaning)
    if kind == "input":
        return Signal(key, kind, ch.input_names, ch.input_units, meaning)
    if kind == "accel":
        return Signal(key, kind, ch.input_names, ch.accel_units, meaning)
    if kind == "sliding":
        return Signal(key, kind, ch.input_names, ("",) * len(ch.input_names), meaning)
    return Signal(key, kind, tuple(str(j) for j in range(width)), ("",) * max(width, 1), meaning)


def describe(
    trace: Mapping[str, np.ndarray],
    channels: Channels,
    declared: Mapping[str, tuple[str, str]] | None = None,
) -> dict[str, Signal]:
    """The ``Signal`` of every field of ``trace``, in its order. ``declared``: a
    controller's own fields (key -> (kind, meaning)), which take precedence. A declared
    field whose width is not its kind's raises ValueError."""
    table = {**FIELDS, **(declared or {})}
    out = {}
    for key, value in trace.items():
        width = 0 if np.ndim(value) == 1 else int(np.shape(value)[1])
        kind, meaning = table.get(key, ("undeclared", UNDECLARED))
        signal = _signal(key, kind, meaning, width, channels)
        if signal.channels and len(signal.channels) != width:
            raise ValueError(
                f"trace field {key!r}: {width} channel(s), but its kind {kind!r} has "
                f"{len(signal.channels)}"
            )
        out[key] = signal
    return out


__all__ = ["FIELDS", "KINDS", "Channels", "Signal", "accel_units", "channels", "describe"]
