"""Tube MPC (scheme 'tube_mpc', docs/tube.md): the error's invariant set, its accuracy, the
tightening it gives, the region of attraction, and the closed loop under the adversarial
disturbances at their declared bounds.

Every set property is checked by a second method the code does not use: the 2-D set as the
convex hull of the explicit Minkowski sum (its facets, its vertices), the 4-D set by a gauge
LP over generators rebuilt here, supports by LPs over the terms of the sum.
"""

from __future__ import annotations

import itertools
import warnings
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest
import scipy.optimize
from scipy.spatial import ConvexHull

from mpcism_mj import ConfigError, build, load_config, run
from mpcism_mj.control.region import free_start_region, region_of_attraction, state_grid
from mpcism_mj.control.tube import minimal_rpi
from mpcism_mj.errors import SolverError

KINDS = ("constant_sign", "aligned", "switching", "worst_margin")
# What the design assumes of w_m's shape for each adversary (as tests/test_guarantees.py): the
# tube uses the bound only, the kind keeps each run inside the assumption.
BELIEF = {
    "constant_sign": ["assume.matched_kind='constant'"],
    "aligned": ["assume.matched_kind='any'"],
    "worst_margin": ["assume.matched_kind='any'"],
    "switching": ["assume.matched_kind='switching'", "assume.reversal_interval=0.5"],
}
TUBE = ["scheme='tube_mpc'"]
# The arm: the MPC's own LQR gain leaves no region (test below); a tube gain that does.
ARM_GAIN = ["tube.Q=[[1e5, 0, 0, 0], [0, 1e5, 0, 0], [0, 0, 1e4, 0], [0, 0, 0, 1e4]]"]
# file -> (its overrides for the tube, the adversary's amplitude at the file's bound)
PLANTS = {
    "cart": ("cart_tube_mpc", [], []),
    "two": ("two_carts_ism_mpc", TUBE, ["disturbance.matched_amplitude=0.2"]),
    "arm": ("arm_tracking", TUBE + ARM_GAIN, ["disturbance.matched_amplitude=[1.0, 0.5]"]),
}
TOL = 1e-9  # round-off on a membership test of sets of size ~1 [state units]


def _tube(stack):
    return getattr(stack.controller, "inner", stack.controller).tube


@pytest.fixture(scope="module")
def cart():
    stack = build(load_config("cart_tube_mpc", ["sim.duration=0.2"]))
    return stack, _tube(stack)


@pytest.fixture(scope="module")
def two():
    stack = build(load_config("two_carts_ism_mpc", [*TUBE, "sim.duration=0.2"]))
    return stack, _tube(stack)


# --- independent set computations --------------------------------------------------------------


def terms(A_K, W, s):
    """The vertex sets of A_K^i W, i < s (each (2^n, n)), rebuilt here."""
    corners = np.array(list(itertools.product(*[(-1.0, 1.0)] * len(W)))) * W
    out, power = [], np.eye(len(W))
    for _ in range(s):
        out.append(corners @ power.T)
        power = A_K @ power
    return out


def hull_of_sum(A_K, W, s):
    """Vertices of (+)_{i<s} A_K^i W in 2-D: sums of vertices, pruned to the hull each step."""
    points = np.zeros((1, len(W)))
    for V in terms(A_K, W, s):
        points = (points[:, None, :] + V[None, :, :]).reshape(-1, len(W))
        points = points[ConvexHull(points).vertices]
    return points


def gauge(G, e):
    """min t with e = G lam, |lam_i| <= t: e is in the zonotope of G iff gauge <= 1 (an LP)."""
    p = G.shape[1]
    c = np.zeros(p + 1)
    c[-1] = 1.0
    A_ub = np.block([[np.eye(p), -np.ones((p, 1))], [-np.eye(p), -np.ones((p, 1))]])
    res = scipy.optimize.linprog(
        c,
        A_ub=A_ub,
        b_ub=np.zeros(2 * p),
        A_eq=np.hstack([G, np.zeros((len(e), 1))]),
        b_eq=e,
        bounds=[(None, None)] * p + [(0, None)],
        method="highs",
    )
    assert res.status == 0, res.message
    return res.fun


def generators(A_K, W, s, alpha):
    """The columns (1 - alpha)^-1 A_K^i W_j e_j (n, n s), rebuilt here."""
    powers = [np.linalg.matrix_power(A_K, i) for i in range(s)]
    return np.hstack([P * W for P in powers]) / (1 - alpha)


