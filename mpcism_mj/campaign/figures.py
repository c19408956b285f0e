"""A finished campaign's figures: histograms.png of the headline metrics and, over a
``--grid``, tradeoff.png; a margin search's margin_boundary.png (``docs/campaigns.md``).

Any values are drawn, a diverged run's too: each axis shows the bulk of its values
(``AxisRange``: Tukey's fences), the others at its edge, and says so in a note on the panel.
Each figure is written atomically, as every campaign file.
"""

from __future__ import annotations

import io
from dataclasses import dataclass
from pathlib import Path
from typing import TYPE_CHECKING, Any

import numpy as np

from mpcism_mj.campaign.worker import write_atomic

if TYPE_CHECKING:
    from mpcism_mj.campaign.margin_search import Boundary

HISTOGRAMS = ("x_rms", "min_state_margin", "max_dev_nominal", "mpc_solve_us.median")
FENCE = 3.0  # a figure's axis shows the values within 3 interquartile ranges of the quartiles
LIMIT = 1e150  # |values| beyond this are at this, so that no range below overflows
RESOLUTION = 1e-9  # a relative range below this is one value to a figure
NOTE = {"fontsize": 6, "color": "tab:red", "wrap": True}  # what a figure could not show


def _units(state_units: list[str]) -> str:
    unique = list(dict.fromkeys(u for u in state_units if u))
    return ", ".join(unique) if unique else "state units"


def labels(state_units: list[str]) -> dict[str, str]:
    """Axis labels of the headline metrics, with the state's units (``state_units``)."""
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
    frame: Any,
    folder: Path,
    name: str,
    grid_keys: list[str],
    pair: tuple[str, str],
    state_units: list[str],
) -> str:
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


__all__ = ["AxisRange", "histograms", "labels", "margin_boundary", "tradeoff", "tradeoff_metrics"]
