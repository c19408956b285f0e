"""The guarantee test (issue 8, docs/guarantees.md): from feasible initial states and under
every adversarial disturbance kind at its full declared bound, the robust design keeps every
true constraint at every physics step, never falls back, and the measured one-period
residual stays below the gamma the tightening was built with at every MPC instant.

The default suite runs a coarse grid; ``-m slow`` runs the full one (>= 200 feasible initial
states per scheme on the cart, fewer on the two-cart plant).
"""

from __future__ import annotations

import itertools
import warnings
from concurrent.futures import ProcessPoolExecutor

import numpy as np
import pytest

from mpcism_mj import ConfigError, build, load_config, run
from mpcism_mj.errors import SolverError

KINDS = ("constant_sign", "aligned", "switching", "worst_margin")
SIGNS = {"constant_sign": (1, -1), "aligned": (1,), "switching": (1, -1), "worst_margin": (1,)}
FILES = {
    "cart_ism_mpc": "cart", "cart_multirate": "cart", "cart_event_triggered": "cart",
    "two_carts_ism_mpc": "two", "two_carts_multirate": "two", "two_carts_event_triggered": "two",
    "arm_regulation": "arm", "arm_tracking": "arm", "arm_event_triggered": "arm",
}  # fmt: skip
# The two-cart files' friction is replaced by the adversary; its bound is the files' 0.2 N.
# On the arm the adversary's torque replaces the files' friction at its bound (1.0, 0.5 N m);
# the payload (0.5 kg) and the extra damping the model does not know stay in the plant.
AMPLITUDE = {"cart": [], "two": ["disturbance.matched_amplitude=0.2"],
             "arm": ["disturbance.matched_amplitude=[1.0, 0.5]"]}  # fmt: skip
# What the design assumes of w_m's shape for each adversary (the belief, apart from the truth):
# the adversary stays inside it, so each run is a run within the assumption.
BELIEF = {
    "constant_sign": ["assume.matched_kind='constant'"],
    "aligned": ["assume.matched_kind='any'"],
    "worst_margin": ["assume.matched_kind='any'"],
    "switching": ["assume.matched_kind='switching'", "assume.reversal_interval=0.5"],
}
# Cases that are a shipped file with overrides: the arm regulated to q = 0 with the robust
# terminal set (the by-construction design; the shipped arm files track, terminal 'none').
CASES = {"arm_regulation": ("arm_tracking", ["reference.kind='none'", "mpc.terminal='polytope'"])}


def _file(name: str) -> tuple[str, list[str]]:
    return CASES.get(name, (name, []))


# The multirate design's one-step estimate d_hat = d_{t-1} cannot be made robust against a
# matched force that may reverse at every ISM step (aligned, worst_margin): the design says so
# at build (no robust terminal set), and the test holds it to that refusal.
REFUSED = {("multirate", "aligned"), ("multirate", "worst_margin")}


def _scheme(name: str) -> str:
    return name.split("_", 2)[-1] if name.startswith("two") else name.split("_", 1)[1]


def feasible_starts(
    name: str, kind: str, count: int, seed: int = 0, duration: float = 3.0
) -> list[list[float]]:
    """``count`` initial states, drawn uniformly in the state box, whose first FHOCP is
    feasible for the design built for that disturbance kind (its gamma, hence its radii and
    terminal set, depend on the kind's bounds): the 'feasible starts' of the guarantee. For
    the multirate scheme: the level with the most MPC input (the run starts at the feasible
    level with the most ISM). A tracking case's reference starts at x0: it must also pass
    the build's admissibility check over the run (else the build refuses the start)."""
    path, extra = _file(name)
    overrides = ["sim.duration=0.2", f"disturbance.kind='{kind}'", *AMPLITUDE[FILES[name]],
                 *BELIEF[kind], *extra]  # fmt: skip
    stack = build(load_config(path, overrides))
    mpc = stack.controller.supervisor.mpc
    lo, hi = stack.x_bounds[:, 0], stack.x_bounds[:, 1]
    rng = np.random.default_rng(seed)
    starts: list[list[float]] = []
    for _ in range(200 * count):
        x0 = rng.uniform(lo, hi)
        try:
            if hasattr(mpc, "levels"):
                mpc.levels[-1].mpc.solve(x0)  # the level with the most MPC input
            else:
                mpc.solve(x0)
            if not stack.reference.is_zero:  # a tracking reference from x0 must be admissible
                build(load_config(path, [*overrides, f"sim.x0={x0.tolist()}",
                                         f"sim.duration={duration}"]))  # fmt: skip
        except (SolverError, ConfigError):
            continue
        starts.append([float(v) for v in x0])
        if len(starts) == count:
            return starts
    raise AssertionError(f"{name}: only {len(starts)} feasible starts found")


