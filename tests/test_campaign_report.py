"""A campaign's report (issue 18): the design apart from the outcomes with their units, the
worst runs as distinct configurations, the figures over a grid, the table's provenance, and
the space-filling designs of ``--design`` (docs/campaigns.md)."""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mpcism_mj
from mpcism_mj.campaign import cli as campaign
from mpcism_mj.campaign import figures, report
from mpcism_mj.campaign import summary_tables as tables
from mpcism_mj.campaign.margin_report import unit as margin_unit
from mpcism_mj.campaign.plan import Base, Spec, make_plan
from mpcism_mj.running import metric_units

CART = tables.Units(["m", "m/s"], ["N"])


def parse(argv: list[str]) -> argparse.Namespace:
    parser = argparse.ArgumentParser(prog="mpcism-mj")
    campaign.add_parser(parser.add_subparsers(dest="command", required=True))
    return parser.parse_args(["campaign", *argv])


def summary(frame: pd.DataFrame, varied: list[str], grid_keys: list[str]) -> str:
    return report.summary(
        frame,
        title="cart",
        command="c",
        varied=varied,
        commands={int(r): f"cmd {int(r)}" for r in frame["run"]},
        objective=None,
        grid_keys=grid_keys,
        figures=[],
        search_log=None,
        units=CART,
    )


def grid_frame(starts: int = 3, grid: tuple = (1, 2), second: tuple | None = None) -> pd.DataFrame:
    """``starts`` starts (seed, x0) at every grid point, as a --grid campaign's table: the
    margin depends on the start and a little on the grid point."""
    points = [(g, h) for g in grid for h in (second or (None,))]
    rows = []
    for p, (g, h) in enumerate(points):
        for i in range(starts):
            row = {"run": p * starts + i, "seed": 100 + i, "status": "ok", "g": g}
            if second:
                row["h"] = h
            row |= {"sim.x0[0]": -2.0 - 0.1 * i, "min_state_margin": 1.0 - 0.2 * i - 0.01 * p}
            row |= {"x_rms": 1.5 + 0.1 * i + 0.05 * p, "tightening_gamma": 0.013}
            rows.append(row)
    return pd.DataFrame(rows)


# -- units and the design section ------------------------------------------------------------


def test_units_come_from_the_table_and_an_undeclared_one_is_none():
    assert metric_units.unit("x_rms", ["m", "m/s"], ["N"]) == "state units (m, m/s)"
    assert metric_units.unit("x_rms", ["rad", "rad"], ["N m"]) == "rad"
    assert metric_units.unit("u_tv_per_s", ["rad", "rad/s"], ["N m", "N m"]) == "N m/s"
    assert metric_units.unit("mpc_solve_us.p99", ["m"], ["N"]) == "us"
    assert metric_units.unit("eta_max", ["rad", "rad/s"], ["N m"]) == "rad/s^2"
    assert metric_units.unit("n_up", [], []) == "count" and metric_units.unit("rtf", [], []) == "1"
    assert metric_units.unit("terminal_rho_f", ["m"], ["N"]) is None  # never guessed
    assert metric_units.config_unit("plant.payload_mass", [], []) == "kg"
    assert tables.Units().of("no_such_metric") == "-"
    # the margin search reads the same table of config keys
    assert margin_unit("disturbance.matched_amplitude", {"u": ["N"], "q": ["m"]}) == "N"


def test_constants_are_listed_once_in_the_design_section_with_their_units():
    frame = pd.DataFrame(
        {
            "run": range(4),
            "seed": range(4),
            "status": ["ok"] * 4,
            "x_rms": [1.0, 1.2, 1.1, 1.3],
            "tightening_gamma": [0.013] * 4,
            "mpc_period": [0.2] * 4,
            "terminal_rho_f": [8.6] * 4,
            "max_state_violation": [0.0] * 4,  # measured: an outcome though the same everywhere
        }
    )
    text = summary(frame, [], [])
    design, outcomes = text.split("## Design (the same in every run)")[1].split("## Outcomes")
    outcomes = outcomes.split("## The 5 worst")[0]
    assert "| tightening_gamma | 0.013 | state units (m, m/s) |" in design
    assert "| mpc_period | 0.2 | s |" in design
    assert "| terminal_rho_f | 8.6 | - |" in design  # no declared unit: '-'
    assert text.count("tightening_gamma") == 1 and text.count("mpc_period") == 1
    assert "max_state_violation" not in design and "x_rms" not in design
    assert "| x_rms | state units (m, m/s) | 1 | 1.15 |" in outcomes
    assert "| max_state_violation | state units (m, m/s) | 0 | 0 |" in outcomes
    # a constant that varies with the grid is an outcome: its values are not one
    assert tables.split(frame.assign(mpc_period=[0.2, 0.2, 0.1, 0.1]), ["mpc_period"]) == (
        [],
        ["mpc_period"],
    )


