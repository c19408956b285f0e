"""Controller files: TOML in, validated frozen dataclasses out.

A controller file describes one controller stack and one scenario. Every key is checked
where it enters: unknown keys, wrong types and out-of-range values raise ``ConfigError``
with the dotted key in the message. ``--set KEY=VALUE`` overrides are applied to the raw
tables before validation, so they are checked exactly like the file.

The package, by job: ``fields`` (typed-field parsing and the one-line checks), ``sections``
(the plant and the run), ``design`` (what the design reads), ``scheme_sections`` (the
sections one scheme reads, declared by the scheme where it registers), ``schema``
(``Config``: the whole file, and which scheme reads which section) and ``loading`` (TOML,
overrides, the plant's default scenario, moved keys).
"""

from typing import Any

from mpcism_mj.config.design import (
    DESIGNS,
    INNER_LOOP_KINDS,
    ISM_VARIANTS,
    MATCHED_KINDS,
    OUTER_LAWS,
    QP_SOLVERS,
    TERMINAL_SETS,
    TIGHTENINGS,
    AssumeConfig,
    InnerLoopConfig,
    ISMConfig,
    MPCConfig,
)
from mpcism_mj.config.loading import (
    MOVED,
    apply_overrides,
    build_section,
    check_overrides,
    for_scheme,
    from_dict,
    load,
    parse_override,
    read_toml,
    with_scenario,
)
from mpcism_mj.config.schema import (
    Config,
    Declared,
    declared_sections,
    section_owners,
    sections_of,
)
from mpcism_mj.config.scheme_sections import (
    ALLOCATION_RULES,
    DELAY_KINDS,
    NMPC_SOLVERS,
    NOMINAL_INPUTS,
    AllocationConfig,
    DiscreteISMConfig,
    NetworkConfig,
    NMPCConfig,
    TriggerConfig,
    TubeConfig,
)
from mpcism_mj.config.sections import (
    ACTUATIONS,
    MAX_FPS,
    NOISE_KINDS,
    REFERENCE_KINDS,
    VELOCITY_ESTIMATES,
    VIDEO_KINDS,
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


def __getattr__(name: str) -> Any:
    # ``SCHEME_SECTIONS`` (section -> scheme) was a constant; the registry holds it now
    if name == "SCHEME_SECTIONS":
        return section_owners()
    raise AttributeError(f"module {__name__!r} has no attribute {name!r}")


__all__ = [
    "ACTUATIONS",
    "ALLOCATION_RULES",
    "DELAY_KINDS",
    "DESIGNS",
    "INNER_LOOP_KINDS",
    "ISM_VARIANTS",
    "MATCHED_KINDS",
    "MAX_FPS",
    "MOVED",
    "NMPC_SOLVERS",
    "NOISE_KINDS",
    "NOMINAL_INPUTS",
    "OUTER_LAWS",
    "QP_SOLVERS",
    "REFERENCE_KINDS",
    "SCHEME_SECTIONS",
    "TERMINAL_SETS",
    "TIGHTENINGS",
    "VELOCITY_ESTIMATES",
    "VIDEO_KINDS",
    "ActuationConfig",
    "AllocationConfig",
    "AssumeConfig",
    "Config",
    "ConstraintsConfig",
    "Declared",
    "DiscreteISMConfig",
    "DisturbanceConfig",
    "ISMConfig",
    "InnerLoopConfig",
    "MPCConfig",
    "NMPCConfig",
    "NetworkConfig",
    "PlantConfig",
    "RatesConfig",
    "ReferenceConfig",
    "SensingConfig",
    "SimConfig",
    "TriggerConfig",
    "TubeConfig",
    "VideoConfig",
    "apply_overrides",
    "build_section",
    "check_overrides",
    "declared_sections",
    "for_scheme",
    "from_dict",
    "load",
    "parse_override",
    "read_toml",
    "section_owners",
    "sections_of",
    "with_scenario",
]
