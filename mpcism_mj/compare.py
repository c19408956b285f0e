"""Controller stacks side by side on one controller file, same seed and disturbance.

``mpcism-mj compare CONFIG [--out DIR] [--set KEY=VALUE ...]`` runs the variants below from
the same file (overrides applied to all), prints a table and writes ``comparison.md``,
``comparison.json`` and ``comparison.png`` into DIR. The variants differ only in the keys
listed; everything else (seed, x0, disturbance, MPC weights, rates) is the file's. Which
variants run depends on the file: a file with an inverse-dynamics inner loop (a manipulator,
``[inner_loop]``) gets the manipulator's stacks (``ARM_VARIANTS``, ``ARM_COLUMNS``: the
computed-torque PD baseline, inverse dynamics + MPC without and with ISM, the multirate and
the event-triggered schemes, docs/manipulator.md; the nonlinear MPC without and with ISM,
docs/nmpc.md); any other file the ISM variants
(``VARIANTS``, ``COLUMNS``: continuous-sign ISM vs discrete ISM vs no ISM).

Columns. x_RMS and Sigma_RMS as in Sec. 7 (Sigma is G x - phi for the sign ISM, s of (24)
for the discrete one, 0 without ISM: not the same quantity across schemes). Chattering is
the total variation of the applied u per second. The one-period residual is the largest
|x(t_{k+1}) - (A_T x(t_k) + B_T u_MPC(t_k))| over the MPC instants, the gap between the
plant and the MPC's own one-step prediction, computed the same way for every variant: it
is what the tightening (27) has to cover. Margins are min_j (x_max_j - |x_j|) and
u_bar - max |u| over the run.

Manipulator columns: per joint (shown "a / b"): tracking RMS and max |q - q_ref| [mrad], peak
and RMS applied torque [N m]; the smallest joint-range and velocity margins [rad, rad/s], the
steps where the commanded torque was beyond the limits, chattering (total variation of the
applied torque per second) [N m/s], the MPC periods whose residual exceeded gamma, MPC solves,
updates (state packets for the event-triggered scheme), in-loop solve times [us], the physics
steps with a joint or velocity bound exceeded and the real-time factor.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpcism_mj import baselines as baselines_mod
from mpcism_mj import config as config_mod
from mpcism_mj.control.inner_loop import InverseDynamicsLoop
from mpcism_mj.control.mpc import MPCDesign
from mpcism_mj.resources import controller_path
from mpcism_mj.running import compare_plots, provenance, results
from mpcism_mj.running import metrics as metrics_mod
from mpcism_mj.running.build import build
from mpcism_mj.running.loop import Result, simulate
from mpcism_mj.running.stack import Stack

# (label, scheme, overrides): the file's multirate-only sections are dropped for 'ism_mpc'.
VARIANTS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("no ISM", "multirate", ("ism.enabled=false",)),
    ("sign ISM, physics step", "ism_mpc", ("ism.variant='sign'", "rates.ism_period=0.0")),
    ("sign ISM, T_ism", "ism_mpc", ("ism.variant='sign'",)),
    ("discrete ISM, U_ism = ism.Umax", "multirate", ("allocation.table=[]",)),
    ("discrete ISM, allocation", "multirate", ()),
)

# Manipulator stacks. The multirate and event-triggered rows take the file's own settings
# if it has a section the scheme declared ([discrete_ism], [allocation]; [trigger],
# [network]: ``config.sections_of``), else these settings
# (those of controllers/arm_multirate.toml and arm_event_triggered.toml, with U_ism =
# ism.Umax per joint: an allocation table is per joint count).
# The multirate design on the arm: eta's change per ISM step is stated, as in
# arm_multirate.toml; gamma is derived per component with arm_tracking's box tightening
# (control/discrete_ism_box.py, docs/manipulator.md).
ARM_MULTIRATE = ("assume.matched_change=2.0",)
ARM_EVENT_TRIGGERED = ("trigger.eps1=0.02", "trigger.eps2=0.002", "trigger.nominal_input='mpc'")
ARM_VARIANTS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("computed-torque PD", "ism_mpc", ("inner_loop.outer='pd'",)),
    # untightened: the open-loop residual bound leaves no box (docs/manipulator.md)
    ("ID + MPC, no ISM", "ism_mpc", ("ism.enabled=false", "mpc.tighten=false")),
    ("ID + MPC/ISM", "ism_mpc", ()),
    ("ID + MPC/sign ISM", "ism_mpc", ("ism.variant='sign'",)),
    ("ID + multirate MPC/ISM", "multirate", ARM_MULTIRATE),
    ("ID + event-triggered MPC/ISM", "event_triggered", ARM_EVENT_TRIGGERED),
    # the nonlinear MPC baseline (issue 17, docs/nmpc.md): torques straight to the plant
    ("NMPC, no ISM", "nmpc", ("inner_loop.kind='none'", "ism.enabled=false")),
    ("NMPC/ISM", "nmpc", ("inner_loop.kind='none'",)),
)
TORQUE_WINDOW_S = 0.02  # [s] moving mean of the torques in the manipulator's figure

COLUMNS = (
    ("x_rms", "x_RMS", "{:.4f}"),
    ("sigma_rms", "Sigma_RMS", "{:.2e}"),
    ("u_tv_per_s", "chattering [N/s]", "{:.3g}"),
    ("period_residual", "1-period residual", "{:.2e}"),
    ("min_state_margin", "state margin", "{:.3f}"),
    ("min_input_margin", "input margin [N]", "{:.3f}"),
    ("mpc_fallbacks", "fallbacks", "{}"),
)


ARM_COLUMNS = (
    ("tracking_rms_joints", "tracking RMS [mrad]", "mrad"),
    ("max_tracking_error_joints", "max error [mrad]", "mrad"),
    ("peak_torque", "peak torque [N m]", "joints"),
    ("rms_torque", "RMS torque [N m]", "joints"),
    ("joint_limit_margin", "joint margin [rad]", "{:.3f}"),
    ("velocity_limit_margin", "velocity margin [rad/s]", "{:.3f}"),
    ("torque_saturation_steps", "torque sat. steps", "{}"),
    ("u_tv_per_s", "chattering [N m/s]", "{:.3g}"),
    ("mpc_residual_periods_above", "residual > gamma", "{}"),
    ("n_mpc_solves", "MPC solves", "{}"),
    ("n_up", "updates", "{}"),
    ("solve_median", "solve median [us]", "{:.0f}"),
    ("solve_p99", "solve p99 [us]", "{:.0f}"),
    ("state_violation_steps", "state violation steps", "{}"),
    ("rtf", "real-time factor", "{:.3g}"),
)


@dataclass
class Row:
    """One variant's run."""

    label: str
    overrides: tuple[str, ...]
    stack: Stack
    result: Result
    metrics: dict[str, Any]


