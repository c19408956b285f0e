"""Every fast path against its general path, live, on random inputs (issue 14, STYLE: Tests).

The single-input hot paths keep the scalar arithmetic of the single-input code so that the
stored cart traces stay bit for bit (``tests/test_reference_traces.py``); a stored trace only
checks the inputs it happened to see. Here each fast path and the general path beside it are
driven by the same seeded random inputs, many cases, and compared bit for bit where both do
the same operations in the same order (stated per test), otherwise to a stated tolerance.

Why not always bit for bit: NumPy's matrix products go through OpenBLAS, whose kernels fuse
multiply-adds. Measured here: a 2 x 2 matrix times a vector differs from the same two products
and one sum written out in floats in 25 % of random cases, always by one rounding (it equals
the fused result). A fast path in floats and a general path in ``@`` then agree to within a
few roundings, which ``ROUNDING`` allows; the decisions (transmit, clip) must agree
exactly.

* the event-triggered kernels: the sensor's ``_TwoStateKernel`` (2 states, 1 input, floats)
  against its ``_GeneralKernel`` (NumPy, any size), the actuator's ``_FloatLaw`` against its
  ``_GeneralLaw`` and the controller's ``_FloatInputs`` against its ``_ArrayInputs``;
* ``DiscreteISM._update_single`` against the general (m-input) update;
* (``ContinuousISM``'s float paths: ``tests/test_ism_paths.py``);
* the cart's fused plant step against the disturbances' general hooks;
* ``NominalPropagator`` with one input against its multi-input path.
"""

from __future__ import annotations

from types import SimpleNamespace

import numpy as np
import pytest

from mpcism_mj import build, load_config
from mpcism_mj.control import base as base_mod
from mpcism_mj.control.base import NominalPropagator
from mpcism_mj.control.discrete_ism import DiscreteISM, LinearNominalMap
from mpcism_mj.control.ism import ContinuousISM
from mpcism_mj.nominal.linear import zoh
from mpcism_mj.schemes.event_triggered import _ArrayInputs, _FloatInputs
from mpcism_mj.schemes.smart_actuator import _FloatLaw, _GeneralLaw
from mpcism_mj.schemes.smart_sensor import SmartSensor, _GeneralKernel, _TwoStateKernel

# Relative to the values' scale (at least 1): measured worst 1.6e-15 (sensor, over 600 steps)
# and 3.7e-16 (discrete ISM); a few fused roundings accumulated, asserted with 6x to spare.
ROUNDING = 1e-14


def _close(a, b) -> None:
    a, b = np.asarray(a, dtype=float), np.asarray(b, dtype=float)
    np.testing.assert_allclose(a, b, rtol=ROUNDING, atol=ROUNDING * max(1.0, np.abs(b).max()))


def _stable(rng: np.random.Generator, n: int) -> np.ndarray:
    """A random drift with eigenvalues of real part in [-2, 0.5]: bounded over the runs."""
    A = rng.normal(size=(n, n))
    return A - (np.max(np.linalg.eigvals(A).real) + rng.uniform(-0.5, 2.0)) * np.eye(n)


# -- the event-triggered sensor ----------------------------------------------------------------


def _drive_sensors(rng, fast: SmartSensor, general: SmartSensor, steps: int) -> int:
    """Random measurements, inputs and plan deliveries/timeouts, the same for both; returns
    the transmissions. Recorded at every step and compared at the end: the decision, |e|^2,
    the threshold, the copy checked, both copies and the sensor's counters."""
    names = ("pending", "deadline", "timeouts", "suppressed", "refreshes", "last_sent")
    x = rng.normal(size=2)
    floats = {"fast": [], "general": []}
    exact = {"fast": [], "general": []}
    for i in range(steps):
        x = x + 0.02 * rng.normal(size=2)
        if rng.uniform() < 0.01:  # a jump: the trigger must fire
            x = x + rng.normal(size=2)
        for key, sensor in (("fast", fast), ("general", general)):
            due = sensor.check(i, x)
            exact[key].append([due, *(getattr(sensor, name) for name in names)])
        for key, sensor in (("fast", fast), ("general", general)):
            floats[key].append(
                [sensor.error_sq[i], sensor.threshold_sq[i], *sensor.confirmed, *sensor.candidate]
            )
        if fast.pending >= 0:
            roll = rng.uniform()
            if roll < 0.05:  # the plan for the state in flight arrives
                assert fast.acknowledge(fast.pending) == general.acknowledge(general.pending)
            elif roll < 0.07:  # a stale stamp: nothing changes
                assert not fast.acknowledge(fast.pending - 1)
                assert not general.acknowledge(general.pending - 1)
            elif i >= fast.deadline:
                fast.expire()
                general.expire()
        u = float(rng.uniform(-2.0, 2.0))
        fast.set_input(np.array([u]))
        general.set_input(np.array([u]))
        assert fast.u == u and general.u.tolist() == [u]
    np.testing.assert_array_equal(exact["fast"], exact["general"])
    _close(floats["fast"], floats["general"])
    checked = {"fast": np.zeros((steps, 2)), "general": np.zeros((steps, 2))}
    fast.kernel.write_checked(checked["fast"])
    general.kernel.write_checked(checked["general"])
    _close(checked["fast"], checked["general"])  # the copy (29) was checked against
    return int(sum(row[0] for row in exact["fast"]))


