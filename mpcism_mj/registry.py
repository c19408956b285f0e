"""Registries: one place each for schemes, disturbance kinds and plants' default scenarios.

A registry maps a name (the value a controller file gives) to what implements it. Entries
register themselves where they are defined (``@SCHEMES.add("name")``); a user's own register
the same way from a script, before the file is loaded.

This module is a plain container: it imports nothing of the package but its errors. The
shipped entries, and those of other installed packages, are found on the first lookup
through the entry-point group ``mpcism_mj.plugins`` (``PLUGINS``): each entry point names a
module that registers its entries when imported. The package's own is ``mpcism_mj.shipped``;
a source checkout whose installed metadata predates the entry point imports it by name.
"""

from __future__ import annotations

import importlib
from collections.abc import Callable, Iterator
from typing import Any, Generic, TypeVar

from mpcism_mj.errors import ConfigError

T = TypeVar("T")

PLUGINS = "mpcism_mj.plugins"  # the entry-point group of the modules that register entries
SHIPPED = "mpcism_mj.shipped"  # the package's own: its disturbances, scenarios and schemes


class Registry(Generic[T]):
    """Name -> entry, with one-line errors that list the valid names.

    ``what`` names the kind of entry in messages (``"scheme"``); ``key`` is the controller
    file's key that names an entry (``"disturbance.kind"``).
    """

    def __init__(self, what: str, key: str) -> None:
        self.what = what
        self.key = key
        self._entries: dict[str, T] = {}
        self._traits: dict[str, dict[str, Any]] = {}

    def add(self, name: str, **traits: Any) -> Callable[[T], T]:
        """Decorator: register ``entry`` under ``name`` (a name is registered once).

        ``traits``: what the entry declares about itself for whoever builds it: a scheme's
        ``drives_torques = True`` (it commands the plant's torques itself, no inner loop) and
        ``sections = {"name": FrozenDataclass, ...}`` (the settings sections only it reads,
        ``mpcism_mj.config.schema``).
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

    def declared(self, trait: str) -> dict[str, Any]:
        """Name -> the value of ``trait``, for the entries that declared it, in the order
        they registered (a later registration's conflict is then the later one's)."""
        load_plugins()
        return {
            name: self._traits[name][trait]
            for name in self._entries
            if trait in self._traits.get(name, {})
        }

    def get(self, name: str) -> T:
        """The entry ``name``; a ConfigError listing the registered names if there is none."""
        load_plugins()
        if name not in self._entries:
            raise ConfigError(f"{self.key} must be one of {self.names()}, got '{name}'")
        return self._entries[name]

    def names(self) -> list[str]:
        """The registered names, sorted."""
        load_plugins()
        return sorted(self._entries)

    def __contains__(self, name: object) -> bool:
        load_plugins()
        return name in self._entries

    def __iter__(self) -> Iterator[str]:
        return iter(self.names())


# scheme name -> builder(config, parts) -> controller (``mpcism_mj.schemes``)
SCHEMES: Registry[Callable[..., Any]] = Registry("scheme", "scheme")
# disturbance kind -> class of ``mpcism_mj.plant.disturbances.Disturbance``
DISTURBANCES: Registry[type] = Registry("disturbance kind", "disturbance.kind")
# MJCF model name -> default scenario values (dotted keys) for controller files of that plant
SCENARIOS: Registry[dict[str, Any]] = Registry("plant scenario", "plant.model")

_state = "idle"  # "loading" while the plugins import (their lookups then see what is there)


def load_plugins() -> None:
    """Import the modules of the ``PLUGINS`` entry points, the package's own first (once).

    A Ctrl-C or an error while they import leaves the registries to load again at the next
    lookup; a third-party module that fails is named in the error.
    """
    global _state
    if _state != "idle":
        return
    _state = "loading"
    try:
        from importlib import metadata  # here: importing the registry stays light

        found = sorted(metadata.entry_points(group=PLUGINS), key=lambda ep: ep.name)
        importlib.import_module(SHIPPED)  # by name too: a checkout's metadata may predate it
        for ep in found:
            if ep.value == SHIPPED:
                continue
            try:
                ep.load()
            except Exception as exc:
                raise ImportError(
                    f"the {PLUGINS} entry point '{ep.name}' ({ep.value}) failed to load: {exc}"
                ) from exc
    except BaseException:
        _state = "idle"
        raise
    _state = "done"