def one_run(args: tuple[str, str, int, list[float], float]) -> dict:
    name, kind, sign, x0, duration = args
    path, extra = _file(name)
    overrides = [f"disturbance.kind='{kind}'", f"disturbance.sign={sign}",
                 f"sim.x0={x0}", f"sim.duration={duration}", *AMPLITUDE[FILES[name]],
                 *BELIEF[kind], *extra]  # fmt: skip
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)  # the ISM's dominance note
        _, _, m = run(path, overrides)
    keys = ("status", "max_state_violation", "max_input_violation", "state_violation_steps",
            "mpc_fallbacks", "mpc_residual_periods_above", "mpc_residual_worst_ratio",
            "allocation_retries", "torque_saturation_steps")  # fmt: skip
    return {"run": (name, kind, sign, x0), **{k: m.get(k) for k in keys}}


# Counts that must be 0 for the guarantee to hold (besides status "ok" and a ratio <= 1).
BREAKS = (
    "state_violation_steps",
    "max_input_violation",
    "mpc_fallbacks",
    "mpc_residual_periods_above",
    "allocation_retries",
    "torque_saturation_steps",
)


def broken(row: dict) -> list[str]:
    """What in one run breaks the guarantee (empty: it held)."""
    out = [f"status {row['status']}"] if row["status"] != "ok" else []
    out += [f"{key} {row[key]}" for key in BREAKS if row.get(key)]
    if row["mpc_residual_worst_ratio"] > 1.0:
        out.append(f"mpc_residual_worst_ratio {row['mpc_residual_worst_ratio']:.3f}")
    return out


def check(rows: list[dict]) -> None:
    bad = [(r["run"], broken(r)) for r in rows if broken(r)]
    assert not bad, f"{len(bad)} of {len(rows)} runs broke the guarantee, e.g. {bad[:3]}"


def plan(names, starts_per_file: int, duration: float, seed: int = 0):
    jobs = []
    for name, kind in itertools.product(names, KINDS):
        if (_scheme(name), kind) in REFUSED:
            continue
        starts = feasible_starts(name, kind, starts_per_file, seed, duration)
        # aligned and worst_margin choose their directions from the state: one sign (the
        # package refuses -1 for them, test_a_sign_is_refused_where_it_has_no_effect)
        for sign, x0 in itertools.product(SIGNS[kind], starts):
            jobs.append((name, kind, sign, x0, duration))
    return jobs


@pytest.mark.parametrize(
    "name",
    [pytest.param(n, marks=pytest.mark.slow) if FILES[n] != "cart" else n for n in FILES],
)  # the other plants' coarse grids run with -m slow (CI), for the default suite's time
@pytest.mark.slow
def test_guarantee_on_a_coarse_grid(name):
    rows = [one_run(job) for job in plan([name], starts_per_file=2, duration=2.0)]
    assert len(rows) >= 8
    check(rows)


@pytest.mark.parametrize("kind", ["aligned", "worst_margin"])
@pytest.mark.parametrize("name", ["cart_multirate", "two_carts_multirate"])
@pytest.mark.slow
def test_the_multirate_design_refuses_what_it_cannot_guarantee(name, kind):
    with pytest.raises(ConfigError, match="no robust terminal set"):
        # the belief at the adversary's bound (the two-cart file assumes 0.3 N of W sin(v))
        same = [a.replace("disturbance.", "assume.") for a in AMPLITUDE[FILES[name]]]
        build(load_config(name, [f"disturbance.kind='{kind}'", *AMPLITUDE[FILES[name]],
                                 *BELIEF[kind], *same]))  # fmt: skip


