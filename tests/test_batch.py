"""Runs simulated as a batch (issue 19, docs/campaigns.md "Batched runs"): every batched run
equals its single run bit for bit (trace, counters, status, signals, metrics; timing aside),
for every shipped controller file (the unbatchable ones through the fallback), for the cart's
ISM variants and disturbance kinds, with a run diverging inside the batch; the batch's ISM
step against the scalar law on random states; the predicate; ``campaign --batch``."""

from __future__ import annotations

import json
import warnings
from pathlib import Path

import numpy as np
import pandas as pd
import pytest

import mpcism_mj
from mpcism_mj.campaign import batch_size
from mpcism_mj.campaign.report import is_timing
from mpcism_mj.campaign.worker import flatten, run_batch, run_one
from mpcism_mj.cli import main as cli
from mpcism_mj.control.base import SimpleController
from mpcism_mj.plant.disturbances import Bounds, MatchedForce
from mpcism_mj.running import batch as batch_mod
from mpcism_mj.running import batch_physics
from mpcism_mj.running import metrics as metrics_mod
from mpcism_mj.running.batch import MIN_SIZE, batchable, simulate_batch
from mpcism_mj.schemes.periodic_batch import PeriodicISMBatch

SHIPPED = sorted(p.stem for p in (Path(__file__).parent.parent / "controllers").glob("*.toml"))
FAST = {"cart_ism_mpc", "cart_tube_mpc"}  # the others build in 0.1-0.9 s each: CI (-m slow)
CART_X0 = ["sim.x0=[-2.2,1.7]", "sim.x0=[-2.0,1.5]", "sim.x0=[-1.9,1.6]"]
#: the shipped files the batched loop runs (the others through the fallback, guarded)
BATCHED = {
    "cart_ism_mpc",
    "cart_multirate",
    "cart_multirate_friction",
    "cart_event_triggered",
    "arm_tracking",
    "arm_3link_tracking",
    "panda_tracking",
    "arm_sinusoid",
}


def stacks(name: str, runs: list[list[str]], **kw) -> list:
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        return [mpcism_mj.build(mpcism_mj.load_config(name, ov), **kw) for ov in runs]


def quiet(function, *args):
    with warnings.catch_warnings():  # MPC fallbacks, the ISM's dominance note
        warnings.simplefilter("ignore")
        return function(*args)


def timeless(metrics: dict) -> dict:
    return {k: v for k, v in flatten(metrics).items() if not is_timing(k)}


def assert_same_runs(name: str, runs: list[list[str]], **kw) -> list:
    """Build the runs twice, simulate one set alone and one as a batch: identical results."""
    single_stacks, batch_stacks = stacks(name, runs, **kw), stacks(name, runs, **kw)
    supported = [batchable(s) for s in batch_stacks]
    single = [quiet(mpcism_mj.simulate, s) for s in single_stacks]
    batched = quiet(simulate_batch, batch_stacks, 1)  # the batched loop for 2 or 3 runs too
    for a, b, sa, sb in zip(single, batched, single_stacks, batch_stacks, strict=True):
        assert list(a.trace) == list(b.trace)
        for key in a.trace:
            assert a.trace[key].dtype == b.trace[key].dtype, key
            np.testing.assert_array_equal(a.trace[key], b.trace[key], err_msg=key, strict=True)
        assert (a.status, a.samples, a.sim_s) == (b.status, b.samples, b.sim_s)
        assert repr(a.counters) == repr(b.counters) and a.warnings == b.warnings  # NaN == NaN
        assert a.signals == b.signals and len(a.solve_us) == len(b.solve_us)
        for field in ("time", "qpos", "qvel"):  # the plant's own MjData after the run too
            np.testing.assert_array_equal(
                getattr(sa.plant.data, field), getattr(sb.plant.data, field), err_msg=field
            )
        ma, mb = quiet(metrics_mod.compute, sa, a), quiet(metrics_mod.compute, sb, b)
        assert json.dumps(timeless(ma)) == json.dumps(timeless(mb))  # NaN == NaN here
    return supported


@pytest.mark.parametrize(
    "name", [n if n in FAST else pytest.param(n, marks=pytest.mark.slow) for n in SHIPPED]
)
def test_every_shipped_file_runs_the_same_batched_as_alone(name):
    runs = [[f"sim.seed={seed}", "sim.duration=0.3"] for seed in (1, 2, 3)]
    if name in ("cart_ism_mpc", "cart_event_triggered"):
        runs = [[*ov, x0] for ov, x0 in zip(runs, CART_X0, strict=True)]
    supported = assert_same_runs(name, runs)
    assert all(supported) == (name in BATCHED)  # the others: the fallback, guarded


