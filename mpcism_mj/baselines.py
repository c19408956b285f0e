"""``mpcism-mj compare CONFIG --baselines``: the standard alternatives measured beside the
project's stacks, on the same plant, disturbance bound and seed (issue 17, docs/baselines.md).

Rows: the file's variants (``compare.variants_for``: on the arm the nonlinear MPC without and
with ISM are among them) plus tube MPC (``tube_mpc``: no ISM, the whole disturbance in its
RPI set; on the arm with the gain of docs/tube.md). Columns, per row:

* the tightening its design made: the residual bound gamma (the ISM's, or the open-loop one
  without ISM), the RPI set F (tube), none (the untightened and nonlinear MPCs: no
  guarantee), or - (no MPC);
* the region of attraction: the share of a fixed grid of x0 (``control.region.state_grid``:
  ``points`` evenly spaced values per state over the true state box, faces included) whose
  first problem is feasible, the reference taken as 0 (``control.region``). For the nonlinear
  MPC a start counts when the solver converges from its cold start: a local solver's failure
  is not a proof of infeasibility, so that share is a lower bound of its region on the grid;
* the run under the file's disturbance: x RMS (the arm: tracking RMS per joint), peak and RMS
  of the applied input per channel, the physics steps with a state bound exceeded, the MPC's
  solve time median and p99, the real-time factor;
* the same stack under each adversarial kind (``plant.disturbances``: constant_sign and
  switching with both signs, aligned, worst_margin), w_m at the file's declared bound (a file
  whose matched disturbance is Coulomb friction: w_m at its frictionloss) and the design's
  belief of w_m's shape set to the adversary's (so each run is within its assumption): the
  steps with a state bound exceeded, summed over the signs, or "refused" when the scheme
  builds no robust design for that kind (its ConfigError says why).
"""

from __future__ import annotations

import sys
from dataclasses import dataclass
from typing import Any

import numpy as np

from mpcism_mj import config as config_mod
from mpcism_mj.control.nmpc import NonlinearMPC
from mpcism_mj.control.region import region_of_attraction, state_grid
from mpcism_mj.errors import ConfigError, SolverError
from mpcism_mj.running import metrics as metrics_mod
from mpcism_mj.running.build import build
from mpcism_mj.running.loop import simulate
from mpcism_mj.running.stack import Stack

# The tube's error gain on the arm (docs/tube.md): the default LQR gain leaves no box.
ARM_TUBE_GAIN = "tube.Q=[[1e5, 0, 0, 0], [0, 1e5, 0, 0], [0, 0, 1e4, 0], [0, 0, 0, 1e4]]"
BASELINES: tuple[tuple[str, str, tuple[str, ...]], ...] = (("tube MPC, no ISM", "tube_mpc", ()),)
ARM_BASELINES: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("tube MPC, no ISM", "tube_mpc", (ARM_TUBE_GAIN,)),
)
# kind -> the signs it is run with (the state-driven kinds have no sign)
ADVERSARIES: dict[str, tuple[int, ...]] = {
    "constant_sign": (1, -1),
    "aligned": (1,),
    "switching": (1, -1),
    "worst_margin": (1,),
}
# What the design assumes of w_m's shape under each adversary (tests/test_guarantees.py).
BELIEF: dict[str, tuple[str, ...]] = {
    "constant_sign": ("assume.matched_kind='constant'",),
    "aligned": ("assume.matched_kind='any'",),
    "switching": ("assume.matched_kind='switching'", "assume.reversal_interval=0.5"),
    "worst_margin": ("assume.matched_kind='any'",),
}
REFUSED = "refused"
# the metrics keys of the baseline table, written to comparison.json
COLUMNS = (
    "tightening",
    "region_fraction",
    "x_rms",
    "tracking_rms_joints",
    "peak_u",
    "rms_u",
    "state_violation_steps",
    "adversary_violation_steps",
    "adversary_refusals",
    "mpc_solve_us",
    "rtf",
)


def grid_points(n: int) -> int:
    """The default grid: 21 values per state for up to two states, 5 beyond (5^4 = 625 starts
    on the planar arm; the nonlinear MPC's cold solves take about 15 s there)."""
    return 21 if n <= 2 else 5


