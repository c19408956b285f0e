"""The manipulator's runs batched (``schemes/arm_batch.py``, ``batch_physics._ArmPhysics``):
every batched arm run equals its single run bit for bit (trace, counters, status, signals,
metrics; timing aside) for arm_tracking over seeds, x0s, payloads, friction and a run's own
MjModel change, for the other arm files the kind accepts and the ISM variants, with runs
diverging inside the batch; the batch's step against the scalar law and the inverse dynamics
on random states; the inner loop's vectorised torque fields against their per-row formula;
the predicate."""

from __future__ import annotations

import numpy as np
import pinocchio as pin
import pytest

import mpcism_mj
from mpcism_mj.running import batch_physics
from mpcism_mj.running.batch import batchable
from mpcism_mj.schemes import arm_batch
from mpcism_mj.schemes.arm_batch import ArmISMBatch
from tests.test_batch import assert_same_runs, quiet, stacks

SHORT = "sim.duration=0.2"
# G B = I (decoupled) with G x and period G A x sums the gemv fuses (the file's G = B' has one
# entry per row: no sum to differ in)
G_SUMS = "ism.G=[[0.3,0.1,1.0,0.0],[0.2,0.4,0.0,1.0]]"
FAR = "sim.allow_infeasible_x0=true"


def test_arm_tracking_runs_the_same_batched_over_seeds_x0s_payloads_and_friction():
    runs = [
        [SHORT, "sim.seed=1"],
        [SHORT, "sim.seed=2", "sim.x0=[-0.5,0.7,0.1,-0.2]", "plant.payload_mass=0.2"],
        [
            SHORT,
            "sim.seed=3",
            "sim.x0=[-0.7,0.9,0.0,0.3]",
            "disturbance.frictionloss=[0.3,0.8]",
            "disturbance.damping=[0.1,0.6]",
        ],
    ]
    assert all(assert_same_runs("arm_tracking", runs))


@pytest.mark.slow
def test_a_run_that_changes_its_own_mjmodel_is_batched_beside_the_others(monkeypatch):
    import tests.test_batch as test_batch

    def changed(name, runs, **kw):  # the second run's plant: a heavier, more damped forearm
        built = stacks(name, runs, **kw)
        model = built[1].plant.model
        model.body_mass[2] *= 1.3
        model.dof_damping[1] += 0.2
        return built

    monkeypatch.setattr(test_batch, "stacks", changed)
    assert all(assert_same_runs("arm_tracking", [[SHORT, f"sim.seed={j}"] for j in range(3)]))


@pytest.mark.parametrize(
    "overrides",
    [
        [G_SUMS],
        pytest.param(["ism.variant='sign'"], marks=pytest.mark.slow),
        pytest.param(["ism.variant='boundary'", G_SUMS], marks=pytest.mark.slow),
        pytest.param(["rates.ism_period=0.002"], marks=pytest.mark.slow),
        pytest.param(["ism.realign=false"], marks=pytest.mark.slow),
        pytest.param(["sim.duration=1.0"], marks=pytest.mark.slow),  # the whole min-jerk start
    ],
)
def test_arm_ism_variants_and_rates_run_the_same_batched(overrides):
    runs = [[SHORT, f"sim.seed={j}", *overrides] for j in (4, 5)]
    assert all(assert_same_runs("arm_tracking", runs))


@pytest.mark.slow
@pytest.mark.parametrize("name", ["arm_3link_tracking", "panda_tracking", "arm_sinusoid"])
def test_the_other_arm_files_run_the_same_batched(name):
    runs = [[f"sim.seed={seed}", "sim.duration=0.3"] for seed in (1, 2, 3)]
    assert all(assert_same_runs(name, runs))


def test_diverging_arm_runs_leave_the_batch_and_the_others_finish_identically():
    runs = [
        [SHORT, "sim.seed=1"],
        [SHORT, "sim.x0=[0.0,0.0,3e4,1e4]", FAR],  # QACC huge at step 7, between MPC instants
        [SHORT, "sim.x0=[0.0,0.0,1e300,0.0]", FAR],  # QVEL at the first step
    ]
    single = [quiet(mpcism_mj.simulate, s) for s in stacks("arm_tracking", runs)]
    assert [r.samples for r in single] == [201, 8, 1]
    assert single[1].status.startswith("diverged before t = 0.0080 s: MuJoCo: Nan, Inf or huge")
    assert all(assert_same_runs("arm_tracking", runs))


