"""Figures fit for a paper from a run's trace, for any number of states n and inputs m.

Plotting reads a trace (a dict of arrays, one row per physics sample) and a ``FigureInfo``
(names, units, bounds); it never reaches back into a controller. Headless (Agg backend).

- ``states.png``: one panel per state: the plant x (solid), the nominal trajectory x_nom
  (dashed grey), the reference x_ref (dotted), the true state bounds (red) and the innermost
  tightened MPC bounds (dashed orange); the MPC update instants as ticks along the bottom;
  with a sensing stage, the state the controller measured, x_meas (thin, light).
- ``tracking.png`` (with a reference only): per state the tracking error |x - x_ref| on a log
  axis with its RMS over the run (the arm's millirad errors beside its radian motion).
- ``input.png``: one panel per input: the applied u (thin black), u_mpc (blue), u_ism as a
  moving min-max envelope with its moving mean (green), the true input bounds (red) and the
  MPC's own input bound (dashed blue); MPC instants as ticks.
- ``updates.png``: the deviation |x - x_nom| (or, event-triggered, the sensor's trigger error
  against its threshold on a log axis) above the update / transmission flags.
- ``sliding.png``: per input channel, the sliding variable sigma and u_ism (moving mean and
  envelope) against -w_m, with the ISM's allocated bound +-u_ism_bound when given; behind an
  inner loop (the arm) v_ISM against -eta in the joint's acceleration unit, the whole matched
  uncertainty it cancels (friction, damping, payload and inertia errors), not the friction
  alone; the multirate residual monitor (|d - d_hat|, a norm over the state's components,
  against its bound, log axis) in a last panel.

Every figure carries ``FigureInfo.title`` as its suptitle and one figure legend under the
t axis, so no legend covers data.
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path

import numpy as np
from matplotlib.figure import Figure

from mpcism_mj.running.plot_parts import (
    C_BOUND,
    C_MEAS,
    C_MPC,
    C_NOM,
    C_PLANT,
    C_REF,
    C_TIGHT,
    C_UPDATE,
    DPI,
    L_ERROR,
    L_ISMBOUND,
    L_MEAS,
    L_MPCBOUND,
    L_NOM,
    L_PLANT,
    L_REF,
    L_RMS,
    L_TIGHT,
    L_U,
    L_UBOUND,
    L_UMPC,
    L_UPDATE,
    L_WM,
    L_XBOUND,
    Trace,
    axis_label,
    bounds_of,
    check_width,
    columns,
    common_unit,
    envelope,
    finish_figure,
    hlines,
    log_if_positive,
    new_figure,
    plt,
    positive,
    save_figure,
    time_axis,
    update_ticks,
    window,
)
from mpcism_mj.running.signals import accel_units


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
    return save_figure(_states_figure(trace, info), path)


def inputs(trace: Trace, info: FigureInfo, path: Path | str) -> Path:
    """Write the input figure (one panel per input) to ``path``."""
    return save_figure(_inputs_figure(trace, info), path)


def updates(trace: Trace, info: FigureInfo, path: Path | str) -> Path | None:
    """Write the update figure to ``path``; None when the trace has no update information."""
    fig = _updates_figure(trace, info)
    return None if fig is None else save_figure(fig, path)


def sliding(trace: Trace, info: FigureInfo, path: Path | str) -> Path | None:
    """Write the sliding-mode figure to ``path``; None when the ISM is off (no sigma/u_ism)."""
    fig = _sliding_figure(trace, info)
    return None if fig is None else save_figure(fig, path)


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
    written = []
    for name, build in _builders().items():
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


def figures(trace: Trace, info: FigureInfo) -> list[Figure]:
    """The figures of ``all_figures``, open and unsaved (a notebook shows them; the caller
    closes them)."""
    built = (build(trace, info) for build in _builders().values())
    return [fig for fig in built if fig is not None]


def _builders() -> dict[str, Callable[[Trace, FigureInfo], Figure | None]]:
    return {
        "states": _states_figure,
        "tracking": _tracking_figure,
        "input": _inputs_figure,
        "updates": _updates_figure,
        "sliding": _sliding_figure,
    }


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
    t, x = time_axis(trace), columns(trace, "x")
    n = check_width(x, info.state_names, info.state_units, "x", "state")
    x_nom, x_ref = columns(trace, "x_nom"), columns(trace, "x_ref")
    x_meas = columns(trace, "x_meas")
    bounds = bounds_of(info.x_bounds, n, "x_bounds")
    tight = None if info.x_tight is None else bounds_of(info.x_tight, n, "x_tight")
    fig, axes = new_figure(n, info.title)
    for j, ax in enumerate(axes):
        if x_meas is not None:
            ax.plot(t, x_meas[:, j], color=C_MEAS, lw=0.6, alpha=0.7, label=L_MEAS, zorder=2)
        ax.plot(t, x[:, j], color=C_PLANT, lw=1.2, label=L_PLANT, zorder=4)
        if x_nom is not None:
            ax.plot(t, x_nom[:, j], color=C_NOM, lw=1.2, ls="--", label=L_NOM, zorder=3)
        if x_ref is not None:
            ax.plot(t, x_ref[:, j], color=C_REF, lw=1.4, ls=":", label=L_REF, zorder=3)
        hlines(ax, bounds[j], color=C_BOUND, lw=0.9, ls="-", label=L_XBOUND)
        if tight is not None:
            hlines(ax, tight[j], color=C_TIGHT, lw=0.8, ls="--", label=L_TIGHT)
        update_ticks(ax, t, trace)
        ax.set_ylabel(axis_label(info.state_names[j], info.state_units[j]))
    return finish_figure(fig, axes, t)


def _tracking_figure(trace: Trace, info: FigureInfo) -> Figure | None:
    """Per state, the tracking error |x - x_ref| on a log axis (the arm's millirad errors are
    invisible beside its radian motion in the state figure); None without a reference."""
    x_ref = columns(trace, "x_ref")
    if x_ref is None:
        return None
    t, x = time_axis(trace), columns(trace, "x")
    n = check_width(x, info.state_names, info.state_units, "x", "state")
    error = np.abs(x - x_ref)
    fig, axes = new_figure(n, info.title)
    for j, ax in enumerate(axes):
        ax.plot(t, positive(error[:, j]), color=C_PLANT, lw=0.9, label=L_ERROR)
        rms = float(np.sqrt(np.mean(error[:, j] ** 2)))
        ax.axhline(rms, color=C_MPC, lw=0.9, ls="--", label=L_RMS)
        log_if_positive(ax)
        update_ticks(ax, t, trace)
        name = info.state_names[j]
        ax.set_ylabel(axis_label(f"|error| {name}", info.state_units[j]))
    return finish_figure(fig, axes, t)


def _inputs_figure(trace: Trace, info: FigureInfo) -> Figure:
    t, u = time_axis(trace), columns(trace, "u")
    m = check_width(u, info.input_names, info.input_units, "u", "input")
    u_mpc, u_ism = columns(trace, "u_mpc"), columns(trace, "u_ism")
    bounds = bounds_of(info.u_bounds, m, "u_bounds")
    mpc_bounds = (
        None if info.u_mpc_bounds is None else bounds_of(info.u_mpc_bounds, m, "u_mpc_bounds")
    )
    w, w_ms = window(t)
    fig, axes = new_figure(m, info.title)
    for j, ax in enumerate(axes):
        if u_ism is not None:
            envelope(ax, t, u_ism[:, j], w, w_ms)
        # u = u_mpc + u_ism chatters with u_ism: thin and under u_mpc, which must stay readable
        ax.plot(t, u[:, j], color=C_PLANT, lw=0.4, alpha=0.55, label=L_U, zorder=2)
        if u_mpc is not None:
            ax.plot(t, u_mpc[:, j], color=C_MPC, lw=1.8, label=L_UMPC, zorder=5)
        hlines(ax, bounds[j], color=C_BOUND, lw=0.9, ls="-", label=L_UBOUND)
        if mpc_bounds is not None:
            hlines(ax, mpc_bounds[j], color=C_MPC, lw=0.9, ls="--", label=L_MPCBOUND)
        update_ticks(ax, t, trace)
        ax.set_ylabel(axis_label(info.input_names[j], info.input_units[j]))
    return finish_figure(fig, axes, t)


def _updates_figure(trace: Trace, info: FigureInfo) -> Figure | None:
    has_trigger = "trigger_error" in trace
    has_update = "update" in trace
    if not (has_trigger or has_update):
        return None
    t = time_axis(trace)
    x, x_nom = columns(trace, "x"), columns(trace, "x_nom")
    top = has_trigger or x_nom is not None
    # The flags carry one bit each: half a panel is enough.
    ratios = [1.0] * int(top) + [0.5] * int(has_update)
    fig, axes = new_figure(len(ratios), info.title, ratios)
    if top:
        ax = axes[0]
        unit = common_unit(info.state_units)
        if has_trigger:
            ax.plot(
                t,
                positive(trace["trigger_error"]),
                color=C_PLANT,
                lw=1.0,
                label="trigger error $|\\hat{x} - x|$",
            )
            if "threshold" in trace:
                ax.plot(
                    t,
                    positive(trace["threshold"]),
                    color=C_BOUND,
                    lw=1.0,
                    ls="--",
                    label="threshold $\\max(\\varepsilon_1|x|, \\varepsilon_2)$",
                )
            log_if_positive(ax)
            ax.set_ylabel(axis_label("$|\\hat{x} - x|$", unit))
        else:
            dev = np.linalg.norm(x - x_nom, axis=1)
            ax.plot(t, dev, color=C_PLANT, lw=1.0, label="deviation $\\|x - \\hat{x}\\|_2$")
            ax.set_ylabel(axis_label("$\\|x - \\hat{x}\\|_2$", unit))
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
    return finish_figure(fig, axes, t)


def _sliding_figure(trace: Trace, info: FigureInfo) -> Figure | None:
    if "sigma" not in trace or "u_ism" not in trace:
        return None
    t = time_axis(trace)
    sigma, u_ism = columns(trace, "sigma"), columns(trace, "u_ism")
    m = check_width(u_ism, info.input_names, info.input_units, "u_ism", "input")
    w_m, u_ism_bound = columns(trace, "w_m"), columns(trace, "u_ism_bound")
    # Behind an inner loop the ISM acts on the joint accelerations: v_ISM against -eta, the
    # whole matched uncertainty it cancels (friction, damping, payload, inertia errors), in
    # the joints' acceleration units; on a plain plant u_ISM against -w_m.
    arm = "v_ism" in trace and "eta" in trace
    if arm:
        u_ism, w_m = columns(trace, "v_ism"), columns(trace, "eta")
        u_ism_bound = columns(trace, "v_ism_bound")
    units = accel_units(info.input_units) if arm else info.input_units
    ism_symbol = "$v_{\\mathrm{ISM}}$" if arm else "$u_{\\mathrm{ISM}}$"
    cancelled = "$-\\eta$ (matched uncertainty)" if arm else L_WM
    has_residual = "residual" in trace
    w, w_ms = window(t)
    symbol = info.sigma_label.split("=")[0].strip() or "σ"
    fig, axes = new_figure(2 * m + int(has_residual), info.title)
    for j in range(m):
        name, unit = info.input_names[j], units[j]
        ax_s, ax_u = axes[2 * j], axes[2 * j + 1]
        ax_s.plot(t, sigma[:, j], color=C_PLANT, lw=0.9, label=info.sigma_label)
        ax_s.axhline(0.0, color="0.6", lw=0.5, zorder=1)
        # The unit of sigma depends on G (or C), which the trace does not carry.
        ax_s.set_ylabel(symbol if m == 1 else f"{symbol}\n({name})")
        envelope(ax_u, t, u_ism[:, j], w, w_ms, ism_symbol)
        if w_m is not None:
            ax_u.plot(t, -w_m[:, j], color=C_PLANT, lw=1.0, ls="--", label=cancelled, zorder=5)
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
        ax_u.set_ylabel(axis_label(f"{ism_symbol} {name}", unit))
    if has_residual:
        ax = axes[-1]
        # 0 before the first ISM estimate: masked so the log axis keeps the observed values
        ax.plot(
            t,
            positive(trace["residual"]),
            color=C_MPC,
            lw=0.9,
            label="observed residual $|d - \\hat{d}|$",
        )
        if "residual_bound" in trace:
            ax.plot(
                t,
                positive(trace["residual_bound"]),
                color=C_BOUND,
                lw=1.0,
                ls="--",
                label="residual bound",
            )
        log_if_positive(ax)
        # |d - d_hat| is a norm over the state's components (d: the one-step state residual)
        ax.set_ylabel(axis_label("residual $|d - \\hat{d}|$", common_unit(info.state_units)))
    return finish_figure(fig, axes, t)
