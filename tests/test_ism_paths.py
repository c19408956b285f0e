"""The continuous ISM's float paths and its NumPy path give the same u_ISM and Sigma.

Decoupled channels (G B diagonal) run in Python floats, one channel at a time, and so does
one input; any other G B runs the general NumPy path. Two checks, live on random inputs:

* on the same G, the float path against the NumPy path with the float path's flag off, bit
  for bit (``test_continuous_ism_float_paths_are_the_numpy_path``);
* with T an invertible, non-diagonal (m, m), the sliding rows T G give Sigma' = T Sigma and
  the same (G B)^-1 Sigma, hence the same u_ISM: the general path on T G against the float
  path on G, to round-off.
"""

import numpy as np
import pytest

from mpcism_mj.control.ism import ContinuousISM

PERIOD = 1e-3
RTOL = 1e-12  # round-off only: T and its inverse, and the general path's matrix products


def _decoupled_case(m: int, rng: np.random.Generator):
    """A random drift A (n, n), B = [0; diag(b)] and G = [diag(g1), diag(g2)]: G B diagonal."""
    n = 2 * m
    A = rng.normal(size=(n, n))
    B = np.vstack([np.zeros((m, m)), np.diag(rng.uniform(0.5, 2.0, m))])
    G = np.hstack([np.diag(rng.uniform(0.1, 1.0, m)), np.diag(rng.uniform(0.5, 2.0, m))])
    return A, B, G


def _run(ism: ContinuousISM, states: np.ndarray, u_mpc: np.ndarray, realign_every: int):
    """(u_ISM (steps, m), Sigma (steps, m)) over the states, realigned every few steps."""
    ism.reset(states[0])
    us, sigmas = [], []
    for k, x in enumerate(states):
        if k and k % realign_every == 0:
            ism.realign(x)
        us.append(ism.update(x, u_mpc[k]).copy())
        sigmas.append(ism.sigma.copy())
    return np.array(us), np.array(sigmas)


@pytest.mark.parametrize("m", [2, 3])
@pytest.mark.parametrize("variant", ["sign", "boundary", "filtered"])
def test_float_path_matches_the_general_path(m, variant):
    rng = np.random.default_rng(10 + m)
    A, B, G = _decoupled_case(m, rng)
    Umax = rng.uniform(1.0, 5.0, m)
    T = np.eye(m) + 0.3 * rng.normal(size=(m, m))
    options = dict(period=PERIOD, variant=variant, delta=0.05, filter_tau=0.005)
    fast = ContinuousISM(A, B, G, Umax, **options)
    general = ContinuousISM(A, B, T @ G, Umax, **options)
    assert fast.decoupled and not general.decoupled  # both paths exercised

    steps = 400
    states = rng.normal(scale=0.5, size=(steps, 2 * m))
    u_mpc = rng.normal(size=(steps, m))
    u_fast, s_fast = _run(fast, states, u_mpc, realign_every=20)
    u_general, s_general = _run(general, states, u_mpc, realign_every=20)

    assert np.abs(u_fast).max() > 0.1  # the law did act
    np.testing.assert_allclose(u_fast, u_general, rtol=RTOL, atol=RTOL * Umax.max())
    sigma_back = np.linalg.solve(T, s_general.T).T  # T^-1 Sigma'
    scale = np.abs(s_fast).max()
    np.testing.assert_allclose(s_fast, sigma_back, rtol=0, atol=RTOL * scale)
    phi_back = np.linalg.solve(T, general.phi_now)
    np.testing.assert_allclose(fast.phi_now, phi_back, rtol=0, atol=RTOL * scale)


@pytest.mark.parametrize("variant", ["sign", "boundary", "filtered"])
@pytest.mark.parametrize("m", [1, 2, 3])
def test_continuous_ism_float_paths_are_the_numpy_path(m, variant):
    """The same G on both: one instance runs its float path (``update_float`` for one input,
    ``update_floats`` for decoupled channels), its twin has the flag off and runs the NumPy
    code. Bit for bit: with G B diagonal the NumPy products only add exact zeros to the float
    path's one-term products (the module's claim)."""
    rng = np.random.default_rng(300 + 10 * m + len(variant))
    A, B, G = _decoupled_case(m, rng)
    Umax = rng.uniform(1.0, 5.0, m)
    options = dict(period=1e-3, variant=variant, delta=0.05, filter_tau=0.005)
    fast, general = ContinuousISM(A, B, G, Umax, **options), ContinuousISM(A, B, G, Umax, **options)
    general._scalar = general._decoupled = False
    assert fast._scalar or fast.decoupled  # the float path is the one under test
    x = rng.normal(scale=0.5, size=2 * m)
    fast.reset(x)
    general.reset(x)
    a, b = [], []
    for k in range(500):
        x = x + 0.01 * rng.normal(size=2 * m)
        u_mpc = rng.normal(size=m)
        if k % 37 == 0:
            fast.realign(x)
            general.realign(x)
        if m == 1:  # the scalar entry point, as the schemes' fast loops call it
            a.append([fast.update_float(x, float(u_mpc[0])), fast.last_sigma])
        else:
            a.append([*fast.update_floats(x, u_mpc.tolist()), *fast.last_sigmas])
        b.append([*general.update(x, u_mpc), *general.sigma])
        a[-1] += fast.phi_now.tolist()
        b[-1] += general.phi_now.tolist()
    np.testing.assert_array_equal(a, b)
    assert len({row[0] for row in a}) >= 2  # the law did act, both ways
