"""Load an MJCF file into MuJoCo, turning every failure into a one-line ``ConfigError``."""

from pathlib import Path

import mujoco

from mpcism_mj.errors import ConfigError


def load_mujoco(path: Path) -> mujoco.MjModel:
    """Compile the MJCF at ``path``; a missing or broken file names the file and the reason."""
    if not path.is_file():
        raise ConfigError(f"MJCF model file not found: {path}")
    try:
        return mujoco.MjModel.from_xml_path(str(path))
    except ValueError as exc:
        reason = " ".join(str(exc).split())
        raise ConfigError(f"{path}: broken MJCF: {reason}") from None
