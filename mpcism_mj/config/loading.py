"""Reading controller files: TOML in, ``Config`` out.

``load`` finds a file by shipped name or path (``read_toml``), applies the ``--set KEY=VALUE``
overrides to the raw tables (``apply_overrides``, so they are checked exactly like the file),
fills in the plant's default scenario (``with_scenario``) and validates every section
(``from_dict``). A key that moved says where it went (``MOVED``).
"""

from __future__ import annotations

import copy
import hashlib
import tomllib
from collections import OrderedDict
from pathlib import Path
from typing import Any

from mpcism_mj.config.fields import coerce, hints
from mpcism_mj.config.schema import Config, declared_sections, field_sections, section_owners
from mpcism_mj.config.sections import PlantConfig
from mpcism_mj.errors import ConfigError
from mpcism_mj.registry import SCENARIOS
from mpcism_mj.resources import controller_path

# Keys that moved: what the design assumes is declared in [assume] (the belief), apart from
# the sections that make the plant (the truth).
MOVED = {
    "inner_loop.payload_bound": "assume.payload_mass (the payload the design allows for) [kg]",
    "discrete_ism.matched_bound": "assume.matched_amplitude (the W the design assumes)",
    "discrete_ism.delta": "assume.matched_change (the design bound of w_m's change per ISM step)",
}


def build_section(section: str, cls: type, table: Any) -> Any:
    """The frozen dataclass ``cls`` from the TOML table ``table`` of ``[section]``: every key
    known and of its annotated type (``fields.coerce``), else a one-line ConfigError; a key
    that moved (``MOVED``) says where to."""
    if not isinstance(table, dict):
        raise ConfigError(f"[{section}] must be a table, got {table!r}")
    known = hints(cls)
    unknown = sorted(set(table) - set(known))
    for key in unknown:
        moved = MOVED.get(f"{section}.{key}")
        if moved:
            raise ConfigError(f"{section}.{key} is now {moved}")
    if unknown:
        raise ConfigError(
            f"unknown key '{section}.{unknown[0]}'. Valid keys in [{section}]: {sorted(known)}"
        )
    kwargs = {k: coerce(f"{section}.{k}", v, known[k]) for k, v in table.items()}
    return cls(**kwargs)


def from_dict(raw: dict[str, Any], name: str = "config", source: Path | None = None) -> Config:
    """Validate raw TOML tables into a ``Config``: the sections of ``Config`` and those the
    registered schemes declared (``schema.declared_sections``)."""
    fields = field_sections()
    sections = {**fields, **{s: d.cls for s, d in declared_sections().items()}}
    raw = with_scenario(raw)
    kwargs: dict[str, Any] = {}
    extra: list[tuple[str, Any]] = []
    for key, value in raw.items():
        if key == "scheme":
            kwargs["scheme"] = coerce("scheme", value, str)
        elif key in fields:
            kwargs[key] = build_section(key, sections[key], value)
        elif key in sections:
            extra.append((key, build_section(key, sections[key], value)))
        else:
            valid = ["scheme", *sorted(sections)]
            raise ConfigError(f"unknown key '{key}'. Valid top-level keys: {valid}")
    return Config(**kwargs, extra=tuple(extra), name=name, source=source)


def for_scheme(raw: dict[str, Any], scheme: str) -> dict[str, Any]:
    """The raw tables ``raw`` run under ``scheme``: the sections that another scheme declared
    as its own are dropped (so one file can be compared across schemes), ``scheme`` set."""
    owners = section_owners()
    out = {k: v for k, v in raw.items() if owners.get(k, scheme) == scheme}
    out["scheme"] = scheme
    return out


def with_scenario(raw: dict[str, Any]) -> dict[str, Any]:
    """``raw`` with the plant's default scenario filled in where the file is silent.

    The defaults of a shipped plant (``mpcism_mj.plant.scenarios``: the cart's are the
    paper's Sec. 7 values) are registered by its MJCF name; a file's own values win.
    """
    plant = raw.get("plant", {})
    model = plant.get("model", PlantConfig.model) if isinstance(plant, dict) else None
    if not isinstance(model, str) or model not in SCENARIOS:
        return raw
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    for dotted, value in SCENARIOS.get(model).items():
        section, key = dotted.split(".")
        table = out.setdefault(section, {})
        if isinstance(table, dict):
            table.setdefault(key, value)
    return out


