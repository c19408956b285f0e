"""A finished campaign's outputs: the table, summary.md and the JSON files (the figures:
``figures``).

The table is always assembled from the run files ``runs/<index>.json`` (never from memory),
so an interrupted-and-resumed campaign and an uninterrupted one give the same table.
Columns: ``run``, ``seed``, ``status``, the varied keys, then the metrics in the order the
first run reports them. Timing columns (``TIMING``) differ from one execution to the next;
everything else is a function of the plan.
"""

from __future__ import annotations

import json
import math
from collections.abc import Iterable
from pathlib import Path
from typing import Any

import numpy as np

from mpcism_mj._json import json_safe
from mpcism_mj.campaign import summary_tables as tables
from mpcism_mj.campaign.summary_tables import Units
from mpcism_mj.campaign.summary_tables import fmt as _fmt
from mpcism_mj.campaign.summary_tables import md_table as _md_table
from mpcism_mj.campaign.worker import write_atomic

TIMING = ("wall_s", "run_wall_s", "rtf")  # and every mpc_solve_us.* column
ALARMS = ("residual_steps_above", "mpc_residual_periods_above")
MAX_LISTED = 20


def is_timing(column: str) -> bool:
    """Whether ``column`` differs from one execution to the next (``TIMING``)."""
    return column in TIMING or column.startswith("mpc_solve_us.")


def write_json(path: Path, data: Any) -> None:
    write_atomic(path, json.dumps(json_safe(data), indent=1) + "\n")


# -- the table ------------------------------------------------------------------------------


def table(folder: Path, indices: Iterable[int], varied: list[str]) -> Any:
    """The DataFrame of the run files of ``indices``, sorted by ``run``."""
    import pandas as pd

    rows = [json.loads((folder / "runs" / f"{i}.json").read_text())["row"] for i in indices]
    columns: dict[str, None] = dict.fromkeys(["run", "seed", "status", *varied])
    for row in rows:
        columns.update(dict.fromkeys(row))
    frame = pd.DataFrame(rows, columns=list(columns))
    for column in frame.columns:  # a null of a numeric metric (NaN in JSON) stays NaN
        if frame[column].dtype == object and column != "status":
            kinds = {type(v) for v in frame[column] if v is not None}
            if kinds <= {int, float}:
                frame[column] = pd.to_numeric(frame[column])
            elif len(kinds) > 1:
                frame[column] = frame[column].map(lambda v: None if v is None else str(v))
    return frame.sort_values("run", kind="stable").reset_index(drop=True)


PARQUET_KEY = b"mpcism_mj"  # the parquet schema's metadata key of the campaign's provenance


def parquet_bytes(frame: Any, metadata: dict[str, Any] | None = None) -> bytes:
    """``frame`` as parquet, ``metadata`` as JSON under ``PARQUET_KEY`` in its schema's
    metadata beside pandas' own (``pandas.read_parquet`` reads it as before)."""
    import pyarrow as pa
    import pyarrow.parquet as pq

    arrow = pa.Table.from_pandas(frame, preserve_index=False)
    if metadata is not None:
        text = json.dumps(json_safe(metadata), sort_keys=True).encode()
        arrow = arrow.replace_schema_metadata({**(arrow.schema.metadata or {}), PARQUET_KEY: text})
    buffer = pa.BufferOutputStream()
    pq.write_table(arrow, buffer)
    return buffer.getvalue().to_pybytes()


def parquet_metadata(path: Path) -> dict[str, Any] | None:
    """The campaign's provenance stored in ``path``'s schema (``parquet_bytes``), or None."""
    import pyarrow.parquet as pq

    stored = (pq.read_schema(path).metadata or {}).get(PARQUET_KEY)
    return None if stored is None else json.loads(stored)


def write_table(frame: Any, folder: Path, metadata: dict[str, Any] | None = None) -> None:
    """runs.parquet (with ``metadata``, the campaign's provenance, in its schema) and
    runs.csv, each written whole or not at all (``write_atomic``)."""
    write_atomic(folder / "runs.parquet", parquet_bytes(frame, metadata))
    write_atomic(folder / "runs.csv", frame.to_csv(index=False))


