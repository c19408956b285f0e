"""The run folder: config.toml, metrics.json, trace.npz and the figures.

Written into a hidden sibling folder first and renamed at the end, so a run folder either
exists whole or not at all; an existing empty folder (``--out .`` in an empty directory)
is filled, never replaced. ``check_target`` finds an unusable target (a path under a file,
an unwritable place, a name too long) before anything runs, by making and removing a probe
folder where the run folder will go.
"""

from __future__ import annotations

import contextlib
import json
import os
import shutil
import tempfile
from collections.abc import Iterator
from datetime import datetime
from pathlib import Path
from typing import Any

import numpy as np
import tomli_w

from mpcism_mj._json import json_safe
from mpcism_mj.control.inner_loop import InverseDynamicsLoop
from mpcism_mj.errors import ConfigError
from mpcism_mj.running import plots, trace_files, video
from mpcism_mj.running.loop import Result
from mpcism_mj.running.stack import Stack


def default_folder(name: str) -> Path:
    """``runs/<config>-<timestamp>-<pid>`` under the working directory: unique even for
    runs started in the same second."""
    stamp = datetime.now().strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{name}-{stamp}-{os.getpid()}"


def check_target(out: Path, *, may_exist: bool = False) -> None:
    """Refuse, before the run, a target that cannot become the run folder: one that exists
    and is not an empty folder, one under a file, one in a place that cannot be written,
    a name too long. Creates nothing that stays.

    ``may_exist``: an existing folder, empty or not, is a good target if it can be written
    in (a campaign's ``--resume`` continues the folder it made).
    """
    out = Path(os.path.abspath(out))
    for part in out.parts:
        if len(os.fsencode(part)) > 255:
            raise ConfigError(f"--out: the name '{part[:40]}...' is longer than 255 bytes")
    try:
        taken = out.exists() and (not out.is_dir() or (not may_exist and any(out.iterdir())))
    except OSError as exc:
        raise ConfigError(f"--out {out}: {exc.strerror}") from None
    if taken:
        raise ConfigError(f"--out {out}: exists and is not an empty folder")
    ancestor = out if may_exist and out.is_dir() else out.parent
    while not ancestor.exists():
        ancestor = ancestor.parent
    if not ancestor.is_dir():
        raise ConfigError(f"--out {out}: {ancestor} is a file, not a folder")
    try:
        tempfile.TemporaryDirectory(dir=ancestor, prefix=".mpcism-probe-").cleanup()
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write in {ancestor}: {exc.strerror}") from None


@contextlib.contextmanager
def atomic_folder(out: Path) -> Iterator[Path]:
    """Yield a hidden sibling folder to fill; it becomes ``out`` only if the block succeeds.

    ``out`` must not exist or be an empty folder; on any exception nothing is left behind.
    """
    out = out.resolve()
    check_target(out)
    try:
        out.parent.mkdir(parents=True, exist_ok=True)
        tmp = Path(tempfile.mkdtemp(dir=out.parent, prefix=f".partial-{os.getpid()}-"))
        umask = os.umask(0)
        os.umask(umask)
        tmp.chmod(0o777 & ~umask)  # mkdtemp's 0700 is for temporary files, not a run folder
    except OSError as exc:
        raise ConfigError(f"--out {out}: cannot write there: {exc.strerror}") from None
    try:
        yield tmp
        if out.exists():  # an empty folder given by the user (or '.'): fill it, keep it
            for item in sorted(tmp.iterdir()):
                os.replace(item, out / item.name)
            tmp.rmdir()
        else:
            tmp.rename(out)
    except BaseException:
        shutil.rmtree(tmp, ignore_errors=True)
        raise


def write_json(path: Path, data: Any) -> None:
    """JSON with non-finite floats as null (NaN is not JSON)."""
    path.write_text(json.dumps(json_safe(data), indent=2) + "\n")


def write_into(
    folder: Path,
    stack: Stack,
    result: Result,
    metrics: dict[str, Any],
    figures: tuple[str, ...] = ("png",),
    dpi: float = plots.DPI,
) -> None:
    """The run folder's files (config, metrics, trace, figures) into an existing ``folder``;
    ``figures``: the formats of the figures (``plots.FORMATS``; empty: none), ``dpi`` the
    resolution of the raster ones."""
    resolved = stack.config.to_dict()
    resolved["plant"]["model"] = _portable_model(stack.config.plant.model, stack.model_path)
    (folder / "config.toml").write_text(tomli_w.dumps(resolved))
    write_json(folder / "metrics.json", metrics)
    info = figure_info(stack)
    trace_files.write(folder, result, info, stack.config.name)
    if result.samples > 1:
        plots.all_figures(result.trace, info, folder, figures, dpi)
        video.write(folder, stack, result)  # None, with one line on stderr, without GL


def figure_info(stack: Stack) -> plots.FigureInfo:
    """What the figures need besides the trace: names, units, bounds, title."""
    cfg, info, design = stack.config, stack.info, stack.design
    x_tight = u_mpc = None
    if design is not None:
        lo, hi = design.x_box(design.horizon)
        x_tight = np.column_stack([lo, hi])
        # the MPC's own input bound, when it is in the plant's input units (an inner loop's
        # MPC bounds v [rad/s^2], not the torque drawn)
        u_mpc = design.u_bounds if not isinstance(stack.controller, InverseDynamicsLoop) else None
    scheme = cfg.scheme if not _custom(stack) else type(stack.controller).__name__
    sigma = "s = C (x − x̂)" if cfg.scheme == "multirate" else "Σ = G x − φ"
    return plots.FigureInfo(
        title=f"{cfg.name} · scheme {scheme} · seed {cfg.sim.seed}",
        state_names=info.state_names,
        state_units=info.state_units,
        input_names=info.input_names,
        input_units=info.input_units,
        x_bounds=stack.x_bounds,
        u_bounds=stack.u_bounds,
        x_tight=x_tight,
        u_mpc_bounds=u_mpc,
        sigma_label=sigma,
    )


def _custom(stack: Stack) -> bool:
    return type(stack.controller).__module__.split(".")[0] != "mpcism_mj"


def _portable_model(name: str, resolved: Path) -> str:
    """A shipped model stays a name; a path becomes absolute, so the saved config.toml runs
    again from anywhere (a relative path would resolve beside the run folder)."""
    return name if Path(name).suffix != ".xml" and Path(name).parent == Path(".") else str(resolved)


def write(
    stack: Stack,
    result: Result,
    metrics: dict[str, Any],
    out: Path,
    figures: tuple[str, ...] = ("png",),
    dpi: float = plots.DPI,
) -> Path:
    """Write the run folder ``out`` atomically (figures as for ``write_into``); return its
    path. A format not in ``plots.FORMATS`` or a dpi outside (0, 1200] is a ConfigError,
    before anything is written."""
    unknown = [f for f in figures if f not in plots.FORMATS]
    if unknown:
        raise ConfigError(f"figures: {unknown[0]!r} is not one of {list(plots.FORMATS)}")
    if not (0 < dpi <= 1200):
        raise ConfigError(f"dpi must be in (0, 1200], got {dpi:g}")
    with atomic_folder(out) as tmp:
        write_into(tmp, stack, result, metrics, figures, dpi)
    return out.resolve()