def test_rates_keep_their_wilson_intervals_and_the_assumption_split():
    text = summary(grid_frame(), ["g", "sim.x0[0]"], ["g"])
    assert "### Within and outside the assumption" in text
    assert "| within the assumption | 6 | 0 (0 %, 95 % CI 0-39 %) |" in text


# -- the worst runs, distinct configurations -----------------------------------------------------


def test_the_worst_runs_are_distinct_starts_each_at_its_worst_grid_point():
    frame = grid_frame()  # 3 starts x 2 grid points: start 2 is worst, at g = 2
    rows = tables.worst_distinct(frame, "min_state_margin", False, ["g", "sim.x0[0]"], ["g"])
    assert list(rows["seed"]) == [102, 101, 100]
    assert list(rows["g"]) == [2, 2, 2] and list(rows["grid points"]) == [2, 2, 2]
    text = summary(frame, ["g", "sim.x0[0]"], ["g"])
    worst = text.split("## The 5 worst runs by min_state_margin")[1].split("Commands")[0]
    assert worst.count("| ok |") == 3 and "Distinct configurations (seed, sim.x0[0])" in worst
    # without a grid every run is its own configuration (its own seed, by the seed rule)
    alone = frame.drop(columns="g").assign(seed=range(6))
    assert len(tables.worst_distinct(alone, "min_state_margin", False, ["sim.x0[0]"], [])) == 5