@pytest.mark.parametrize("case", range(12))
@pytest.mark.slow
def test_sensor_two_state_kernel_is_the_general_kernel(case):
    """The general kernel's A_dt @ c + B_dt @ u and e @ e are the same sums of the same
    products as the two-state kernel's written-out floats, but BLAS fuses them: to
    ``ROUNDING``; the transmissions and every counter exactly."""
    rng = np.random.default_rng(100 + case)
    A, B = _stable(rng, 2), rng.normal(size=(2, 1))
    dt = float(rng.choice([5e-4, 1e-3, 2e-3]))
    eps1 = float(rng.uniform(0.05, 0.6))
    options = dict(
        dt=dt,
        eps1=eps1,
        eps2=eps1 * float(rng.uniform(0.05, 0.5)),
        check_every=int(rng.integers(1, 4)),
        periodic_every=int(rng.choice([0, 0, 40])),
        round_trip=int(rng.integers(1, 30)),
    )
    options["refresh_every"] = int(rng.choice([0, 60]))
    fast = SmartSensor(A, B, **options)
    general = SmartSensor(A, B, **options, kernel=_GeneralKernel)
    assert type(fast.kernel) is _TwoStateKernel  # chosen for two states and one input
    x0 = rng.normal(size=2)
    steps = 600
    fast.reset(x0, steps)
    general.reset(x0, steps)
    sent = _drive_sensors(rng, fast, general, steps)
    assert sent >= 2  # t = 0 and at least one more: the decision path was exercised


# -- the event-triggered actuator and input stage ----------------------------------------------


@pytest.mark.parametrize("case", range(6))
def test_actuator_float_law_is_the_general_law(case):
    """-(k1 x1 + k2 x2) in floats against -K @ x_hat (BLAS, may fuse: to ``ROUNDING``),
    clipped in floats against ``clip_input``: whether the bound acts, exactly."""
    rng = np.random.default_rng(300 + case)
    K, hi = rng.normal(size=(1, 2)), float(rng.uniform(0.2, 2.0))
    u_bounds = np.array([[-hi, hi]])
    design = SimpleNamespace(
        K=K, u_bounds=u_bounds, clip_input=lambda u: np.clip(u, u_bounds[:, 0], u_bounds[:, 1])
    )
    fast, general = _FloatLaw(K, u_bounds), _GeneralLaw(design, None)
    values = {"fast": [], "general": []}
    for i in range(400):
        x_hat = rng.normal(size=2) * rng.choice([0.1, 1.0, 10.0])
        values["fast"].append(fast(i, x_hat))
        values["general"].append(float(general(i, x_hat)[0]))
    clipped = {key: [abs(u) == hi for u in us] for key, us in values.items()}
    assert clipped["fast"] == clipped["general"]
    assert 0 < sum(clipped["fast"]) < len(clipped["fast"])  # both branches of the clip
    _close(values["fast"], values["general"])