def term_support(A_K, W, s, c):
    """h of (+)_{i<s} A_K^i W in the directions c (k, n): the sum over the terms of the
    largest c'v over each term's vertices (the support of a Minkowski sum is the sum)."""
    return sum((V @ c.T).max(axis=0) for V in terms(A_K, W, s))


_FACETS: dict = {}


def facets(F, block):
    """The facets (k, 3) of F's projection on the 2 states ``block``, F(alpha, s) rebuilt as
    the hull of its explicit sum (cached per set)."""
    key = (F.s, F.alpha, tuple(F.W), tuple(block))
    if key not in _FACETS:
        idx = np.ix_(block, block)
        V = hull_of_sum(F.A_K[idx], F.W[list(block)], F.s) / (1 - F.alpha)
        _FACETS[key] = ConvexHull(V).equations
    return _FACETS[key]


def outside(F, errors: np.ndarray) -> float:
    """How far the worst of ``errors`` (k, n) lies outside F: > 0 outside, <= 0 inside (in
    the facets' units for a 2-D set or a product of 2-D sets, the gauge less 1 otherwise).
    The arm's A_K (diagonal weights) is a product over the joints (q_j, qdot_j): checked."""
    n = F.A_K.shape[0]
    if n == 2:
        blocks = [(0, 1)]
    else:
        nq = n // 2
        blocks = [(j, nq + j) for j in range(nq)]
        mask = np.zeros((n, n), dtype=bool)
        for b in blocks:
            mask[np.ix_(b, b)] = True
        if np.any(F.A_K[~mask] != 0):  # coupled (the two carts): the gauge LP
            G = generators(F.A_K, F.W, F.s, F.alpha)
            return max(gauge(G, e) for e in errors) - 1.0
    worst = -np.inf
    for b in blocks:
        eq = facets(F, b)
        worst = max(worst, float((errors[:, list(b)] @ eq[:, :2].T + eq[:, 2]).max()))
    return worst


# --- the RPI set -------------------------------------------------------------------------------


def test_the_rpi_set_meets_rakovics_conditions_at_the_smallest_s(cart):
    _, tube = cart
    F = tube.rpi
    A_K, W = F.A_K, F.W
    power = np.linalg.matrix_power(A_K, F.s)
    # A_K^s W in alpha W (box in box: |A_K^s| W <= alpha W), alpha the least such
    assert np.all(np.abs(power) @ W <= F.alpha * W * (1 + 1e-12))
    assert np.max(np.abs(power) @ W / W) == pytest.approx(F.alpha, rel=1e-12)
    sums = [
        sum(np.abs(np.linalg.matrix_power(A_K, i)) @ W for i in range(s)).max()
        for s in (F.s - 1, F.s)
    ]
    alpha_before = np.max(np.abs(np.linalg.matrix_power(A_K, F.s - 1)) @ W / W)
    assert F.alpha <= F.epsilon / (F.epsilon + sums[1])
    assert alpha_before > F.epsilon / (F.epsilon + sums[0])  # s - 1 would not do
    assert F.s == 66 and F.epsilon == 1e-4  # the shipped cart file (docs/tube.md)


