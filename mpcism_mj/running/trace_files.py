"""A run's trace on disk with its metadata, and read back (issue 18: run folders as data).

Three files in the run folder:

* ``trace.npz``: the arrays as they were, one per field (for NumPy users; unchanged);
* ``trace.json``: every field's channels, units and meaning (``running.signals``), what the
  figures need besides the trace (``plots.FigureInfo``: names, units, bounds, title) and the
  run's own record (status, samples, simulated and wall time, the MPC's solve times [us]);
* ``trace.parquet``: the same trace self-described, one column per channel named as in
  ``Result.to_dataframe`` (``x[slide position] [m]``), each column's field metadata giving
  its field, channel, unit and meaning, and the schema's metadata ``mpcism_mj`` the whole of
  trace.json: pandas, polars or DuckDB read it with no knowledge of this package.

``read`` gives back the ``Result`` with the same arrays, bit for bit, and the same signals.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import numpy as np

from mpcism_mj._json import json_safe
from mpcism_mj.errors import ConfigError
from mpcism_mj.running import plots
from mpcism_mj.running import signals as signals_mod
from mpcism_mj.running.loop import Result

METADATA_KEY = b"mpcism_mj"


def _bounds(values: np.ndarray | None) -> list | None:
    """(k, 2) bounds for JSON: an infinite bound becomes None (its column gives its sign)."""
    return None if values is None else json_safe(np.asarray(values, dtype=float).tolist())


def _unbounds(values: list | None) -> np.ndarray | None:
    if values is None:
        return None
    out = np.array([[np.nan if v is None else v for v in row] for row in values], dtype=float)
    out[:, 0] = np.where(np.isnan(out[:, 0]), -np.inf, out[:, 0])
    out[:, 1] = np.where(np.isnan(out[:, 1]), np.inf, out[:, 1])
    return out


def figure_to_dict(info: plots.FigureInfo) -> dict[str, Any]:
    return {
        "title": info.title,
        "state_names": list(info.state_names),
        "state_units": list(info.state_units),
        "input_names": list(info.input_names),
        "input_units": list(info.input_units),
        "x_bounds": _bounds(info.x_bounds),
        "u_bounds": _bounds(info.u_bounds),
        "x_tight": _bounds(info.x_tight),
        "u_mpc_bounds": _bounds(info.u_mpc_bounds),
        "sigma_label": info.sigma_label,
    }


def figure_from_dict(data: dict[str, Any]) -> plots.FigureInfo:
    return plots.FigureInfo(
        title=data["title"],
        state_names=tuple(data["state_names"]),
        state_units=tuple(data["state_units"]),
        input_names=tuple(data["input_names"]),
        input_units=tuple(data["input_units"]),
        x_bounds=_unbounds(data["x_bounds"]),
        u_bounds=_unbounds(data["u_bounds"]),
        x_tight=_unbounds(data["x_tight"]),
        u_mpc_bounds=_unbounds(data["u_mpc_bounds"]),
        sigma_label=data["sigma_label"],
    )


def metadata(result: Result, info: plots.FigureInfo, name: str) -> dict[str, Any]:
    """trace.json's content (module docstring); ``name`` the controller file's."""
    return {
        "config_name": name,
        "signals": {key: s.to_dict() for key, s in result.signals.items()},
        "figure": figure_to_dict(info),
        "run": {
            "status": result.status,
            "samples": result.samples,
            "sim_s": result.sim_s,
            "wall_s": result.wall_s,
            "solve_us": np.asarray(result.solve_us, dtype=float).tolist(),
            "warnings": list(result.warnings),
        },
    }


def write(folder: Path, result: Result, info: plots.FigureInfo, name: str) -> list[Path]:
    """trace.npz, trace.json and trace.parquet into ``folder`` (``name``: the controller
    file's, kept for ``read``); the paths written."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    np.savez_compressed(folder / "trace.npz", **result.trace)
    meta = metadata(result, info, name)
    text = json.dumps(json_safe(meta), indent=2) + "\n"
    (folder / "trace.json").write_text(text)
    fields, columns = [], []
    for key, value in result.trace.items():
        signal = result.signals[key]
        parts = [(None, value)] if value.ndim == 1 else enumerate(value.T)
        for j, column in parts:
            channel = "" if j is None else signal.channels[j]
            unit = signal.units[0 if j is None else j]
            field_meta = {"field": key, "channel": channel, "unit": unit, "meaning": signal.meaning}
            array = pa.array(np.ascontiguousarray(column))
            fields.append(pa.field(signal.column(j), array.type, metadata=field_meta))
            columns.append(array)
    schema = pa.schema(fields, metadata={METADATA_KEY: text.encode()})
    pq.write_table(pa.Table.from_arrays(columns, schema=schema), folder / "trace.parquet")
    return [folder / "trace.npz", folder / "trace.json", folder / "trace.parquet"]


def _signal(key: str, data: dict[str, Any]) -> signals_mod.Signal:
    return signals_mod.Signal(
        key, data["kind"], tuple(data["channels"]), tuple(data["units"]), data["meaning"]
    )


def read(folder: Path) -> tuple[Result, str]:
    """The ``Result`` of the trace files in ``folder`` (counters are not stored: {}; its
    ``figure_info`` the figures'), and the controller file's name. A missing or unreadable
    file is a ConfigError naming it."""
    npz, meta_path = folder / "trace.npz", folder / "trace.json"
    for path in (npz, meta_path):
        if not path.is_file():
            raise ConfigError(f"{path}: no such file (not a run folder of mpcism-mj 0.x?)")
    try:
        meta = json.loads(meta_path.read_text())
        with np.load(npz) as stored:
            trace = {key: stored[key] for key in stored.files}
    except (OSError, ValueError) as exc:
        raise ConfigError(f"{folder}: cannot read the trace: {exc}") from None
    signals = {key: _signal(key, meta["signals"][key]) for key in trace}
    info = figure_from_dict(meta["figure"])
    run = meta["run"]
    result = Result(
        trace=trace,
        counters={},
        solve_us=np.array(run["solve_us"], dtype=float),
        wall_s=run["wall_s"],
        sim_s=run["sim_s"],
        status=run["status"],
        samples=run["samples"],
        state_names=info.state_names,
        state_units=info.state_units,
        input_names=info.input_names,
        input_units=info.input_units,
        warnings=list(run["warnings"]),
        signals=signals,
        figure_info=info,
    )
    return result, meta.get("config_name", "config")