def test_batch_step_is_the_scalar_law_and_the_inverse_dynamics_on_random_states():
    """``ArmISMBatch.between`` against ``ContinuousISM.update_floats`` and
    ``InverseDynamics.command`` run by run, over many random states and held inputs, for
    every variant; and the check can fail: the elementwise sums the batch does not use
    differ from the law's gemv."""
    rng = np.random.default_rng(19)
    for variant in ("sign", "boundary", "filtered"):
        ov = [f"ism.variant='{variant}'", G_SUMS, "sim.duration=0.1"]
        built = stacks("arm_tracking", [ov] * 2)
        loops = [s.controller for s in built]
        x0 = np.array([-0.6, 0.8, 0.0, 0.0])
        for c in loops:
            rows = {"t": np.zeros(3), "x": np.zeros((3, 4)), "u_cmd": np.zeros((3, 2))}
            c.reset(x0, rows)
        batch = ArmISMBatch(loops, rows=2)
        batch.u_mpc[:] = rng.uniform(-5, 5, (2, 2))
        elementwise_differs = False
        for _ in range(200):
            x = rng.normal(size=(2, 4)) * rng.choice([1e-6, 1.0, 1e3], size=(2, 1))
            x[:, :2] = np.clip(x[:, :2], -3.0, 3.0)
            tau = batch.between(1, x, [0, 1])
            for b, c in enumerate(loops):
                ism, inner = c.inner.ism, c.inner
                u_ism = ism.update_floats(x[b], batch.u_mpc[b].tolist())
                assert u_ism == batch.u_ism[b].tolist()
                assert ism.last_sigmas == batch.sigma[b].tolist()
                assert ism._d_phi == batch.phi[b].tolist()
                v = np.array([m + u for m, u in zip(batch.u_mpc[b].tolist(), u_ism, strict=True)])
                assert v.tolist() == batch.rec_v[1, b].tolist()
                assert c.law.command(x[b], v).tolist() == tau[b].tolist()
                assert inner.m == 2
                r, gemv = ism._rows, ism._rows.dot(x[b])
                elementwise = (r * x[b]).sum(axis=1)
                elementwise_differs |= bool(np.any(elementwise != gemv))
        assert elementwise_differs


@pytest.mark.parametrize(
    "name", ["arm_tracking", pytest.param("panda_tracking", marks=pytest.mark.slow)]
)
def test_the_torque_fields_are_the_per_row_formula(name):
    """``InverseDynamics.mass_matrices`` and ``commands`` (one Pinocchio call per row, the rest
    over the rows at once) against ``mass_matrix`` and ``torque`` row by row, and the stacked
    matmul against ``M @ v`` per row; elementwise products would differ (the check can fail)."""
    rng = np.random.default_rng(7)
    law = stacks(name, [["sim.duration=0.1"]])[0].controller.law
    nq = law.nq
    x = rng.normal(size=(300, 2 * nq))
    v = rng.normal(size=(300, nq)) * 30.0
    M = law.mass_matrices(x[:, :nq])
    products = np.matmul(M, v[:, :, None])[:, :, 0]
    commands = law.commands(x, v)
    differs = False
    for i in range(len(x)):
        Mi = law.mass_matrix(x[i, :nq])
        assert Mi.tolist() == M[i].tolist()
        assert (Mi @ v[i]).tolist() == products[i].tolist()
        expected = law.torque(x[i, :nq], x[i, nq:], v[i])[law.dofs] / law.gains
        assert expected.tolist() == commands[i].tolist()
        differs |= bool(np.any((Mi * v[i]).sum(axis=1) != products[i]))
    assert differs


