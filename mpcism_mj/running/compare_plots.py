"""The comparison figure (``comparison.png`` of ``mpcism-mj compare``) as small multiples.

Reads rows of (``label``, ``stack``, ``result``), one per variant (``compare.Row``); never a
controller. Two blocks under one title and one figure legend:

- **Above, one panel per state (the cart) or per joint (the arm), every variant a line.**
  The arm's panels show the tracking error |q - q_ref| [mrad] on a log axis: the variants'
  errors differ by orders of magnitude (computed-torque PD against ISM), which a log axis
  keeps apart on one scale per joint, so a reviewer ranks the variants at a glance; small
  multiples would put each variant on its own scale and the ranking in the tick labels. The
  cart's panels show the states with their bounds, as the paper's Fig. 2 does.
- **Below, a grid: a row per variant, a column per input** (the arm's joint torques, as
  their moving mean over ``window_s``: the sign ISM's switching would cover the rest, the
  peaks are in the table; the cart's applied u and u_MPC). The panels of a column share
  their y axis, fitted to the column's data (not to the limits), so a column compares the
  variants on one scale; all panels share t.

A limit (state bound, input limit) is drawn where it lies within its panel's data range
widened by ``LIMIT_REACH`` of it, and named with its value in the legend ("shoulder torque
limit ±80 N m"); a limit out of range is still given, in its column's title. Every axis
carries its unit.
"""

from __future__ import annotations

from collections.abc import Sequence
from typing import Any

import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure

from mpcism_mj.running.plot_parts import C_BOUND, C_PLANT, STYLE, moving, plt, positive

DPI = 110
WIDTH = 7.5  # [in]
TOP_HEIGHT = 1.9  # [in] the block of per-state / per-joint panels
ROW_HEIGHT = 0.85  # [in] per variant in the grid
HEADER_HEIGHT = 1.3  # [in] title, legend, t labels
LIMIT_REACH = 0.25  # a limit this fraction of the data range beyond it is still drawn


def _colours(count: int) -> list:
    cmap = plt.get_cmap("tab10" if count <= 10 else "tab20")
    return [cmap(i % cmap.N) for i in range(count)]


def _span(lo: float, hi: float) -> float:
    return hi - lo if hi > lo else max(abs(hi), 1.0) * 0.1


def limit_text(quantity: str, lo_hi: np.ndarray, unit: str) -> str:
    """'shoulder torque limit ±80 N m', or '... limits [-1, 2] N' when not symmetric."""
    lo, hi = (float(v) for v in lo_hi)
    if np.isfinite(lo) and np.isfinite(hi) and lo == -hi:
        return f"{quantity} limit ±{hi:g} {unit}"
    return f"{quantity} limits [{lo:g}, {hi:g}] {unit}"


def fit_with_limits(
    axes: Sequence[Axes], data: Sequence[np.ndarray], lo_hi: np.ndarray, label: str
) -> bool:
    """Set the shared y range of ``axes`` to their ``data`` and draw each finite limit of
    ``lo_hi`` (2,) that lies within LIMIT_REACH of that range (the legend entry ``label`` on
    the first); True when any was drawn."""
    values = np.concatenate([np.ravel(d) for d in data])
    values = values[np.isfinite(values)]
    lo, hi = (float(values.min()), float(values.max())) if values.size else (-1.0, 1.0)
    reach = LIMIT_REACH * _span(lo, hi)
    shown = [float(b) for b in lo_hi if np.isfinite(b) and lo - reach <= b <= hi + reach]
    lo, hi = min([lo, *shown]), max([hi, *shown])
    pad = 0.06 * _span(lo, hi)
    for ax in axes:
        for b in shown:
            ax.axhline(b, color=C_BOUND, lw=0.9, ls=":", label=label, zorder=2)
            label = "_nolegend_"
        ax.set_ylim(lo - pad, hi + pad)
    return bool(shown)