def metric_columns(frame: Any, varied: list[str]) -> list[str]:
    """The numeric columns of ``frame`` that are metrics, not the plan's (run, seed, varied)."""
    skip = {"run", "seed", "status", *varied}
    return [c for c in frame.columns if c not in skip and _numeric(frame[c])]


def _numeric(column: Any) -> bool:
    return column.dtype.kind in "biuf"


# -- violations -----------------------------------------------------------------------------


def outside(frame: Any) -> Any:
    """(rows,) bool: the runs whose plant lay outside the design's assumption."""
    if "within_assumption" not in frame:
        return frame["status"].astype(str).str.contains("assumption_violated")
    return frame["within_assumption"].astype(object).eq(False)


def violations(frame: Any) -> Any:
    """Rows that broke the guarantee (``--fail-on-violation``): a true constraint violated
    within the design's assumption, a divergence or an error. A violation outside the
    assumption is expected and measured, not a failure (``outside_violations``)."""
    status = frame["status"].astype(str)
    failed = (status != "") & ~status.str.split("+").map(lambda p: set(p) <= FINE)
    return frame[failed | (violated(frame) & ~outside(frame))]


def violated(frame: Any) -> Any:
    """Per row, True where a true constraint was violated (its status says so, or a measured
    state or input violation above 0)."""
    parts = frame["status"].astype(str).str.split("+")
    out = parts.map(lambda p: "constraint_violated" in p).astype(bool)
    for column in ("max_state_violation", "max_input_violation"):
        if column in frame:
            out |= frame[column].fillna(0) > 0
    return out


def outside_violations(frame: Any) -> Any:
    """Rows that violated a true constraint with the plant outside the assumption."""
    status = frame["status"].astype(str)
    violated = status.str.contains("constraint_violated")
    for column in ("max_state_violation", "max_input_violation"):
        if column in frame:
            violated |= frame[column].fillna(0) > 0
    return frame[violated & outside(frame)]


FINE = {"ok", "constraint_violated", "assumption_violated"}  # statuses a finished run can have


def reason(row: Any) -> str:
    """Why a row is listed: its status and its positive violations (``'ok, ... 0.02'``)."""
    status = str(row["status"])
    parts = [status]
    for column in ("max_state_violation", "max_input_violation"):
        value = row.get(column)
        if value is not None and not _isnan(value) and value > 0:
            parts.append(f"{column} {value:.4g}")
    return ", ".join(parts)


def _isnan(value: Any) -> bool:
    return isinstance(value, float) and math.isnan(value)


def counts(frame: Any) -> dict[str, int]:
    """Runs per kind of failure (a run can count in several)."""
    status = frame["status"].astype(str)
    out = {
        "runs": len(frame),
        "ok": int((status == "ok").sum()),
        "constraint_violated": int(status.str.contains("constraint_violated").sum()),
        "outside the assumption": int(outside(frame).sum()),
        "constraint_violated outside the assumption": len(outside_violations(frame)),
        "max_state_violation > 0": _positive(frame, "max_state_violation"),
        "max_input_violation > 0": _positive(frame, "max_input_violation"),
        "diverged": int(status.str.startswith("diverged").sum()),
        "error": int(status.str.startswith("error").sum()),
    }
    for column in ALARMS:
        if column in frame:
            out[f"{column} > 0 (monitor alarm)"] = _positive(frame, column)
    return out


def _positive(frame: Any, column: str) -> int:
    return int((frame[column].fillna(0) > 0).sum()) if column in frame else 0


# -- summary.md -----------------------------------------------------------------------------


def worst(frame: Any, column: str, largest: bool, k: int = 5) -> Any:
    """The ``k`` rows of ``frame`` with the largest (or smallest) finite ``column``."""
    if column not in frame:
        return frame.iloc[0:0]
    valid = frame[np.isfinite(frame[column].to_numpy(dtype=float))]
    return valid.sort_values(column, ascending=not largest, kind="stable").head(k)


