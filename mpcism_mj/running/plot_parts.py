"""Building blocks of the run figures (``running/plots.py``): style, colours and labels,
the figure frame (stacked panels sharing t, one legend under them), reading a trace's
fields, bounds as horizontal lines, MPC instants as ticks, and the moving window that turns
the chattering u_ism into a min-max band and a mean.
"""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np
from matplotlib.axes import Axes
from matplotlib.figure import Figure
from numpy.lib.stride_tricks import sliding_window_view

Trace = Mapping[str, np.ndarray]

DPI = 120
WIDTH = 7.0  # [in]: a two-column paper's text width; the figure goes in at 100 %
PANEL_HEIGHT = 1.45  # [in] per panel
HEADER_HEIGHT = 1.25  # [in]: suptitle, legend and the t axis label
WINDOW_S = 0.02  # [s] moving window over u_ism: long enough to average out the chattering
LEGEND_COLUMNS = 4

STYLE = {
    "font.size": 9,
    "axes.labelsize": 9,
    "legend.fontsize": 8,
    "xtick.labelsize": 8,
    "ytick.labelsize": 8,
    "figure.titlesize": 10,
    "axes.linewidth": 0.6,
}

C_PLANT = "black"
C_NOM = "0.55"
C_REF = "tab:purple"
C_BOUND = "tab:red"
C_TIGHT = "tab:orange"
C_MPC = "tab:blue"
C_ISM = "tab:green"
C_UPDATE = "tab:blue"
C_MEAS = "tab:cyan"

L_PLANT = "plant $x$"
L_NOM = "nominal $\\hat{x}$"
L_MEAS = "measured $x_{\\mathrm{meas}}$"
L_REF = "reference $x_{\\mathrm{ref}}$"
L_XBOUND = "state bound"
L_TIGHT = "tightened (MPC)"
L_U = "applied $u$"
L_UMPC = "$u_{\\mathrm{MPC}}$"
L_UBOUND = "input bound"
L_MPCBOUND = "MPC bound"
L_WM = "$-w_m$"
L_ISMBOUND = "$\\pm$ ISM bound"
L_UPDATE = "MPC update"
L_ERROR = "tracking error $|x - x_{\\mathrm{ref}}|$"
L_RMS = "RMS over the run"


def new_figure(
    panels: int, title: str, ratios: list[float] | None = None
) -> tuple[Figure, list[Axes]]:
    """``panels`` stacked axes sharing t; height grows with the panels (``ratios`` in units
    of one panel)."""
    ratios = ratios or [1.0] * panels
    with plt.rc_context(STYLE):
        fig, axes = plt.subplots(
            panels,
            1,
            sharex=True,
            squeeze=False,
            layout="constrained",
            dpi=DPI,
            figsize=(WIDTH, HEADER_HEIGHT + PANEL_HEIGHT * sum(ratios)),
            gridspec_kw={"height_ratios": ratios},
        )
        fig.suptitle(title, fontsize=STYLE["figure.titlesize"])
    return fig, list(axes[:, 0])


def finish_figure(fig: Figure, axes: list[Axes], t: np.ndarray) -> Figure:
    """Grid, t axis and one de-duplicated figure legend under the panels.

    Under, not above: constrained layout places an "outside upper" legend over the suptitle.
    """
    for ax in axes:
        ax.grid(True, color="0.85", lw=0.5)
        ax.tick_params(labelsize=STYLE["xtick.labelsize"])
        ax.yaxis.label.set_size(STYLE["axes.labelsize"])
        ax.margins(x=0.0)
    if t.size > 1 and t[-1] > t[0]:
        axes[-1].set_xlim(t[0], t[-1])
    elif t.size == 1:  # a line through one sample draws nothing: show the sample as a dot
        for ax in axes:
            for line in ax.get_lines():
                if np.size(line.get_xdata()) == 1 and line.get_marker() in (None, "", "None"):
                    line.set_marker("o")
                    line.set_markersize(3)
    axes[-1].set_xlabel("t [s]", fontsize=STYLE["axes.labelsize"])
    handles, labels = {}, []
    for ax in axes:
        for h, lab in zip(*ax.get_legend_handles_labels(), strict=True):
            if lab not in handles:
                handles[lab] = h
                labels.append(lab)
    if labels:
        fig.legend(
            [handles[lab] for lab in labels],
            labels,
            loc="outside lower center",
            ncols=min(LEGEND_COLUMNS, len(labels)),
            frameon=False,
            fontsize=STYLE["legend.fontsize"],
            handlelength=2.2,
        )
    fig.align_ylabels(axes)
    return fig


def save_figure(fig: Figure, path: Path | str) -> Path:
    """Write ``fig`` to ``path`` (the format from its suffix) at ``DPI`` and close it."""
    path = Path(path)
    try:
        fig.savefig(path, dpi=DPI)
    finally:
        plt.close(fig)
    return path


def time_axis(trace: Trace) -> np.ndarray:
    """The trace's t (rows,) [s]; ValueError for an empty trace."""
    t = np.asarray(trace["t"], dtype=float).reshape(-1)
    if t.size == 0:
        raise ValueError("empty trace: 't' has no rows")
    return t


