"""summary.md's tables of the metrics (``docs/campaigns.md``, Outputs): the design apart from
the outcomes, each with its unit, and the worst runs as distinct configurations.

**Design (the same in every run)**: a metric whose value is the same in every run (NaN
counting as one value) and that is not measured from the run (``metric_units.measured``):
periods, gamma, radii, bounds; listed once, with its value and unit. **Outcomes**: every
other numeric metric, with its percentiles (``PERCENTILES``) and unit; a measured metric
stays an outcome even when every run gave the same value (``max_state_violation`` = 0).
Units come from ``mpcism_mj.running.metric_units``; an undeclared one is '-'.

**Worst runs, distinct configurations**: a configuration is a start, the run's ``seed``
and its ``--vary`` values; with ``--grid`` one start runs at every grid point (common
random numbers), so it is listed once, at its worst grid point, with how many of its grid
points there are. Without a grid every run is its own configuration.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np

from mpcism_mj.running import metric_units

PERCENTILES = (0, 50, 90, 99, 100)


def fmt(value: Any) -> str:
    """A table cell: floats to 6 significant digits, None and NaN as '-'."""
    if value is None or (isinstance(value, float) and value != value):
        return "-"
    if isinstance(value, float | np.floating):
        return f"{value:.6g}"
    return str(value)


def md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    """A markdown table's lines."""
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    lines += ["| " + " | ".join(r) + " |" for r in rows]
    return lines


def percentile_rows(frame: Any, columns: list[str]) -> list[list[str]]:
    """Per column, the ``PERCENTILES`` of its finite values and their n."""
    rows = []
    for column in columns:
        values = frame[column].to_numpy(dtype=float)
        values = values[np.isfinite(values)]
        if values.size == 0:
            rows.append([column, *["-"] * len(PERCENTILES), "0"])
            continue
        with np.errstate(over="ignore", invalid="ignore"):  # between -1e308 and 1e308: inf
            ps = np.percentile(values, PERCENTILES)
        rows.append([column, *(fmt(float(p)) for p in ps), str(values.size)])
    return rows


class Units:
    """The units of a campaign's plant: ``state`` (n,) and ``input`` (m,) unit names."""

    def __init__(self, state: Sequence[str] = (), inputs: Sequence[str] = ()) -> None:
        self.state, self.inputs = tuple(state), tuple(inputs)

    def of(self, column: str) -> str:
        """A metric's unit, else a config key's, else '-' (never guessed)."""
        found = metric_units.unit(column, self.state, self.inputs)
        if found is None:
            found = metric_units.config_unit(column, self.state, self.inputs)
        return "-" if found is None else found


def same_in_every_run(frame: Any, column: str) -> bool:
    """Whether ``column`` has one value in every run (all NaN counts as one value)."""
    values = frame[column].to_numpy(dtype=float)
    nan = np.isnan(values)
    if nan.all():
        return True
    return not nan.any() and bool(np.all(values == values[0]))


def split(frame: Any, columns: list[str]) -> tuple[list[str], list[str]]:
    """(design, outcomes) of the metric ``columns`` (the module docstring's rule)."""
    design = [c for c in columns if not metric_units.measured(c) and same_in_every_run(frame, c)]
    return design, [c for c in columns if c not in design]


def design_section(frame: Any, columns: list[str], units: Units) -> list[str]:
    """'## Design (the same in every run)': each constant metric once, value and unit."""
    lines = ["## Design (the same in every run)", ""]
    if not columns:
        return [*lines, "No metric has the same value in every run."]
    lines += ["Metrics of the configuration that every run reported with the same value.", ""]
    rows = [[c, fmt(frame[c].iloc[0]), units.of(c)] for c in columns]
    return lines + md_table(["metric", "value", "unit"], rows)


def outcomes_section(frame: Any, columns: list[str], units: Units) -> list[str]:
    """'## Outcomes': the percentiles of each measured or varying metric, with its unit."""
    lines = ["## Outcomes", ""]
    lines += ["Percentiles over the runs of each metric measured in the run or that varies.", ""]
    rows = [[r[0], units.of(r[0]), *r[1:]] for r in percentile_rows(frame, columns)]
    header = ["metric", "unit", *(f"p{p}" for p in PERCENTILES), "n"]
    return lines + md_table(header, rows)


def configuration_keys(varied: list[str], grid_keys: list[str]) -> list[str]:
    """The columns that name a configuration apart from its grid point: seed, --vary keys."""
    return ["seed", *(k for k in varied if k not in grid_keys)]


def worst_distinct(
    frame: Any, column: str, largest: bool, varied: list[str], grid_keys: list[str], k: int = 5
) -> Any:
    """The ``k`` distinct configurations with the worst finite ``column``, each as its worst
    row, with ``grid points``: the runs of that configuration in ``frame``."""
    if column not in frame:
        return frame.iloc[0:0]
    keys = configuration_keys(varied, grid_keys)
    sizes = frame.groupby(keys, sort=False, dropna=False)["run"].transform("size")
    frame = frame.assign(**{"grid points": sizes})
    valid = frame[np.isfinite(frame[column].to_numpy(dtype=float))]
    ranked = valid.sort_values([column, "run"], ascending=[not largest, True], kind="stable")
    return ranked.drop_duplicates(subset=keys, keep="first").head(k)


__all__ = [
    "PERCENTILES",
    "Units",
    "configuration_keys",
    "design_section",
    "fmt",
    "md_table",
    "outcomes_section",
    "percentile_rows",
    "same_in_every_run",
    "split",
    "worst_distinct",
]