def worst_so_far(frame: Any, column: str, largest: bool) -> list[tuple[int, float]]:
    """(runs spent, worst value among them) at 10, 25, 50 and 100 % of the runs, run order."""
    values = frame.sort_values("run")[column].to_numpy(dtype=float)
    values = np.where(np.isfinite(values), values, -np.inf if largest else np.inf)
    best = np.maximum.accumulate(values) if largest else np.minimum.accumulate(values)
    marks = sorted({max(1, math.ceil(f * len(values))) for f in (0.1, 0.25, 0.5, 1.0)})
    return [(k, float(best[k - 1])) for k in marks]


def _listed(rows: Any, commands: dict[int, str]) -> list[str]:
    lines = [
        f"- run {int(row['run'])}: {reason(row)}: `{commands[int(row['run'])]}`"
        for _, row in rows.head(MAX_LISTED).iterrows()
    ]
    if len(rows) > MAX_LISTED:
        lines.append(f"- ... and {len(rows) - MAX_LISTED} more")
    return lines


def wilson(k: int, n: int, confidence: float = 0.95) -> tuple[float, float]:
    """The Wilson score interval of a rate of ``k`` events in ``n`` runs (scipy's
    ``binomtest``): it stays inside [0, 1] and is not empty at k = 0, where the normal
    approximation says 0 +- 0."""
    from scipy.stats import binomtest

    ci = binomtest(k, n).proportion_ci(confidence_level=confidence, method="wilson")
    return float(ci.low), float(ci.high)


def rate_text(k: int, n: int) -> str:
    """'3 (1.5 %, 95 % CI 0.51-4.3 %)': a count with its rate and Wilson interval."""
    if n == 0:
        return "0"
    lo, hi = wilson(k, n)
    return f"{k} ({100 * k / n:.3g} %, 95 % CI {100 * lo:.2g}-{100 * hi:.2g} %)"


def assumption_split(frame: Any) -> list[str]:
    """summary.md's table of the runs within and outside the design's assumption: the
    guarantee covers the first group only, so their violations mean different things. Each
    count comes with its rate and 95 % Wilson interval over the group's runs."""
    out = outside(frame)
    status = frame["status"].astype(str)
    violated = status.str.contains("constraint_violated")
    for column in ("max_state_violation", "max_input_violation"):
        if column in frame:
            violated |= frame[column].fillna(0) > 0
    failed = status.str.startswith("diverged") | status.str.startswith("error")
    alarms = [column for column in ALARMS if column in frame]
    rows = []
    for name, group in (("within the assumption", ~out), ("outside the assumption", out)):
        n = int(group.sum())
        events = [violated & group, failed & group]
        events += [(frame[column].fillna(0) > 0) & group for column in alarms]
        rows.append([name, str(n), *(rate_text(int(e.sum()), n) for e in events)])
    header = ["runs", "count", "constraint_violated", "diverged or error"]
    header += [f"{column} > 0" for column in alarms]
    lines = ["### Within and outside the assumption", ""]
    return lines + _md_table(header, rows)


