"""A finished campaign's figures: histograms.png of the headline metrics and, over a
``--grid``, tradeoff.png; a margin search's margin_boundary.png (``docs/campaigns.md``).

Any values are drawn, a diverged run's too: each axis shows the bulk of its values
(``AxisRange``: Tukey's fences), the others at its edge, and says so in a note on the panel.
Each figure is written atomically, as every campaign file.
"""

from __future__ import annotations

import io
import textwrap
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mpcism_mj.campaign.worker import write_atomic
from mpcism_mj.running import metric_units

if TYPE_CHECKING:
    from mpcism_mj.campaign.margin_search import Boundary

HISTOGRAMS = ("x_rms", "min_state_margin", "max_dev_nominal", "mpc_solve_us.median")
FENCE = 3.0  # a figure's axis shows the values within 3 interquartile ranges of the quartiles
LIMIT = 1e150  # |values| beyond this are at this, so that no range below overflows
RESOLUTION = 1e-9  # a relative range below this is one value to a figure
NOTE = {"fontsize": 6, "color": "tab:red", "wrap": True}  # what a figure could not show


def labels(state_units: list[str]) -> dict[str, str]:
    """Axis labels of the headline metrics, each with its unit from the one table of units
    (``running.metric_units``) for the plant's ``state_units``."""
    words = {
        "x_rms": "x_RMS per run",
        "min_state_margin": "min over t and j of the distance of x_j to its bound",
        "max_dev_nominal": "max |x − x_nom| per run",
        "mpc_solve_us.median": "median MPC solve time per run",
        "n_up": "n_up: MPC updates / transmissions per run",
        "sigma_rms": "Σ_RMS per run",
        "tracking_rms": "tracking RMS per run",
    }
    out = {}
    for name, text in words.items():
        unit = metric_units.unit(name, state_units)
        out[name] = text if unit is None else f"{text} [{unit}]"
    return out


def _figure(width: float = 6.0, height: float = 3.6, layout: str | None = None) -> Any:
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=(width, height), dpi=120, layout=layout)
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


def _grid_points(
    frame: Any, grid_keys: list[str] | tuple[str, ...], short: bool = False
) -> list[tuple[str, Any]]:
    """(label, rows mask) of each grid point in plan order ('key = v, ...', or 'v, ...' when
    ``short``); one unlabelled group without a grid."""
    if not grid_keys:
        return [("", np.ones(len(frame), dtype=bool))]
    groups = frame.groupby(list(grid_keys), sort=False, dropna=False).indices
    out = []
    for point, rows in groups.items():
        point = point if isinstance(point, tuple) else (point,)
        mask = np.zeros(len(frame), dtype=bool)
        mask[rows] = True
        parts = [str(v) if short else f"{k} = {v}" for k, v in zip(grid_keys, point, strict=True)]
        out.append((", ".join(parts), mask))
    return out


LINESTYLES = ("-", "--", ":", "-.")  # outlines that coincide stay visible


def histogram_figure(
    frame: Any, name: str, state_units: list[str], grid_keys: list[str] | tuple[str, ...] = ()
) -> Any:
    """The histograms' Figure: one panel per headline metric present (``HISTOGRAMS``).

    Without a grid, one filled histogram of the runs. With ``grid_keys``, one outline per
    grid point (colour and line style, a legend), each counting that point's runs: the N
    starts, each once, since every grid point runs the same N starts (common random
    numbers); the title says so. None when no headline metric has a finite value.
    """
    text = labels(state_units)
    points = _grid_points(frame, grid_keys)
    panels = []
    for column in HISTOGRAMS:
        if column in frame:
            values = frame[column].to_numpy(dtype=float)
            axis = AxisRange.of(values)
            if axis is not None:
                panels.append((column, axis, values))
    if not panels:
        return None
    rows = (len(panels) + 1) // 2
    fig = _figure(9.0, 0.9 + 2.6 * rows, layout="constrained")
    import matplotlib

    cmap = matplotlib.colormaps["viridis"]
    for j, (column, axis, values) in enumerate(panels):
        ax = fig.add_subplot(rows, 2, j + 1)
        size = max(int(mask.sum()) for _, mask in points)
        bins = min(50, max(5, int(np.sqrt(size)) * 2))
        edges = np.linspace(axis.lo, axis.hi, bins + 1)
        for g, (label, mask) in enumerate(points):
            counts, _ = np.histogram(axis.clip(values[mask]), bins=edges)
            if not grid_keys:
                ax.stairs(counts, edges, fill=True, color="tab:blue", edgecolor="white")
                continue
            colour = cmap(g / max(1, len(points) - 1))
            style = LINESTYLES[g % len(LINESTYLES)]
            width = 2.4 - 1.4 * g / max(1, len(points) - 1)
            ax.stairs(counts, edges, color=colour, linestyle=style, linewidth=width, label=label)
        ax.set_xlabel(text.get(column, column), fontsize=8)
        ax.set_ylabel("runs" if not grid_keys else "starts", fontsize=8)
        ax.tick_params(labelsize=7)
        ax.yaxis.get_major_locator().set_params(integer=True)
        if axis.note:
            ax.text(0.98, 0.96, axis.note, transform=ax.transAxes, **NOTE, ha="right", va="top")
        if grid_keys and j == 0:
            ax.legend(fontsize=6, title="grid point", title_fontsize=6, loc="upper left")
    if grid_keys:
        starts = max(int(mask.sum()) for _, mask in points)
        title = (
            f"{name}: {len(frame)} runs = {starts} starts x {len(points)} grid points; one "
            f"outline per grid point, each counting its {starts} starts once"
        )
    else:
        title = f"{name}: {len(frame)} runs"
    fig.suptitle(textwrap.fill(title, 110), fontsize=9)
    return fig