def test_the_rpi_set_is_invariant_on_the_cart_by_its_facets(cart):
    _, tube = cart
    F = tube.rpi
    V = hull_of_sum(F.A_K, F.W, F.s) / (1 - F.alpha)
    hull = ConvexHull(V)
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=2))) * F.W
    # A_K F (+) W in F iff it holds at the vertices of F and of W (both convex)
    images = (V[hull.vertices] @ F.A_K.T)[:, None, :] + corners[None, :, :]
    slack = images.reshape(-1, 2) @ hull.equations[:, :2].T + hull.equations[:, 2]
    assert slack.max() <= TOL, slack.max()
    # and at random points of F and of W
    rng = np.random.default_rng(1)
    e = rng.uniform(-1, 1, (300, F.generators.shape[1])) @ F.generators.T
    w = rng.uniform(-1, 1, (300, 2)) * F.W
    assert ((e @ F.A_K.T + w) @ hull.equations[:, :2].T + hull.equations[:, 2]).max() <= TOL
    # The same test sees a set that is not invariant: the sum without the 1 / (1 - alpha)
    # (off by alpha W ~ 1e-5 only) and the sum of half the terms.
    for smaller in (V * (1 - F.alpha), hull_of_sum(F.A_K, F.W, F.s // 2)):
        h = ConvexHull(smaller)
        image = (smaller[h.vertices] @ F.A_K.T)[:, None, :] + corners[None, :, :]
        assert (image.reshape(-1, 2) @ h.equations[:, :2].T + h.equations[:, 2]).max() > 1e-7


@pytest.mark.slow
def test_the_rpi_set_is_invariant_on_the_two_carts_by_lp(two):
    _, tube = two
    F = tube.rpi
    G = generators(F.A_K, F.W, F.s, F.alpha)  # rebuilt here from A_K, W, s, alpha
    assert np.allclose(np.abs(G).sum(axis=1), F.box, rtol=1e-12)
    rng = np.random.default_rng(2)
    corners = np.array(list(itertools.product((-1.0, 1.0), repeat=4)))
    worst = 0.0
    for _ in range(12):  # zonotope vertices (lam at +-1) and W's vertices: the extremes
        e = G @ rng.choice((-1.0, 1.0), G.shape[1])
        w = corners[rng.integers(len(corners))] * F.W
        worst = max(worst, gauge(G, F.A_K @ e + w))
    assert worst <= 1 + TOL, worst
    # Supports in random directions: h_F(c) >= h_F(A_K' c) + h_W(c) (the inclusion, sampled)
    c = rng.normal(size=(2000, 4))
    lhs = np.abs(c @ G).sum(axis=1)
    rhs = np.abs(c @ F.A_K @ G).sum(axis=1) + np.abs(c) @ F.W
    assert np.all(rhs <= lhs * (1 + 1e-12))
    # RPISet.contains, the code's own LP, against the gauge
    for e in (G @ rng.uniform(-1, 1, G.shape[1]), 1.001 * F.box, 0.999 * G @ np.ones(G.shape[1])):
        assert F.contains(e) == (gauge(G, e) <= 1 + TOL)


@pytest.mark.parametrize("epsilon", [1e-4, 1e-2])
def test_the_rpi_set_is_epsilon_accurate_against_a_much_longer_sum(cart, epsilon):
    _, tube = cart
    F = minimal_rpi(tube.rpi.A_K, tube.rpi.W, epsilon)
    angles = np.linspace(0, 2 * np.pi, 1440, endpoint=False)
    c = np.column_stack([np.cos(angles), np.sin(angles)])
    h_F = term_support(F.A_K, F.W, F.s, c) / (1 - F.alpha)
    h_long = term_support(F.A_K, F.W, 6 * F.s, c)  # inside F_inf, within 1e-20 of it
    assert np.allclose(h_F, F.support(c), rtol=1e-12)  # the code's closed form
    assert np.all(h_long <= h_F + TOL)  # an outer approximation of F_inf
    assert np.all(h_F <= h_long + epsilon * np.abs(c).sum(axis=1) + TOL)  # F in F_inf (+) B(eps)
    assert np.max(h_F - h_long) > 0.1 * epsilon * F.alpha  # and not F_inf itself


def test_minimal_rpi_refuses_what_it_cannot_compute():
    with pytest.raises(ConfigError, match="spectral radius"):
        minimal_rpi(np.array([[1.01]]), np.array([0.1]), 1e-3)
    with pytest.raises(ConfigError, match=r"tube\.s_max"):
        minimal_rpi(np.array([[0.9]]), np.array([0.1]), 1e-6, s_max=10)
    with pytest.raises(ConfigError, match="flat in state 1"):
        minimal_rpi(0.5 * np.eye(2), np.array([0.1, 0.0]), 1e-3)
    zero = minimal_rpi(0.5 * np.eye(2), np.zeros(2), 1e-3)
    assert zero.s == 0 and np.all(zero.box == 0) and zero.contains(np.zeros(2))


# --- the tightening ----------------------------------------------------------------------------


def test_the_cart_tightening_equals_the_vertices_of_the_sum(cart):
    stack, tube = cart
    F = tube.rpi
    V = hull_of_sum(F.A_K, F.W, F.s) / (1 - F.alpha)
    h_F = np.abs(V).max(axis=0)  # vertices of a symmetric set: max |v_j| = h_F(+-e_j)
    h_KF = np.abs(V @ tube.K.T).max(axis=0)
    assert np.allclose(F.box, h_F, rtol=1e-12)
    assert np.allclose(tube.u_support, h_KF, rtol=1e-12)
    d = tube.mpc
    margin = tube.W + tube.mu
    assert np.allclose(d.x_margin, margin)
    assert np.allclose(tube.x_box[:, 1], stack.x_bounds[:, 1] - margin - h_F)
    assert np.allclose(tube.x_box[:, 0], stack.x_bounds[:, 0] + margin + h_F)
    assert np.allclose(d.u_bounds[:, 1], stack.u_bounds[:, 1] - h_KF)
    assert np.allclose(d.x_box(0)[1], stack.x_bounds[:, 1] - margin)  # x_0 in X', not X' - F
    # The paper's cart: F leaves [-1.873, 1.873] x [-1.907, 1.907] of +-3, |v| <= 1.307 of 2 N
    assert np.allclose(tube.x_box[:, 1], [1.8735, 1.9073], atol=1e-4)
    assert d.u_bounds[0, 1] == pytest.approx(1.3071, abs=1e-4)


def test_the_two_cart_tightening_equals_lp_supports_of_the_sum(two):
    _, tube = two
    F = tube.rpi
    n, s = 4, F.s
    powers = [np.linalg.matrix_power(F.A_K, i) for i in range(s)]
    bounds = [(-wj, wj) for wj in F.W] * s

    def support(c):  # max c' sum_i A_K^i w_i over w_i in W: one LP over all the terms
        obj = -np.concatenate([c @ P for P in powers])
        res = scipy.optimize.linprog(obj, bounds=bounds, method="highs")
        return -res.fun / (1 - F.alpha)

    for j in range(n):
        assert support(np.eye(n)[j]) == pytest.approx(F.box[j], rel=1e-9)
    for j in range(tube.K.shape[0]):
        assert support(tube.K[j]) == pytest.approx(tube.u_support[j], rel=1e-9)


# --- the region of attraction ------------------------------------------------------------------


def _lp_feasible(d, x0):
    """The tube's first problem (z_0 = x_0) as an LP feasibility, built here from its data."""
    n, m, N = d.A_d.shape[0], d.B_d.shape[1], d.horizon
    lo0, hi0 = d.x_box(0)
    if np.any(x0 < lo0) or np.any(x0 > hi0):
        return False
    rows, free, z = [], [], np.array(x0, dtype=float)
    for k in range(1, N + 1):
        row = np.hstack(
            [
                np.linalg.matrix_power(d.A_d, k - 1 - j) @ d.B_d if j < k else np.zeros((n, m))
                for j in range(N)
            ]
        )
        rows.append(row)
        free.append(np.linalg.matrix_power(d.A_d, k) @ z)
    lo = np.concatenate([d.x_box(k)[0] for k in range(1, N + 1)])
    hi = np.concatenate([d.x_box(k)[1] for k in range(1, N + 1)])
    A, f = np.vstack(rows), np.concatenate(free)
    A_ub = np.vstack([A, -A, d.terminal_H @ A[-n:]])
    b_ub = np.concatenate([hi - f, f - lo, d.terminal_h - d.terminal_H @ f[-n:]])
    res = scipy.optimize.linprog(
        np.zeros(N * m),
        A_ub=A_ub,
        b_ub=b_ub,
        bounds=[tuple(b) for b in np.tile(d.u_bounds, (N, 1))],
    )
    return res.status == 0


@pytest.mark.slow
def test_the_region_of_attraction_is_the_lp_feasible_set(cart):
    stack, tube = cart
    grid = state_grid(stack.x_bounds, 11)
    region = region_of_attraction(stack, grid)
    lp = np.array([_lp_feasible(tube.mpc, x0) for x0 in grid])
    assert np.array_equal(region.feasible, lp)
    assert 0.3 < region.fraction < 0.7
    some = grid[::3]  # z_0 free in x_0 - F: a larger region, containing this one
    free = free_start_region(tube, some)
    assert np.all(free.feasible[region.feasible[::3]])
    assert free.fraction > region.feasible[::3].mean()


@pytest.mark.slow
def test_the_region_of_attraction_applies_to_the_ism_scheme_and_leaves_its_run_alone():
    from mpcism_mj.control.mpc import LinearMPC
    from mpcism_mj.running.loop import simulate

    grid = state_grid([[-3.0, 3.0], [-3.0, 3.0]], 11)
    traces = []
    for probe in (False, True):
        stack = build(load_config("cart_ism_mpc", ["sim.duration=0.6"]))
        if probe:
            region = region_of_attraction(stack, grid)
            mpc = LinearMPC(stack.design)
            brute = []
            for x0 in grid:
                try:
                    mpc.solve(x0)
                    brute.append(True)
                except SolverError:
                    brute.append(False)
            assert np.array_equal(region.feasible, brute) and 0.3 < region.fraction < 0.9
        with warnings.catch_warnings():
            warnings.simplefilter("ignore", RuntimeWarning)
            traces.append(simulate(stack).trace["u_mpc"])
    assert np.array_equal(*traces)  # the probe solved on its own copies of the QP


# --- the closed loop ---------------------------------------------------------------------------


_STARTS: dict = {}


def feasible_starts(plant: str, kind: str, count: int, seed: int = 0) -> list[list[float]]:
    """``count`` starts drawn in the state box whose first nominal FHOCP is feasible (the
    tube's design does not depend on the kind, only on the bounds: cached per plant)."""
    key = (plant, count, seed)
    if key not in _STARTS:
        _STARTS[key] = _draw_starts(plant, kind, count, seed)
    return _STARTS[key]


def _draw_starts(plant: str, kind: str, count: int, seed: int) -> list[list[float]]:
    name, extra, amplitude = PLANTS[plant]
    overrides = [
        *extra,
        "sim.duration=0.2",
        f"disturbance.kind='{kind}'",
        *amplitude,
        *BELIEF[kind],
    ]
    stack = build(load_config(name, overrides))
    mpc = stack.controller.supervisor.mpc
    rng = np.random.default_rng(seed)
    starts = []
    for _ in range(500 * count):
        x0 = rng.uniform(stack.x_bounds[:, 0], stack.x_bounds[:, 1])
        try:
            mpc.solve(x0)
        except SolverError:
            continue
        starts.append(x0.tolist())
        if len(starts) == count:
            return starts
    raise AssertionError(f"{plant}: {len(starts)} feasible starts")


def one_run(plant: str, kind: str, sign: int, x0, duration: float, extra=()) -> dict:
    name, overrides, amplitude = PLANTS[plant]
    args = [
        *overrides,
        f"disturbance.kind='{kind}'",
        f"disturbance.sign={sign}",
        f"sim.duration={duration}",
        *amplitude,
        *BELIEF[kind],
        *extra,
    ]
    if x0 is not None:
        args.append(f"sim.x0={x0}")
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        stack, result, m = run(name, args)
    tr = result.trace
    rows = np.flatnonzero(tr["update"])
    errors = tr["x"][rows] - tr["x_nom"][rows]  # e_k = x_k - z_k at the sampling instants
    outside_F = outside(_tube(stack).rpi, errors)
    return {"run": (plant, kind, sign, x0), "outside_F": outside_F, **m}


def check(rows: list[dict]) -> None:
    bad = [
        r["run"]
        for r in rows
        if r["status"] != "ok"
        or r["state_violation_steps"]
        or r["max_input_violation"]
        or r["mpc_fallbacks"]
        or r["mpc_residual_periods_above"]
        or r["outside_F"] > TOL
        or r.get("torque_saturation_steps")
        or not r["within_assumption"]
    ]
    assert not bad, f"{len(bad)} of {len(rows)} runs broke the tube's guarantee: {bad[:3]}"
    assert max(r["mpc_residual_worst_ratio"] for r in rows) <= 1.0


SIGNED = ("constant_sign", "switching")  # the kinds that read disturbance.sign


@pytest.mark.parametrize("kind", KINDS)
@pytest.mark.slow
def test_the_tube_holds_on_the_cart_under_each_adversary(kind):
    x0 = feasible_starts("cart", kind, 1, seed=3)[0]
    signs = (1, -1) if kind in SIGNED else (1,)  # the other kinds choose their own directions
    rows = [one_run("cart", kind, sign, x0, 1.0) for sign in signs]
    check(rows)
    assert max(r["tube_error_worst_ratio"] for r in rows) > 0.3  # the error does move in F


@pytest.mark.slow
def test_the_tube_holds_on_the_two_carts():
    x0 = feasible_starts("two", "worst_margin", 1, seed=3)[0]
    check([one_run("two", "worst_margin", 1, x0, 1.0)])


@pytest.mark.slow
def test_the_tube_runs_on_the_arm_tracking_its_reference():
    row = one_run("arm", "constant_sign", 1, None, 1.0)
    check([row])
    assert row["tube_rpi_s"] > 0 and row["max_tracking_error_joints"][0] < 0.5


def test_with_the_mpcs_own_gain_the_arm_has_no_tube():
    with pytest.raises(
        ConfigError,
        match=r"^constraints.x_max: the tube leaves no feasible region: "
        r"'shoulder velocity' .*F takes 1.921",
    ):
        build(load_config("arm_tracking", [*TUBE, "sim.duration=0.2"]))


def test_a_halved_disturbance_bound_is_noticed():
    # The belief halved (W_m = 0.5 N) against a constant 1 N: the residual monitor and the
    # trace's error, checked as in ``check``, both say the tube no longer holds.
    row = one_run("cart", "constant_sign", 1, [0.5, 0.5], 2.0, ["assume.matched_amplitude=0.5"])
    assert row["mpc_residual_periods_above"] > 0 and row["outside_F"] > 1e-3
    assert not row["within_assumption"]
    with pytest.raises(AssertionError, match="broke the tube"):
        check([row])


def _job(args) -> dict:
    return one_run(*args)


@pytest.mark.slow
def test_the_tube_holds_on_a_grid_of_feasible_starts():
    # 25 feasible starts on the cart, 6 on the two carts, the arm from its file's start; every
    # adversarial kind (both signs of the kinds that read one), 3 s (the arm 2 s), on two
    # worker processes.
    jobs = []
    for plant, count in (("cart", 25), ("two", 6), ("arm", 1)):
        for kind in KINDS:
            starts = feasible_starts(plant, kind, count, seed=11) if plant != "arm" else [None]
            signs = (1, -1) if kind in SIGNED else (1,)
            for sign, x0 in itertools.product(signs, starts):
                jobs.append((plant, kind, sign, x0, 3.0 if plant != "arm" else 2.0))
    with ProcessPoolExecutor(max_workers=2) as pool:
        rows = list(pool.map(_job, jobs, chunksize=4))
    assert len(rows) == 6 * (25 + 6 + 1)
    check(rows)


# --- configuration -----------------------------------------------------------------------------


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["tube.epsilon=0.0"], "tube.epsilon must be > 0, got 0.0"),
        (["tube.s_max=0"], "tube.s_max must be >= 1, got 0"),
        (["tube.gain=1"], "unknown key 'tube.gain'"),
        (
            ["scheme='ism_mpc'", "tube.epsilon=0.01"],
            "tube.epsilon applies to scheme 'tube_mpc' only, not 'ism_mpc'",
        ),
    ],
)
def test_bad_tube_keys_are_refused_in_one_line(overrides, message):
    with pytest.raises(ConfigError, match=message):
        load_config("cart_tube_mpc", overrides)


