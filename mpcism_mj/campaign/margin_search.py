"""The search of ``--margin KEY`` (``margin``): the key and its reference, the evaluated
points, and the bisection (``docs/campaigns.md``, "Margin to failure").

The key is a number of the controller file (``plant.payload_mass``, ``sensing.delay``) or a
per-channel list (``disturbance.frictionloss = [1.0, 0.5]``), whose channels are scaled
together: the searched value t is the list's largest entry, the list is t d with d the
reference list over its largest entry. The reference is the design's assumption, the
``[assume]`` counterpart of the key (``COUNTERPARTS``) when it is declared, else the file's
value.

Method (``search``), for a failure that is monotone in t: lo is the reference (or the
``--bracket LO,HI``'s); hi is tried at 2 lo, 4 lo, ... up to 2^``MAX_DOUBLINGS`` lo (from
lo = 0: the file's value, else 1, then doubled) until a point fails; then bisection of
[largest passing, smallest failing] until their difference is at most tol times the
failing value (an integer key: or at most 1). When lo itself fails, lo is halved (at most
``MAX_HALVINGS`` times) until a point passes: the margin is then below 1, the design fails
within its assumption. With ``--bracket`` the search stays inside it.
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any

from mpcism_mj.campaign.arguments import Key, toml_value
from mpcism_mj.errors import ConfigError

ON = ("violation", "alarm")
DEFAULT_TOL = 0.01  # relative: the failing and the largest passing value within 1 %
MAX_DOUBLINGS = 14  # hi tried at 2 lo, 4 lo, ..., 2^14 lo looking for a failure
MAX_HALVINGS = 10  # lo shrinks at most to 2^-10 times the reference looking for a pass
MAX_BISECTIONS = 60
UNIT_START = 1.0  # the first hi when lo = 0 and the file's value is 0 too (key's unit)
# the [assume] key that states the design's belief about a key of the truth
COUNTERPARTS = {
    "plant.payload_mass": "assume.payload_mass",
    "disturbance.matched_amplitude": "assume.matched_amplitude",
    "disturbance.unmatched_bound": "assume.unmatched_bound",
    "disturbance.frictionloss": "assume.frictionloss",
    "disturbance.damping": "assume.damping",
}


def _lookup(resolved: dict[str, Any], dotted: str, arg: str) -> Any:
    table: Any = resolved
    for part in dotted.split("."):
        if not isinstance(table, dict) or part not in table:
            valid = sorted(table) if isinstance(table, dict) else []
            raise ConfigError(f"{arg}: unknown key '{dotted}'. Valid keys here: {valid}")
        table = table[part]
    return table


def _numbers(value: Any) -> bool:
    return all(isinstance(v, int | float) and not isinstance(v, bool) for v in value)


@dataclass(frozen=True)
class MarginKey:
    """The searched key: ``text`` (dotted), ``direction`` d (the reference list over its
    largest entry; (1.0,) for a number), ``integer`` (an int key: whole values only),
    ``reference`` (t of the reference: the assumption's, else the file's value; its largest
    entry), ``reference_source`` (where the reference comes from) and ``file_value`` (the
    resolved configuration's value)."""

    text: str
    direction: tuple[float, ...]
    integer: bool
    reference: float
    reference_source: str
    file_value: Any

    @classmethod
    def resolve(
        cls, resolved: dict[str, Any], text: str, arg: str, *, bracket: bool = False
    ) -> MarginKey:
        """The key ``text`` of the resolved configuration ``resolved`` (``Config.to_dict``);
        a one-line ``ConfigError`` naming ``arg`` for an unknown or a non-scalar key, or a
        negative reference without a ``--bracket`` (``bracket``)."""
        key = Key.parse(arg, text)
        if key.indices:
            raise ConfigError(
                f"{arg}: {text}: give the whole key {key.dotted}; a list's channels are "
                f"scaled together"
            )
        if key.dotted == "sim.seed":
            raise ConfigError(f"{arg}: sim.seed is set per run from --seed (the seed rule)")
        value = _lookup(resolved, key.dotted, arg)
        values = value if isinstance(value, list) else [value]
        if not values or not _numbers(values):
            raise ConfigError(
                f"{arg}: {key.dotted} is not a number or a list of numbers (its value is "
                f"{value!r}); a margin is searched over a scalar key"
            )
        integer = not isinstance(value, list) and isinstance(value, int)
        source = f"the file's {key.dotted}"
        reference = [float(v) for v in values]
        counterpart = COUNTERPARTS.get(key.dotted)
        if counterpart is not None:
            assumed = _lookup(resolved, counterpart, arg)
            assumed = assumed if isinstance(assumed, list) else [assumed]
            if assumed and all(v >= 0 for v in assumed):
                source, reference = counterpart, [float(v) for v in assumed]
            else:
                source += f" ({counterpart} is not declared)"
        channels = max(len(values), len(reference))
        if {len(values), len(reference)} - {1, channels}:
            raise ConfigError(
                f"{arg}: {key.dotted} has {len(values)} channels, {source} {len(reference)}"
            )
        reference = reference * channels if len(reference) == 1 else reference
        top = max(reference)
        if min(reference) < 0 and not bracket:
            raise ConfigError(
                f"{arg}: {key.dotted}: the reference {_show(reference)} ({source}) is "
                f"negative; give --bracket LO,HI"
            )
        if top > 0 and min(reference) >= 0:
            direction = tuple(r / top for r in reference)
        else:
            direction = (1.0,) * channels
        return cls(key.dotted, direction, integer, max(top, 0.0), source, value)

    def setting(self, t: float) -> Any:
        """The key's value at t: a number, or the list t d."""
        if self.integer:
            return round(t)
        if len(self.direction) == 1:
            return float(t)
        return [float(t * d) for d in self.direction]

    def override(self, t: float) -> str:
        """The ``--set`` text of the key at t."""
        return f"{self.text}={toml_value(self.setting(t))}"

    def first_hi(self, lo: float) -> float:
        """The first upper end tried: 2 lo, or from lo = 0 the file's value (else 1)."""
        if lo > 0:
            return 2 * lo
        values = self.file_value if isinstance(self.file_value, list) else [self.file_value]
        top = max(float(v) for v in values)
        return top if top > 0 else UNIT_START


def _show(values: list[float]) -> str:
    return f"{values[0]:g}" if len(values) == 1 else "[" + ", ".join(f"{v:g}" for v in values) + "]"


def parse_bracket(text: str | None) -> tuple[float, float] | None:
    """``--bracket LO,HI`` -> (lo, hi) with 0 <= lo < hi, finite."""
    if text is None:
        return None
    parts = text.split(",")
    try:
        lo, hi = (float(p) for p in parts)
    except ValueError:
        raise ConfigError(f"--bracket {text}: expected two numbers LO,HI") from None
    if not (math.isfinite(lo) and math.isfinite(hi) and 0 <= lo < hi):
        raise ConfigError(f"--bracket {text}: expected finite 0 <= LO < HI, got {lo:g}, {hi:g}")
    return lo, hi


def parse_over(text: str | None) -> tuple[str, list[float]] | None:
    """``--over KEY2=a:b:n`` -> (KEY2, n values from a to b)."""
    if text is None:
        return None
    key, sep, grid = text.partition("=")
    parts = grid.split(":")
    try:
        a, b, n = float(parts[0]), float(parts[1]), int(parts[2])
        if len(parts) != 3:
            raise ValueError
    except (ValueError, IndexError):
        raise ConfigError(f"--over {text}: expected KEY2=a:b:n (n values from a to b)") from None
    if not sep or not key.strip():
        raise ConfigError(f"--over {text}: expected KEY2=a:b:n (n values from a to b)")
    if n < 2 or not (math.isfinite(a) and math.isfinite(b)) or a == b:
        raise ConfigError(f"--over {text}: expected finite a != b and n >= 2")
    return key.strip(), [a + (b - a) * j / (n - 1) for j in range(n)]


@dataclass(frozen=True)
class Point:
    """One evaluated value t of the key: its runs and how many failed, and why.

    ``failing_command``: the command of the first failing run (None when all passed)."""

    value: float
    setting: Any
    runs: int
    failed_runs: int
    violated: int
    alarmed: int
    diverged: int
    errors: int
    failing_command: str | None = None
    passing_command: str | None = None

    @property
    def failed(self) -> bool:
        return self.failed_runs > 0

    def to_dict(self) -> dict[str, Any]:
        names = ("value", "setting", "runs", "failed_runs", "violated", "alarmed", "diverged")
        out = {name: getattr(self, name) for name in names}
        out |= {"errors": self.errors, "failed": self.failed}
        out |= {"failing_command": self.failing_command, "passing_command": self.passing_command}
        return out


@dataclass(frozen=True)
class Search:
    """What the bisection found: every point in the order evaluated, the failing value and
    the largest passing one (None when there is none), and why it stopped: 'converged',
    'no failure' (none up to the cap or the bracket's top), 'fails at the bottom' (no
    passing value down to the cap or the bracket's bottom)."""

    points: tuple[Point, ...]
    failing: float | None
    passing: float | None
    outcome: str
    lower_fails: bool


def search(
    evaluate: Callable[[float], Point],
    *,
    lo: float,
    hi: float | None,
    tol: float,
    integer: bool,
    bracket: bool,
    first_hi: float = UNIT_START,
) -> Search:
    """Bisection on a monotone failure: ``evaluate(t)`` runs the plan at t.

    ``lo``, ``hi``: the bracket (``hi`` None: ``first_hi`` grown x2 until a failure, at most
    ``MAX_DOUBLINGS`` times); ``bracket``: the ends are the user's, the search stays in
    [lo, hi]; ``integer``: whole values only."""
    points: list[Point] = []

    def at(t: float) -> bool:
        point = evaluate(float(round(t)) if integer else t)
        points.append(point)
        return point.failed

    lower_fails = at(lo)
    passing: float | None = None
    failing: float | None = None
    if lower_fails:
        failing = lo
        if not bracket and lo > 0:
            t = lo
            for _ in range(MAX_HALVINGS):
                t = math.floor(t / 2) if integer else t / 2
                if not at(t):
                    passing = t
                    break
                failing = t
                if t == 0:
                    break
        if passing is None:
            return Search(tuple(points), failing, None, "fails at the bottom", True)
    else:
        passing = lo
        if hi is not None:
            if at(hi):
                failing = hi
            else:
                passing = hi
        else:
            t = max(1, round(first_hi)) if integer else first_hi
            for _ in range(MAX_DOUBLINGS):
                if at(t):
                    failing = t
                    break
                passing = t
                t = 2 * t
        if failing is None:
            return Search(tuple(points), None, passing, "no failure", False)
    for _ in range(MAX_BISECTIONS):
        if _close(passing, failing, tol, integer):
            break
        mid = (passing + failing) / 2
        if integer:
            mid = math.floor(mid)
        if at(mid):
            failing = mid
        else:
            passing = mid
    return Search(tuple(points), failing, passing, "converged", lower_fails)


def _close(passing: float, failing: float, tol: float, integer: bool) -> bool:
    return failing - passing <= max(1.0 if integer else 0.0, tol * abs(failing))


@dataclass(frozen=True)
class Margin:
    """The margin to failure of ``key`` over a plan (``find_margin``).

    ``failing``: the smallest failing value found (None: none up to the bracket's top);
    ``passing``: the largest passing value (None: every value tried failed); ``margin``:
    failing / ``reference`` (None without a failure or with a reference of 0);
    ``reference_source``: the ``[assume]`` key the reference is, or the file's key;
    ``lower_fails``: the lower end (the reference by default) already failed: with the
    reference as lower end the margin is below 1, the design fails within its assumption;
    ``runs_per_point``: the plan's runs, all evaluated at every point; ``outcome``:
    'converged', 'no failure' or 'fails at the bottom' (``margin_search.Search``)."""

    config: str
    key: str
    on: str
    unit: str
    reference: float
    reference_source: str
    bracket: tuple[float, float | None]
    tol: float
    runs_per_point: int
    points: tuple[Point, ...]
    failing: float | None
    passing: float | None
    outcome: str
    lower_fails: bool
    over: dict[str, Any] = field(default_factory=dict)  # {KEY2: value} under --over

    @property
    def margin(self) -> float | None:
        if self.failing is None or self.reference <= 0:
            return None
        return self.failing / self.reference

    @property
    def passing_margin(self) -> float | None:
        if self.passing is None or self.reference <= 0:
            return None
        return self.passing / self.reference

    def to_dict(self) -> dict[str, Any]:
        """margin.json's result."""
        names = ("config", "key", "on", "unit", "reference", "reference_source", "tol")
        out: dict[str, Any] = {name: getattr(self, name) for name in names}
        out |= {"bracket": list(self.bracket), "runs_per_point": self.runs_per_point}
        out |= {"failing": self.failing, "passing": self.passing, "margin": self.margin}
        out |= {"passing_margin": self.passing_margin, "outcome": self.outcome}
        out |= {"lower_fails": self.lower_fails, "over": self.over}
        out["points"] = [p.to_dict() for p in self.points]
        return out


@dataclass(frozen=True)
class Boundary:
    """``--over KEY2=a:b:n``: the margin of ``Margin.key`` at each value of ``key`` (KEY2),
    ``reference`` its assumption or file value (``reference_source``)."""

    key: str
    unit: str
    reference: float
    reference_source: str
    values: tuple[float, ...]
    margins: tuple[Margin, ...]

    def to_dict(self) -> dict[str, Any]:
        names = ("key", "unit", "reference", "reference_source", "values")
        out: dict[str, Any] = {name: getattr(self, name) for name in names}
        out["margins"] = [m.to_dict() for m in self.margins]
        return out


__all__ = [
    "COUNTERPARTS",
    "DEFAULT_TOL",
    "MAX_DOUBLINGS",
    "ON",
    "Boundary",
    "Margin",
    "MarginKey",
    "Point",
    "Search",
    "parse_bracket",
    "parse_over",
    "search",
]