@pytest.mark.parametrize("kind", ["aligned", "worst_margin", "paper", "friction", "constant"])
@pytest.mark.slow
def test_a_sign_is_refused_where_it_has_no_effect(kind):
    # the state-driven kinds ran twice with both signs, the same run each time
    with pytest.raises(ConfigError, match=rf"disturbance.sign = -1 has no effect on .*'{kind}'"):
        build(load_config("cart_ism_mpc", [f"disturbance.kind='{kind}'", "disturbance.sign=-1"]))
    for signed in ("constant_sign", "switching"):  # where it sets the first direction
        overrides = [f"disturbance.kind='{signed}'", "disturbance.sign=-1"]
        stack = build(load_config("cart_ism_mpc", overrides))
        assert stack.plant.disturbances.items[0].sign == -1.0


def test_the_paper_example_is_reported_as_not_dominated():
    with pytest.warns(RuntimeWarning, match="the ISM does not dominate"):
        _, _, m = run("cart_ism_mpc", ["sim.duration=0.4"])
    assert m["ism_dominates"] is False
    assert m["ism_margin"] == pytest.approx(-0.02)  # U_max - (W + |(GB)^-1 G B_perp| w_u)
    assert m["gamma_deficit"] > 0 and m["gamma_chattering"] > 0


@pytest.mark.slow
def test_guarantee_on_the_full_grid():
    cart = plan([n for n in FILES if FILES[n] == "cart"], starts_per_file=200, duration=3.0)
    two = plan([n for n in FILES if FILES[n] == "two"], starts_per_file=40, duration=3.0, seed=1)
    with ProcessPoolExecutor(max_workers=2) as pool:
        rows = list(pool.map(one_run, cart + two, chunksize=8))
    assert len({r["run"][3].__repr__() for r in rows if r["run"][0] == "cart_ism_mpc"}) >= 200
    check(rows)


@pytest.mark.slow
def test_guarantee_on_the_arm_full_grid():
    # 200 feasible starts for the by-construction case (regulation, robust terminal set), 40
    # for each tracking file, every adversarial kind (both signs of the signed ones), 2 s each.
    rows_plan = plan(["arm_regulation"], starts_per_file=200, duration=2.0)
    rows_plan += plan(["arm_tracking", "arm_event_triggered"], starts_per_file=40, duration=2.0,
                      seed=1)  # fmt: skip
    with ProcessPoolExecutor(max_workers=2) as pool:
        rows = list(pool.map(one_run, rows_plan, chunksize=8))
    assert len({r["run"][3].__repr__() for r in rows if r["run"][0] == "arm_regulation"}) >= 200
    check(rows)


def _gaps(A, B, period, x0s, us, points=601):
    """Per state, the largest distance of the nominal x(tau) under the held u from the
    segment joining its two end values, over the given starts: (n,)."""
    from mpcism_mj.nominal.linear import zoh

    taus = np.linspace(0.0, period, points)
    maps = [zoh(A, B, float(t)) for t in taus]
    worst = np.zeros(A.shape[0])
    for x0, u in zip(x0s, us, strict=True):
        path = np.array([Phi @ x0 + Gam @ u for Phi, Gam in maps])
        s = (taus / period)[:, None]
        chord = (1 - s) * path[0] + s * path[-1]
        worst = np.maximum(worst, np.abs(path - chord).max(axis=0))
    return worst


