"""What a margin search (``margin``) says: each point's verdict from its runs' rows, the
lines it prints, ``margin.md`` and ``margin.json`` (``docs/campaigns.md``, "Margin to
failure").

A run fails (``classify``) when it diverged or errored, or, by ``on``: 'violation', a true
constraint violated (status ``constraint_violated``, ``max_state_violation > 0`` or
``max_input_violation > 0``); 'alarm', the residual monitor's alarm (``report.ALARMS`` > 0).
"""

from __future__ import annotations

import math
from pathlib import Path
from typing import TYPE_CHECKING, Any

from mpcism_mj.campaign import report
from mpcism_mj.campaign.margin_search import Boundary, Margin, Point
from mpcism_mj.campaign.plan import PlannedRun, Spec, reproduce_command
from mpcism_mj.campaign.worker import write_atomic
from mpcism_mj.running import metric_units

if TYPE_CHECKING:
    from mpcism_mj.campaign.preflight import Prepared

FAILURE = {
    "violation": "a true constraint violated (status constraint_violated, max_state_violation "
    "> 0 or max_input_violation > 0), a divergence or an error",
    "alarm": "a residual-monitor alarm (mpc_residual_periods_above > 0 or "
    "residual_steps_above > 0), a divergence or an error",
}
# units of the keys a margin is usually searched over: {u} the input's, {q} the position's
UNITS = metric_units.CONFIG_UNITS
FORCE = {"m": "N", "rad": "N m"}  # the generalized force of a slide / hinge joint


def units_of(p: Prepared) -> dict[str, list[str]]:
    """The position and input units of the plan's plant, from its state units."""
    nq = len(p.units) // 2
    positions = list(dict.fromkeys(p.units[:nq]))
    return {"q": positions, "u": [FORCE.get(q, f"force per {q}") for q in positions]}


def unit(key: str, units: dict[str, list[str]]) -> str:
    """The unit of ``key`` for a label ('' when unknown: the controller file's units)."""
    text = UNITS.get(key) or UNITS.get(key.rpartition(".")[2]) or ""
    if key.startswith("sensing.") and key not in UNITS:
        text = ""
    return text.format(u=", ".join(units["u"]), q=", ".join(units["q"]))


def _bad(value: Any) -> bool:
    return isinstance(value, int | float) and not isinstance(value, bool) and value > 0


def classify(
    t: float,
    setting: Any,
    batch: list[PlannedRun],
    rows: dict[int, dict[str, Any]],
    on: str,
    spec: Spec,
) -> Point:
    """The point at t from its runs' rows (``rows`` by index): a run fails as the module
    docstring says; the command of the first failing run and of the first passing one."""
    counts = {"failed": 0, "violated": 0, "alarmed": 0, "diverged": 0, "errors": 0}
    failing = passing = None
    for run in batch:
        row = rows[run.index]
        status = str(row.get("status", ""))
        violated = "constraint_violated" in status.split("+") or any(
            _bad(row.get(c)) for c in ("max_state_violation", "max_input_violation")
        )
        alarmed = any(_bad(row.get(c)) for c in report.ALARMS)
        diverged, error = status.startswith("diverged"), status.startswith("error")
        failed = diverged or error or (violated if on == "violation" else alarmed)
        for name, hit in [("failed", failed), ("violated", violated), ("alarmed", alarmed)]:
            counts[name] += hit
        counts["diverged"] += diverged
        counts["errors"] += error
        if failed and failing is None:
            failing = reproduce_command(spec.config, run)
        if not failed and passing is None:
            passing = reproduce_command(spec.config, run)
    return Point(
        value=t,
        setting=setting,
        runs=len(batch),
        failed_runs=counts["failed"],
        violated=counts["violated"],
        alarmed=counts["alarmed"],
        diverged=counts["diverged"],
        errors=counts["errors"],
        failing_command=failing,
        passing_command=passing,
    )


def _v(value: float | None, u: str = "") -> str:
    if value is None or (isinstance(value, float) and math.isnan(value)):
        return "-"
    return f"{value:.6g}" + (f" {u}" if u else "")


def _setting(value: Any) -> str:
    if isinstance(value, list):
        return "[" + ", ".join(f"{v:.6g}" for v in value) + "]"
    return f"{value:.6g}" if isinstance(value, float) else str(value)


def progress_line(key: str, point: Point) -> str:
    """One line per evaluated point, on stderr."""
    verdict = "fails" if point.failed else "passes"
    counts = f"{point.failed_runs} of {point.runs} runs failed"
    return f"margin: {key} = {_setting(point.setting)}: {verdict} ({counts})"


def _ratio(value: float | None, m: Margin) -> str:
    """'x 3.75 the reference 1 N (assume.matched_amplitude)', or why there is no ratio."""
    ref = f"{_v(m.reference, m.unit)} ({m.reference_source})"
    if m.reference <= 0:
        return f"the reference {ref} is 0: no ratio, the value itself is the margin"
    return f"{_v(None if value is None else value / m.reference)} x the reference {ref}"