@pytest.mark.parametrize("drive_total", [True, False])
@pytest.mark.parametrize("with_ism", [True, False])
@pytest.mark.parametrize("case", range(3))
def test_float_inputs_are_the_array_inputs(case, with_ism, drive_total):
    """u = u_MPC + u_ISM and the copies' input: floats and lists against (1,) arrays written
    into the trace. The one-input ISM's ``update`` runs its ``update_float``, a float sum is
    an array sum of one entry, a float clamp is ``np.clip`` of one entry: bit for bit."""
    rng = np.random.default_rng(500 + case)
    A, B = _stable(rng, 2), rng.normal(size=(2, 1))
    ism_every, steps = int(rng.integers(1, 6)), 300
    u_bounds = np.array([[-1.5, 1.5]])

    def stage(kind):
        ism = None
        if with_ism:
            ism = ContinuousISM(A, B, rng_g.normal(size=2), 0.8, ism_every * 5e-4)
            ism.reset(x0)
        sensor = SmartSensor(A, B, 5e-4, 0.5, 0.05, 1, 0, round_trip=10)
        trace = {key: np.zeros((steps, 1)) for key in ("u_mpc", "u_ism", "sigma")}
        inputs = kind(ism, ism_every, u_bounds, drive_total)
        inputs.reset(trace)
        return inputs, sensor, trace

    x0 = rng.normal(size=2)
    rng_g = np.random.default_rng(case)
    fast, fast_sensor, fast_trace = stage(_FloatInputs)
    rng_g = np.random.default_rng(case)
    general, general_sensor, general_trace = stage(_ArrayInputs)
    commands, drives = {"fast": [], "general": []}, {"fast": [], "general": []}
    for i in range(steps):
        x, u_mpc = rng.normal(size=2), float(rng.uniform(-1.0, 1.0))
        for key, inputs, sensor in (
            ("fast", fast, fast_sensor),
            ("general", general, general_sensor),
        ):
            commands[key].append(float(inputs.step(i, x, u_mpc, sensor)[0]))
            drives[key].append(sensor.u)
    fast.finish()
    general.finish()
    assert commands["fast"] == commands["general"]
    assert drives["fast"] == drives["general"]
    assert all(type(u) is float for u in drives["general"])  # the two-state kernel's form
    for key in ("u_mpc", "u_ism", "sigma"):
        np.testing.assert_array_equal(fast_trace[key], general_trace[key])
    if with_ism and drive_total:
        assert any(abs(u) == 1.5 for u in drives["fast"])  # the clamp acted


# -- the discrete ISM --------------------------------------------------------------------------


def _general_twin(ism: DiscreteISM) -> DiscreteISM:
    """The same single-input ISM made to run the m-input code: its gain (C B_d)^-1 C as that
    code forms it (a solve), the flag that picks the path off."""
    ism._single = False
    ism.CB = np.atleast_2d(ism.CB)
    ism._gain = np.linalg.solve(ism.CB, ism.C)
    return ism


@pytest.mark.parametrize("estimate", [True, False])
@pytest.mark.parametrize("case", range(6))
@pytest.mark.slow
def test_discrete_ism_single_input_is_the_general_update(case, estimate):
    """The gain is C / CB on one path and LAPACK's 1 x 1 solve on the other (one rounding
    apart in some cases); C (x - x_hat) and the gain's product are sums the general path
    forms with ``@`` (BLAS, fused): to ``ROUNDING``; whether u_ISM is clipped, exactly."""
    rng = np.random.default_rng(200 + case)
    n = int(rng.integers(2, 5))
    A, B = _stable(rng, n), rng.normal(size=(n, 1))
    tau = float(rng.choice([1e-3, 5e-3, 1e-2]))
    C = rng.normal(size=n)
    u_bounds = np.array([[-2.0, 2.0]])
    fast = DiscreteISM(LinearNominalMap(A, B, tau), C, estimate, u_bounds)
    general = _general_twin(DiscreteISM(LinearNominalMap(A, B, tau), C, estimate, u_bounds))
    _close(fast._gain, general._gain[0])  # C / CB; LAPACK's solve may scale by 1 / CB
    x = rng.normal(size=n)
    fast.reset(x)
    general.reset(x)
    records, clipped = {"fast": [], "general": []}, {"fast": [], "general": []}
    for t in range(400):
        if t % int(rng.integers(5, 30)) == 0:  # an MPC instant: the prediction restarts
            fast.reset_prediction(x)
            general.reset_prediction(x)
        u_mpc = rng.uniform(-1.5, 1.5, 1)
        U = rng.uniform(0.0, 1.0, 1)
        for key, ism in (("fast", fast), ("general", general)):
            u = ism.update(x, u_mpc, U)[0]
            clipped[key].append(abs(u) == U[0])
            error = ism.estimate_error if t else 0.0
            records[key].append([u, *ism.s, *ism.x_hat, *ism.d_prev, error])
        # the plant: the nominal map, a random matched force and noise, the applied input
        force = u_mpc[0] + records["fast"][-1][0] + rng.normal()
        x = fast.map.A_d @ x + fast.B_d * force + 1e-3 * rng.normal(size=n)
    assert clipped["fast"] == clipped["general"]
    assert 0 < sum(clipped["fast"]) < len(clipped["fast"])  # both branches of the clip
    _close(records["fast"], records["general"])


