"""A whole controller file: ``Config``, its sections, and which scheme reads which.

Every scheme reads the common sections (``mpcism_mj.config.sections`` and ``.design``). A
scheme's own sections are declared where it registers, and only there::

    @SCHEMES.add("multirate", sections={"discrete_ism": DiscreteISMConfig, ...})

``declared_sections`` reads them from the registry; the check below ("applies to scheme
'multirate' only"), ``load(..., scheme=...)`` and ``compare`` use it. The shipped schemes'
sections are also typed fields of ``Config``, so every resolved configuration lists them (a
run folder's ``config.toml`` and its hash, whatever the scheme). A section that a user's
scheme brings is held in ``Config.extra`` and read as ``config.<section>`` all the same.
"""

from __future__ import annotations

import dataclasses
import functools
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, NamedTuple

from mpcism_mj.config.design import AssumeConfig, InnerLoopConfig, ISMConfig, MPCConfig
from mpcism_mj.config.fields import hints
from mpcism_mj.config.scheme_sections import (
    AllocationConfig,
    DiscreteISMConfig,
    NetworkConfig,
    NMPCConfig,
    TriggerConfig,
    TubeConfig,
)
from mpcism_mj.config.sections import (
    ActuationConfig,
    ConstraintsConfig,
    DisturbanceConfig,
    PlantConfig,
    RatesConfig,
    ReferenceConfig,
    SensingConfig,
    SimConfig,
    VideoConfig,
)
from mpcism_mj.errors import ConfigError
from mpcism_mj.registry import SCHEMES


@dataclass(frozen=True)
class Config:
    """A whole controller file, validated. ``name`` is the file's stem, ``source`` its path.

    ``extra``: (section, frozen dataclass) pairs of the sections that the file's scheme
    declared when it registered and that are not fields here (a user's scheme's own,
    ``docs/api.md``), each also read as ``config.<section>``; filled with their defaults.
    """

    scheme: str = "ism_mpc"
    plant: PlantConfig = field(default_factory=PlantConfig)
    sim: SimConfig = field(default_factory=SimConfig)
    rates: RatesConfig = field(default_factory=RatesConfig)
    constraints: ConstraintsConfig = field(default_factory=ConstraintsConfig)
    mpc: MPCConfig = field(default_factory=MPCConfig)
    ism: ISMConfig = field(default_factory=ISMConfig)
    disturbance: DisturbanceConfig = field(default_factory=DisturbanceConfig)
    assume: AssumeConfig = field(default_factory=AssumeConfig)
    reference: ReferenceConfig = field(default_factory=ReferenceConfig)
    discrete_ism: DiscreteISMConfig = field(default_factory=DiscreteISMConfig)
    allocation: AllocationConfig = field(default_factory=AllocationConfig)
    trigger: TriggerConfig = field(default_factory=TriggerConfig)
    network: NetworkConfig = field(default_factory=NetworkConfig)
    tube: TubeConfig = field(default_factory=TubeConfig)
    inner_loop: InnerLoopConfig = field(default_factory=InnerLoopConfig)  # manipulator
    video: VideoConfig = field(default_factory=VideoConfig)  # manipulator
    nmpc: NMPCConfig = field(default_factory=NMPCConfig)  # nonlinear MPC (issue 17)
    sensing: SensingConfig = field(default_factory=SensingConfig)  # issue 15
    actuation: ActuationConfig = field(default_factory=ActuationConfig)  # issue 15
    extra: tuple[tuple[str, Any], ...] = ()
    name: str = field(default="config", compare=False)
    source: Path | None = field(default=None, compare=False)

    def __post_init__(self) -> None:
        if self.scheme not in SCHEMES:
            raise ConfigError(f"scheme must be one of {SCHEMES.names()}, got '{self.scheme}'")
        declared = declared_sections()
        given = dict(self.extra)
        for section, value in given.items():
            if section not in declared or section in field_sections():
                raise ConfigError(f"unknown section '[{section}]' in Config.extra")
            if not isinstance(value, declared[section].cls):
                raise ConfigError(
                    f"[{section}] must be a {declared[section].cls.__name__}, got a "
                    f"{type(value).__name__}"
                )
        for section, (scheme, cls) in declared.items():  # settings that would be ignored
            if self.scheme == scheme:
                continue
            table, default = self.section(section), cls()
            for f in dataclasses.fields(default):
                if getattr(table, f.name) != getattr(default, f.name):
                    raise ConfigError(
                        f"{section}.{f.name} applies to scheme '{scheme}' only, not '{self.scheme}'"
                    )
        own = tuple(
            (section, given[section] if section in given else cls())
            for section, (scheme, cls) in declared.items()
            if scheme == self.scheme and section not in field_sections()
        )
        object.__setattr__(self, "extra", own)  # canonical: equal files, equal configs

    def section(self, name: str) -> Any:
        """The section ``name``: a field, or one a registered scheme declared (its defaults
        when the file does not give it); an AttributeError naming the sections otherwise."""
        if name in field_sections():
            return getattr(self, name)
        for section, value in self.extra:
            if section == name:
                return value
        declared = declared_sections()
        if name not in declared:
            raise AttributeError(
                f"Config has no section '{name}'. Sections: "
                f"{sorted({*field_sections(), *declared})}"
            )
        return declared[name].cls()

    def __getattr__(self, name: str) -> Any:
        # only names that are not attributes: the sections a registered scheme brings
        if name.startswith("_") or name == "extra":  # never while unpickling or copying
            raise AttributeError(name)
        return self.section(name)

    def to_dict(self) -> dict[str, Any]:
        """The resolved configuration as plain TOML-able tables (tuples become lists): a new
        dict each call, made from the tables kept at the first (the Config is frozen; a run
        asks for them three times: its hash, its provenance, its metrics)."""
        tables = self.__dict__.get("_tables")
        if tables is None:
            tables = {"scheme": self.scheme}
            for f in dataclasses.fields(self):
                value = getattr(self, f.name)
                if dataclasses.is_dataclass(value):
                    tables[f.name] = _plain(dataclasses.asdict(value))
            for section, value in self.extra:
                tables[section] = _plain(dataclasses.asdict(value))
            object.__setattr__(self, "_tables", tables)
        return _plain(tables)