def parse_override(text: str) -> tuple[list[str], Any]:
    """``KEY=VALUE`` -> (dotted key parts, TOML value). A bare word is taken as a string."""
    key, sep, value = text.partition("=")
    key = key.strip()
    if not sep or not key or any(not part for part in key.split(".")):
        raise ConfigError(f"--set expects KEY=VALUE with a dotted key, got '{text}'")
    try:
        parsed = tomllib.loads(f"v = {value.strip()}")["v"]
    except tomllib.TOMLDecodeError:
        if not value.strip().replace("_", "").replace("-", "").isalnum():
            raise ConfigError(f"--set {key}: '{value}' is not a TOML value") from None
        parsed = value.strip()
    return key.split("."), parsed


def check_overrides(overrides: Any) -> list[str]:
    """``overrides`` as a list of ``KEY=VALUE`` strings (None: none), or a ConfigError
    saying what it is instead (a lone string, a number in the list)."""
    if overrides is None:
        return []
    if isinstance(overrides, str | bytes):
        raise ConfigError(
            f"overrides must be a list of 'KEY=VALUE' strings, got the {type(overrides).__name__} "
            f"{overrides!r:.60}; put it in a list"
        )
    if not isinstance(overrides, list | tuple):
        raise ConfigError(
            f"overrides must be a list of 'KEY=VALUE' strings, got a {type(overrides).__name__}"
        )
    for j, text in enumerate(overrides):
        if not isinstance(text, str):
            raise ConfigError(
                f"overrides[{j}] must be a 'KEY=VALUE' string, got {text!r:.60} "
                f"({type(text).__name__})"
            )
    return list(overrides)


def apply_overrides(raw: dict[str, Any], overrides: list[str]) -> dict[str, Any]:
    """Return a copy of ``raw`` with each ``KEY=VALUE`` override set (sections created)."""
    out = {k: dict(v) if isinstance(v, dict) else v for k, v in raw.items()}
    for text in check_overrides(overrides):
        parts, value = parse_override(text)
        table = out
        for part in parts[:-1]:
            nxt = table.setdefault(part, {})
            if not isinstance(nxt, dict):
                raise ConfigError(f"--set {'.'.join(parts)}: '{part}' is not a table")
            table[part] = nxt = dict(nxt)
            table = nxt
        table[parts[-1]] = value
    return out


_PARSED: OrderedDict[tuple[str, bytes], dict[str, Any]] = OrderedDict()  # read_toml's


def read_toml(path: Path) -> dict[str, Any]:
    """Parse a TOML file; a syntax error becomes a one-line ``ConfigError`` naming the file.

    The tables of the last 32 files read are kept by path and content (a campaign loads its
    file once per run): a file read again with the same bytes is not parsed again, and each
    caller gets its own copy."""
    try:
        data = path.read_bytes()
        key = (str(path), hashlib.blake2b(data, digest_size=20).digest())
        if key in _PARSED:
            _PARSED.move_to_end(key)
            return copy.deepcopy(_PARSED[key])
        tables = tomllib.loads(data.decode("utf-8"))
        _PARSED[key] = copy.deepcopy(tables)
        if len(_PARSED) > 32:
            _PARSED.popitem(last=False)
        return tables
    except tomllib.TOMLDecodeError as exc:
        raise ConfigError(f"{path}: malformed TOML: {exc}") from None
    except UnicodeDecodeError as exc:
        raise ConfigError(
            f"{path}: not UTF-8 text (byte {exc.start}): a TOML file is UTF-8"
        ) from None
    except OSError as exc:
        raise ConfigError(f"{path}: cannot read: {exc.strerror}") from None


def load(
    name_or_path: str, overrides: list[str] | None = None, scheme: str | None = None
) -> Config:
    """Load a controller file by shipped name or path, apply overrides, validate.

    ``scheme`` runs the file under another scheme: the sections only the file's own scheme
    reads are dropped first (``for_scheme``), so one file can be compared across schemes.
    """
    path = controller_path(name_or_path)
    raw = read_toml(path)
    if scheme is not None:
        raw = for_scheme(raw, scheme)
    raw = apply_overrides(raw, overrides or [])
    return from_dict(raw, name=path.stem, source=path)