@pytest.mark.parametrize("name", ["cart_ism_mpc", "two_carts_ism_mpc"])
@pytest.mark.slow
def test_the_intersample_margin_bounds_the_excursion_under_the_hold(name):
    from mpcism_mj.control.guarantees import intersample_margin

    stack = build(load_config(name, ["sim.duration=0.2"]))
    d = stack.controller.supervisor.mpc.design
    n, m = d.B_c.shape
    x_max = np.max(np.abs(d.x_bounds), axis=1)
    u_bar = np.max(np.abs(d.u_bounds), axis=1)
    mu = intersample_margin(d.A_c, d.B_c, d.period, x_max, u_bar)
    # Every corner of the (x_0, u) box (the gap is linear in them, so its extremes are
    # there) and random points inside: the bound holds and is attained to within the grid.
    corners = np.array(list(itertools.product(*[(-1.0, 1.0)] * (n + m))))
    points = np.vstack([corners, np.random.default_rng(3).uniform(-1, 1, (100, n + m))])
    worst = _gaps(d.A_c, d.B_c, d.period, points[:, :n] * x_max, points[:, n:] * u_bar)
    assert np.all(worst <= mu), (worst, mu)
    assert np.all(worst >= 0.98 * mu), (worst, mu)  # tight: not a loose bound
    # The design is built on X less gamma + mu and x_0 itself must lie there. Where the solve
    # starts refusing x_0 as outside that box is found by bisection along each axis (not read
    # from the design): it is the true bound less gamma and the simulated excursion, to within
    # the 2 % the excursion is attained to.
    mpc = stack.controller.supervisor.mpc
    for j in range(n):
        for side in (1.0, -1.0):
            edge = _refusal_edge(mpc, j, side, x_max[j])
            room = x_max[j] - d.gamma - worst[j]  # mu >= worst: the box ends at or inside it
            assert room - worst[j] * (1 / 0.98 - 1) - 1e-8 <= edge <= room + 1e-8, (j, side)


def _refusal_edge(mpc, j: int, side: float, x_max: float) -> float:
    """The largest |x_j| (the other states 0) that ``solve`` does not refuse as outside the
    intersample box, by bisection on its refusal (other failures do not count)."""

    def refused(t: float) -> bool:
        x0 = np.zeros(mpc.n)
        x0[j] = side * t
        try:
            mpc.solve(x0)
        except SolverError as exc:
            return "intersample" in str(exc)
        return False

    lo, hi = 0.0, x_max
    assert not refused(lo) and refused(hi)
    for _ in range(50):
        mid = 0.5 * (lo + hi)
        lo, hi = (lo, mid) if refused(mid) else (mid, hi)
    return lo


def test_intersample_false_keeps_the_design_at_the_sampling_instants():
    on = build(load_config("cart_ism_mpc", ["sim.duration=0.2"])).controller.supervisor.mpc
    off = build(load_config("cart_ism_mpc", ["sim.duration=0.2", "mpc.intersample=false"]))
    off = off.controller.supervisor.mpc
    assert off.design.x_margin.size == 0 and on.design.x_margin.size == 2
    assert np.allclose(off.design.x_box(1)[1] - on.design.x_box(1)[1], on.design.x_margin)


@pytest.mark.slow
def test_without_the_intersample_margin_a_feasible_start_violates_between_the_samples():
    # Found by sampling the two-cart state box: the first FHOCP of the robust design without
    # the margin is feasible (every sampled prediction inside its box), yet the nominal motion
    # under the held first input leaves the true box between the first two sampling instants,
    # and the plant does too. The design with the margin does not count it as a feasible start.
    from mpcism_mj.nominal.linear import zoh

    x0 = [-2.370992525094216, 2.482652026450623, -0.7551498063209316, 1.5851402818708777]
    old = build(load_config("two_carts_ism_mpc", ["mpc.intersample=false"]))
    mpc = old.controller.supervisor.mpc
    plan = mpc.solve(np.array(x0)).plan
    d = mpc.design
    path = np.array([Phi @ x0 + Gam @ plan[0] for Phi, Gam in
                     (zoh(d.A_c, d.B_c, t) for t in np.linspace(0.0, d.period, 101))])  # fmt: skip
    excess = np.max(np.maximum(path - d.x_bounds[:, 1], d.x_bounds[:, 0] - path))
    assert excess > 0.05
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", RuntimeWarning)
        _, _, m = run("two_carts_ism_mpc", [f"sim.x0={x0}", "sim.duration=1.0",
                                            "mpc.intersample=false"])  # fmt: skip
    assert m["mpc_fallbacks"] == 0 and m["state_violation_steps"] > 0
    assert m["max_state_violation"] > 0.05
    new = build(load_config("two_carts_ism_mpc", [])).controller.supervisor.mpc
    with pytest.raises(SolverError, match="intersample"):
        new.solve(np.array(x0))