def _frame(
    rows: Sequence[Any], top: int, columns: int, title: str
) -> tuple[Figure, list[Axes], np.ndarray]:
    """The figure: ``top`` panels in a row above a (variants, ``columns``) grid."""
    with plt.rc_context(STYLE):
        fig = plt.figure(
            figsize=(WIDTH, HEADER_HEIGHT + TOP_HEIGHT + ROW_HEIGHT * len(rows)),
            layout="constrained",
            dpi=DPI,
        )
        upper, lower = fig.subfigures(
            2, 1, height_ratios=[TOP_HEIGHT, ROW_HEIGHT * len(rows)], hspace=0.02
        )
        top_axes = list(upper.subplots(1, top, squeeze=False, sharex=True)[0])
        grid = lower.subplots(len(rows), columns, squeeze=False, sharex=True, sharey="col")
        fig.suptitle(title, fontsize=STYLE["figure.titlesize"])
    # t is shared within each block; across the two subfigures each block gets the same
    # limits instead (an axis shared across subfigures redraws the figure on every change)
    return fig, top_axes, grid


def _finish(fig: Figure, top_axes: list[Axes], grid: np.ndarray, rows: Sequence[Any]) -> Figure:
    """Grids, t labels, the variants' names beside their rows, one de-duplicated legend."""
    t = np.asarray(rows[0].result.trace["t"], dtype=float)
    for ax in [*top_axes, *grid.ravel()]:
        ax.grid(True, color="0.85", lw=0.5)
        ax.tick_params(labelsize=7)
        ax.yaxis.label.set_size(7)
    if t.size > 1 and t[-1] > t[0]:
        top_axes[0].set_xlim(t[0], t[-1])
        grid[0, 0].set_xlim(t[0], t[-1])
    for ax in top_axes:
        ax.set_xlabel("t [s]", fontsize=8)
    for ax in grid[:-1].ravel():
        ax.tick_params(labelbottom=False)
    for ax in grid[-1]:
        ax.set_xlabel("t [s]", fontsize=8)
    handles: dict[str, Any] = {}
    for ax in [*top_axes, *grid.ravel()]:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            handles.setdefault(lab, h)
    fig.legend(
        list(handles.values()),
        list(handles),
        loc="outside lower center",
        ncols=3,
        frameon=False,
        fontsize=STYLE["legend.fontsize"],
    )
    return fig


def _name_rows(grid: np.ndarray, rows: Sequence[Any], ylabels: Sequence[str]) -> None:
    """Each row's variant in its first panel's top left corner (a name beside the row would
    take a column of its own); each column's quantity and unit on its y axes."""
    for i, row in enumerate(rows):
        grid[i, 0].text(
            0.01,
            0.93,
            row.label,
            transform=grid[i, 0].transAxes,
            ha="left",
            va="top",
            fontsize=7,
            bbox={"facecolor": "white", "alpha": 0.8, "lw": 0, "pad": 1.0},
            zorder=7,
        )
        for j, ylabel in enumerate(ylabels):
            grid[i, j].set_ylabel(ylabel)


