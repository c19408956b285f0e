"""The typed-field parsing of controller files, and the checks with their one-line errors.

A section is a frozen dataclass; ``coerce`` checks a TOML value against a field's annotation
(``float``, ``int``, ``bool``, ``str``, ``tuple[float, ...]``, a matrix as
``tuple[tuple[float, ...], ...]`` or ``tuple[Any, ...]``) and the sections' ``__post_init__``
check ranges with the helpers here. Every error is a ``ConfigError`` naming the dotted key.
"""

from __future__ import annotations

import functools
import math
import types
import typing
from collections.abc import Callable
from typing import Any

import numpy as np

from mpcism_mj.errors import ConfigError, how_many


def positive(key: str, value: float) -> None:
    """``value > 0``, else a ConfigError naming ``key``."""
    if not value > 0:
        raise ConfigError(f"{key} must be > 0, got {value}")


def nonnegative(key: str, value: float) -> None:
    """``value >= 0``, else a ConfigError naming ``key``."""
    if not value >= 0:
        raise ConfigError(f"{key} must be >= 0, got {value}")


def one_of(key: str, value: str, options: tuple[str, ...]) -> None:
    """``value`` is one of ``options``, else a ConfigError listing them."""
    if value not in options:
        raise ConfigError(f"{key} must be one of {list(options)}, got '{value}'")


def square(key: str, matrix: tuple[tuple[float, ...], ...]) -> None:
    """``matrix`` (a list of rows) is empty or square, else a ConfigError naming ``key``."""
    if matrix and any(len(row) != len(matrix) for row in matrix):
        raise ConfigError(f"{key} must be a square matrix (list of rows), got {matrix}")


def nonnegative_channels(key: str, values: tuple[float, ...]) -> None:
    """A per-channel value: at least one entry, each >= 0."""
    if not values:
        raise ConfigError(f"{key} must be a number or a list of numbers, got []")
    for value in values:
        nonnegative(key, value)


def whole_steps(key: str, value: int) -> None:
    """A number of physics steps >= 0."""
    if value < 0:
        raise ConfigError(f"{key} must be a whole number of physics steps >= 0, got {value}")


@functools.cache
def hints(cls: type) -> dict[str, Any]:
    """``typing.get_type_hints(cls)``, once per class: it evaluates every annotation's text
    again on each call, 4 ms of a config load's 6 ms (a campaign loads every run's)."""
    return typing.get_type_hints(cls)


def describe(tp: Any) -> str:
    """What an annotation ``tp`` expects, in words, for a message (``a list of numbers``)."""
    origin = typing.get_origin(tp)
    if origin is tuple:
        inner = typing.get_args(tp)[0]
        return f"a list of {describe(inner)}" if typing.get_origin(inner) else "a list of numbers"
    return {float: "a number", int: "an integer", bool: "true or false", str: "a string"}.get(
        tp, str(tp)
    )


def number(key: str, value: Any) -> float:
    """``value`` as a finite float: a TOML integer or float, not a boolean."""
    if not isinstance(value, int | float) or isinstance(value, bool):
        raise ConfigError(f"{key} must be a number, got {value!r}")
    return finite(key, value)


def finite(key: str, value: int | float) -> float:
    """``value`` as a finite float, or a ConfigError (an int beyond a float's range too)."""
    try:
        out = float(value)
    except OverflowError:  # an int of more than 308 digits (TOML and Python allow them)
        digits = int(value.bit_length() * math.log10(2))
        raise ConfigError(
            f"{key} must be a finite number, got an integer too large for a float (about "
            f"10^{digits})"
        ) from None
    if not math.isfinite(out):
        raise ConfigError(f"{key} must be a finite number, got {value!r}")
    return out


# the scalar annotations a TOML value maps to, and what each accepts (a bool is not a number)
_SCALARS: dict[Any, Callable[[Any], bool]] = {
    bool: lambda v: isinstance(v, bool),
    int: lambda v: isinstance(v, int) and not isinstance(v, bool),
    float: lambda v: isinstance(v, int | float) and not isinstance(v, bool),
    str: lambda v: isinstance(v, str),
}


def coerce(key: str, value: Any, tp: Any) -> Any:
    """Check ``value`` against the annotated type ``tp``; return it in that type.

    A number where a list of numbers is expected is a one-entry list (a per-channel value
    given once for every channel); ``tuple[Any, ...]`` is a matrix given as a list of rows,
    or as one row.
    """
    origin = typing.get_origin(tp)
    if origin is tuple:
        inner = typing.get_args(tp)[0]
        if inner is Any:
            if not isinstance(value, list):
                raise ConfigError(f"{key} must be a list of numbers or of rows, got {value!r}")
            if all(isinstance(v, list) for v in value) and value:
                return tuple(
                    tuple(number(f"{key}[{i}][{j}]", x) for j, x in enumerate(row))
                    for i, row in enumerate(value)
                )
            return tuple(number(f"{key}[{i}]", v) for i, v in enumerate(value))
        if inner is float and isinstance(value, int | float) and not isinstance(value, bool):
            return (number(key, value),)
        if not isinstance(value, list):
            raise ConfigError(f"{key} must be {describe(tp)}, got {value!r}")
        return tuple(coerce(f"{key}[{i}]", v, inner) for i, v in enumerate(value))
    if origin in (typing.Union, types.UnionType) or tp not in _SCALARS:
        raise TypeError(f"unsupported annotation for {key}: {tp}")  # a section's own, not TOML
    if not _SCALARS[tp](value):
        raise ConfigError(f"{key} must be {describe(tp)}, got {value!r}")
    return finite(key, value) if tp is float else value


def per_channel(key: str, values: tuple[float, ...], size: int, what: str) -> np.ndarray:
    """The setting ``key``'s ``values`` as a (size,) float array: one value for every channel,
    or one per channel (``what``: 'input', 'position', 'joint', 'state'); a ConfigError
    naming ``key`` for another count."""
    if len(values) == 1:
        return np.full(size, float(values[0]))
    if len(values) != size:
        raise ConfigError(f"{key} must have {how_many(size, what)}, got {len(values)}")
    return np.array(values, dtype=float)
