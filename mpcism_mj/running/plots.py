"""Figures fit for a paper from a run's trace, for any number of states n and inputs m.

Plotting reads a trace (a dict of arrays, one row per physics sample) and a ``FigureInfo``
(names, units, bounds); it never reaches back into a controller. Headless (Agg backend).

- ``states.png``: one panel per state: the plant x (solid), the nominal trajectory x_nom
  (dashed grey), the reference x_ref (dotted), the true state bounds (red) and the innermost
  tightened MPC bounds (dashed orange); the MPC update instants as ticks along the bottom;
  with a sensing stage, the state the controller measured, x_meas (thin, light).
- ``input.png``: one panel per input: the applied u (thin black), u_mpc (blue), u_ism as a
  moving min-max envelope with its moving mean (green), the true input bounds (red) and the
  MPC's own input bound (dashed blue); MPC instants as ticks.
- ``updates.png``: the deviation |x - x_nom| (or, event-triggered, the sensor's trigger error
  against its threshold on a log axis) above the update / transmission flags.
- ``sliding.png``: per input channel, the sliding variable sigma and u_ism (moving mean and
  envelope) against -w_m, with the ISM's allocated bound +-u_ism_bound when given; the
  multirate residual monitor (residual against its bound, log axis) in a last panel.

Every figure carries ``FigureInfo.title`` as its suptitle and one figure legend under the
t axis, so no legend covers data.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass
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


@dataclass(frozen=True)
class FigureInfo:
    """What a trace does not carry: names, units, bounds and the run's title."""

    title: str  # e.g. "cart_ism_mpc · scheme ism_mpc · seed 0"
    state_names: tuple[str, ...]  # n names
    state_units: tuple[str, ...]  # n units
    input_names: tuple[str, ...]  # m names
    input_units: tuple[str, ...]  # m units
    x_bounds: np.ndarray  # (n, 2) true state bounds [lo, hi]; +-inf entries are not drawn
    u_bounds: np.ndarray  # (m, 2) true input bounds [lo, hi]
    x_tight: np.ndarray | None = None  # (n, 2) innermost tightened MPC bounds (k = N)
    u_mpc_bounds: np.ndarray | None = None  # (m, 2) the MPC's own input bound
    sigma_label: str = "Σ"  # "Σ = G x − φ" (continuous ISM) or "s = C (x − x̂)" (discrete)


# ---------------------------------------------------------------------------------------------
# public API: each writes one PNG and closes its figure


def states(trace: Trace, info: FigureInfo, path: Path | str) -> Path:
    """Write the state figure (one panel per state) to ``path``."""
    return _save(_states_figure(trace, info), path)


def inputs(trace: Trace, info: FigureInfo, path: Path | str) -> Path:
    """Write the input figure (one panel per input) to ``path``."""
    return _save(_inputs_figure(trace, info), path)


def updates(trace: Trace, info: FigureInfo, path: Path | str) -> Path | None:
    """Write the update figure to ``path``; None when the trace has no update information."""
    fig = _updates_figure(trace, info)
    return None if fig is None else _save(fig, path)


def sliding(trace: Trace, info: FigureInfo, path: Path | str) -> Path | None:
    """Write the sliding-mode figure to ``path``; None when the ISM is off (no sigma/u_ism)."""
    fig = _sliding_figure(trace, info)
    return None if fig is None else _save(fig, path)


FORMATS = ("png", "pdf", "svg")  # what ``--figures`` may ask for (matplotlib's backends)


def all_figures(
    trace: Trace,
    info: FigureInfo,
    folder: Path | str,
    formats: tuple[str, ...] = ("png",),
    dpi: float = DPI,
) -> list[Path]:
    """Write ``states``, ``input`` and, when they apply, ``updates`` and ``sliding`` into
    ``folder``, once per format of ``formats`` (``FORMATS``; PDF and SVG are vector, ``dpi``
    sets the raster images' resolution); return the paths written."""
    folder = Path(folder)
    folder.mkdir(parents=True, exist_ok=True)
    builders = (("states", _states_figure), ("input", _inputs_figure),
                ("updates", _updates_figure), ("sliding", _sliding_figure))  # fmt: skip
    written = []
    for name, build in builders:
        if not formats:
            break
        fig = build(trace, info)
        if fig is None:
            continue
        try:
            for fmt in formats:
                path = folder / f"{name}.{fmt}"
                fig.savefig(path, dpi=dpi)
                written.append(path)
        finally:
            plt.close(fig)
    return written


