"""The event-triggered cart batched (issue 19, ``schemes/event_triggered_batch.py``): every
batched run equals its single run bit for bit (trace, counters, status, signals, metrics;
timing aside) for the shipped file over seeds and x0, for the keys that change its code
paths (trigger, ISM, disturbance, network: every network is batched), with a run diverging
inside the batch; the batch's per-step sensor and input law against the scalar one on random
states; what ``batchable`` refuses."""

from __future__ import annotations

import numpy as np
import pytest

import mpcism_mj
from mpcism_mj.running.batch import batchable, simulate_batch
from mpcism_mj.schemes import event_triggered_batch, periodic_batch
from mpcism_mj.schemes.event_triggered_batch import EventTriggeredBatch
from tests.test_batch import CART_X0, assert_same_runs, quiet, stacks

NAME = "cart_event_triggered"
SLOW = pytest.mark.slow


def test_the_shipped_file_over_seeds_and_x0_runs_the_same_batched():
    runs = [
        [f"sim.seed={seed}", "sim.duration=0.3", x0]
        for seed, x0 in zip((1, 2, 3), CART_X0, strict=True)
    ]
    assert all(assert_same_runs(NAME, runs))


#: the keys that change the batch's code paths, one run each (one batch per group key)
VARIANTS = [
    ["trigger.eps1=0.05", "trigger.eps2=0.005"],  # many transmissions, at each run's own steps
    ["trigger.eps1=0.05", "trigger.eps2=0.005", "trigger.check_period=0.002"],
    ["trigger.enabled=false"],  # periodic: every MPC instant
    ["trigger.nominal_input='mpc'", "trigger.eps1=0.1"],
    ["ism.variant='boundary'", "trigger.eps1=0.1"],
    ["ism.variant='filtered'", "ism.realign=false"],
    ["disturbance.kind='friction'", "disturbance.frictionloss=0.3"],
    ["mpc.terminal='none'"],  # the sensor's refreshes before the plan runs out
    ["ism.enabled=false", "mpc.design='nominal'"],  # u = u_MPC alone
]
#: more of them, in CI (-m slow)
MORE_VARIANTS = [
    ["mpc.design='nominal'", "trigger.eps1=0.1"],  # no realignment
    ["ism.G=[1.3,0.7]", "trigger.eps1=0.1"],  # G x a sum the gemv fuses
    ["disturbance.kind='constant'", "disturbance.matched_amplitude=0.5"],
    ["disturbance.kind='none'"],
    ["disturbance.kind='aligned'"],  # through each run's own Plant.step
]


def test_trigger_ism_and_disturbance_variants_run_the_same_batched():
    runs = [["sim.seed=4", "sim.duration=0.3", CART_X0[1], *ov] for ov in VARIANTS]
    assert all(assert_same_runs(NAME, runs))


@pytest.mark.slow
@pytest.mark.parametrize("overrides", VARIANTS + MORE_VARIANTS)
def test_each_variant_runs_the_same_in_a_batch_of_its_own(overrides):
    runs = [
        [f"sim.seed={j}", "sim.duration=0.4", x0, *overrides] for j, x0 in enumerate(CART_X0[:2])
    ]
    assert all(assert_same_runs(NAME, runs))


EPS = ["trigger.eps1=0.05", "trigger.eps2=0.005"]


NETWORKS = [
    ["network.state_delay=0.001", "network.plan_delay=0.0015"],  # states in flight
    ["network.delay='uniform'", "network.state_delay_max=3e-3", "network.plan_delay_max=2e-3"],
    ["network.state_loss=0.4", "network.plan_loss=0.3", "network.plan_delay=0.001"],
    ["network.state_loss=0.5", "trigger.enabled=false"],  # skipped periodic instants
]