@pytest.mark.parametrize(
    "overrides",
    [
        ["ism.variant='boundary'"],
        ["ism.variant='filtered'", "ism.realign=true"],
        ["ism.realign=true"],
        ["rates.ism_period=0.002"],
        ["disturbance.kind='constant'", "disturbance.matched_amplitude=0.5"],
        ["disturbance.kind='friction'", "disturbance.frictionloss=0.3"],
        ["disturbance.kind='none'"],
        ["ism.G=[1.3,0.7]"],  # G x a sum the gemv fuses
    ],
)
def test_cart_variants_and_disturbance_kinds_run_the_same_batched(overrides):
    runs = [
        [f"sim.seed={j}", "sim.duration=0.4", x0, *overrides] for j, x0 in enumerate(CART_X0[:2])
    ]
    assert all(assert_same_runs("cart_ism_mpc", runs))


def test_a_batch_of_mixed_kinds_and_schemes_gives_each_its_own_run():
    runs = [
        ["sim.duration=0.5"],
        ["sim.duration=0.5", "disturbance.kind='friction'", "disturbance.frictionloss=0.2"],
        ["sim.duration=0.5", "sensing.noise=0.001"],  # not batchable: alone
        ["sim.duration=0.4"],  # another schedule: its own batch
        ["sim.duration=0.5", "disturbance.kind='aligned'"],  # through its own Plant.step
    ]
    assert assert_same_runs("cart_ism_mpc", runs) == [True, True, False, True, True]


def test_a_diverging_run_leaves_the_batch_and_the_others_finish_identically():
    far = "sim.allow_infeasible_x0=true"
    runs = [
        ["sim.duration=0.5", "sim.seed=1"],
        ["sim.duration=0.5", "sim.x0=[9.9e9,1e9]", far],  # QPOS huge at step 285, mid-period
        ["sim.duration=0.5", "sim.x0=[1e300,0.0]", far],  # at the first step
        ["sim.duration=0.5", "sim.seed=2"],
    ]
    single = [quiet(mpcism_mj.simulate, s) for s in stacks("cart_ism_mpc", runs)]
    assert [r.samples for r in single] == [1001, 286, 1, 1001]
    assert single[1].status.startswith("diverged before t = 0.1430 s: MuJoCo: Nan, Inf or huge")
    assert all(assert_same_runs("cart_ism_mpc", runs))


def test_the_paper_cart_steps_through_one_rollout_a_physics_step_and_friction_does_not():
    cart = stacks("cart_ism_mpc", [["sim.duration=0.1"]] * 2)
    assert batch_physics._CartRollout.usable([s.plant for s in cart])
    dry = stacks("cart_ism_mpc", [["sim.duration=0.1", "disturbance.kind='friction'"]])
    assert not batch_physics.never_constrained(dry[0].plant.model)  # a constraint row: warm start
    assert not batch_physics._CartRollout.usable([dry[0].plant])
    model = cart[0].plant.model
    model.geom_contype[:] = model.geom_conaffinity[:] = 1  # the rail and the cart may touch
    assert not batch_physics.never_constrained(model)
    model.geom_contype[:] = 0
    assert batch_physics.never_constrained(model)
    model.jnt_limited[0] = True  # a joint limit: a constraint row when reached
    assert not batch_physics.never_constrained(model)


