"""The grammar of a campaign's arguments: ``--vary KEY=DIST``, ``--grid KEY=V1,V2,...`` and
their keys and values (usage: ``docs/campaigns.md``).

Keys: any dotted config key, with ``[i]`` element indices for list keys (``sim.x0[0]``,
``mpc.Q[1][1]``). Values: TOML literals, a bare word being a string as for ``--set``;
``toml_value`` writes a value back so that it parses to the same value (floats exactly).
"""

from __future__ import annotations

import math
import re
import tomllib
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpcism_mj.errors import ConfigError

_KEY = re.compile(r"^([A-Za-z_]\w*(?:\.[A-Za-z_]\w*)*)((?:\[\d+\])*)$")
_DIST = re.compile(r"^\s*(uniform|normal|choice)\s*\((.*)\)\s*$", re.DOTALL)
DIST_FORMS = "uniform(a,b), normal(mu,sigma) or choice(v1,v2,...)"


def split_top(text: str) -> list[str]:
    """Split at the commas outside brackets and quotes: ``1,[2,3],"a,b"`` -> 3 items."""
    items, depth, quote, start = [], 0, "", 0
    for j, ch in enumerate(text):
        if quote:
            quote = "" if ch == quote else quote
        elif ch in "\"'":
            quote = ch
        elif ch in "[{(":
            depth += 1
        elif ch in "]})":
            depth -= 1
        elif ch == "," and depth == 0:
            items.append(text[start:j].strip())
            start = j + 1
    items.append(text[start:].strip())
    return items


def parse_value(arg: str, text: str) -> Any:
    """A TOML value (a bare word is a string, as for ``--set``)."""
    try:
        return tomllib.loads(f"v = {text}")["v"]
    except tomllib.TOMLDecodeError:
        if text and text.replace("_", "").replace("-", "").isalnum():
            return text
        raise ConfigError(f"{arg}: '{text}' is not a TOML value") from None


def toml_value(value: Any) -> str:
    """``value`` as a TOML literal that parses back to the same value (floats exactly)."""
    if isinstance(value, bool):
        return "true" if value else "false"
    if isinstance(value, int | np.integer):
        return str(int(value))
    if isinstance(value, float | np.floating):
        return repr(float(value))
    if isinstance(value, str):
        return '"' + value.replace("\\", "\\\\").replace('"', '\\"') + '"'
    if isinstance(value, list | tuple):
        return "[" + ",".join(toml_value(v) for v in value) + "]"
    raise TypeError(f"no TOML literal for {value!r}")


@dataclass(frozen=True)
class Key:
    """A dotted config key with optional list-element indices: ``sim.x0[0]``."""

    text: str
    dotted: str
    indices: tuple[int, ...] = ()

    @classmethod
    def parse(cls, arg: str, text: str) -> Key:
        match = _KEY.match(text.strip())
        if not match:
            raise ConfigError(f"{arg}: '{text}' is not a dotted key such as sim.x0 or sim.x0[0]")
        indices = tuple(int(j) for j in re.findall(r"\[(\d+)\]", match.group(2)))
        return cls(text.strip(), match.group(1), indices)

    def overlaps(self, other: Key) -> bool:
        """Same key, or one is an element of the other."""
        if self.dotted != other.dotted:
            return False
        k = min(len(self.indices), len(other.indices))
        return self.indices[:k] == other.indices[:k]


@dataclass(frozen=True)
class Dist:
    """``--vary KEY=DIST``: uniform(a,b), normal(mu,sigma) or choice(v1,v2,...)."""

    arg: str
    key: Key
    kind: str
    params: tuple[float, ...] = ()  # (a, b) | (mu, sigma)
    options: tuple[Any, ...] = ()  # choice

    @classmethod
    def parse(cls, text: str) -> Dist:
        arg = f"--vary {text}"
        key_text, sep, dist = text.partition("=")
        if not sep:
            raise ConfigError(f"{arg}: expected KEY=DIST with DIST one of {DIST_FORMS}")
        key = Key.parse(arg, key_text)
        match = _DIST.match(dist)
        if not match:
            raise ConfigError(f"{arg}: '{dist.strip()}' is not {DIST_FORMS}")
        kind, inside = match.group(1), match.group(2)
        items = split_top(inside)
        if kind == "choice":
            if not inside.strip() or any(not item for item in items):
                raise ConfigError(f"{arg}: choice needs one or more values, choice(v1,v2,...)")
            return cls(arg, key, kind, options=tuple(parse_value(arg, v) for v in items))
        if len(items) != 2:
            names = "a,b" if kind == "uniform" else "mu,sigma"
            raise ConfigError(f"{arg}: {kind} takes two numbers, {kind}({names}), got {dist}")
        try:
            p = tuple(float(v) for v in items)
        except ValueError:
            raise ConfigError(f"{arg}: {kind} takes two numbers, got {dist.strip()}") from None
        if not all(math.isfinite(v) for v in p):
            raise ConfigError(f"{arg}: {kind} takes finite numbers, got {dist.strip()}")
        if kind == "uniform" and not p[0] < p[1]:
            raise ConfigError(f"{arg}: uniform(a,b) needs a < b, got a = {p[0]:g}, b = {p[1]:g}")
        if kind == "normal" and not p[1] > 0:
            raise ConfigError(f"{arg}: normal(mu,sigma) needs sigma > 0, got {p[1]:g}")
        return cls(arg, key, kind, params=p)

    def draw(self, rng: np.random.Generator) -> Any:
        """One value from ``rng`` (one generator call whatever the kind)."""
        if self.kind == "uniform":
            return float(rng.uniform(*self.params))
        if self.kind == "normal":
            return float(rng.normal(*self.params))
        return self.options[int(rng.integers(len(self.options)))]

    def samples(self) -> list[Any]:
        """Values that check the argument on its own: both ends, the mean, every option."""
        if self.kind == "uniform":
            return list(self.params)
        if self.kind == "normal":
            return [self.params[0]]
        return list(self.options)

    def from_unit(self, z: float) -> Any:
        """The value at z in [0, 1] of the search box: [a, b] for uniform, mu +- 3 sigma for
        normal, the options as k equal cells (categorical) for choice."""
        z = min(max(float(z), 0.0), 1.0)
        if self.kind == "uniform":
            a, b = self.params
            return float(a + z * (b - a))
        if self.kind == "normal":
            mu, sigma = self.params
            return float(mu - 3 * sigma + z * 6 * sigma)
        return self.options[min(int(z * len(self.options)), len(self.options) - 1)]


@dataclass(frozen=True)
class GridAxis:
    """``--grid KEY=V1,V2,...``: one axis of the full factorial."""

    arg: str
    key: Key
    values: tuple[Any, ...]

    @classmethod
    def parse(cls, text: str) -> GridAxis:
        arg = f"--grid {text}"
        key_text, sep, values = text.partition("=")
        if not sep or not values.strip():
            raise ConfigError(f"{arg}: expected KEY=V1,V2,...")
        items = split_top(values)
        if any(not item for item in items):
            raise ConfigError(f"{arg}: an empty value in '{values}'")
        parsed = tuple(parse_value(arg, v) for v in items)
        return cls(arg, Key.parse(arg, key_text), parsed)


__all__ = ["DIST_FORMS", "Dist", "GridAxis", "Key", "parse_value", "split_top", "toml_value"]
