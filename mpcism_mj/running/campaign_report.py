"""A finished campaign's outputs: the table, summary.md, histograms and provenance.

The table is always assembled from the run files ``runs/<index>.json`` (never from memory),
so an interrupted-and-resumed campaign and an uninterrupted one give the same table.
Columns: ``run``, ``seed``, ``status``, the varied keys, then the metrics in the order the
first run reports them. Timing columns (``TIMING``) differ from one execution to the next;
everything else is a function of the plan.
"""

from __future__ import annotations

import io
import json
import math
from collections.abc import Iterable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpcism_mj.running.campaign_worker import write_atomic

TIMING = ("wall_s", "run_wall_s", "rtf")  # and every mpc_solve_us.* column
PERCENTILES = (0, 50, 90, 99, 100)
HISTOGRAMS = ("x_rms", "min_state_margin", "max_dev_nominal", "mpc_solve_us.median")
ALARMS = ("residual_steps_above", "mpc_residual_periods_above")
MAX_LISTED = 20
FENCE = 3.0  # a figure's axis shows the values within 3 interquartile ranges of the quartiles
LIMIT = 1e150  # |values| beyond this are at this, so that no range below overflows
RESOLUTION = 1e-9  # a relative range below this is one value to a figure
NOTE = {"fontsize": 6, "color": "tab:red", "wrap": True}  # what a figure could not show


def is_timing(column: str) -> bool:
    return column in TIMING or column.startswith("mpc_solve_us.")


def json_safe(value: Any) -> Any:
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return json_safe(value.item())
    return value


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


def write_table(frame: Any, folder: Path) -> None:
    """runs.parquet and runs.csv, each written whole or not at all (``write_atomic``)."""
    write_atomic(folder / "runs.parquet", frame.to_parquet(index=False))
    write_atomic(folder / "runs.csv", frame.to_csv(index=False))


def metric_columns(frame: Any, varied: list[str]) -> list[str]:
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
    parts = status.str.split("+")
    failed = (status != "") & ~parts.map(lambda p: set(p) <= FINE)
    violated = parts.map(lambda p: "constraint_violated" in p).astype(bool)
    for column in ("max_state_violation", "max_input_violation"):
        if column in frame:
            violated |= frame[column].fillna(0) > 0
    return frame[failed | (violated & ~outside(frame))]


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


def _fmt(value: Any) -> str:
    if value is None or _isnan(value):
        return "-"
    if isinstance(value, float | np.floating):
        return f"{value:.6g}"
    return str(value)


def percentile_rows(frame: Any, columns: list[str]) -> list[list[str]]:
    rows = []
    for column in columns:
        values = frame[column].to_numpy(dtype=float)
        values = values[np.isfinite(values)]
        if values.size == 0:
            rows.append([column, *["-"] * len(PERCENTILES), "0"])
            continue
        with np.errstate(over="ignore", invalid="ignore"):  # between -1e308 and 1e308: inf
            ps = np.percentile(values, PERCENTILES)
        rows.append([column, *(_fmt(float(p)) for p in ps), str(values.size)])
    return rows


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def worst(frame: Any, column: str, largest: bool, k: int = 5) -> Any:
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


def assumption_split(frame: Any) -> list[str]:
    """summary.md's table of the runs within and outside the design's assumption: the
    guarantee covers the first group only, so their violations mean different things."""
    out = outside(frame)
    status = frame["status"].astype(str)
    violated = status.str.contains("constraint_violated")
    for column in ("max_state_violation", "max_input_violation"):
        if column in frame:
            violated |= frame[column].fillna(0) > 0
    failed = status.str.startswith("diverged") | status.str.startswith("error")
    rows = []
    for name, group in (("within the assumption", ~out), ("outside the assumption", out)):
        counted = (group, violated & group, failed & group)
        rows.append([name, *(str(int(c.sum())) for c in counted)])
    lines = ["### Within and outside the assumption", ""]
    return lines + _md_table(["runs", "count", "constraint_violated", "diverged or error"], rows)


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
) -> str:
    """summary.md: counts, violations, percentiles, worst runs with their commands."""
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
    lines += ["", "## Percentiles of the scalar metrics", ""]
    header = ["metric", *(f"p{p}" for p in PERCENTILES), "n"]
    lines += _md_table(header, percentile_rows(frame, metric_columns(frame, varied)))
    worst_by = [("min_state_margin", False)]
    if objective is not None and objective not in worst_by:
        worst_by.append(objective)
    for column, largest in worst_by:
        rows = worst(frame, column, largest)
        if not len(rows):
            continue
        word = "largest" if largest else "smallest"
        lines += ["", f"## The 5 worst runs by {column} ({word} first)", ""]
        header = ["run", "seed", "status", *varied, column]
        table_rows = [[_fmt(r[h]) for h in header] for _, r in rows.iterrows()]
        lines += _md_table(header, table_rows)
        lines += ["", "Commands that reproduce them:", "", "```"]
        lines += [commands[int(r["run"])] for _, r in rows.iterrows()]
        lines += ["```"]
        curve = worst_so_far(frame, column, largest)
        text = ", ".join(f"{k} runs: {_fmt(v)}" for k, v in curve)
        lines += ["", f"Worst {column} after the first k runs (run order): {text}."]
    if search_log:
        lines += ["", "## Search (CMA-ES)", ""]
        header = ["generation", "runs", "popsize", "sigma", "best objective so far"]
        rows = [[str(g["generation"]), f"{g['first_run']}-{g['last_run']}", str(g["popsize"]),
                 _fmt(g["sigma"]), _fmt(g["best"])] for g in search_log]  # fmt: skip
        lines += _md_table(header, rows)
    if grid_keys:
        lines += ["", "## Grid points (medians)", ""]
        shown = [m for m in ("n_up", "x_rms", "min_state_margin") if m in frame]
        header = [*grid_keys, "runs", "ok", *shown]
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