def parse_formats(text: str) -> tuple[str, ...]:
    """``--figures``: 'none', or formats separated by commas (``FORMATS``); a ValueError
    naming the one not known."""
    if text.strip() == "none":
        return ()
    formats = tuple(dict.fromkeys(f.strip().lower() for f in text.split(",")))
    for fmt in formats:
        if fmt not in FORMATS:
            raise ValueError(f"--figures: '{fmt}' is not one of {[*FORMATS, 'none']}")
    return formats


# ---------------------------------------------------------------------------------------------
# figure builders: return the Figure unsaved (the tests inspect it); the caller closes it


def _states_figure(trace: Trace, info: FigureInfo) -> Figure:
    t, x = _time(trace), _columns(trace, "x")
    n = _check_width(x, info.state_names, info.state_units, "x", "state")
    x_nom, x_ref = _columns(trace, "x_nom"), _columns(trace, "x_ref")
    x_meas = _columns(trace, "x_meas")
    bounds = _bounds(info.x_bounds, n, "x_bounds")
    tight = None if info.x_tight is None else _bounds(info.x_tight, n, "x_tight")
    fig, axes = _new_figure(n, info.title)
    for j, ax in enumerate(axes):
        if x_meas is not None:
            ax.plot(t, x_meas[:, j], color=C_MEAS, lw=0.6, alpha=0.7, label=L_MEAS, zorder=2)
        ax.plot(t, x[:, j], color=C_PLANT, lw=1.2, label=L_PLANT, zorder=4)
        if x_nom is not None:
            ax.plot(t, x_nom[:, j], color=C_NOM, lw=1.2, ls="--", label=L_NOM, zorder=3)
        if x_ref is not None:
            ax.plot(t, x_ref[:, j], color=C_REF, lw=1.4, ls=":", label=L_REF, zorder=3)
        _hlines(ax, bounds[j], color=C_BOUND, lw=0.9, ls="-", label=L_XBOUND)
        if tight is not None:
            _hlines(ax, tight[j], color=C_TIGHT, lw=0.8, ls="--", label=L_TIGHT)
        _update_ticks(ax, t, trace)
        ax.set_ylabel(_label(info.state_names[j], info.state_units[j]))
    return _finish(fig, axes, t)


def _inputs_figure(trace: Trace, info: FigureInfo) -> Figure:
    t, u = _time(trace), _columns(trace, "u")
    m = _check_width(u, info.input_names, info.input_units, "u", "input")
    u_mpc, u_ism = _columns(trace, "u_mpc"), _columns(trace, "u_ism")
    bounds = _bounds(info.u_bounds, m, "u_bounds")
    mpc_bounds = (
        None if info.u_mpc_bounds is None else _bounds(info.u_mpc_bounds, m, "u_mpc_bounds")
    )
    w, w_ms = _window(t)
    fig, axes = _new_figure(m, info.title)
    for j, ax in enumerate(axes):
        if u_ism is not None:
            _envelope(ax, t, u_ism[:, j], w, w_ms)
        # u = u_mpc + u_ism chatters with u_ism: thin and under u_mpc, which must stay readable
        ax.plot(t, u[:, j], color=C_PLANT, lw=0.4, alpha=0.55, label=L_U, zorder=2)
        if u_mpc is not None:
            ax.plot(t, u_mpc[:, j], color=C_MPC, lw=1.8, label=L_UMPC, zorder=5)
        _hlines(ax, bounds[j], color=C_BOUND, lw=0.9, ls="-", label=L_UBOUND)
        if mpc_bounds is not None:
            _hlines(ax, mpc_bounds[j], color=C_MPC, lw=0.9, ls="--", label=L_MPCBOUND)
        _update_ticks(ax, t, trace)
        ax.set_ylabel(_label(info.input_names[j], info.input_units[j]))
    return _finish(fig, axes, t)


