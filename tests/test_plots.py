"""Figures from synthetic traces (no simulation): files written, panels, units, legends."""

from __future__ import annotations

import dataclasses

import matplotlib.pyplot as plt
import numpy as np
import pytest
from matplotlib.transforms import Bbox

from mpcism_mj.running import plot_parts, plots
from mpcism_mj.running.plots import FigureInfo

DT = 1e-3  # [s] physics step of the synthetic traces
PERIOD = 200  # samples between MPC updates (T = 0.2 s)
PNG_MAGIC = b"\x89PNG\r\n\x1a\n"


def make_info(n: int, m: int, *, mpc: bool = True, infinite: bool = False, sigma_label="Σ"):
    names = ("slide position", "slide velocity") if n == 2 else tuple(f"q{i}" for i in range(n))
    units = ("m", "m/s") if n == 2 else tuple("m" if i % 2 == 0 else "m/s" for i in range(n))
    x_bounds = np.tile([-3.0, 3.0], (n, 1))
    if infinite:  # a free state and a one-sided bound
        x_bounds[1] = [-np.inf, np.inf]
        x_bounds[-1, 1] = np.inf
    return FigureInfo(
        title=f"synthetic n{n} m{m} · scheme test · seed 0",
        state_names=names,
        state_units=units,
        input_names=("force",) if m == 1 else tuple(f"tau{j}" for j in range(m)),
        input_units=("N",) if m == 1 else tuple("N m" for _ in range(m)),
        x_bounds=x_bounds,
        u_bounds=np.tile([-2.0, 2.0], (m, 1)),
        x_tight=np.tile([-2.6, 2.6], (n, 1)) if mpc else None,
        u_mpc_bounds=np.tile([-1.0, 1.0], (m, 1)) if mpc else None,
        sigma_label=sigma_label,
    )


def make_trace(
    n: int,
    m: int,
    rows: int,
    *,
    ism: bool = True,
    update: bool = True,
    x_ref: bool = False,
    trigger: bool = False,
    multirate: bool = False,
) -> dict[str, np.ndarray]:
    rng = np.random.default_rng(0)
    k = np.arange(rows)
    t = k * DT
    i, j = np.arange(n), np.arange(m)
    x = 2.0 * np.exp(-t[:, None] / (1.0 + i)) * np.cos(2 * np.pi * (0.5 + 0.2 * i) * t[:, None])
    tr = {"t": t, "x": x, "x_nom": x + 0.05 * np.sin(7 * t[:, None] + i)}
    held = k - k % PERIOD  # u_mpc is held between MPC updates
    tr["u_mpc"] = np.clip(-np.exp(-held[:, None] * DT) * np.cos(held[:, None] * DT + j), -1, 1)
    tr["w_m"] = 0.3 * np.sin(2 * np.pi * t[:, None] + j)
    tr["u"] = tr["u_mpc"].copy()
    if ism:
        chatter = 0.5 * np.sign(rng.standard_normal((rows, m)))
        tr["u_ism"] = -tr["w_m"] + chatter
        tr["sigma"] = 1e-3 * rng.standard_normal((rows, m))
        tr["u"] = tr["u_mpc"] + tr["u_ism"]
    if update:
        tr["update"] = (k % PERIOD == 0).astype(int)
    if x_ref:
        tr["x_ref"] = np.ones((rows, 1)) * np.linspace(-1, 1, n)
    if trigger:
        tr["trigger_error"] = 1e-4 * (k % PERIOD) + 0.0
        tr["threshold"] = np.maximum(0.05 * np.linalg.norm(x, axis=1), 1e-3)
    if multirate:
        tr["u_ism_bound"] = np.full((rows, m), 0.9)
        tr["residual"] = np.where(k >= 10, 0.02 + 0.01 * rng.random(rows), 0.0)
        tr["residual_bound"] = np.full(rows, 0.05)
    return tr


# name: (n, m, trace options, info options, expected files)
CASES = {
    "cart_ism": (2, 1, {}, {}, {"states.png", "input.png", "updates.png", "sliding.png"}),
    "multirate_4x2": (
        4,
        2,
        {"multirate": True},
        {"infinite": True, "sigma_label": "s = C (x − x̂)"},
        {"states.png", "input.png", "updates.png", "sliding.png"},
    ),
    "event_6x3_ref_no_ism": (
        6,
        3,
        {"ism": False, "x_ref": True, "trigger": True},
        {},
        {"states.png", "tracking.png", "input.png", "updates.png"},
    ),
    "plain_8x4": (
        8,
        4,
        {"ism": False, "update": False},
        {"mpc": False},
        {"states.png", "input.png"},
    ),
}


def case(name: str, rows: int):
    n, m, trace_opts, info_opts, expected = CASES[name]
    return make_trace(n, m, rows, **trace_opts), make_info(n, m, **info_opts), expected