def test_batch_ism_step_is_the_scalar_law_on_random_states():
    """``PeriodicISMBatch.between`` against ``ContinuousISM.update_float`` run by run, over
    many random states and held inputs, for every variant; and the check can fail: the
    elementwise r0 x0 + r1 x1 the batch does not use differs from the law's gemv."""
    rng = np.random.default_rng(19)
    for variant in ("sign", "boundary", "filtered"):
        # G = [1.3, 0.7]: G x itself is a sum the gemv fuses (with the file's G = [1, 1] only
        # period G A x is, whose last bits phi mostly absorbs)
        ov = [f"ism.variant='{variant}'", "ism.G=[1.3,0.7]", "sim.duration=0.1"]
        built = stacks("cart_ism_mpc", [ov] * 3)
        ctrls = [s.controller for s in built]
        x0 = np.array([-2.2, 1.7])
        for c in ctrls:
            c.reset(x0, {"t": np.zeros(3), "x": np.zeros((3, 2)), "u_cmd": np.zeros((3, 1))})
        batch = PeriodicISMBatch(ctrls, rows=2)
        batch.u_mpc[:] = rng.uniform(-1, 1, 3)
        elementwise_differs = False
        for _ in range(300):
            x = rng.normal(size=(3, 2)) * rng.choice([1e-6, 1.0, 1e3], size=(3, 1))
            u = batch.between(1, x)
            for b, c in enumerate(ctrls):
                u_ism = c.ism.update_float(x[b], float(batch.u_mpc[b]))
                assert (u_ism, c.ism.last_sigma) == (batch.u_ism[b], batch.sigma[b])
                assert c.ism._s_phi == batch.phi[b] and u[b] == batch.u_mpc[b] + u_ism
                r, gemv = c.ism._rows, c.ism._rows.dot(x[b])
                elementwise = r[:, 0] * x[b, 0] + r[:, 1] * x[b, 1]
                elementwise_differs |= bool(np.any(elementwise != gemv))
        assert elementwise_differs


def test_fewer_runs_than_a_batch_is_worth_run_alone(monkeypatch):
    def refuse(stacks):
        raise AssertionError(f"batched {len(stacks)} runs")

    monkeypatch.setattr(batch_mod, "_simulate_group", refuse)
    built = stacks("cart_ism_mpc", [["sim.duration=0.05", f"sim.seed={j}"] for j in range(3)])
    assert [r.status for r in quiet(simulate_batch, built)] == ["ok"] * 3
    with pytest.raises(AssertionError, match="batched 4 runs"):
        simulate_batch(stacks("cart_ism_mpc", [["sim.duration=0.05"]] * 4))


class Hold(SimpleController):
    def law(self, t, x):
        return np.zeros(1)


class Push(MatchedForce):
    def force(self, t, x):
        return np.zeros(1)

    def bounds(self):
        return Bounds(np.zeros(1), np.zeros(1))


def test_the_predicate_says_which_stacks_the_batch_runs():
    def one(name, overrides=(), **kw):
        return stacks(name, [["sim.duration=0.1", *overrides]], **kw)[0]

    assert batchable(one("cart_ism_mpc"))
    assert batchable(one("cart_event_triggered"))  # tests/test_batch_event_triggered.py
    assert batchable(one("cart_multirate"))  # schemes/multirate_batch.py (test_batch_multirate)
    for kind in ("constant", "friction", "none"):  # the cart's fast path
        assert batchable(one("cart_ism_mpc", [f"disturbance.kind='{kind}'"]))
        assert batch_physics.cart_physics(one("cart_ism_mpc", [f"disturbance.kind='{kind}'"]).plant)
    # any other disturbance through each run's own Plant.step
    for other in (one("cart_ism_mpc", ["disturbance.kind='aligned'"]),
                  one("cart_ism_mpc", extra_disturbances=[Push()])):  # fmt: skip
        assert batchable(other) and batch_physics.cart_physics(other.plant) is None
    refused = [
        one("cart_ism_mpc", ["ism.enabled=false"]),
        one("cart_ism_mpc", ["sensing.noise=0.001"]),
        one("cart_ism_mpc", ["actuation.lag=0.002"]),
        one("cart_ism_mpc", controller=Hold(1)),
        one("cart_tube_mpc"),
        one("two_carts_multirate"),  # two inputs
        one("two_carts_event_triggered"),
        one("two_carts_ism_mpc"),
    ]
    assert not any(batchable(s) for s in refused)
    ran = one("cart_ism_mpc")
    quiet(mpcism_mj.simulate, ran)
    assert not batchable(ran)


def test_run_batch_gives_the_rows_of_run_one(tmp_path):
    runs = [
        {"overrides": ["sim.duration=0.3", x0], "seed": 7 + j, "index": j, "values": {"k": j}}
        # 4 built runs: a batch (MIN_SIZE); the last a ConfigError
        for j, x0 in enumerate([*CART_X0, "sim.x0=[-2.1,1.4]", "sim.x0=[9.0,0.0]"])
    ]
    batched = run_batch("cart_ism_mpc", runs, True, str(tmp_path / "b"))
    alone = [
        run_one(
            "cart_ism_mpc",
            r["overrides"],
            r["seed"],
            True,
            str(tmp_path / "a"),
            index=r["index"],
            values=r["values"],
        )
        for r in runs
    ]
    assert MIN_SIZE == 4
    assert batched[4]["status"].startswith("error: ConfigError: sim.x0[0] = 9 is outside")
    for a, b in zip(alone, batched, strict=True):
        assert list(a) == list(b)
        assert {k: v for k, v in a.items() if not is_timing(k)} == {
            k: v for k, v in b.items() if not is_timing(k)
        }
    with (
        np.load(tmp_path / "a" / "traces" / "2.npz") as a,
        np.load(tmp_path / "b" / "traces" / "2.npz") as b,
    ):
        assert a.files == b.files and all(np.array_equal(a[k], b[k]) for k in a.files)


