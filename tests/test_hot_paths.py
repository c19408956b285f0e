"""The rollout's fast paths give what the general code beside them gives, bit for bit.

Each fast path (the min-jerk window, the reference window's caches, the inverse dynamics in
floats, the unmatched noise in floats, the plant's fused friction-and-noise step) is run next
to the general path it stands in for, on the same inputs, and compared with
``assert_array_equal``: the runs' traces must not change by a single rounding.
"""

from types import SimpleNamespace

import mujoco
import numpy as np
import pytest

from mpcism_mj import config as config_mod
from mpcism_mj.control.reference import Reference
from mpcism_mj.errors import SolverError
from mpcism_mj.running.build import build
from mpcism_mj.schemes.common import reference_window

START, DURATION = 0.5, 2.0


def _min_jerk(nq: int = 2) -> Reference:
    section = SimpleNamespace(
        kind="min_jerk", value=(0.7, -0.9, 0.3)[:nq], initial=(), start=START, duration=DURATION
    )
    return Reference(section, nq, 2 * nq, np.array([0.1, -0.2, 0.05, 0.0, 0.0, 0.0])[: 2 * nq])


def _times(rng: np.random.Generator) -> np.ndarray:
    """Random times around the motion, with its edges and the round-off next to them."""
    edges = np.array([START, START + DURATION, 0.0, 3.0])
    near = np.concatenate([np.nextafter(edges, -np.inf), np.nextafter(edges, np.inf)])
    return np.concatenate([rng.uniform(-0.5, 3.5, 200), edges, near])


@pytest.mark.parametrize("nq", [1, 2, 3])
def test_min_jerk_states_match_the_general_polynomials(nq):
    ref, rng = _min_jerk(nq), np.random.default_rng(0)
    for size in (1, 2, 11, 219):
        t = _times(rng)[:size] if size < 219 else _times(rng)
        np.testing.assert_array_equal(ref.states(t), np.hstack(ref._positions(t)))


def test_a_held_piece_is_what_states_gives_at_every_time_in_it():
    ref, rng = _min_jerk(), np.random.default_rng(1)
    before = ref.states(np.array([START - 1.0]))[0]
    after = ref.states(np.array([START + DURATION + 1.0]))[0]
    seen = set()
    for t0 in np.concatenate([rng.uniform(-0.5, 3.5, 300), [START, START + DURATION]]):
        t = t0 + np.array([0.0, 0.02, 0.04, 0.2])
        piece = ref.held(float(t[0]), float(t[-1]))
        seen.add(piece)
        if piece is not None:
            expected = before if piece == 0 else after
            np.testing.assert_array_equal(ref.states(t), np.tile(expected, (t.size, 1)))
    assert seen == {0, 1, None}


def _original_window(parts, mpc, t0, first_period):
    """reference_window as it was before its caches: the definition they must reproduce."""
    d = mpc.design
    N, T = d.horizon, d.period
    times = t0 + np.concatenate([[0.0], first_period + T * np.arange(N)])
    r = np.hstack(parts.reference._positions(times))
    A0, B0 = (M.copy() for M in mpc.first_step_map(first_period))
    v = np.empty((N, d.B_d.shape[1]))
    v[0] = np.linalg.pinv(B0) @ (r[1] - A0 @ r[0])
    v[1:] = (r[2:] - r[1:-1] @ d.A_d.T) @ np.linalg.pinv(mpc.first_step_map(T)[1].copy()).T
    return r, v


@pytest.fixture(scope="module")
def arm():
    return build(config_mod.load("arm_tracking", ["sim.duration=0.5", "sim.progress=false"]))


@pytest.mark.slow
def test_reference_window_with_its_caches_is_the_original(arm):
    scheme = arm.controller.inner
    parts, mpc = scheme.parts, scheme.supervisor.mpc
    T = mpc.design.period
    for first in (T, 0.007):  # the periodic MPC's first interval, and an asynchronous one
        for k in range(160):  # t0 from 0 to 3.2 s: before, during and after the motion
            t0 = k * T
            r, v = reference_window(parts, mpc, t0, first)
            r0, v0 = _original_window(parts, mpc, t0, first)
            np.testing.assert_array_equal(r, r0)
            np.testing.assert_array_equal(v, v0)
    dt, rng = parts.schedule.dt, np.random.default_rng(4)
    steady = np.arange(0, 3300, 20)  # the periodic schemes' instants: served from blocks
    irregular = np.cumsum(rng.integers(1, 40, 150))  # event-triggered-like stamps
    for first, stamps in ((T, steady), (0.007, steady), (T, irregular), (T, steady[::-1])):
        for i in stamps.tolist():
            r, v = reference_window(parts, mpc, i * dt, first)
            r0, v0 = _original_window(parts, mpc, i * dt, first)
            np.testing.assert_array_equal(r, r0)
            np.testing.assert_array_equal(v, v0)
    assert len(parts.reference.window_cache) == 2
    r, _ = reference_window(parts, mpc, 3.0, T)  # a held piece: cached, read-only
    with pytest.raises(ValueError):
        r[0, 0] = 1.0