class Declared(NamedTuple):
    """A section a scheme declared when it registered: the scheme and the section's class."""

    scheme: str
    cls: type


@functools.cache
def field_sections() -> dict[str, type]:
    """Section name -> frozen dataclass, for the sections that are fields of ``Config``."""
    return {name: tp for name, tp in hints(Config).items() if dataclasses.is_dataclass(tp)}


_RESERVED = ("scheme", "extra", "name", "source")
_OWN_MODULE = DiscreteISMConfig.__module__  # where the shipped schemes' own sections live


def declared_sections() -> dict[str, Declared]:
    """Section -> (scheme, class) for every section a registered scheme declared
    (``@SCHEMES.add(name, sections={section: frozen dataclass})``), the fields of ``Config``
    first in their order. A section is read by one scheme only; every field of its class has
    a default (a file that does not give the section runs with them). A registration that
    breaks these raises ValueError here, at the first configuration loaded after it."""
    declared = SCHEMES.declared("sections")
    for scheme, sections in declared.items():
        if not isinstance(sections, dict):
            raise ValueError(f"scheme '{scheme}': sections must be a dict, got {sections!r:.60}")
    return dict(_checked(tuple((s, tuple(sections.items())) for s, sections in declared.items())))


@functools.lru_cache(maxsize=16)  # a campaign loads every run's configuration
def _checked(declared: tuple[tuple[str, tuple[tuple[str, Any], ...]], ...]) -> dict[str, Declared]:
    found: dict[str, Declared] = {}
    for scheme, sections in declared:
        for section, cls in sections:
            if section in found:
                raise ValueError(
                    f"scheme '{scheme}' declares section [{section}], which scheme "
                    f"'{found[section].scheme}' declared already: a section is one scheme's"
                )
            _check_declared(scheme, section, cls)
            found[section] = Declared(scheme, cls)
    fields = field_sections()
    return {
        **{name: found[name] for name in fields if name in found},
        **{name: found[name] for name in found if name not in fields},
    }


def _check_declared(scheme: str, section: str, cls: Any) -> None:
    where = f"scheme '{scheme}' declares section [{section}]"
    fields = field_sections()
    if section in _RESERVED or not section.isidentifier():
        raise ValueError(f"{where}: not a section name")
    if section in fields and fields[section].__module__ != _OWN_MODULE:
        raise ValueError(f"{where}, a section every scheme reads")
    if section in fields and fields[section] is not cls:
        raise ValueError(f"{where} as {cls!r}, but [{section}] is {fields[section].__name__}")
    if not (isinstance(cls, type) and dataclasses.is_dataclass(cls)):
        raise ValueError(f"{where} as {cls!r}: a section is a frozen dataclass")
    if not cls.__dataclass_params__.frozen:  # type: ignore[attr-defined]
        raise ValueError(f"{where} as {cls.__name__}: a section is a frozen dataclass")
    missing = [
        f.name
        for f in dataclasses.fields(cls)
        if f.default is dataclasses.MISSING and f.default_factory is dataclasses.MISSING
    ]
    if missing:
        raise ValueError(f"{where} as {cls.__name__}: its fields {missing} have no default")


def section_owners() -> dict[str, str]:
    """Section -> the scheme that reads it (the sections only one scheme reads)."""
    return {section: d.scheme for section, d in declared_sections().items()}


def sections_of(scheme: str) -> tuple[str, ...]:
    """The sections ``scheme`` declared as its own, in order (() for none)."""
    return tuple(section for section, d in declared_sections().items() if d.scheme == scheme)


def _plain(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: _plain(v) for k, v in value.items()}
    if isinstance(value, tuple | list):
        return [_plain(v) for v in value]
    return value