@pytest.mark.parametrize(
    "overrides",
    [NETWORKS[2], *(pytest.param(n, marks=SLOW) for n in NETWORKS[:2] + NETWORKS[3:])],
)
def test_delayed_random_and_lossy_networks_are_batched_and_run_the_same(overrides):
    runs = [
        [f"sim.seed={j}", "sim.duration=0.4", x0, *EPS, *overrides] for j, x0 in enumerate(CART_X0)
    ]
    assert all(assert_same_runs(NAME, runs))
    counters = [r.counters for r in quiet(simulate_batch, stacks(NAME, runs), 1)]
    assert sum(c["state_packets_sent"] for c in counters) > 2 * len(runs)  # through the network
    if any("loss" in ov for ov in overrides):
        assert sum(c["state_packets_lost"] + c["plan_packets_lost"] for c in counters)


def test_a_diverging_run_leaves_the_batch_and_the_others_finish_identically():
    far = "sim.allow_infeasible_x0=true"
    runs = [
        ["sim.duration=0.4", "sim.seed=1", *EPS],
        ["sim.duration=0.4", "sim.x0=[9.9e9,1e9]", far],
        ["sim.duration=0.4", "sim.x0=[1e300,0.0]", far],
        ["sim.duration=0.4", "sim.seed=2", *EPS],
    ]
    single = [quiet(mpcism_mj.simulate, s) for s in stacks(NAME, runs)]
    assert [r.samples for r in single][::3] == [801, 801]
    assert all(r.samples < 801 and r.status.startswith("diverged") for r in single[1:3])
    assert all(assert_same_runs(NAME, runs))


@pytest.mark.slow  # 1.5 s runs of many transmissions, a lossy delayed network: about 10 s
@pytest.mark.parametrize("overrides", [[], EPS, [*EPS, "network.state_loss=0.3",
                                                  "network.plan_delay=0.002"]])  # fmt: skip
def test_longer_runs_run_the_same_batched(overrides):
    runs = [
        [f"sim.seed={j}", "sim.duration=1.5", f"sim.x0=[{-2.4 + 0.1 * j!r},1.7]", *overrides]
        for j in range(5)
    ]
    assert all(assert_same_runs(NAME, runs))


def test_the_predicate_batches_the_cart_and_refuses_the_general_kernels():
    def one(name, overrides=()):
        return stacks(name, [["sim.duration=0.1", *overrides]])[0]

    for ov in ([], ["network.state_loss=0.2", "network.plan_delay=0.001"],
               ["trigger.enabled=false"], ["mpc.terminal='none'"]):  # fmt: skip
        assert batchable(one(NAME, ov))
    refused = [
        one("two_carts_event_triggered"),  # 4 states, 2 inputs: the NumPy kernels
        one("arm_event_triggered"),
        # a tracking reference: the actuator's general law
        one(NAME, ["mpc.terminal='none'", "reference.kind='setpoint'", "reference.value=[0.5,0]"]),
        one(NAME, ["sensing.noise=0.001"]),
    ]
    assert not any(batchable(s) for s in refused)
    assert not event_triggered_batch.batchable(one("cart_ism_mpc").controller)


def _reset(controllers, rows):
    x0 = np.array([-2.2, 1.7])
    for c in controllers:
        trace = {"t": np.zeros(rows), "x": np.zeros((rows, 2)), "u_cmd": np.zeros((rows, 1))}
        c.reset(x0, trace)