@pytest.fixture(scope="module")
def grid_campaign(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("report") / "grid"
    argv = ["cart_ism_mpc", "--runs", "2", "--set", "sim.duration=0.3", "--vary",
            "sim.x0[0]=uniform(-2.2,-1.8)", "--grid", "disturbance.matched_amplitude=0.5,1.0",
            "--workers", "2", "--quiet", "--out", str(out)]  # fmt: skip
    assert campaign.main(parse(argv)) == 0
    return out


@pytest.mark.slow  # a real campaign, about 4 s
def test_a_grid_campaign_lists_each_start_once_and_stores_its_provenance(grid_campaign):
    text = (grid_campaign / "summary.md").read_text()
    worst = text.split("## The 5 worst runs by min_state_margin")[1].split("Commands")[0]
    rows = [
        line.split(" | ") for line in worst.splitlines() if line.startswith("| ") and "|" in line
    ]
    listed = [(r[1], r[4]) for r in rows[1:] if r[0] != "| ---"]  # (seed, sim.x0[0])
    assert len(listed) == 2 and len(set(listed)) == 2  # 4 runs, 2 starts: each once
    frame = pd.read_parquet(grid_campaign / "runs.parquet")
    assert len(frame) == 4 and list(frame["seed"][:2]) == list(frame["seed"][2:])
    meta = report.parquet_metadata(grid_campaign / "runs.parquet")
    stored = json.loads((grid_campaign / "campaign.json").read_text())
    assert meta["command"] == stored["command"] and meta["spec"] == stored["spec"]
    assert meta["provenance"]["versions"]["mpcism_mj"] == mpcism_mj.__version__
    assert "| tightening_gamma |" in text.split("## Outcomes")[0]  # the design section


# -- the table's provenance ----------------------------------------------------------------------


def test_the_parquet_schema_holds_the_provenance_and_pandas_reads_the_table(tmp_path):
    frame = grid_frame()
    provenance = {"command": "mpcism-mj campaign cart --runs 3", "provenance": {"git": None}}
    report.write_table(frame, tmp_path, provenance)
    pd.testing.assert_frame_equal(pd.read_parquet(tmp_path / "runs.parquet"), frame)
    assert report.parquet_metadata(tmp_path / "runs.parquet") == provenance
    report.write_table(frame, tmp_path)
    assert report.parquet_metadata(tmp_path / "runs.parquet") is None


# -- the figures ---------------------------------------------------------------------------------


def _series(ax) -> list[np.ndarray]:
    return [p.get_data().values for p in ax.patches if hasattr(p, "get_data")]


def test_the_histograms_of_a_grid_count_each_start_once_per_grid_point():
    frame = grid_frame(starts=3, grid=(1, 2))  # 6 runs, 3 distinct configurations
    fig = figures.histogram_figure(frame, "cart", ["m", "m/s"], ["g"])
    for ax in fig.axes:
        counts = _series(ax)
        assert len(counts) == 2 and all(c.sum() == 3 for c in counts)
    assert [t.get_text() for t in fig.axes[0].get_legend().get_texts()] == ["g = 1", "g = 2"]
    assert "3 starts x 2 grid points" in fig._suptitle.get_text()
    plain = figures.histogram_figure(frame, "cart", ["m", "m/s"])  # no grid: every run once
    assert [c.sum() for c in _series(plain.axes[0])] == [6]


def test_the_trade_off_with_two_grid_keys_fits_its_title_and_names_every_value():
    frame = grid_frame(starts=2, grid=(1, 2), second=("x", "y"))
    fig = figures.tradeoff_figure(frame, "cart_event_triggered", ["g", "h"], ("x_rms",
                                  "min_state_margin"), ["m", "m/s"])  # fmt: skip
    fig.canvas.draw()
    title = fig._suptitle.get_window_extent(fig.canvas.get_renderer())
    box = fig.bbox
    assert box.x0 <= title.x0 and title.x1 <= box.x1 and box.y0 <= title.y0 and title.y1 <= box.y1
    assert "colour by g, marker by h" in fig._suptitle.get_text().replace("\n", " ")
    texts = [t.get_text() for t in fig.legends[0].get_texts()]
    for value in ("g = 1", "g = 2", "h = x", "h = y"):
        assert texts.count(value) == 1
    labels = sorted(a.get_text() for a in fig.axes[0].texts)
    assert labels == ["1, x", "1, y", "2, x", "2, y"]  # one median label per grid point


# -- --design lhs / sobol ------------------------------------------------------------------------

BOX = ["sim.x0[0]=uniform(-2.4,-2.0)", "sim.x0[1]=uniform(1.5,1.9)"]
BOX_KEYS = ["sim.x0[0]", "sim.x0[1]"]


@pytest.mark.parametrize("design", ["lhs", "sobol"])
def test_a_design_puts_each_keys_values_one_per_stratum_and_is_deterministic(design):
    spec = Spec.make("cart_ism_mpc", 8, seed=5, vary=BOX, design=design)
    base = Base(spec)
    plan = make_plan(spec, base)
    for key, (a, b) in (("sim.x0[0]", (-2.4, -2.0)), ("sim.x0[1]", (1.5, 1.9))):
        values = np.array([run.values[key] for run in plan])
        strata = np.floor((values - a) / (b - a) * 8).astype(int)
        assert sorted(strata) == list(range(8))  # one value in each eighth of [a, b)
    again = make_plan(Spec.make("cart_ism_mpc", 8, seed=5, vary=BOX, design=design), base)
    assert [r.to_dict() for r in again] == [r.to_dict() for r in plan]
    other = make_plan(Spec.make("cart_ism_mpc", 8, seed=6, vary=BOX, design=design), base)
    assert [r.values for r in other] != [r.values for r in plan]
    children = np.random.SeedSequence(5).spawn(8)  # sim.seed keeps the seed rule
    assert [r.seed for r in plan] == [int(c.generate_state(1)[0]) for c in children]
    assert spec.to_dict()["design"] == design


def test_random_sampling_is_not_stratified_so_the_test_above_can_fail():
    plan = make_plan(Spec.make("cart_ism_mpc", 8, seed=5, vary=BOX), Base(Spec.make(
        "cart_ism_mpc", 8, seed=5, vary=BOX)))  # fmt: skip
    values = np.array([run.values["sim.x0[0]"] for run in plan])
    assert sorted(np.floor((values + 2.4) / 0.4 * 8).astype(int)) != list(range(8))


@pytest.mark.parametrize(
    ("args", "message"),
    [
        (["--design", "lhs", "--vary", "sim.x0[0]=normal(-2,0.1)"], "is normal; a design"),
        (["--design", "lhs", "--search", "min:x_rms", "--vary", f"{BOX[0]}"], "--search makes"),
        (["--design", "sobol", "--runs", "6", "--vary", BOX[0]], "--runs 6 is not a power of 2"),
        (["--design", "grid", "--vary", BOX[0]], "expected one of lhs, sobol"),
        (["--design", "lhs"], "needs --vary KEY=uniform(a,b)"),
        (["--design", "lhs", "--margin", "plant.payload_mass"], "--design (a margin search"),
    ],
)
def test_a_design_that_cannot_be_made_is_one_line_and_exit_2(tmp_path, capsys, args, message):
    runs = [] if "--runs" in args else ["--runs", "4"]
    out = tmp_path / "c"
    assert campaign.main(parse(["cart_ism_mpc", *runs, *args, "--out", str(out)])) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("mpcism-mj: error: --") and message in err[0]
    assert not out.exists()


@pytest.mark.slow  # two short campaigns, about 5 s
def test_a_design_campaign_resumes_onto_the_same_runs(tmp_path, capsys):
    out = tmp_path / "lhs"
    argv = ["cart_ism_mpc", "--runs", "4", "--set", "sim.duration=0.3", "--design", "lhs"]
    argv += ["--vary", BOX[0], "--vary", BOX[1], "--workers", "2", "--quiet", "--out", str(out)]
    assert campaign.main(parse(argv)) == 0
    first = pd.read_parquet(out / "runs.parquet")
    (out / "runs" / "2.json").unlink()
    capsys.readouterr()
    assert campaign.main(parse([*argv, "--resume"])) == 0
    assert "4 runs (1 run now)" in capsys.readouterr().out
    again = pd.read_parquet(out / "runs.parquet")
    pd.testing.assert_frame_equal(
        again[["run", "seed", *BOX_KEYS]], first[["run", "seed", *BOX_KEYS]]
    )
    assert "--design lhs" in json.loads((out / "campaign.json").read_text())["command"]
