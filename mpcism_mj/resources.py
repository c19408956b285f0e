"""Find the shipped MJCF models and controller files, by name or by path.

In an installed wheel they live in ``mpcism_mj/models`` and ``mpcism_mj/controllers``; in a
source checkout (editable install) they are the top-level ``models/`` and ``controllers/``.
"""

from pathlib import Path

from mpcism_mj.errors import ConfigError

_PACKAGE = Path(__file__).resolve().parent


def _shipped_dir(kind: str) -> Path:
    for candidate in (_PACKAGE / kind, _PACKAGE.parent / kind):
        if candidate.is_dir():
            return candidate
    raise ConfigError(f"the package's {kind}/ folder is missing (looked in {_PACKAGE})")


def shipped_names(kind: str, suffix: str) -> list[str]:
    """Names (without suffix) of the files shipped in ``kind`` ('models' or 'controllers')."""
    return sorted(p.stem for p in _shipped_dir(kind).glob(f"*{suffix}"))


def _resolve(name_or_path: str, kind: str, suffix: str, what: str) -> Path:
    path = Path(name_or_path).expanduser()
    if path.suffix == suffix or path.parent != Path("."):
        if not path.is_file():
            raise ConfigError(f"{what} file not found: {name_or_path}")
        return path.resolve()
    shipped = _shipped_dir(kind) / f"{name_or_path}{suffix}"
    if shipped.is_file():
        return shipped
    if path.is_file():
        return path.resolve()
    names = ", ".join(shipped_names(kind, suffix))
    raise ConfigError(f"no {what} named '{name_or_path}'. Available names: [{names}]")


def controller_path(name_or_path: str) -> Path:
    """A controller TOML: a shipped name (``cart_ism_mpc``) or a path to a ``.toml`` file."""
    return _resolve(name_or_path, "controllers", ".toml", "controller")


def model_path(name_or_path: str, relative_to: Path | None = None) -> Path:
    """An MJCF model: a shipped name (``cart_spring_damper``) or a path to an ``.xml`` file.

    A relative path is looked up beside the controller file first (``relative_to``).
    """
    if relative_to is not None and not Path(name_or_path).is_absolute():
        beside = relative_to / name_or_path
        if beside.is_file() and beside.suffix == ".xml":
            return beside.resolve()
    return _resolve(name_or_path, "models", ".xml", "MJCF model")