# -- the cart's fused plant step ---------------------------------------------------------------


@pytest.mark.parametrize("seed", [0, 11])
@pytest.mark.slow
def test_the_carts_fused_step_is_the_general_hooks(seed):
    """The paper's cart fuses W sin(v) and the unmatched noise into ``Plant.step``; the twin
    (the same build) runs the disturbances' hooks with their general NumPy branches (the
    force through the gains and dofs, the noise by rows). Bit for bit: a gain of exactly 1.0
    and one dof, one noise row of one entry, the same operations in the same order."""
    cfg = load_config("cart_ism_mpc", ["sim.duration=0.5", f"sim.seed={seed}"])
    fused, general = build(cfg).plant, build(cfg).plant
    assert fused._fused is not None
    general._fused = None
    sine, noise = general.disturbances.items
    sine._scalar = False
    noise._scalar, noise._rows = None, noise.steps.tolist()
    np.testing.assert_array_equal(noise.steps, fused.disturbances.items[1].steps)
    rng = np.random.default_rng(seed)
    x0 = rng.uniform(-2.5, 2.5, 2)
    fused.reset(x0)
    general.reset(x0)
    xa, xb = np.zeros((fused.n_steps, 2)), np.zeros((fused.n_steps, 2))
    for i, u in enumerate(rng.uniform(-3.0, 3.0, (fused.n_steps, 1))):  # past the ctrlrange too
        fused.step(u)
        general.step(u)
        fused.read(xa[i])
        general.read(xb[i])
    np.testing.assert_array_equal(xa, xb)
    rows = np.zeros((fused.n_steps + 1, 2))
    np.testing.assert_array_equal(fused.matched_trace(rows), general.matched_trace(rows))


# -- the nominal propagator --------------------------------------------------------------------


@pytest.mark.parametrize("case", range(8))
def test_nominal_propagator_one_input_is_the_multi_input_path(case, monkeypatch):
    """One input keeps the vector recursion and inputs * u; the multi-input path a matrix
    recursion and inputs @ u. The twin gets the same B_dt with a zero column appended (its
    ZOH patched to the same maps, so only the paths differ). To ``ROUNDING`` of the state's
    scale: BLAS forms the matrix-matrix and matrix-vector products with its own summation
    and fused multiply-adds (measured: 14 % of the entries differ, by at most 8.9e-16 of the
    scale)."""
    rng = np.random.default_rng(400 + case)
    n = int(rng.integers(2, 6))
    A, B = _stable(rng, n), rng.normal(size=(n, 1))
    dt, max_steps = float(rng.choice([5e-4, 1e-3])), int(rng.integers(20, 400))
    fast = NominalPropagator(A, B, dt, max_steps)
    A_dt, B_dt = zoh(A, B, dt)
    monkeypatch.setattr(base_mod, "zoh", lambda *_: (A_dt, np.hstack([B_dt, np.zeros((n, 1))])))
    general = NominalPropagator(A, np.hstack([B, np.zeros((n, 1))]), dt, max_steps)
    assert fast.m == 1 and general.m == 2
    np.testing.assert_array_equal(fast.powers, general.powers)
    for _ in range(50):
        x, u = rng.normal(size=n), rng.normal(size=1)
        steps = int(rng.integers(0, max_steps + 1))
        a = fast.block(x, u, steps)
        b = general.block(x, np.array([u[0], 0.0]), steps)
        assert a.shape == b.shape == (steps + 1, n)
        scale = np.abs(a).max()
        np.testing.assert_allclose(a, b, rtol=0, atol=ROUNDING * scale)