@dataclass(frozen=True)
class Adversaries:
    """Per adversarial kind: the state-violation steps (summed over its signs) or REFUSED,
    and for a refusal the design's reason."""

    steps: dict[str, int | str]
    reasons: dict[str, str]


def tightening(stack: Stack) -> str:
    """What the stack's design tightened its constraints by (module docstring)."""
    config = stack.config
    if config.scheme == "tube_mpc":
        return "RPI set F"
    if config.scheme == "nmpc":
        return "none"
    if config.inner_loop.outer == "pd":
        return "-"
    return "gamma" if config.mpc.tighten else "none"


def nonlinear_region(mpc: NonlinearMPC, grid: np.ndarray) -> np.ndarray:
    """(k,) bool: the starts of ``grid`` (k, n) from which ``mpc`` converges, cold, with the
    reference 0. The controller's reference and warm start are put back as they were."""
    N = mpc.design.horizon
    x_ref, u_ref = mpc.x_ref.copy(), mpc.u_ref.copy()
    mpc.set_reference(np.zeros((N + 1, mpc.n)), np.zeros((N, mpc.nq)))
    feasible = np.zeros(len(grid), dtype=bool)
    try:
        for i, x0 in enumerate(grid):
            mpc.reset_warm_start()
            try:
                mpc.solve(x0)
            except SolverError:
                continue
            feasible[i] = True
    finally:
        mpc.x_ref[:], mpc.u_ref[:] = x_ref, u_ref
        mpc.reset_warm_start()
    return feasible


def region_fraction(stack: Stack, grid: np.ndarray) -> float | None:
    """The feasible share of ``grid`` for the stack's MPC, None without an MPC."""
    mpc = getattr(stack.controller, "mpc", None)
    if isinstance(mpc, NonlinearMPC):
        return float(np.mean(nonlinear_region(mpc, grid)))
    try:
        return region_of_attraction(stack, grid).fraction
    except TypeError:  # no MPC (the computed-torque PD)
        return None


def adversary_overrides(config: config_mod.Config, kind: str, sign: int) -> list[str]:
    """The overrides that put adversary ``kind`` at the file's declared matched bound."""
    out = [f"disturbance.kind='{kind}'", *BELIEF[kind]]
    if len(ADVERSARIES[kind]) > 1:
        out.append(f"disturbance.sign={sign}")
    if config.disturbance.kind == "friction":
        out.append(f"disturbance.matched_amplitude={list(config.disturbance.frictionloss)}")
    return out


def adversarial_runs(
    name_or_path: str, overrides: list[str], scheme: str, config: config_mod.Config
) -> Adversaries:
    """The stack of ``overrides`` under every adversarial kind (module docstring)."""
    steps: dict[str, int | str] = {}
    reasons: dict[str, str] = {}
    for kind, signs in ADVERSARIES.items():
        total = 0
        for sign in signs:
            extra = adversary_overrides(config, kind, sign)
            try:
                stack = build(config_mod.load(name_or_path, [*overrides, *extra], scheme=scheme))
            except ConfigError as exc:
                steps[kind], reasons[kind] = REFUSED, str(exc)
                break
            metrics = metrics_mod.compute(stack, simulate(stack))
            total += int(metrics["state_violation_steps"])
        else:
            steps[kind] = total
    return Adversaries(steps, reasons)


def input_statistics(u: np.ndarray) -> tuple[list[float], list[float]]:
    """Peak |u| and RMS u per channel of the applied inputs u (samples, m)."""
    return np.abs(u).max(axis=0).tolist(), np.sqrt(np.mean(u**2, axis=0)).tolist()


def measure(row: Any, name_or_path: str, overrides: list[str], grid: np.ndarray) -> None:
    """Add the baseline columns to ``row.metrics`` (a ``compare.Row``)."""
    stack, m = row.stack, row.metrics
    scheme = stack.config.scheme
    m["tightening"] = tightening(stack)
    m["region_fraction"] = region_fraction(stack, grid)
    m["peak_u"], m["rms_u"] = input_statistics(row.result.trace["u"])
    extra = [*overrides, *row.overrides[1:]]
    adversaries = adversarial_runs(name_or_path, extra, scheme, stack.config)
    m["adversary_violation_steps"] = adversaries.steps
    m["adversary_refusals"] = adversaries.reasons