def columns(trace: Trace, key: str) -> np.ndarray | None:
    """The field as (rows, k); a 1-D field is one column. None when the trace lacks it."""
    if key not in trace:
        return None
    a = np.asarray(trace[key], dtype=float)
    return a.reshape(a.shape[0], -1)


def check_width(a: np.ndarray, names: tuple, units: tuple, key: str, what: str) -> int:
    """The columns k of the field ``key`` (rows, k), after checking that ``names`` and
    ``units`` give one entry per column (ValueError naming ``what``: 'state' or 'input')."""
    k = a.shape[1]
    if len(names) != k or len(units) != k:
        raise ValueError(
            f"trace '{key}' has {k} columns but FigureInfo gives {len(names)} {what} names "
            f"and {len(units)} units"
        )
    return k


def bounds_of(b: np.ndarray, k: int, name: str) -> np.ndarray:
    """``FigureInfo.<name>`` as a float array (k, 2) [lo, hi]; ValueError for another shape."""
    b = np.asarray(b, dtype=float)
    if b.shape != (k, 2):
        raise ValueError(f"FigureInfo.{name} must be ({k}, 2), got {b.shape}")
    return b


def hlines(ax: Axes, lo_hi: np.ndarray, label: str, **style) -> None:
    """The finite entries of ``lo_hi`` (2,) as horizontal lines, ``label`` on the first."""
    for v in lo_hi:
        if np.isfinite(v):  # an infinite bound is no constraint: nothing to draw
            ax.axhline(v, label=label, zorder=2, **style)
            label = "_nolegend_"


def update_ticks(ax: Axes, t: np.ndarray, trace: Trace) -> None:
    """MPC instants as ticks along the bottom edge: visible without hiding the data."""
    if "update" not in trace:
        return
    t_up = t[np.asarray(trace["update"]).reshape(-1) > 0]
    if t_up.size:
        ax.plot(
            t_up,
            np.full(t_up.size, 0.0),
            ls="none",
            marker=2,
            ms=5,
            mew=0.8,
            color=C_UPDATE,
            alpha=0.7,
            transform=ax.get_xaxis_transform(),
            clip_on=False,
            label=L_UPDATE,
            zorder=6,
        )


def envelope(
    ax: Axes,
    t: np.ndarray,
    y: np.ndarray,
    w: int,
    w_ms: float,
    symbol: str = "$u_{\\mathrm{ISM}}$",
) -> None:
    """u_ism (or ``symbol``'s signal) as its moving min-max band and moving mean: the raw
    signal chatters at the sampling rate and would paint a solid block over everything else."""
    lo, mean, hi = moving(y, w)
    span = f" ({w_ms:.3g} ms)" if w > 1 else ""
    ax.fill_between(
        t,
        lo,
        hi,
        color=C_ISM,
        alpha=0.22,
        lw=0,
        label=f"{symbol} min–max{span}",
        zorder=1,
    )
    ax.plot(t, mean, color=C_ISM, lw=1.3, label=f"{symbol} mean{span}", zorder=4)


def window(t: np.ndarray) -> tuple[int, float]:
    """Samples in WINDOW_S from the median t spacing, at least 1 and at most the trace
    length; and the window's duration in ms for the legend."""
    if t.size < 2:
        return 1, 0.0
    dt = float(np.median(np.diff(t)))
    if not np.isfinite(dt) or dt <= 0.0:
        return 1, 0.0
    w = int(np.clip(round(WINDOW_S / dt), 1, t.size))
    return w, 1e3 * w * dt


def moving(y: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Centred moving min, mean and max of y (rows,) over w samples, clipped at both ends."""
    y = np.asarray(y, dtype=float).reshape(-1)
    rows = y.size
    w = max(1, min(int(w), rows))
    left = (w - 1) // 2
    right = w - 1 - left
    # Repeating the end samples does not change a min or max, so min/max over the padded
    # window equal min/max over the window clipped to the trace.
    win = sliding_window_view(np.pad(y, (left, right), mode="edge"), w)
    # The mean is over the clipped window only (padding would weight the end samples).
    csum = np.concatenate(([0.0], np.cumsum(y)))
    i = np.arange(rows)
    a, b = np.maximum(i - left, 0), np.minimum(i + right + 1, rows)
    return win.min(axis=1), (csum[b] - csum[a]) / (b - a), win.max(axis=1)


def positive(y: np.ndarray) -> np.ndarray:
    """y with non-positive entries as NaN (gaps), so a log axis shows the rest."""
    y = np.asarray(y, dtype=float).reshape(-1)
    return np.where(y > 0.0, y, np.nan)


def log_if_positive(ax: Axes) -> None:
    # A log axis with no positive sample has no range: stay linear (e.g. 1-row traces).
    if any(np.any(np.isfinite(line.get_ydata())) for line in ax.get_lines()):
        ax.set_yscale("log")


def common_unit(units: tuple[str, ...]) -> str:
    """The unit of a norm over channels: theirs when they agree, else 'mixed units'."""
    return units[0] if len(set(units)) == 1 else "mixed units"


def axis_label(name: str, unit: str) -> str:
    """'name [unit]', the unit on its own line when the label would crowd a short panel."""
    sep = "\n" if len(name) + len(unit) > 18 else " "
    return f"{name}{sep}[{unit}]"