def period_residual(stack: Stack, result: Result) -> float:
    """max_k |x(t_{k+1}) - (A_T x(t_k) + B_T u_MPC(t_k))| over the run's MPC instants."""
    every = stack.schedule.mpc_every
    d = stack.design
    # the MPC's own input: v_MPC [rad/s^2] behind an inner loop, u_MPC otherwise
    key = "v_mpc" if "v_mpc" in result.trace else "u_mpc"
    if not isinstance(d, MPCDesign) or key not in result.trace:
        return float("nan")  # no MPC, or a nonlinear one (no (A_T, B_T): docs/nmpc.md)
    x = result.trace["x"][::every]
    u = result.trace[key][::every]
    if len(x) < 2:
        return float("nan")
    predicted = x[:-1] @ d.A_d.T + u[:-1] @ d.B_d.T
    return float(np.linalg.norm(x[1:] - predicted, axis=1).max())


def variants_for(
    name_or_path: str, overrides: list[str] | None = None, baselines: bool = False
) -> tuple[tuple[str, str, tuple[str, ...]], ...]:
    """The variants for this file: the manipulator's behind an inner loop, else the ISM ones;
    with ``baselines`` the standard alternatives after them (``mpcism_mj.baselines``)."""
    base = config_mod.load(name_or_path, overrides)
    if base.inner_loop.kind == "none":
        return VARIANTS + (baselines_mod.BASELINES if baselines else ())
    raw = config_mod.read_toml(controller_path(name_or_path))
    out = []
    for label, scheme, extra in ARM_VARIANTS:
        if any(section in raw for section in config_mod.sections_of(scheme)):
            extra = ()  # the file's own settings for this scheme
        out.append((label, scheme, extra))
    return tuple(out) + (baselines_mod.ARM_BASELINES if baselines else ())


def run_variants(
    name_or_path: str, overrides: list[str] | None = None, baselines: bool = False
) -> list[Row]:
    """Build every variant first (so a bad input fails before any run), then run them.
    ``baselines``: the standard alternatives too, without their extra columns
    (``run_with_baselines``)."""
    stacks = []
    for label, scheme, extra in variants_for(name_or_path, overrides, baselines):
        config = config_mod.load(name_or_path, [*(overrides or []), *extra], scheme=scheme)
        stacks.append((label, (f"scheme='{scheme}'", *extra), build(config)))
    rows = []
    for label, extra, stack in stacks:
        result = simulate(stack)
        metrics = metrics_mod.compute(stack, result)
        metrics["period_residual"] = period_residual(stack, result)
        solve = metrics["mpc_solve_us"]
        metrics["solve_median"], metrics["solve_p99"] = solve["median"], solve["p99"]
        rows.append(Row(label, extra, stack, result, metrics))
    return rows