# -- figures --------------------------------------------------------------------------------


def _units(state_units: list[str]) -> str:
    unique = list(dict.fromkeys(u for u in state_units if u))
    return ", ".join(unique) if unique else "state units"


def labels(state_units: list[str]) -> dict[str, str]:
    u = _units(state_units)
    return {
        "x_rms": f"x_RMS per run [{u}]",
        "min_state_margin": f"min over t and j of the distance of x_j to its bound [{u}]",
        "max_dev_nominal": f"max |x − x_nom| per run [{u}]",
        "mpc_solve_us.median": "median MPC solve time per run [µs]",
        "n_up": "n_up: MPC updates / transmissions per run [count]",
        "sigma_rms": "Σ_RMS per run",
        "tracking_rms": f"tracking RMS per run [{u}]",
    }


def _figure(width: float = 6.0, height: float = 3.6) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=120)
    FigureCanvasAgg(fig)
    return fig


def _save(fig: Any, path: Path) -> None:
    """A figure written atomically, as every campaign file (a full disk leaves no part)."""
    buffer = io.BytesIO()
    fig.savefig(buffer, format="png")
    write_atomic(path, buffer.getvalue())


@dataclass(frozen=True)
class AxisRange:
    """The range a figure's axis shows of some values, and how many it could not show.

    ``lo``, ``hi``: the bulk of the finite values (inside Tukey's fences, ``FENCE``
    interquartile ranges beyond the quartiles), never an empty or unresolvable interval;
    ``outside``: finite values beyond it, drawn at its edge; ``dropped``: non-finite values.
    """

    lo: float
    hi: float
    outside: int
    dropped: int

    @classmethod
    def of(cls, values: np.ndarray) -> AxisRange | None:
        values = np.asarray(values, dtype=float)
        finite = values[np.isfinite(values)]
        if finite.size == 0:
            return None
        bounded = np.clip(finite, -LIMIT, LIMIT)  # so that no difference below overflows
        q1, q3 = np.percentile(bounded, [25, 75], method="nearest")
        spread = FENCE * (q3 - q1)
        bulk = bounded[(bounded >= q1 - spread) & (bounded <= q3 + spread)]
        lo, hi = float(bulk.min()), float(bulk.max())
        if not (hi - lo) > RESOLUTION * max(abs(lo), abs(hi)):  # one value, or too close
            centre = lo / 2 + hi / 2
            half = max(0.5, 0.01 * abs(centre))
            lo, hi = centre - half, centre + half
        outside = int(((finite < lo) | (finite > hi)).sum())
        return cls(lo, hi, outside, int(values.size - finite.size))

    def clip(self, values: np.ndarray) -> np.ndarray:
        """The finite values, those beyond the range moved to its edge."""
        values = np.asarray(values, dtype=float)
        return np.clip(values[np.isfinite(values)], self.lo, self.hi)

    @property
    def note(self) -> str:
        """What the figure does not show as it is ('' when it shows everything)."""
        parts = []
        if self.outside:
            parts.append(
                f"{self.outside} run{'s' if self.outside > 1 else ''} outside "
                f"[{self.lo:.3g}, {self.hi:.3g}] drawn at the edge"
            )
        if self.dropped:
            parts.append(f"{self.dropped} non-finite not drawn")
        return "; ".join(parts)


