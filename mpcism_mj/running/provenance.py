"""Where a result came from: package versions, Python, platform, git commit, config hash.

Every result file (``metrics.json``, ``comparison.json``, ``table1.json``,
``campaign.json``) carries ``provenance`` as made here, and ``mpcism-mj --version`` prints
the same. A result is reproducible bit for bit only under the same versions (the lock file,
``requirements-lock.txt``); across the versions the declared ranges allow it holds to a
stated tolerance (``tests/trace_rule.py``).

The config hash is the SHA-256 of the resolved configuration as canonical JSON (sorted keys,
every default filled in, the overrides applied): two runs with the same hash ran the same
configuration. The model file's own SHA-256 is recorded beside it, since a path in the
configuration says nothing about an edited MJCF.
"""

from __future__ import annotations

import functools
import hashlib
import importlib.metadata
import json
import platform
import subprocess
from pathlib import Path
from typing import Any

# distribution name -> key in the record; the QP backends are CasADi plugins (in its wheel)
PACKAGES = (
    ("mpcism-mj", "mpcism_mj"),
    ("mujoco", "mujoco"),
    ("pin", "pinocchio"),
    ("casadi", "casadi"),
    ("numpy", "numpy"),
    ("scipy", "scipy"),
)
OPTIONAL = ("pandas", "pyarrow", "matplotlib", "dask", "distributed", "cma")


@functools.cache
def versions() -> dict[str, str]:
    """Versions of the packages a result depends on, Python's and the platform (cached: they
    do not change inside a process)."""
    out: dict[str, str] = {}
    for dist, key in PACKAGES:
        try:
            out[key] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            out[key] = "not installed"
    for dist in OPTIONAL:
        try:
            out[dist] = importlib.metadata.version(dist)
        except importlib.metadata.PackageNotFoundError:
            continue
    out["python"] = platform.python_version()
    out["platform"] = platform.platform()
    return out


@functools.cache
def git_commit() -> dict[str, Any] | None:
    """HEAD of the git checkout the package runs from, and whether tracked files differ from
    it; None for an installed wheel (no checkout) or without git. Cached per process."""
    where = Path(__file__).resolve().parents[2]  # mpcism_mj/running/provenance.py -> root
    if not (where / ".git").exists():
        return None
    try:
        head = subprocess.run(
            ["git", "rev-parse", "HEAD"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
        dirty = subprocess.run(
            ["git", "status", "--porcelain", "--untracked-files=no"],
            cwd=where,
            capture_output=True,
            text=True,
            timeout=10,
            check=True,
        ).stdout.strip()
    except (OSError, subprocess.SubprocessError):
        return None
    return {"commit": head, "modified_files": bool(dirty)}


def canonical_json(data: Any) -> str:
    """``data`` as JSON with sorted keys and no whitespace: equal data, equal text."""
    return json.dumps(data, sort_keys=True, separators=(",", ":"), allow_nan=True)


def config_hash(resolved: dict[str, Any]) -> str:
    """SHA-256 (hex) of a resolved configuration (``Config.to_dict()``)."""
    return hashlib.sha256(canonical_json(resolved).encode()).hexdigest()


def file_hash(path: Path) -> str:
    """SHA-256 (hex) of a file's bytes (cached per path, size and modification time: a file
    edited while the process runs, as between a campaign and its ``--resume`` from Python, is
    hashed again)."""
    stat = Path(path).stat()
    return _file_hash(Path(path), stat.st_size, stat.st_mtime_ns)


@functools.cache
def _file_hash(path: Path, size: int, mtime_ns: int) -> str:
    return hashlib.sha256(path.read_bytes()).hexdigest()


def qp_backend(solver: str) -> dict[str, str]:
    """The QP backend a configuration uses: a CasADi conic plugin, versioned with CasADi."""
    return {"name": solver, "version": f"casadi {versions()['casadi']} plugin"}


def record(config: Any = None, model_path: Path | None = None) -> dict[str, Any]:
    """The provenance block of a result file.

    ``config``: a ``Config`` (its hash and QP backend are recorded) or None (a result that
    gathers several configurations records theirs per entry); ``model_path``: the MJCF file
    the plant was built from.
    """
    out: dict[str, Any] = {"versions": dict(versions()), "git": git_commit()}
    if config is not None:
        out["config_hash"] = config_hash(config.to_dict())
        out["qp_backend"] = qp_backend(config.mpc.solver)
    if model_path is not None:
        out["model_sha256"] = file_hash(Path(model_path))
    return out


def version_text() -> str:
    """What ``mpcism-mj --version`` prints: the same record, one line per item."""
    v = versions()
    lines = [f"mpcism-mj {v['mpcism_mj']}"]
    lines += [f"  {key:<12} {value}" for key, value in v.items() if key != "mpcism_mj"]
    casadi = v["casadi"]
    lines.append(
        f"  {'qp backend':<12} daqp (default), qrqp, osqp, qpoases, proxqp, highs: "
        f"CasADi {casadi} plugins"
    )
    git = git_commit()
    if git is None:
        lines.append(f"  {'git':<12} not a checkout")
    else:
        mark = " (tracked files modified)" if git["modified_files"] else ""
        lines.append(f"  {'git':<12} {git['commit']}{mark}")
    return "\n".join(lines)


__all__ = [
    "config_hash",
    "file_hash",
    "git_commit",
    "qp_backend",
    "record",
    "version_text",
    "versions",
]