def test_first_step_map_is_cached_read_only_and_the_exact_hold(arm):
    mpc = arm.controller.inner.supervisor.mpc
    A0, B0 = mpc.first_step_map(0.007)
    assert mpc.first_step_map(0.007)[0] is A0
    assert not A0.flags.writeable and not B0.flags.writeable
    # The arm's MPC model is the double integrator per joint, whose hold over t is known in
    # closed form (A = [[0, I], [0, 0]] is nilpotent): e^{A t} = [[I, t I], [0, I]] and
    # int_0^t e^{A s} ds B = [[t^2 / 2 I], [t I]]. Checked for the periodic first interval
    # (the design's own A_d, B_d) and an asynchronous one.
    eye, zero = np.eye(2), np.zeros((2, 2))
    d = mpc.design
    for t, (A0, B0) in (
        (d.period, (d.A_d, d.B_d)),
        (d.period, mpc.first_step_map(d.period)),
        (0.007, mpc.first_step_map(0.007)),
    ):
        np.testing.assert_allclose(A0, np.block([[eye, t * eye], [zero, eye]]), rtol=0, atol=1e-15)
        np.testing.assert_allclose(B0, np.vstack([t * t / 2 * eye, t * eye]), rtol=1e-13, atol=0)


def _outside(mpc, x: np.ndarray) -> bool:
    """True when solve refuses x for the intersample box (any other outcome: False)."""
    try:
        mpc.solve(x)
    except SolverError as exc:
        return "outside X less the intersample margin" in str(exc)
    return False


def test_solve_refuses_a_start_outside_the_intersample_box(arm):
    mpc = arm.controller.inner.supervisor.mpc
    lo, hi = mpc._x0_box
    x = 0.5 * (lo + hi)
    assert not _outside(mpc, x)
    for j in range(x.size):
        for bad, allowed in ((lo[j] - 1e-6, lo[j] - 0.5e-9), (hi[j] + 1e-6, hi[j] + 0.5e-9)):
            y = x.copy()
            y[j] = bad
            assert _outside(mpc, y)
            y[j] = allowed  # inside the 1e-9 allowance
            assert not _outside(mpc, y)
    for j in range(x.size):  # NaN compares false both ways: the box must still refuse it
        for bad in (np.nan, np.inf, -np.inf):
            y = x.copy()
            y[j] = bad
            with pytest.raises(SolverError, match="x0 is not finite"):
                mpc.solve(y)


def test_inverse_dynamics_in_floats_is_the_numpy_path(arm):
    law = arm.controller.law
    assert law._float_terms is not None
    rng = np.random.default_rng(2)
    for _ in range(200):
        x, v = rng.uniform(-3, 3, 4), rng.uniform(-50, 50, 2)
        fast = law.command(x, v).copy()
        terms, law._float_terms = law._float_terms, None
        try:
            general = law.command(x, v).copy()
        finally:
            law._float_terms = terms
        np.testing.assert_array_equal(fast, general)


@pytest.mark.slow
def test_fused_and_hooked_plant_steps_are_the_same(arm):
    """The arm's plant with its friction and noise fused into the step, and the same plant
    (a second build, the same seed) through the hooks, with the noise in NumPy rows."""
    cfg = config_mod.load("arm_tracking", ["sim.duration=0.5", "sim.progress=false"])
    fused, hooked = build(cfg).plant, build(cfg).plant
    assert fused._fused_arm is not None
    hooked._fused_arm = None
    noise = hooked.disturbances.items[1]
    np.testing.assert_array_equal(noise.steps, fused.disturbances.items[1].steps)
    x0 = np.array([0.1, -0.2, 0.0, 0.0])
    fused.reset(x0)
    hooked.reset(x0)
    rng = np.random.default_rng(3)
    xa, xb = np.zeros(4), np.zeros(4)
    for i in range(fused.n_steps):
        u = rng.uniform(-20, 20, 2)
        fused.step(u)
        if i % 2:  # the float rows of the hook, then the NumPy row it replaced
            hooked.step(u)
        else:
            hooked._ctrl[:] = u
            mujoco.mj_step(hooked.model, hooked.data)
            hooked.disturbances.items[0].after_step(i)
            hooked.data.qpos[:] += noise.steps[i]
            hooked._step_index = i + 1
        fused.read(xa)
        hooked.read(xb)
        np.testing.assert_array_equal(xa, xb)
    rows = np.zeros((fused.n_steps + 1, 4))
    np.testing.assert_array_equal(fused.matched_trace(rows), hooked.matched_trace(rows))