def _updates_figure(trace: Trace, info: FigureInfo) -> Figure | None:
    has_trigger = "trigger_error" in trace
    has_update = "update" in trace
    if not (has_trigger or has_update):
        return None
    t = _time(trace)
    x, x_nom = _columns(trace, "x"), _columns(trace, "x_nom")
    top = has_trigger or x_nom is not None
    # The flags carry one bit each: half a panel is enough.
    ratios = [1.0] * int(top) + [0.5] * int(has_update)
    fig, axes = _new_figure(len(ratios), info.title, ratios)
    if top:
        ax = axes[0]
        unit = _common_unit(info.state_units)
        if has_trigger:
            ax.plot(
                t,
                _positive(trace["trigger_error"]),
                color=C_PLANT,
                lw=1.0,
                label="trigger error $|\\hat{x} - x|$",
            )
            if "threshold" in trace:
                ax.plot(
                    t,
                    _positive(trace["threshold"]),
                    color=C_BOUND,
                    lw=1.0,
                    ls="--",
                    label="threshold $\\max(\\varepsilon_1|x|, \\varepsilon_2)$",
                )
            _log_if_positive(ax)
            ax.set_ylabel(_label("$|\\hat{x} - x|$", unit))
        else:
            dev = np.linalg.norm(x - x_nom, axis=1)
            ax.plot(t, dev, color=C_PLANT, lw=1.0, label="deviation $\\|x - \\hat{x}\\|_2$")
            ax.set_ylabel(_label("$\\|x - \\hat{x}\\|_2$", unit))
    if has_update:
        ax = axes[-1]
        flags = np.asarray(trace["update"]).reshape(-1) > 0
        t_up = t[flags]
        if t_up.size:
            markers, stems, _ = ax.stem(
                t_up,
                np.ones(t_up.size),
                basefmt=" ",
                label=f"{L_UPDATE} / transmission ({t_up.size})",
            )
            plt.setp(stems, color=C_UPDATE, lw=0.8)
            plt.setp(markers, color=C_UPDATE, ms=2.5)
        ax.set_ylim(0.0, 1.25)
        ax.set_yticks([0, 1])
        ax.set_ylabel("update\n[0/1]")
    return _finish(fig, axes, t)


def _sliding_figure(trace: Trace, info: FigureInfo) -> Figure | None:
    if "sigma" not in trace or "u_ism" not in trace:
        return None
    t = _time(trace)
    sigma, u_ism = _columns(trace, "sigma"), _columns(trace, "u_ism")
    m = _check_width(u_ism, info.input_names, info.input_units, "u_ism", "input")
    w_m, u_ism_bound = _columns(trace, "w_m"), _columns(trace, "u_ism_bound")
    has_residual = "residual" in trace
    w, w_ms = _window(t)
    symbol = info.sigma_label.split("=")[0].strip() or "σ"
    fig, axes = _new_figure(2 * m + int(has_residual), info.title)
    for j in range(m):
        name, unit = info.input_names[j], info.input_units[j]
        ax_s, ax_u = axes[2 * j], axes[2 * j + 1]
        ax_s.plot(t, sigma[:, j], color=C_PLANT, lw=0.9, label=info.sigma_label)
        ax_s.axhline(0.0, color="0.6", lw=0.5, zorder=1)
        # The unit of sigma depends on G (or C), which the trace does not carry.
        ax_s.set_ylabel(symbol if m == 1 else f"{symbol}\n({name})")
        _envelope(ax_u, t, u_ism[:, j], w, w_ms)
        if w_m is not None:
            ax_u.plot(t, -w_m[:, j], color=C_PLANT, lw=1.0, ls="--", label=L_WM, zorder=5)
        if u_ism_bound is not None:
            for sign in (1.0, -1.0):
                ax_u.plot(
                    t,
                    sign * u_ism_bound[:, j],
                    color=C_BOUND,
                    lw=0.8,
                    ls=":",
                    label=L_ISMBOUND,
                    zorder=3,
                )
        ax_u.set_ylabel(_label(f"$u_{{\\mathrm{{ISM}}}}$ {name}", unit))
    if has_residual:
        ax = axes[-1]
        # 0 before the first ISM estimate: masked so the log axis keeps the observed values
        ax.plot(
            t,
            _positive(trace["residual"]),
            color=C_MPC,
            lw=0.9,
            label="observed residual $|d - \\hat{d}|$",
        )
        if "residual_bound" in trace:
            ax.plot(
                t,
                _positive(trace["residual_bound"]),
                color=C_BOUND,
                lw=1.0,
                ls="--",
                label="residual bound",
            )
        _log_if_positive(ax)
        ax.set_ylabel(_label("residual", _common_unit(info.input_units)))
    return _finish(fig, axes, t)