def summary(
    frame: Any,
    *,
    title: str,
    command: str,
    varied: list[str],
    commands: dict[int, str],
    objective: tuple[str, bool] | None,
    grid_keys: list[str],
    figures: list[str],
    search_log: list[dict[str, Any]] | None,
    units: Units | None = None,
) -> str:
    """summary.md: counts, violations, the design and the outcomes with their units
    (``units``: the plant's; None: every unit '-'), the worst distinct configurations with
    their commands (``summary_tables``)."""
    units = units or Units()
    c = counts(frame)
    lines = [f"# Campaign {title}", "", "```", command, "```", ""]
    statuses = frame["status"].astype(str).map(lambda s: "error" if s.startswith("error") else s)
    lines += ["## Runs and statuses", ""]
    lines += _md_table(
        ["status", "runs"], [[k, str(v)] for k, v in statuses.value_counts().items()]
    )
    lines += ["", f"{c['runs']} runs.", "", "## Violations", ""]
    checks = [[k, str(v)] for k, v in c.items() if k not in ("runs", "ok")]
    lines += _md_table(["check", "runs"], checks)
    lines += ["", *assumption_split(frame)]
    bad = violations(frame)
    if len(bad):
        head = "Runs that broke the guarantee (a true constraint violated within the assumption)"
        lines += ["", f"{head}, diverged or errored:", ""]
        lines += _listed(bad, commands)
    expected = outside_violations(frame)
    if len(expected):
        head = "Runs that violated a true constraint outside the assumption (expected, measured"
        lines += ["", f"{head}; `--fail-on-violation` does not fail on them):", ""]
        lines += _listed(expected, commands)
    design, outcomes = tables.split(frame, metric_columns(frame, varied))
    lines += ["", *tables.design_section(frame, design, units)]
    lines += ["", *tables.outcomes_section(frame, outcomes, units)]
    worst_by = [("min_state_margin", False)]
    if objective is not None and objective not in worst_by:
        worst_by.append(objective)
    for column, largest in worst_by:
        rows = tables.worst_distinct(frame, column, largest, varied, grid_keys)
        if not len(rows):
            continue
        word = "largest" if largest else "smallest"
        lines += ["", f"## The 5 worst runs by {column} ({word} first)", ""]
        if grid_keys:
            keys = ", ".join(tables.configuration_keys(varied, grid_keys))
            lines += [
                f"Distinct configurations ({keys}): a start that runs at every grid point "
                f"is listed once, at its worst grid point.",
                "",
            ]
        header = ["run", "seed", "status", *varied, column]
        header += ["grid points"] if grid_keys else []
        table_rows = [[_fmt(r[h]) for h in header] for _, r in rows.iterrows()]
        unit = units.of(column)
        shown = [f"{h} [{unit}]" if h == column and unit != "-" else h for h in header]
        lines += _md_table(shown, table_rows)
        lines += ["", "Commands that reproduce them:", "", "```"]
        lines += [commands[int(r["run"])] for _, r in rows.iterrows()]
        lines += ["```"]
        curve = worst_so_far(frame, column, largest)
        text = ", ".join(f"{k} runs: {_fmt(v)}" for k, v in curve)
        lines += ["", f"Worst {column} after the first k runs (run order): {text}."]
    if search_log:
        lines += ["", "## Search (CMA-ES)", ""]
        header = ["generation", "runs", "popsize", "sigma", "best objective so far"]
        rows = [
            [
                str(g["generation"]),
                f"{g['first_run']}-{g['last_run']}",
                str(g["popsize"]),
                _fmt(g["sigma"]),
                _fmt(g["best"]),
            ]
            for g in search_log
        ]
        lines += _md_table(header, rows)
    if grid_keys:
        lines += ["", "## Grid points (medians)", ""]
        shown = [m for m in ("n_up", "x_rms", "min_state_margin") if m in frame]
        header = [*grid_keys, "runs", "ok", *(f"{m} [{units.of(m)}]" for m in shown)]
        rows = []
        for point, group in frame.groupby(grid_keys, sort=False, dropna=False):
            point = point if isinstance(point, tuple) else (point,)
            ok = int((group["status"] == "ok").sum())
            with np.errstate(invalid="ignore"):  # the median of -inf and inf: NaN, shown "-"
                medians = [_fmt(float(group[m].median())) for m in shown]
            rows.append([*(_fmt(v) for v in point), str(len(group)), str(ok), *medians])
        lines += _md_table(header, rows)
    if figures:
        lines += ["", "## Figures", ""] + [f"![{f}]({f})" for f in figures]
    return "\n".join(lines) + "\n"


__all__ = [
    "Units",
    "counts",
    "is_timing",
    "json_safe",
    "parquet_metadata",
    "reason",
    "summary",
    "table",
    "violations",
    "worst",
    "write_json",
    "write_table",
]