def arm_comparison(rows: Sequence[Any], window_s: float) -> Figure:
    """The manipulator's comparison (module docstring): the tracking error per joint, every
    variant a line, over the grid of the joint torques' moving means (variants x joints)."""
    stack = rows[0].stack
    info, nq = stack.info, stack.info.nq
    joints = [info.state_names[j].split()[0] for j in range(nq)]
    title = f"{stack.config.name}: manipulator stacks, seed {stack.config.sim.seed}"
    fig, top, grid = _frame(rows, nq, nq, title)
    torques: list[list[np.ndarray]] = [[] for _ in range(nq)]
    for i, (row, colour) in enumerate(zip(rows, _colours(len(rows)), strict=True)):
        tr = row.result.trace
        t, x = np.asarray(tr["t"], dtype=float), np.asarray(tr["x"], dtype=float)
        x_ref = np.asarray(tr.get("x_ref", np.zeros_like(x)), dtype=float)
        window = max(1, round(window_s / row.stack.schedule.dt))
        for j in range(nq):
            # its moving max: the error's zero crossings would be spikes down a log axis
            error = moving(1e3 * np.abs(x[:, j] - x_ref[:, j]), window)[2]
            top[j].plot(t, positive(error), color=colour, lw=0.9, label=row.label)
            mean = moving(np.asarray(tr["u"], dtype=float)[:, j], window)[1]
            grid[i, j].plot(t, mean, color=colour, lw=0.9, label=row.label)
            torques[j].append(mean)
    ms = f"{window_s * 1e3:.0f} ms"
    for j, joint in enumerate(joints):
        top[j].set_yscale("log")
        top[j].set_ylabel(f"|{joint} error| [mrad]")
        top[j].set_title(f"{joint}: tracking error, {ms} moving max", fontsize=8)
        unit = info.input_units[j]
        label = limit_text(f"{joint} torque", stack.u_bounds[j], unit)
        drawn = fit_with_limits(grid[:, j], torques[j], stack.u_bounds[j], label)
        off = "" if drawn else f"\n({label}: off the axis)"
        grid[0, j].set_title(f"{joint} torque, {ms} moving mean{off}", fontsize=8)
    _name_rows(grid, rows, [f"torque [{u}]" for u in info.input_units[:nq]])
    return _finish(fig, top, grid, rows)


def cart_comparison(rows: Sequence[Any]) -> Figure:
    """The ISM variants' comparison (module docstring): every state, every variant a line,
    with the state bounds, over the grid of applied u and u_MPC (variants x inputs)."""
    stack = rows[0].stack
    info = stack.info
    n, m = len(info.state_names), len(info.input_names)
    title = f"{stack.config.name}: ISM variants, seed {stack.config.sim.seed}"
    fig, top, grid = _frame(rows, n, m, title)
    states: list[list[np.ndarray]] = [[] for _ in range(n)]
    inputs: list[list[np.ndarray]] = [[] for _ in range(m)]
    for i, (row, colour) in enumerate(zip(rows, _colours(len(rows)), strict=True)):
        tr = row.result.trace
        t, x = np.asarray(tr["t"], dtype=float), np.asarray(tr["x"], dtype=float)
        for j in range(n):
            top[j].plot(t, x[:, j], color=colour, lw=1.0, label=row.label)
            states[j].append(x[:, j])
        u = np.asarray(tr["u"], dtype=float).reshape(len(t), -1)
        u_mpc = tr.get("u_mpc")
        for j in range(m):
            ax = grid[i, j]
            ax.plot(t, u[:, j], color=C_PLANT, lw=0.4, alpha=0.6, label="applied $u$ (grey)")
            inputs[j].append(u[:, j])
            if u_mpc is not None:
                mpc = np.asarray(u_mpc, dtype=float).reshape(len(t), -1)[:, j]
                ax.plot(t, mpc, color=colour, lw=1.2, label=row.label)
                inputs[j].append(mpc)
    for j in range(n):
        name, unit = info.state_names[j], info.state_units[j]
        label = limit_text(name, stack.x_bounds[j], unit)
        drawn = fit_with_limits([top[j]], states[j], stack.x_bounds[j], label)
        top[j].set_title(name + ("" if drawn else f"\n({label}: off the axis)"), fontsize=8)
        top[j].set_ylabel(f"{name} [{unit}]")
    for j in range(m):
        name, unit = info.input_names[j], info.input_units[j]
        label = limit_text(name, stack.u_bounds[j], unit)
        drawn = fit_with_limits(grid[:, j], inputs[j], stack.u_bounds[j], label)
        off = "" if drawn else f"\n({label}: off the axis)"
        grid[0, j].set_title(
            f"{name}: applied $u$ (grey), $u_{{\\mathrm{{MPC}}}}$ (colour){off}", fontsize=8
        )
    ylabels = [f"{info.input_names[j]} [{info.input_units[j]}]" for j in range(m)]
    _name_rows(grid, rows, ylabels)
    return _finish(fig, top, grid, rows)


__all__ = ["DPI", "arm_comparison", "cart_comparison", "fit_with_limits", "limit_text"]