# Saving costs ~45 ms per panel on a slow machine: only the cases the file set depends on
# are written at full length; the 8 x 4 case is inspected unsaved.
WRITTEN = ["cart_ism", "multirate_4x2", "event_6x3_ref_no_ism"]
BUILDERS = ["_states_figure", "_inputs_figure", "_updates_figure", "_sliding_figure"]
# (_tracking_figure needs a reference: its own tests below)


@pytest.fixture(scope="module", params=WRITTEN)
def written(request, tmp_path_factory):
    """all_figures on a 2001-row trace of each case, written once per module."""
    trace, info, expected = case(request.param, 2001)
    folder = tmp_path_factory.mktemp(request.param)
    return plots.all_figures(trace, info, folder), folder, expected


@pytest.fixture(scope="module")
def cart_figures():
    """The cart's four figures, laid out (drawn without rendering) once for inspection."""
    trace, info, _ = case("cart_ism", 400)
    figs = {name: getattr(plots, name)(trace, info) for name in BUILDERS}
    for fig in figs.values():
        fig.draw_without_rendering()
    yield figs, info
    for fig in figs.values():
        plt.close(fig)


@pytest.mark.slow
def test_all_figures_writes_exactly_the_expected_files(written):
    paths, folder, expected = written
    assert {p.name for p in paths} == expected
    assert {p.name for p in folder.iterdir()} == expected


@pytest.mark.slow
def test_written_files_are_nontrivial_pngs(written):
    paths, _, _ = written
    for p in paths:
        assert p.read_bytes()[:8] == PNG_MAGIC
        assert p.stat().st_size > 10_000, p


@pytest.mark.parametrize(("name", "rows"), [("multirate_4x2", 1), ("cart_ism", 2)])
@pytest.mark.slow
def test_short_traces_do_not_crash(name, rows, tmp_path):
    trace, info, expected = case(name, rows)
    paths = plots.all_figures(trace, info, tmp_path)
    assert {p.name for p in paths} == expected
    assert all(p.read_bytes()[:8] == PNG_MAGIC for p in paths)


@pytest.mark.parametrize("rows", [1, 2])
@pytest.mark.slow
def test_short_event_triggered_trace_does_not_crash(rows, tmp_path):
    """A trigger error of 0 everywhere leaves no positive sample for the log axis."""
    trace, info, _ = case("event_6x3_ref_no_ism", rows)
    path = plots.updates(trace, info, tmp_path / "updates.png")
    assert path.read_bytes()[:8] == PNG_MAGIC


def test_no_ism_and_no_update_fields_give_no_figure(tmp_path):
    trace, info, _ = case("plain_8x4", 20)
    assert plots.sliding(trace, info, tmp_path / "sliding.png") is None
    assert plots.updates(trace, info, tmp_path / "updates.png") is None
    assert not list(tmp_path.iterdir())


@pytest.mark.slow
def test_states_figure_panels_units_title(cart_figures):
    figs, info = cart_figures
    fig = figs["_states_figure"]
    axes = fig.get_axes()
    assert len(axes) == 2
    assert "[m]" in axes[0].get_ylabel()
    assert "[m/s]" in axes[1].get_ylabel()
    assert axes[-1].get_xlabel() == "t [s]"
    assert fig.get_suptitle() == info.title


@pytest.mark.parametrize("builder", BUILDERS)
@pytest.mark.slow
def test_one_figure_legend_outside_every_data_area(cart_figures, builder):
    figs, info = cart_figures
    fig = figs[builder]
    assert fig.get_suptitle() == info.title
    assert len(fig.legends) == 1
    legend = fig.legends[0].get_window_extent()
    title = fig._suptitle.get_window_extent()
    for box in [title, *(ax.get_window_extent() for ax in fig.get_axes())]:
        overlap = Bbox.intersection(legend, box)
        assert overlap is None or overlap.width * overlap.height < 1.0
    assert all(ax.get_legend() is None for ax in fig.get_axes())
    assert all(ax.get_xlabel() in ("", "t [s]") for ax in fig.get_axes())


@pytest.mark.parametrize("name", ["multirate_4x2", "event_6x3_ref_no_ism", "plain_8x4"])
@pytest.mark.slow
def test_panel_counts_follow_n_and_m(name):
    trace, info, _ = case(name, 50)
    n, m = trace["x"].shape[1], trace["u"].shape[1]
    figs = [plots._states_figure(trace, info), plots._inputs_figure(trace, info)]
    try:
        assert len(figs[0].get_axes()) == n
        assert len(figs[1].get_axes()) == m
        for ax, unit in zip(figs[0].get_axes(), info.state_units, strict=True):
            assert f"[{unit}]" in ax.get_ylabel()
        for ax, unit in zip(figs[1].get_axes(), info.input_units, strict=True):
            assert f"[{unit}]" in ax.get_ylabel()
        assert all(fig.get_suptitle() == info.title for fig in figs)
    finally:
        for fig in figs:
            plt.close(fig)