@pytest.mark.parametrize(
    "variant", ["sign", *(pytest.param(v, marks=SLOW) for v in ("boundary", "filtered"))]
)
def test_batch_sensor_and_input_law_is_the_scalar_one_on_random_states(variant):
    """``EventTriggeredBatch.check`` and ``.inputs`` against ``SmartSensor.check`` and
    ``_FloatInputs.step`` run by run, over random states, copies, inputs in flight or not,
    every ISM variant, an MPC instant's realignment; and the check can fail: the copies'
    sums in another order differ from the scalar law's in the last bits."""
    rng = np.random.default_rng(23)
    ov = [f"ism.variant='{variant}'", "ism.G=[1.3,0.7]", "sim.duration=0.1"]
    ctrls = [s.controller for s in stacks(NAME, [ov] * 3)]
    every = ctrls[0].schedule.mpc_every
    rows = every + 1
    _reset(ctrls, rows)
    batch = EventTriggeredBatch(ctrls, rows)
    order_differs = False
    for i in range(1, rows):  # i = every: an MPC instant, realigned
        scale = rng.choice([1e-3, 1.0, 1e2], size=(3, 1))
        X = rng.normal(size=(3, 2)) * scale
        conf, cand = rng.normal(size=(3, 2)) * scale, rng.normal(size=(3, 2)) * scale
        u_drive, u_mpc = rng.uniform(-3, 3, 3), rng.uniform(-2, 2, 3)
        flying = rng.random(3) < 0.5
        phi = rng.normal(size=3) * scale[:, 0]
        batch.conf, batch.cand = conf.T.copy(), cand.T.copy()
        batch.u_drive, batch.in_flight = u_drive.copy(), flying.copy()
        batch.n_flying = int(flying.sum())
        batch.u_mpc, batch.phi = u_mpc.copy(), phi.copy()
        due, _ = batch.check(i, X)
        u = batch.inputs(i, X)
        for b, c in enumerate(ctrls):
            s, k = c.sensor, c.sensor.kernel
            k.confirmed_1, k.confirmed_2 = conf[b].tolist()
            k.candidate_1, k.candidate_2 = cand[b].tolist()
            s.u, s.pending = float(u_drive[b]), (0 if flying[b] else -1)
            s.last_sent, s.suppressed = 0, 0
            c.ism._s_phi = float(phi[b])
            sent, due_b = s.check(i, X[b]), due is not None and b in due
            assert sent == (due_b and not flying[b])
            assert s.suppressed == int(due_b and flying[b])
            checked = (k.checked_1[i], k.checked_2[i])  # x when sent (``transmit``'s part)
            assert checked == tuple(X[b] if sent else batch.rec_checked[i, :, b])
            assert s.error_sq[i] == batch.rec_err[i, b]
            assert s.threshold_sq[i] == batch.rec_thr[i, b]
            if not sent:
                assert (k.candidate_1, k.candidate_2) == tuple(batch.cand[:, b])
            assert (k.confirmed_1, k.confirmed_2) == tuple(batch.conf[:, b])
            if i % every == 0:
                c.ism.realign(X[b])
            command = c.inputs.step(i, X[b], float(u_mpc[b]), s)
            assert command[0] == u[b] and s.u == batch.u_drive[b]
            assert (c.inputs.u_ism, c.inputs.sigma) == (batch.u_ism[b], batch.sigma[b])
            assert c.ism._s_phi == batch.phi[b]
            # the copy summed in another order than the kernel's (a11 x1 + a12 x2) + b1 u
            a11, a12, a21, a22, b1, b2 = k.coefficients
            p1, p2, w = conf[b, 0], conf[b, 1], u_drive[b]
            other = (a11 * p1 + (a12 * p2 + b1 * w), a21 * p1 + (a22 * p2 + b2 * w))
            order_differs |= other != (k.confirmed_1, k.confirmed_2)
    assert order_differs


# -- mutations (python -m pytest -m mutation): the equality checks notice a broken batch ----


@pytest.mark.mutation
def test_the_equality_check_catches_a_batch_ism_without_the_gemv(monkeypatch):
    from tests.test_batch import _EinsumNumPy

    # the ISM's gemv is periodic_batch.ScalarISMs.update's, which this batch calls
    monkeypatch.setattr(periodic_batch, "np", _EinsumNumPy())
    runs = [
        [f"sim.seed={j}", "sim.duration=0.4", "ism.G=[1.3,0.7]", x0] for j, x0 in enumerate(CART_X0)
    ]
    with pytest.raises(AssertionError):
        assert_same_runs(NAME, runs)