def histograms(
    frame: Any,
    folder: Path,
    name: str,
    state_units: list[str],
    grid_keys: list[str] | tuple[str, ...] = (),
) -> list[str]:
    """histograms.png (``histogram_figure``). Any values are drawn, a diverged run's too (a
    margin of -1e17 beside margins of 0.5): each axis shows the bulk of its values
    (``AxisRange``), the others in its edge bins and said in a note on the panel; non-finite
    values are left out, also with a note."""
    fig = histogram_figure(frame, name, state_units, grid_keys)
    if fig is None:
        return []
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


MARKERS = ("o", "s", "^", "v", "P", "X", "*", "h")  # one per value of the second grid key


def _stacked(
    placed: list[tuple[float, float]], x: float, y: float, span: tuple[float, float]
) -> int:
    """How many medians already sit within 3 % of the axes' spans of (x, y)."""
    return sum(abs(x - a) <= 0.03 * span[0] and abs(y - b) <= 0.03 * span[1] for a, b in placed)


def tradeoff_figure(
    frame: Any, name: str, grid_keys: list[str], pair: tuple[str, str], state_units: list[str]
) -> Any:
    """The trade-off Figure: metric y against metric x for every run, coloured by the first
    grid key's value and, with a second grid key, marked by its value; each grid point's
    median as a large marker with a black edge and a label naming the point, labels of
    medians that coincide stacked apart, markers shrinking so that each stays visible. The
    legend has one entry per value of each of the first two grid keys; the full title is
    wrapped above the axes (a constrained layout)."""
    import matplotlib
    from matplotlib.lines import Line2D

    fig = _figure(7.6, 4.8, layout="constrained")
    ax = fig.add_subplot()
    text = labels(state_units)
    first = list(dict.fromkeys(frame[grid_keys[0]].tolist()))
    second = list(dict.fromkeys(frame[grid_keys[1]].tolist())) if len(grid_keys) > 1 else []
    cmap = matplotlib.colormaps["viridis"]

    def colour(value: Any) -> Any:
        return cmap(first.index(value) / max(1, len(first) - 1))

    def marker(value: Any) -> str:
        return MARKERS[second.index(value) % len(MARKERS)] if second else "o"

    # a run is drawn where both its values are finite, each moved into its axis's range
    x_all, y_all = (frame[c].to_numpy(dtype=float) for c in pair)
    both = np.isfinite(x_all) & np.isfinite(y_all)
    axes = [AxisRange.of(v[both]) for v in (x_all, y_all)]
    points = _grid_points(frame, grid_keys, short=True)
    placed: list[tuple[float, float]] = []
    for label, mask in points:
        member = mask & both
        if axes[0] is None or axes[1] is None or not member.any():
            continue
        row = frame.iloc[int(np.flatnonzero(mask)[0])]
        c, m = colour(row[grid_keys[0]]), marker(row[grid_keys[1]] if second else None)
        x, y = axes[0].clip(x_all[member]), axes[1].clip(y_all[member])
        ax.scatter(x, y, s=12, alpha=0.35, color=c, marker=m)
        mx, my = float(np.median(x)), float(np.median(y))
        span = (axes[0].hi - axes[0].lo, axes[1].hi - axes[1].lo)
        rank = _stacked(placed, mx, my, span)
        placed.append((mx, my))
        size = 150 * 0.7**rank
        ax.scatter([mx], [my], s=size, marker=m, color=c, edgecolor="black", linewidth=0.8)
        ax.annotate(
            label,
            (mx, my),
            xytext=(9, 6 + 9 * rank),
            textcoords="offset points",
            fontsize=6,
            arrowprops={"arrowstyle": "-", "lw": 0.4, "color": "0.4"} if rank else None,
        )
    ax.set_xlabel(text.get(pair[0], pair[0]))
    ax.set_ylabel(text.get(pair[1], pair[1]))
    handles = [
        Line2D([], [], ls="", marker="o", color=colour(v), label=f"{grid_keys[0]} = {v}")
        for v in first
    ]
    handles += [
        Line2D([], [], ls="", marker=marker(v), color="0.45", label=f"{grid_keys[1]} = {v}")
        for v in second
    ]
    median = Line2D([], [], ls="", marker="D", color="white", markeredgecolor="black")
    median.set_label("median of a grid point (labelled)")
    handles.append(median)
    if both.any():
        fig.legend(handles=handles, loc="outside lower center", ncols=2, fontsize=7)
    title = (
        f"{name}: {pair[1]} against {pair[0]} per run, colour by {grid_keys[0]}"
        f"{f', marker by {grid_keys[1]}' if second else ''}; the median of each grid point "
        f"labelled with its values of {', '.join(grid_keys)}"
    )
    fig.suptitle(textwrap.fill(title, 90), fontsize=9)
    notes = [f"{c}: {a.note}" for c, a in zip(pair, axes, strict=True) if a is not None and a.note]
    if not both.all():
        notes.append(f"{int((~both).sum())} runs without finite values of both not drawn")
    if notes:
        ax.text(0.01, 0.01, "; ".join(notes), transform=ax.transAxes, **NOTE, va="bottom")
    return fig