def run_with_baselines(
    name_or_path: str, overrides: list[str] | None = None, points: int | None = None
) -> tuple[list[Row], np.ndarray]:
    """The comparison with the baselines and their columns (``mpcism_mj.baselines``): the
    rows and the grid of starts (k, n) of the region column (``points`` values per state,
    default ``baselines.grid_points``)."""
    rows = run_variants(name_or_path, overrides, baselines=True)
    grid = baselines_mod.measure_all(rows, name_or_path, list(overrides or []), points)
    return rows, grid


def is_arm(rows: list[Row]) -> bool:
    """True for the manipulator's comparison (the stacks have an inverse-dynamics loop)."""
    return bool(rows) and isinstance(rows[0].stack.controller, InverseDynamicsLoop)


def _cell(value: Any, fmt: str) -> str:
    if value is None:
        return "-"
    if fmt in ("mrad", "joints"):
        scale, pattern = (1e3, "{:.2f}") if fmt == "mrad" else (1.0, "{:.1f}")
        return " / ".join(pattern.format(scale * v) for v in value)
    if isinstance(value, float) and value != value:
        return "-"
    return fmt.format(value)


def _columns(rows: list[Row]) -> tuple[tuple[str, str, str], ...]:
    return ARM_COLUMNS if is_arm(rows) else COLUMNS


def table(rows: list[Row]) -> str:
    """A Markdown table of the comparison columns."""
    columns = _columns(rows)
    head = "| variant | " + " | ".join(title for _, title, _ in columns) + " |"
    rule = "| --- |" + " ---: |" * len(columns)
    lines = [head, rule]
    for row in rows:
        if columns is COLUMNS:
            cells = [fmt.format(row.metrics[key]) for key, _, fmt in columns]
        else:
            # no design bound (untightened): nothing to exceed, so no count
            worst = row.metrics.get("mpc_residual_worst_ratio")
            unbounded = worst is None or worst != worst  # missing or NaN
            cells = [
                "-"
                if unbounded and key == "mpc_residual_periods_above"
                else _cell(row.metrics.get(key), fmt)
                for key, _, fmt in columns
            ]
        lines.append(f"| {row.label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(rows: list[Row], path: Path) -> Path:
    """comparison.png: every state of every variant above a grid of the applied inputs, a row
    per variant (``running/compare_plots.py``; the manipulator: ``arm_figure``)."""
    if is_arm(rows):
        return arm_figure(rows, path)
    return _save(compare_plots.cart_comparison(rows), path)


def arm_figure(rows: list[Row], path: Path) -> Path:
    """The manipulator's comparison: per joint the tracking error |q - q_ref| of every
    variant (log axis), above a grid of the joint torques (their moving mean over
    ``TORQUE_WINDOW_S``), a row per variant and a column per joint, with the torque limits
    (``running/compare_plots.py``)."""
    return _save(compare_plots.arm_comparison(rows, TORQUE_WINDOW_S), path)


def _save(fig: Any, path: Path) -> Path:
    from mpcism_mj.running.plots import plt  # the package's headless (Agg) pyplot

    try:
        fig.savefig(path, dpi=compare_plots.DPI)
    finally:
        plt.close(fig)
    return path


def write(rows: list[Row], out: Path, command: str, grid: np.ndarray | None = None) -> list[Path]:
    """comparison.md (command + table; with the baselines' ``grid``, their table first),
    comparison.json, comparison.png in ``out``, written into a folder that appears only
    when complete."""
    keys = [k for k, *_ in _columns(rows)]
    if grid is not None:
        keys += list(baselines_mod.COLUMNS)
    variants = {
        row.label: {
            "overrides": list(row.overrides),
            "config_hash": row.metrics["provenance"]["config_hash"],
            **{k: row.metrics.get(k) for k in keys},
        }
        for row in rows
    }
    data = {"command": command, "provenance": provenance.record(), "variants": variants}
    text = f"```\n{command}\n```\n\n"
    if grid is not None:
        data["region_grid"] = grid.tolist()
        text += f"## Baselines\n\n{baselines_mod.table(rows, grid)}\n\n## All columns\n\n"
    with results.atomic_folder(out) as folder:
        (folder / "comparison.md").write_text(f"{text}{table(rows)}\n")
        results.write_json(folder / "comparison.json", data)
        figure(rows, folder / "comparison.png")
    out = out.resolve()
    return [out / "comparison.md", out / "comparison.json", out / "comparison.png"]