def measure_all(
    rows: list[Any], name_or_path: str, overrides: list[str], points: int | None = None
) -> np.ndarray:
    """``measure`` every row (``compare.Row``) on one grid of starts, returned (k, n).
    Progress goes to stderr, a line per row."""
    n = rows[0].stack.info.n
    grid = state_grid(rows[0].stack.x_bounds, points or grid_points(n))
    for i, row in enumerate(rows, 1):
        print(f"baselines: {i}/{len(rows)} {row.label}", file=sys.stderr, flush=True)
        measure(row, name_or_path, overrides, grid)
    return grid


def _joints(values: list[float], pattern: str, scale: float = 1.0) -> str:
    return " / ".join(pattern.format(scale * v) for v in values)


def _number(value: Any, pattern: str) -> str:
    if value is None or (isinstance(value, float) and value != value):
        return "-"
    return pattern.format(value)


def grid_text(stack: Stack, grid: np.ndarray) -> str:
    """The grid of the region column, in words: its size and the box it spans."""
    info = stack.info
    counts = [len(np.unique(grid[:, j])) for j in range(grid.shape[1])]
    box = ", ".join(
        f"{info.state_names[j]} in [{lo:g}, {hi:g}] {info.state_units[j]}"
        for j, (lo, hi) in enumerate(stack.x_bounds)
    )
    return f"{' x '.join(map(str, counts))} = {len(grid)} starts evenly spaced over {box}"


def table(rows: list[Any], grid: np.ndarray) -> str:
    """The baseline table of rows measured by ``measure_all``, Markdown, with a line that
    states the grid and the adversaries above it."""
    stack = rows[0].stack
    arm = stack.config.inner_loop.kind != "none"  # the first row: the file's own stack
    unit = stack.info.input_units[0]
    rms_title = "tracking RMS [mrad]" if arm else "x_RMS"
    kinds = list(ADVERSARIES)
    head = (
        f"| variant | tightening | region [%] | {rms_title} | peak u [{unit}] | RMS u [{unit}] "
        "| violation steps | " + " | ".join(kinds) + " | solve median [us] | solve p99 [us] "
        "| real-time factor |"
    )
    lines = [head, "| --- | --- |" + " ---: |" * (len(kinds) + 8)]
    for row in rows:
        m = row.metrics
        region = m["region_fraction"]
        rms = _joints(m["tracking_rms_joints"], "{:.2f}", 1e3) if arm else f"{m['x_rms']:.4f}"
        cells = [
            m["tightening"],
            "-" if region is None else f"{100 * region:.1f}",
            rms,
            _joints(m["peak_u"], "{:.2f}"),
            _joints(m["rms_u"], "{:.2f}"),
            str(m["state_violation_steps"]),
            *(str(m["adversary_violation_steps"][k]) for k in kinds),
            _number(m["mpc_solve_us"]["median"], "{:.0f}"),
            _number(m["mpc_solve_us"]["p99"], "{:.0f}"),
            f"{m['rtf']:.3g}",
        ]
        lines.append(f"| {row.label} | " + " | ".join(cells) + " |")
    adversary = "w_m at the file's bound"
    if stack.config.disturbance.kind == "friction":
        bound = list(stack.config.disturbance.frictionloss)
        adversary = f"w_m at the file's friction bound {bound}"
    notes = [
        f"Region: the share of {grid_text(stack, grid)} whose first problem is feasible "
        "(reference 0; the nonlinear MPC's: solver converged from a cold start, a lower bound).",
        f"Adversarial columns: physics steps with a state bound exceeded, {adversary}, the "
        "belief of its shape set to the adversary's, both signs summed for constant_sign and "
        "switching; refused: the scheme builds no robust design for that kind.",
    ]
    return "\n".join([*notes, "", *lines])