def tradeoff(
    frame: Any,
    folder: Path,
    name: str,
    grid_keys: list[str],
    pair: tuple[str, str],
    state_units: list[str],
) -> str:
    """tradeoff.png (``tradeoff_figure``)."""
    _save(tradeoff_figure(frame, name, grid_keys, pair, state_units), folder / "tradeoff.png")
    return "tradeoff.png"


def margin_boundary(boundary: Boundary, folder: Path, name: str) -> Any:
    """margin_boundary.png: the failure boundary of the ``--margin`` key (y) over the
    ``--over`` key (x): at each x the smallest failing value and the largest passing one
    (the boundary lies between them), no failure up to the search's cap drawn as a triangle
    at the largest value tried; the assumed values (the references) as dashed lines.
    Returns the figure."""
    fig = _figure(6.4, 4.4)
    ax = fig.add_subplot()
    margins = boundary.margins
    key, on = margins[0].key, margins[0].on
    x = np.array(boundary.values, dtype=float)

    def values(name: str) -> np.ndarray:
        return np.array([np.nan if getattr(m, name) is None else getattr(m, name) for m in margins])

    failing, passing = values("failing"), values("passing")
    ax.fill_between(x, passing, failing, color="tab:red", alpha=0.2, label="boundary between")
    ax.plot(x, failing, "o-", color="tab:red", label="smallest failing value")
    ax.plot(x, passing, "s--", color="tab:green", ms=4, label="largest passing value")
    open_top = np.isnan(failing)
    if open_top.any():
        tops = np.array([m.bracket[1] for m in margins], dtype=float)
        ax.plot(x[open_top], tops[open_top], "^", color="tab:gray", label="no failure up to")
    source_y, source_x = margins[0].reference_source, boundary.reference_source
    ax.plot(x, values("reference"), ":", color="black", label=f"reference: {source_y}")
    ax.axvline(boundary.reference, color="tab:blue", ls=":", label=f"reference: {source_x}")
    unit_y, unit_x = margins[0].unit, boundary.unit
    # a per-channel list is scaled as a whole: its axis is the largest channel's value
    largest_x = " (largest channel)" if isinstance(margins[0].over.get(boundary.key), list) else ""
    largest_y = " (largest channel)" if isinstance(margins[0].points[0].setting, list) else ""
    ax.set_xlabel(f"{boundary.key}{largest_x} [{unit_x or 'as in the file'}]")
    ax.set_ylabel(f"{key}{largest_y} at failure [{unit_y or 'as in the file'}]")
    failure = "true-constraint violation" if on == "violation" else "residual-monitor alarm"
    runs = margins[0].runs_per_point
    ax.set_title(
        f"{name}: {failure} boundary\n{key} over {boundary.key}, "
        f"{runs} run{'s' if runs > 1 else ''} per point (a point fails if any run fails)",
        fontsize=8,
    )
    ax.grid(alpha=0.3)
    ax.legend(fontsize=7, loc="best")
    fig.subplots_adjust(left=0.13, right=0.97, bottom=0.12, top=0.88)
    _save(fig, folder / "margin_boundary.png")
    return fig


__all__ = [
    "AxisRange",
    "histogram_figure",
    "histograms",
    "labels",
    "margin_boundary",
    "tradeoff",
    "tradeoff_figure",
    "tradeoff_metrics",
]
