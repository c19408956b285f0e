"""The multirate scheme batched (issue 19, ``schemes/multirate_batch.py``): every batched run
of the cart's multirate files equals its single run bit for bit (trace, counters, status,
signals, metrics; timing aside), over seeds and x0, for the keys that change the fast path
(disturbance kinds, ISM period, estimate, sliding row, allocation, box tightening, no ISM, a
monitor above its bound), with a run diverging inside the batch; the batch's ISM instant
against ``DiscreteISM``'s scalar update and the residual monitor on random states."""

from __future__ import annotations

import numpy as np
import pytest

import mpcism_mj
from mpcism_mj.running.batch import batchable
from mpcism_mj.schemes import multirate_batch
from mpcism_mj.schemes.multirate_batch import MultirateISMBatch
from tests.test_batch import _EinsumNumPy, assert_same_runs, quiet, stacks

FILES = ("cart_multirate", "cart_multirate_friction")
CART_X0 = ["sim.x0=[-2.2,1.7]", "sim.x0=[-2.0,1.5]", "sim.x0=[-1.9,1.6]"]


@pytest.mark.parametrize("name", FILES)
def test_the_cart_multirate_files_run_the_same_batched_as_alone(name):
    runs = [
        [f"sim.seed={seed}", "sim.duration=0.3", x0]
        for seed, x0 in zip((1, 2, 3), CART_X0, strict=True)
    ]
    assert all(assert_same_runs(name, runs))


@pytest.mark.slow  # ten 2 s runs per file, a batch of ten
@pytest.mark.parametrize("name", FILES)
def test_longer_batches_of_the_cart_multirate_files_run_the_same(name):
    runs = [
        [f"sim.seed={j}", "sim.duration=2.0", f"sim.x0=[{-2.4 + 0.05 * j!r},1.7]"]
        for j in range(10)
    ]
    assert all(assert_same_runs(name, runs))


VARIANTS = [  # the default suite's: the paths of the ISM instant and of no ISM
    ["rates.ism_period=0.0005"],  # an ISM instant every physics step
    ["discrete_ism.C=[0.3,1.0]", "disturbance.matched_amplitude=1.4"],  # a fused C v; the
    # residual monitor above its bound
    ["ism.enabled=false"],  # the MPC alone: u_MPC held
]
SLOW_VARIANTS = [
    ["disturbance.kind='constant'", "disturbance.matched_amplitude=0.5"],
    ["disturbance.kind='none'"],
    ["disturbance.kind='friction'", "disturbance.frictionloss=0.3"],
    ["disturbance.kind='aligned'"],  # through each run's own Plant.step
    ["disturbance.unmatched_bound=0.2"],
    ["rates.ism_period=0.002"],
    ["discrete_ism.estimate=false", "mpc.gamma=0.05"],
    ["allocation.rule='threshold'"],
    ["allocation.table=[]"],
    ["mpc.tightening='box'"],
    ["sim.duration=0.3705"],  # 741 steps: the last sample inside an ISM period
    ["sim.duration=0.2"],  # 400 steps: the last sample an MPC instant
]


@pytest.mark.parametrize(
    "overrides", VARIANTS + [pytest.param(v, marks=pytest.mark.slow) for v in SLOW_VARIANTS]
)
def test_cart_multirate_variants_run_the_same_batched(overrides):
    runs = [
        [f"sim.seed={j}", "sim.duration=0.25", x0, *overrides] for j, x0 in enumerate(CART_X0[:2])
    ]
    assert all(assert_same_runs("cart_multirate", runs))


@pytest.mark.slow
def test_the_friction_file_without_the_estimate_runs_the_same_batched():
    runs = [[f"sim.seed={j}", "sim.duration=0.3", "discrete_ism.estimate=false"] for j in (1, 2)]
    assert all(assert_same_runs("cart_multirate_friction", runs))


def test_a_diverging_multirate_run_leaves_the_batch_and_the_others_finish_identically():
    far = "sim.allow_infeasible_x0=true"
    runs = [
        ["sim.duration=0.25", "sim.seed=1"],
        ["sim.duration=0.25", "sim.x0=[9.9e9,1e9]", far],  # QPOS huge at step 285, mid ISM period
        ["sim.duration=0.25", "sim.x0=[1e150,0.0]", far],  # at the first step
    ]
    single = [quiet(mpcism_mj.simulate, s) for s in stacks("cart_multirate", runs)]
    assert [r.samples for r in single] == [501, 286, 1]
    assert single[1].status.startswith("diverged before t = 0.1430 s: MuJoCo: Nan, Inf or huge")
    assert all(assert_same_runs("cart_multirate", runs))