def table(folder: Path) -> pd.DataFrame:
    frame = pd.read_parquet(folder / "runs.parquet")
    return frame[[c for c in frame.columns if not is_timing(c)]]


@pytest.mark.slow  # two 40-run campaigns and a resume: about 10 s
def test_campaign_batch_gives_the_table_of_the_unbatched_campaign_and_resumes(tmp_path, capsys):
    argv = ["campaign", "cart_ism_mpc", "--runs", "40", "--seed", "1", "--quiet",
            "--set", "sim.duration=1.0", "--vary", "sim.x0[0]=uniform(-2.4,-2.0)"]  # fmt: skip
    assert cli([*argv, "--batch", "1", "--out", str(tmp_path / "one")]) == 0
    assert cli([*argv, "--batch", "10", "--out", str(tmp_path / "ten")]) == 0
    pd.testing.assert_frame_equal(table(tmp_path / "one"), table(tmp_path / "ten"))
    for j in (3, 17, 39):  # resume per run: each missing run once, in batches of 10
        (tmp_path / "ten" / "runs" / f"{j}.json").unlink()
    capsys.readouterr()
    assert cli([*argv, "--batch", "10", "--out", str(tmp_path / "ten"), "--resume"]) == 0
    assert "40 runs (3 run now)" in capsys.readouterr().out
    pd.testing.assert_frame_equal(table(tmp_path / "one"), table(tmp_path / "ten"))


@pytest.mark.parametrize("value", ["0", "-3", "2.5", "many"])
def test_a_bad_batch_size_exits_2_with_one_line_and_writes_nothing(tmp_path, capsys, value):
    out = tmp_path / "c"
    argv = ["campaign", "cart_ism_mpc", "--runs", "2", "--batch", value, "--out", str(out)]
    try:
        status = cli(argv)
    except SystemExit as exc:  # argparse's own: not an integer
        status = exc.code
    err = capsys.readouterr().err.strip().splitlines()
    assert status == 2 and len(err) == 1 and not out.exists()
    if value in ("0", "-3"):
        assert (
            err[0] == f"mpcism-mj: error: --batch must be >= 1 (runs per worker task), got {value}"
        )
    else:
        assert err[0] == (
            f"mpcism-mj: error: argument --batch: invalid value: '{value}' (a whole number "
            f">= 1, or auto)"
        )


@pytest.mark.slow  # a Dask LocalCluster's start and two campaigns: about 10 s
def test_a_dask_cluster_runs_the_batches_with_the_same_table(tmp_path):
    distributed = pytest.importorskip("distributed")
    argv = ["campaign", "cart_ism_mpc", "--runs", "8", "--seed", "2", "--quiet",
            "--set", "sim.duration=0.5", "--vary", "sim.x0[0]=uniform(-2.4,-2.0)"]  # fmt: skip
    assert cli([*argv, "--workers", "2", "--batch", "1", "--out", str(tmp_path / "local")]) == 0
    with distributed.LocalCluster(
        n_workers=2, threads_per_worker=1, processes=True, dashboard_address=":0"
    ) as cluster:
        address = cluster.scheduler_address
        assert (
            cli([*argv, "--batch", "4", "--scheduler", address, "--out", str(tmp_path / "d")]) == 0
        )
    pd.testing.assert_frame_equal(table(tmp_path / "local"), table(tmp_path / "d"))


# -- mutations (python -m pytest -m mutation): the equality checks notice a broken batch ----


class _EinsumNumPy:
    """NumPy with ``matmul`` as ``einsum`` (no gemv: its own sums, no fused multiply-add)."""

    def __getattr__(self, name):
        return getattr(np, name)

    @staticmethod
    def matmul(a, b):
        return np.einsum("bij,bjk->bik", a, b)