def histograms(frame: Any, folder: Path, name: str, state_units: list[str]) -> list[str]:
    """histograms.png: one panel per headline metric present (``HISTOGRAMS``), runs per bin.

    Any values are drawn, a diverged run's too (a margin of -1e17 beside margins of 0.5):
    each axis shows the bulk of its values (``AxisRange``), the others in its edge bins and
    said in a note on the panel; non-finite values are left out, also with a note.
    """
    text = labels(state_units)
    panels = []
    for column in HISTOGRAMS:
        if column in frame:
            values = frame[column].to_numpy(dtype=float)
            axis = AxisRange.of(values)
            if axis is not None:
                panels.append((column, axis, axis.clip(values)))
    if not panels:
        return []
    rows = (len(panels) + 1) // 2
    height = 0.4 + 2.6 * rows
    fig = _figure(9.0, height)
    for j, (column, axis, values) in enumerate(panels):
        ax = fig.add_subplot(rows, 2, j + 1)
        bins = min(50, max(5, int(np.sqrt(values.size)) * 2))
        edges = np.linspace(axis.lo, axis.hi, bins + 1)
        ax.hist(values, bins=edges, color="tab:blue", edgecolor="white", linewidth=0.5)
        ax.set_xlabel(text.get(column, column), fontsize=8)
        ax.set_ylabel("runs", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.yaxis.get_major_locator().set_params(integer=True)
        if axis.note:
            ax.text(0.98, 0.96, axis.note, transform=ax.transAxes, **NOTE, ha="right", va="top")
    fig.suptitle(f"{name}: {len(frame)} runs", fontsize=10)
    fig.subplots_adjust(
        left=0.08,
        right=0.98,
        bottom=0.5 / height + 0.06,
        top=1 - 0.45 / height,
        hspace=0.45,
        wspace=0.22,
    )
    _save(fig, folder / "histograms.png")
    return ["histograms.png"]


def tradeoff_metrics(frame: Any) -> tuple[str, str] | None:
    """(x, y) of the trade-off figure: n_up against x_rms when n_up varies (event-triggered),
    else x_rms against min_state_margin."""

    def varies(c: str) -> bool:
        return c in frame and frame[c].nunique(dropna=True) > 1

    for pair in (("n_up", "x_rms"), ("x_rms", "min_state_margin"), ("x_rms", "max_dev_nominal")):
        if all(c in frame for c in pair) and varies(pair[0]):
            return pair
    return None


def tradeoff(
    frame: Any, folder: Path, name: str, grid_keys: list[str], pair: tuple[str, str],
    state_units: list[str],
) -> str:  # fmt: skip
    """tradeoff.png: metric y against metric x, every run coloured by the first grid key's
    value, the median of each grid point as a large marker."""
    import matplotlib

    fig = _figure(6.4, 4.4)
    ax = fig.add_subplot()
    key, text = grid_keys[0], labels(state_units)
    values = list(dict.fromkeys(frame[key].tolist()))
    cmap = matplotlib.colormaps["viridis"]
    # a run is drawn where both its values are finite, each moved into its axis's range
    x_all, y_all = (frame[c].to_numpy(dtype=float) for c in pair)
    both = np.isfinite(x_all) & np.isfinite(y_all)
    axes = [AxisRange.of(v[both]) for v in (x_all, y_all)]
    for j, value in enumerate(values):
        colour = cmap(j / max(1, len(values) - 1))
        member = (frame[key] == value).to_numpy() & both
        if axes[0] is None or axes[1] is None or not member.any():
            continue
        x, y = axes[0].clip(x_all[member]), axes[1].clip(y_all[member])
        ax.scatter(x, y, s=10, alpha=0.35, color=colour)
        ax.scatter(
            [np.median(x)],
            [np.median(y)],
            s=70,
            marker="D",
            color=colour,
            edgecolor="black",
            linewidth=0.6,
            label=f"{key} = {value}",
        )
    ax.set_xlabel(text.get(pair[0], pair[0]))
    ax.set_ylabel(text.get(pair[1], pair[1]))
    others = f" (other grid keys: {', '.join(grid_keys[1:])})" if len(grid_keys) > 1 else ""
    ax.set_title(f"{name}: {pair[1]} against {pair[0]} over {key}{others}", fontsize=10)
    notes = [f"{c}: {a.note}" for c, a in zip(pair, axes, strict=True) if a is not None and a.note]
    if not both.all():
        notes.append(f"{int((~both).sum())} runs without finite values of both not drawn")
    if notes:
        ax.text(0.01, 0.01, "; ".join(notes), transform=ax.transAxes, **NOTE, va="bottom")
    if both.any():
        ax.legend(fontsize=8, title="median per value", title_fontsize=8)
    fig.subplots_adjust(left=0.12, right=0.97, bottom=0.12, top=0.92)
    _save(fig, folder / "tradeoff.png")
    return "tradeoff.png"


# -- provenance -----------------------------------------------------------------------------


__all__ = [
    "counts", "histograms", "is_timing", "reason", "summary", "table", "tradeoff",
    "tradeoff_metrics", "violations", "write_json", "write_table",
]  # fmt: skip