def test_the_predicate_batches_the_one_input_multirate_controller_only():
    def one(name, overrides=()):
        return stacks(name, [["sim.duration=0.1", *overrides]])[0]

    for name in FILES:
        assert batchable(one(name))
    assert batchable(one("cart_multirate", ["ism.enabled=false"]))
    assert not batchable(one("cart_multirate", ["sensing.noise=0.001"]))
    assert not batchable(one("two_carts_multirate"))  # two inputs: the matrix law
    assert not multirate_batch.batchable(one("cart_ism_mpc").controller)


def _controllers(overrides: list[str], runs: int) -> list:
    ctrls = [s.controller for s in stacks("cart_multirate", [overrides] * runs)]
    for c in ctrls:
        c.reset(np.array([-2.2, 1.7]), {"t": np.zeros(3), "x": np.zeros((3, 2))})
    return ctrls


def test_batch_ism_instant_is_the_scalar_update_and_monitor_on_random_states():
    """``MultirateISMBatch.ism_instant`` against ``DiscreteISM.update`` and
    ``ResidualMonitor.ism_step`` run by run, over many random states, held u_MPC and bounds
    U_ism (clipped and not, saturated and not), with and without the estimate; and the
    check can fail: h_d(x) as the elementwise sum the batch does not use differs from the
    gemv in some samples."""
    rng = np.random.default_rng(19)
    B = 3
    elementwise_differs = False
    for estimate in ("true", "false"):
        # C = [0.3, 1.0]: s = C v and u* = -(C B_d)^-1 C v are sums of two products
        ov = ["discrete_ism.C=[0.3,1.0]", f"discrete_ism.estimate={estimate}", "mpc.gamma=0.05"]
        alone, together = _controllers(ov, B), _controllers(ov, B)
        batch = MultirateISMBatch(together, rows=4)
        x0 = rng.normal(size=(B, 2))
        for b, c in enumerate(alone):  # the first ISM step (no residual yet), then the batch's
            c.ism.update(x0[b], np.zeros(1), np.ones(1))
            ism = c.ism
            batch.x_hat[b], batch.h_prev[b], batch.d_hat[b] = ism.x_hat, ism._h_prev, ism._d_hat
            batch.u_prev[b] = ism._s_u_prev
        for _ in range(100):
            x = rng.normal(size=(B, 2)) * rng.choice([1e-4, 1e-2, 1.0], size=(B, 1))
            batch.u_mpc[:] = rng.uniform(-2.0, 2.0, B)
            batch.U_ism[:] = rng.uniform(0.0, 1.5, B)
            batch.ism_instant(0, x, list(range(B)))
            for b, c in enumerate(alone):
                ism = c.ism
                u = ism.update(x[b], batch.u_mpc[b : b + 1], batch.U_ism[b : b + 1])
                c.monitor.ism_step(ism.estimate_error)
                assert (u[0], ism.s[0]) == (batch.u_ism[b], batch.sigma[b])
                assert ism._s_u_prev == batch.u_prev[b]
                assert batch._U[b, 0] == float(batch.u_mpc[b]) + float(u[0])
                assert ism.estimate_error == batch.rec_r[0, b]
                for mine, theirs in ((ism.x_hat, batch.x_hat), (ism._h_prev, batch.h_prev),
                                     (ism._d_hat, batch.d_hat)):  # fmt: skip
                    np.testing.assert_array_equal(mine, theirs[b], strict=True)
                assert c.monitor.counters() == together[b].monitor.counters()
                # h_d(x) as an elementwise sum instead of the gemv (the ddots of s, u* and
                # |d - d_hat| over n = 2 are no fused sums on every build: not asserted)
                A = ism.map.A_d
                h_x = A[:, 0] * x[b, 0] + A[:, 1] * x[b, 1]
                elementwise_differs |= bool(np.any(h_x != ism._h_prev))
    assert elementwise_differs


@pytest.mark.mutation
def test_the_equality_check_catches_a_multirate_batch_without_the_kernels(monkeypatch):
    monkeypatch.setattr(multirate_batch, "np", _EinsumNumPy())
    with pytest.raises(AssertionError):
        test_batch_ism_instant_is_the_scalar_update_and_monitor_on_random_states()