@pytest.mark.parametrize(
    ("overrides", "message"),
    [
        (["tube.Q=[[1.0]]"], "tube.Q must be 2x2, got 1 rows"),
        (["tube.R=[[-1.0]]"], "tube.R must be symmetric positive definite"),
        (["mpc.gamma=0.1"], "mpc.gamma does not apply to scheme 'tube_mpc'"),
        (["mpc.tighten=false"], "mpc.tighten = false does not apply"),
        (["mpc.terminal='ellipsoid'"], "mpc.terminal = 'ellipsoid': scheme 'tube_mpc'"),
        (["tube.s_max=5"], "tube.s_max: no s <= 5 meets the accuracy"),
        (
            ["constraints.u_max=0.6"],
            r"constraints.u_max: the tube's feedback K F takes up to 0\.69\d\d of 'force'",
        ),
    ],
)
def test_bad_tube_designs_are_refused_in_one_line(overrides, message):
    with pytest.raises(ConfigError, match=message) as info:
        build(load_config("cart_tube_mpc", [*overrides, "sim.duration=0.2"]))
    assert "\n" not in str(info.value)


def test_the_cart_reports_its_tube():
    _, _, m = run("cart_tube_mpc", ["sim.duration=0.4"])
    assert m["tube_rpi_s"] == 66 and m["tube_rpi_epsilon"] == 1e-4
    assert np.allclose(m["tube_rpi_box"], [1.0749, 0.8855], atol=1e-4)
    assert np.allclose(m["tube_W"], [0.02295, 0.17971], atol=1e-5)
    assert m["terminal_polytope_rows"] > 0 and "ism_dominates_true" not in m
    assert len(m["tube_x_box"]) == 2 and len(m["tube_u_box"]) == 1