def test_sliding_panels_per_channel_plus_residual():
    trace, info, _ = case("multirate_4x2", 50)
    fig = plots._sliding_figure(trace, info)
    try:
        axes = fig.get_axes()
        assert len(axes) == 2 * 2 + 1
        assert axes[-1].get_yscale() == "log"  # residual against its bound
        assert any(line.get_label() == info.sigma_label for line in axes[0].get_lines())
        assert "[N m]" in axes[1].get_ylabel()
    finally:
        plt.close(fig)


def test_the_tracking_figure_gives_each_states_error_on_a_log_axis_in_its_unit():
    trace, info, _ = case("event_6x3_ref_no_ism", 50)
    fig = plots._tracking_figure(trace, info)
    try:
        axes = fig.get_axes()
        assert len(axes) == 6
        for j, ax in enumerate(axes):
            assert ax.get_yscale() == "log"
            assert f"[{info.state_units[j]}]" in ax.get_ylabel()
            assert info.state_names[j] in ax.get_ylabel().replace("\n", " ")
        labels = {h.get_label() for h in fig.legends[0].legend_handles}
        assert any("tracking error" in label for label in labels)
        assert "RMS over the run" in labels
    finally:
        plt.close(fig)
    no_ref, info, _ = case("cart_ism", 50)
    assert plots._tracking_figure(no_ref, info) is None


def test_behind_an_inner_loop_the_ism_panel_is_v_ism_against_eta_in_rad_per_s2():
    trace, info, _ = case("multirate_4x2", 50)
    info = dataclasses.replace(info, input_units=("N m", "N m"))
    trace["v_ism"] = trace["u_ism"] / 10.0
    trace["v_ism_bound"] = trace["u_ism_bound"] / 10.0
    trace["eta"] = trace["w_m"] / 10.0
    fig = plots._sliding_figure(trace, info)
    try:
        axes = fig.get_axes()
        assert "[rad/s^2]" in axes[1].get_ylabel() and "v_{" in axes[1].get_ylabel()
        lines = {line.get_label() for line in axes[1].get_lines()}
        assert any("eta" in label for label in lines)
        np.testing.assert_array_equal(
            next(li for li in axes[1].get_lines() if "eta" in li.get_label()).get_ydata(),
            -trace["eta"][:, 0],
        )
        # the residual is a norm over the state's components: the state's units, not N m
        assert "N m" not in axes[-1].get_ylabel() and "mixed units" in axes[-1].get_ylabel()
    finally:
        plt.close(fig)


def test_event_triggered_error_on_a_log_axis():
    trace, info, _ = case("event_6x3_ref_no_ism", 50)
    fig = plots._updates_figure(trace, info)
    try:
        top, flags = fig.get_axes()
        assert top.get_yscale() == "log"
        assert "trigger error" in " ".join(line.get_label() for line in top.get_lines())
        assert flags.get_xlabel() == "t [s]"
    finally:
        plt.close(fig)


def test_infinite_bounds_are_not_drawn():
    trace, info, _ = case("multirate_4x2", 50)
    fig = plots._states_figure(trace, info)
    try:
        axes = fig.get_axes()

        def bound_lines(ax):
            return [
                ln
                for ln in ax.get_lines()
                if ln.get_label() == plots.L_XBOUND or (ln.get_color() == plots.C_BOUND)
            ]

        assert len(bound_lines(axes[0])) == 2
        assert len(bound_lines(axes[1])) == 0  # (-inf, inf)
        assert len(bound_lines(axes[-1])) == 1  # (-3, inf)
    finally:
        plt.close(fig)


def test_moving_window_is_20_ms_and_clipped():
    assert plot_parts.window(np.arange(2001) * 1e-3)[0] == 20
    assert plot_parts.window(np.arange(2001) * 1e-4)[0] == 200
    assert plot_parts.window(np.arange(5) * 1e-3)[0] == 5  # clipped to the trace length
    assert plot_parts.window(np.array([0.0]))[0] == 1
    assert plot_parts.window(np.array([0.0, 1.0]))[0] == 1  # slow sampling: at least 1


@pytest.mark.parametrize("w", [1, 2, 5, 20, 50])
def test_moving_min_mean_max_match_a_clipped_window(w):
    y = np.random.default_rng(1).standard_normal(37)
    lo, mean, hi = plot_parts.moving(y, w)
    w = min(w, y.size)
    left = (w - 1) // 2
    for i in range(y.size):
        ref = y[max(i - left, 0) : i - left + w]
        assert lo[i] == ref.min() and hi[i] == ref.max()
        assert mean[i] == pytest.approx(ref.mean())


def test_mismatched_names_raise():
    trace, info, _ = case("cart_ism", 10)
    with pytest.raises(ValueError, match="state names"):
        plots._states_figure({**trace, "x": np.zeros((10, 3))}, info)
