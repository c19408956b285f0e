"""Registries: one place each for schemes, disturbance kinds and plants' default scenarios.

A registry maps a name (the value a controller file gives) to what implements it. The
shipped implementations register themselves where they are defined (``@SCHEMES.add``);
a user's own registers the same way from outside the package, before ``build``.
"""

from __future__ import annotations

from collections.abc import Callable, Iterator
from typing import Any, Generic, TypeVar

from mpcism_mj.errors import ConfigError

T = TypeVar("T")


class Registry(Generic[T]):
    """Name -> entry, with one-line errors that list the valid names."""

    def __init__(self, what: str, key: str) -> None:
        self.what = what  # "scheme"
        self.key = key  # the config key that names an entry, for error messages
        self._entries: dict[str, T] = {}
        self._traits: dict[str, dict[str, Any]] = {}

    def add(self, name: str, **traits: Any) -> Callable[[T], T]:
        """Decorator: register ``entry`` under ``name`` (a name is registered once).

        ``traits``: what the entry declares about itself for whoever builds it (a scheme's
        ``drives_torques = True``: it commands the plant's torques itself, no inner loop).
        """

        def register(entry: T) -> T:
            if name in self._entries and self._entries[name] is not entry:
                raise ValueError(f"{self.what} '{name}' is already registered")
            self._entries[name] = entry
            self._traits[name] = dict(traits)
            return entry

        return register

    def traits(self, name: str) -> dict[str, Any]:
        """What the entry ``name`` declared when it registered ({} for none)."""
        self.get(name)
        return dict(self._traits.get(name, {}))

    def get(self, name: str) -> T:
        _load_shipped()
        if name not in self._entries:
            raise ConfigError(f"{self.key} must be one of {self.names()}, got '{name}'")
        return self._entries[name]

    def names(self) -> list[str]:
        _load_shipped()
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        _load_shipped()
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())


# scheme name -> builder(config, parts) -> controller (``mpcism_mj.schemes``)
SCHEMES: Registry[Callable[..., Any]] = Registry("scheme", "scheme")
# disturbance kind -> class of ``mpcism_mj.plant.disturbances.Disturbance``
DISTURBANCES: Registry[type] = Registry("disturbance kind", "disturbance.kind")
# MJCF model name -> default scenario values (dotted keys) for controller files of that plant
SCENARIOS: Registry[dict[str, Any]] = Registry("plant scenario", "plant.model")

_loaded = False


def _load_shipped() -> None:
    """Import the modules whose entries are registered where they are defined (once)."""
    global _loaded
    if _loaded:
        return
    _loaded = True
    import mpcism_mj.plant.disturbances
    import mpcism_mj.plant.scenarios
    import mpcism_mj.schemes  # noqa: F401