@pytest.mark.mutation
def test_the_equality_check_catches_a_batch_ism_without_the_gemv(monkeypatch):
    from mpcism_mj.schemes import periodic_batch

    monkeypatch.setattr(periodic_batch, "np", _EinsumNumPy())
    with pytest.raises(AssertionError):
        test_batch_ism_step_is_the_scalar_law_on_random_states()
    runs = [
        [f"sim.seed={j}", "sim.duration=0.4", "ism.G=[1.3,0.7]", x0] for j, x0 in enumerate(CART_X0)
    ]
    with pytest.raises(AssertionError):
        assert_same_runs("cart_ism_mpc", runs)


@pytest.mark.mutation
def test_the_divergence_check_catches_a_batch_that_keeps_a_diverged_run(monkeypatch):
    monkeypatch.setattr(batch_mod, "bad_state", lambda data, messages: None)
    runs = [["sim.duration=0.2"], ["sim.duration=0.2", "sim.x0=[9.99e9,1e9]",
                                   "sim.allow_infeasible_x0=true"]]  # fmt: skip
    with pytest.raises(AssertionError):
        assert_same_runs("cart_ism_mpc", runs)


@pytest.mark.mutation
@pytest.mark.parametrize("broken", ["keeps the rollout's messages", "redoes from stale datas"])
def test_the_divergence_check_catches_a_rollout_that_does_not_redo_its_step_cleanly(
    monkeypatch, broken
):
    """A step in which MuJoCo warned is done again by the per-data loop from the states
    before it: a rollout whose own messages stay (a second copy of the warning) or whose
    runs' MjData are not set to those states first gives other runs than the single path's."""
    if broken == "keeps the rollout's messages":

        class Keep(list):
            def __delitem__(self, index):  # ``del said.all[before:]`` does nothing
                pass

        original = batch_physics.Messages.__init__

        def init(self, messages, runs):
            keep = Keep(messages)
            batch_physics.mujoco.set_mju_user_warning(keep.append)  # restored by the batch
            original(self, keep, runs)

        monkeypatch.setattr(batch_physics.Messages, "__init__", init)
    else:
        monkeypatch.setattr(batch_physics._CartRollout, "_to_loop", lambda self, active: None)
    runs = [["sim.duration=0.5", "sim.seed=1"],
            ["sim.duration=0.5", "sim.x0=[9.9e9,1e9]", "sim.allow_infeasible_x0=true"],
            ["sim.duration=0.5", "sim.seed=2"], ["sim.duration=0.5", "sim.seed=3"]]  # fmt: skip
    with pytest.raises(AssertionError):
        assert_same_runs("cart_ism_mpc", runs)


# -- --batch auto ---------------------------------------------------------------------------


def test_auto_batch_size_takes_four_tasks_a_worker_within_its_bounds():
    cart = batch_size.trace_bytes(20001, 2, 1)  # a 10 s cart run: 4.2 MB
    assert batch_size.auto_size(1000, 2, cart, MIN_SIZE) == batch_size.MOST == 100
    assert batch_size.auto_size(200, 2, cart, MIN_SIZE) == 25  # 8 tasks
    assert batch_size.auto_size(12, 2, cart, MIN_SIZE) == 1  # 2 a task: slower than alone
    huge = batch_size.MEMORY // 10  # a run whose trace is a tenth of a task's memory
    assert batch_size.auto_size(1000, 2, huge, MIN_SIZE) == 10
    assert batch_size.resolve("auto", 1000, 2, True, cart) == 100
    assert batch_size.resolve("auto", 1000, 2, False, cart) == 1  # nothing batches: per run
    assert batch_size.resolve(7, 1000, 2, False, cart) == 7  # a number as given


@pytest.mark.slow  # two 24-run campaigns: about 6 s
def test_the_default_batches_a_batchable_campaign_with_the_rows_of_single_runs(tmp_path):
    argv = ["campaign", "cart_ism_mpc", "--runs", "24", "--seed", "3", "--quiet",
            "--workers", "1", "--set", "sim.duration=0.5",
            "--vary", "sim.x0[0]=uniform(-2.4,-2.0)"]  # fmt: skip
    assert cli([*argv, "--out", str(tmp_path / "auto")]) == 0  # 24 / 4 tasks: 6 a task
    assert cli([*argv, "--batch", "1", "--out", str(tmp_path / "one")]) == 0
    pd.testing.assert_frame_equal(table(tmp_path / "one"), table(tmp_path / "auto"))
    walls = pd.read_parquet(tmp_path / "auto" / "runs.parquet")["wall_s"]
    assert walls.nunique() == 4  # the loop's wall time is its batch's, shared: 4 batches
