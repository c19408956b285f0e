"""MuJoCo, imported so that an unusable ``MUJOCO_GL`` cannot break the package.

``import mujoco`` also imports its OpenGL layer, which picks the backend named by
``MUJOCO_GL`` and raises at import on a value it does not know (``MUJOCO_GL=foo``:
``RuntimeError: invalid value for environment variable MUJOCO_GL``). Nothing in this process
renders (the video is made in a child process, ``mpcism_mj.running.video``), so when the
import fails with ``MUJOCO_GL`` set and succeeds with the GL layer disabled, MuJoCo is used
without it, the variable is put back as the user set it, and ``GL_ERROR`` keeps the reason:
the video says it in one line and is skipped, every other command works. The package's
modules take ``mujoco`` (and its ``rollout`` module) from here (``from mpcism_mj._mujoco import
mujoco``).
"""

from __future__ import annotations

import os

GL_ERROR: str | None = None  # why MUJOCO_GL is unusable (None: it is usable or unset)

try:
    import mujoco
except Exception as exc:  # whatever MuJoCo's GL layer raises for a backend it cannot load
    _value = os.environ.get("MUJOCO_GL", "")
    if not _value.strip() or _value.strip().lower() == "disable":
        raise  # not the GL backend's doing: a broken install
    os.environ["MUJOCO_GL"] = "disable"
    try:
        import mujoco
    except Exception:
        raise exc from None
    finally:
        os.environ["MUJOCO_GL"] = _value
    GL_ERROR = " ".join(str(exc).split()) or type(exc).__name__

from mujoco import rollout  # noqa: E402 (MuJoCo's batched stepping, after the guarded import)

__all__ = ["GL_ERROR", "mujoco", "rollout"]