def test_the_predicate_says_which_arm_controllers_the_kind_batches():
    def one(name, overrides=()):
        return stacks(name, [["sim.duration=0.1", *overrides]])[0]

    for name in ("arm_tracking", "arm_sinusoid"):
        stack = one(name)
        assert arm_batch.batchable(stack.controller) and batchable(stack)
        assert batch_physics.arm_physics(stack.plant)
        assert batch_physics.cart_physics(stack.plant) is None
    refused = [
        one("arm_multirate"),  # other kinds (their own modules)
        one("arm_event_triggered"),
        one("cart_ism_mpc"),
    ]
    assert not any(arm_batch.batchable(s.controller) for s in refused)
    noisy = one("arm_tracking", ["sensing.noise=0.001"])
    assert arm_batch.batchable(noisy.controller) and not batchable(noisy)  # the loop's rule
    # what the kind does not know, each refused: no ISM (the NumPy add of u_MPC), a coupled
    # ISM (its NumPy path's (G B)^-1 Sigma product), an inverse dynamics off its float path
    # (no damping, a spring or a gear: its NumPy path's sums)
    loop = one("arm_tracking").controller
    for change in ("ism", "coupled", "law"):
        ism, terms = loop.inner.ism, loop.law._float_terms
        if change == "ism":
            loop.inner.ism = None
        elif change == "coupled":
            ism._decoupled = False
        else:
            loop.law._float_terms = None
        assert not arm_batch.batchable(loop), change
        loop.inner.ism, ism._decoupled, loop.law._float_terms = ism, True, terms
    assert arm_batch.batchable(loop)


def test_rnea_is_called_per_run_with_the_rows_of_the_batch(monkeypatch):
    """The batch's Pinocchio calls: one per active run and physics step between MPC instants,
    none for a run that left the batch."""
    calls = []
    rnea = pin.rnea

    def counting(model, data, q, qd, v):
        calls.append(id(data))
        return rnea(model, data, q, qd, v)

    built = stacks("arm_tracking", [["sim.duration=0.05", f"sim.seed={j}"] for j in range(2)])
    for s in built:
        s.controller.reset(s.x0, {"t": np.zeros(51), "x": np.zeros((51, 4)),
                                  "u_cmd": np.zeros((51, 2))})  # fmt: skip
    batch = ArmISMBatch([s.controller for s in built], rows=51)
    monkeypatch.setattr(arm_batch.pin, "rnea", counting)
    batch.between(1, np.zeros((2, 4)), [1])
    assert calls == [id(built[1].controller.law._data)]


@pytest.mark.slow
@pytest.mark.parametrize(
    "overrides",
    [
        ["disturbance.kind='none'"],
        ["disturbance.kind='constant'", "disturbance.matched_amplitude=[1.0,0.5]"],
        ["disturbance.kind='aligned'"],
    ],
)
def test_arm_disturbances_off_the_fused_path_run_the_same_through_plant_step(overrides):
    runs = [[SHORT, f"sim.seed={j}", *overrides] for j in (1, 2)]
    assert not batch_physics.arm_physics(stacks("arm_tracking", runs[:1])[0].plant)
    assert all(assert_same_runs("arm_tracking", runs))


# -- mutations (python -m pytest -m mutation): the equality checks notice a broken batch ----


class _ElementwiseNumPy:
    """NumPy with ``matmul`` as elementwise products summed (no gemv; at n = 4 ``einsum``
    happens to sum as the gemv does, so the cart's mutation would not tell)."""

    def __getattr__(self, name):
        return getattr(np, name)

    @staticmethod
    def matmul(a, b):
        return (a * np.swapaxes(b, -1, -2)).sum(axis=-1)[..., None]


@pytest.mark.mutation
def test_the_equality_check_catches_an_arm_batch_without_the_gemv(monkeypatch):
    monkeypatch.setattr(arm_batch, "np", _ElementwiseNumPy())
    with pytest.raises(AssertionError):
        test_batch_step_is_the_scalar_law_and_the_inverse_dynamics_on_random_states()
    with pytest.raises(AssertionError):
        assert_same_runs("arm_tracking", [[SHORT, G_SUMS, f"sim.seed={j}"] for j in (1, 2)])


@pytest.mark.mutation
def test_the_equality_check_catches_an_arm_physics_that_drops_the_unmatched_noise(monkeypatch):
    original = batch_physics._ArmPhysics

    def no_noise(plants):
        physics = original(plants)
        physics.steps = [(*e[:7], [[0.0, 0.0]] * len(e[7]), *e[8:]) for e in physics.steps]
        return physics

    monkeypatch.setattr(batch_physics, "_ArmPhysics", no_noise)
    with pytest.raises(AssertionError):
        assert_same_runs("arm_tracking", [[SHORT, f"sim.seed={j}"] for j in (1, 2)])