# ---------------------------------------------------------------------------------------------
# helpers


def _new_figure(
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


def _finish(fig: Figure, axes: list[Axes], t: np.ndarray) -> Figure:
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


def _save(fig: Figure, path: Path | str) -> Path:
    path = Path(path)
    try:
        fig.savefig(path, dpi=DPI)
    finally:
        plt.close(fig)
    return path


def _time(trace: Trace) -> np.ndarray:
    t = np.asarray(trace["t"], dtype=float).reshape(-1)
    if t.size == 0:
        raise ValueError("empty trace: 't' has no rows")
    return t


def _columns(trace: Trace, key: str) -> np.ndarray | None:
    """The field as (rows, k); a 1-D field is one column. None when the trace lacks it."""
    if key not in trace:
        return None
    a = np.asarray(trace[key], dtype=float)
    return a.reshape(a.shape[0], -1)


def _check_width(a: np.ndarray, names: tuple, units: tuple, key: str, what: str) -> int:
    k = a.shape[1]
    if len(names) != k or len(units) != k:
        raise ValueError(
            f"trace '{key}' has {k} columns but FigureInfo gives {len(names)} {what} names "
            f"and {len(units)} units"
        )
    return k


def _bounds(b: np.ndarray, k: int, name: str) -> np.ndarray:
    b = np.asarray(b, dtype=float)
    if b.shape != (k, 2):
        raise ValueError(f"FigureInfo.{name} must be ({k}, 2), got {b.shape}")
    return b


def _hlines(ax: Axes, lo_hi: np.ndarray, label: str, **style) -> None:
    for v in lo_hi:
        if np.isfinite(v):  # an infinite bound is no constraint: nothing to draw
            ax.axhline(v, label=label, zorder=2, **style)
            label = "_nolegend_"


def _update_ticks(ax: Axes, t: np.ndarray, trace: Trace) -> None:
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


def _envelope(ax: Axes, t: np.ndarray, y: np.ndarray, w: int, w_ms: float) -> None:
    """u_ism as its moving min-max band and moving mean: the raw signal chatters at the
    sampling rate and would paint a solid block over everything else."""
    lo, mean, hi = _moving(y, w)
    span = f" ({w_ms:.3g} ms)" if w > 1 else ""
    ax.fill_between(
        t,
        lo,
        hi,
        color=C_ISM,
        alpha=0.22,
        lw=0,
        label=f"$u_{{\\mathrm{{ISM}}}}$ min–max{span}",
        zorder=1,
    )
    ax.plot(t, mean, color=C_ISM, lw=1.3, label=f"$u_{{\\mathrm{{ISM}}}}$ mean{span}", zorder=4)


def _window(t: np.ndarray) -> tuple[int, float]:
    """Samples in WINDOW_S from the median t spacing, at least 1 and at most the trace
    length; and the window's duration in ms for the legend."""
    if t.size < 2:
        return 1, 0.0
    dt = float(np.median(np.diff(t)))
    if not np.isfinite(dt) or dt <= 0.0:
        return 1, 0.0
    w = int(np.clip(round(WINDOW_S / dt), 1, t.size))
    return w, 1e3 * w * dt


def _moving(y: np.ndarray, w: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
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


def _positive(y: np.ndarray) -> np.ndarray:
    """y with non-positive entries as NaN (gaps), so a log axis shows the rest."""
    y = np.asarray(y, dtype=float).reshape(-1)
    return np.where(y > 0.0, y, np.nan)


def _log_if_positive(ax: Axes) -> None:
    # A log axis with no positive sample has no range: stay linear (e.g. 1-row traces).
    if any(np.any(np.isfinite(line.get_ydata())) for line in ax.get_lines()):
        ax.set_yscale("log")


def _common_unit(units: tuple[str, ...]) -> str:
    """The unit of a norm over channels: theirs when they agree, else 'mixed units'."""
    return units[0] if len(set(units)) == 1 else "mixed units"


def _label(name: str, unit: str) -> str:
    """'name [unit]', the unit on its own line when the label would crowd a short panel."""
    sep = "\n" if len(name) + len(unit) > 18 else " "
    return f"{name}{sep}[{unit}]"