def verdict(m: Margin) -> list[str]:
    """The result in sentences: the failing and passing values, the margin, the warnings."""
    u = m.unit
    where = f" at {', '.join(f'{k} = {_setting(v)}' for k, v in m.over.items())}" if m.over else ""
    if m.failing is None:
        top = m.bracket[1]
        return [
            f"no failure of {m.key}{where} up to {_v(top, u)} ({_ratio(top, m)}; the top of "
            f"the search): the margin is at least that"
        ]
    passing = f"passes at {_v(m.passing, u)}" if m.passing is not None else "no passing value"
    if m.margin is not None:
        ratio = f"margin {_v(m.margin)} = the failing value / the reference"
        ratio += f" {_v(m.reference, u)} ({m.reference_source})"
    else:
        ratio = _ratio(m.failing, m)
    lines = [f"{m.key}{where} fails at {_v(m.failing, u)}, {passing}; {ratio}"]
    if m.lower_fails and m.points[0].value == m.reference:
        lines.append(
            f"the design fails within its assumption: {m.key} = {_v(m.reference, u)} "
            f"({m.reference_source}) already fails (margin < 1)"
        )
    elif m.lower_fails:
        lines.append(f"the lower end of the bracket, {_v(m.points[0].value, u)}, already fails")
    if m.passing is None:
        lowest = min(p.value for p in m.points)
        lines.append(f"no passing value found down to {_v(lowest, u)}: the margin is below that")
    return lines


def _md_table(header: list[str], rows: list[list[str]]) -> list[str]:
    lines = ["| " + " | ".join(header) + " |", "|" + " --- |" * len(header)]
    return lines + ["| " + " | ".join(r) + " |" for r in rows]


def _margin_md(m: Margin) -> list[str]:
    u = m.unit
    low, high = min(p.value for p in m.points), max(p.value for p in m.points)
    rows = [
        ["key", f"{m.key}" + (f" [{u}]" if u else "")],
        ["a run fails on", FAILURE[m.on]],
        ["runs per point", f"{m.runs_per_point} (a point fails if any run fails)"],
        ["smallest failing value", _v(m.failing, u)],
        ["largest passing value", _v(m.passing, u)],
        ["tolerance", f"{100 * m.tol:g} % of the failing value"],
        ["reference", f"{_v(m.reference, u)} ({m.reference_source})"],
        ["margin (failing / reference)", _v(m.margin)],
        ["searched", f"{_v(low, u)} to {_v(high, u)}, outcome: {m.outcome}"],
    ]
    lines = [*_md_table(["", ""], rows), "", *verdict(m), ""]
    lines += ["Points in the order evaluated:", ""]
    header = ["#", "value", "setting", "runs", "failed", "violated", "alarmed", "diverged"]
    header += ["errors", "verdict"]
    table = [
        [
            *(str(j), _v(p.value), _setting(p.setting), str(p.runs), str(p.failed_runs)),
            *(str(p.violated), str(p.alarmed), str(p.diverged), str(p.errors)),
            "fails" if p.failed else "passes",
        ]
        for j, p in enumerate(m.points)
    ]
    lines += _md_table(header, table)
    at = {p.value: p for p in m.points}
    commands = []
    if m.failing is not None and at[m.failing].failing_command:
        commands.append(f"# fails at {_v(m.failing, u)}\n{at[m.failing].failing_command}")
    if m.passing is not None and at[m.passing].passing_command:
        commands.append(f"# passes at {_v(m.passing, u)}\n{at[m.passing].passing_command}")
    if commands:
        lines += ["", "A run at each end (`mpcism-mj run`):", "", "```", *commands, "```"]
    return lines


def markdown(meta: dict[str, Any], result: Margin | Boundary, name: str) -> str:
    """margin.md: the command, the result, every point, a run at each end."""
    lines = [f"# Margin to failure: {name}", "", "```", meta["command"], "```", ""]
    margins = result.margins if isinstance(result, Boundary) else (result,)
    if isinstance(result, Boundary):
        b = result
        lines += [f"Failure boundary over {b.key}: the margin at each value.", ""]
        header = [f"{b.key}" + (f" [{b.unit}]" if b.unit else ""), "passing", "failing"]
        header += ["reference", "margin", "points"]
        rows = [
            [_v(v), _v(m.passing), _v(m.failing), _v(m.reference), _v(m.margin), str(len(m.points))]
            for v, m in zip(b.values, b.margins, strict=True)
        ]
        lines += _md_table(header, rows)
        lines += ["", "![margin_boundary.png](margin_boundary.png)", ""]
    for m in margins:
        if len(margins) > 1:
            lines += [f"## {', '.join(f'{k} = {_setting(v)}' for k, v in m.over.items())}", ""]
        lines += [*_margin_md(m), ""]
    lines.append(f"{meta['wall_s']:.1f} s on {meta['backend']}.")
    return "\n".join(lines) + "\n"


def write(folder: Path, meta: dict[str, Any], result: Margin | Boundary, name: str) -> None:
    """margin.json and margin.md into ``folder``."""
    report.write_json(folder / "margin.json", meta)
    write_atomic(folder / "margin.md", markdown(meta, result, name))


__all__ = ["FAILURE", "classify", "markdown", "progress_line", "unit", "units_of", "verdict"]
