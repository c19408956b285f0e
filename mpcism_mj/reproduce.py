"""``mpcism-mj reproduce table1``: the paper's Table 1 (Sec. 7), trigger on and off.

Runs ``cart_event_triggered`` with ``trigger.enabled`` true and false, writes both run
folders (``trigger_on/``, ``trigger_off/``: config, metrics, trace, Figs. 3-6) and
``table1.md`` / ``table1.json`` under the output folder, and returns the table. The
reported x_RMS, Sigma_RMS and n_up are the paper's formulas as ``mpcism_mj.metrics``
computes them, never rescaled. The "diagnostics" are other numbers that help explain a
difference from the paper; they are labelled as such and are not Table 1's metrics.
"""

from __future__ import annotations

import json
import math
import shlex
from pathlib import Path
from typing import Any

import casadi as ca
import numpy as np

from mpcism_mj import config as config_mod
from mpcism_mj.nominal import zoh
from mpcism_mj.running import metrics as metrics_mod
from mpcism_mj.running import provenance, results
from mpcism_mj.running.build import build
from mpcism_mj.running.loop import Result, simulate
from mpcism_mj.running.stack import Stack

CONFIG = "cart_event_triggered"
ROWS = ("on", "off")
# Table 1 of the paper: performance indices with the triggering mechanism on and off.
PAPER = {
    "on": {"n_up": 8, "x_rms": 0.0707, "sigma_rms": 0.0019},
    "off": {"n_up": 51, "x_rms": 0.0705, "sigma_rms": 0.0019},
}
PACKET_KEYS = (
    "state_packets_sent",
    "state_packets_lost",
    "state_packets_delivered",
    "plan_packets_sent",
    "plan_packets_lost",
    "plan_packets_delivered",
)


def min_x_rms(
    A_c: np.ndarray, B_c: np.ndarray, x0: np.ndarray, force: float, duration: float, step: float
) -> float:
    """Diagnostic: the smallest x_RMS any input |u| <= ``force`` [N] could reach.

    A sparse QP (CasADi + OSQP) over a piecewise-constant input on a grid of ``step`` [s] for
    the nominal model x' = A_c x + B_c u from x0 (n,), with x_RMS = sqrt(mean_i |x_i|^2)
    over the grid points t = step .. duration (no state constraint, no disturbance).
    """
    A, B = zoh(A_c, B_c, step)
    k, n = round(duration / step), A.shape[0]
    opti = ca.Opti("conic")
    X = opti.variable(n, k + 1)
    U = opti.variable(1, k)
    opti.subject_to(X[:, 0] == ca.DM(np.asarray(x0, dtype=float)))
    opti.subject_to(X[:, 1:] == ca.mtimes(ca.DM(A), X[:, :-1]) + ca.mtimes(ca.DM(B), U))
    opti.subject_to(opti.bounded(-force, U, force))
    opti.minimize(ca.sumsqr(X[:, 1:]))
    osqp = {"verbose": False, "eps_abs": 1e-10, "eps_rel": 1e-10, "max_iter": 200000}
    opti.solver("osqp", {"osqp": osqp, "error_on_fail": False})
    states = np.asarray(opti.solve().value(X[:, 1:]))
    return float(np.sqrt(np.mean(np.sum(states**2, axis=0))))


def _trace_diagnostics(result: Result, after: float) -> dict[str, float]:
    tr = result.trace
    tail = tr["t"] >= after
    sigma = tr.get("sigma", np.full((len(tr["t"]), 1), math.nan))  # no ISM: no sliding variable
    max_sigma = float(np.abs(sigma).max()) if len(sigma) else math.nan
    if not tail.any():  # a run shorter than ``after``: nothing to measure
        return {
            f"x_rms_after_{after:g}s": math.nan,
            f"sigma_rms_after_{after:g}s": math.nan,
            "max_abs_sigma": max_sigma,
        }
    return {
        f"x_rms_after_{after:g}s": float(np.sqrt(np.mean(np.sum(tr["x"][tail] ** 2, axis=1)))),
        f"sigma_rms_after_{after:g}s": float(np.sqrt(np.mean(sigma[tail] ** 2))),
        "max_abs_sigma": max_sigma,
    }


def _row(stack: Stack, result: Result, metrics: dict[str, Any]) -> dict[str, Any]:
    row = {key: metrics[key] for key in ("status", "n_up", "x_rms", "sigma_rms")}
    row.update({key: metrics[key] for key in PACKET_KEYS})
    for key in ("n_mpc_solves", "mpc_fallbacks", "max_state_violation", "max_input_violation"):
        row[key] = metrics[key]
    row["update_times"] = metrics["update_times"]
    row["diagnostics"] = _trace_diagnostics(result, after=5.0)
    return row


def format_table(rows: dict[str, dict[str, Any]], bounds: dict[float, float], title: str) -> str:
    """Markdown: Table 1 beside this implementation, packets, then labelled diagnostics.

    ``bounds``: force bound [N] -> the ``min_x_rms`` lower bound for it.
    """
    lines = [
        f"# Table 1 of the paper beside this implementation ({title})",
        "",
        "| trigger | n_up paper | n_up here | x_RMS paper | x_RMS here "
        "| Sigma_RMS paper | Sigma_RMS here |",
        "| --- | --- | --- | --- | --- | --- | --- |",
    ]
    for name, row in rows.items():
        p = PAPER[name]
        lines.append(
            f"| {name} | {p['n_up']} | {row['n_up']} | {p['x_rms']:.4f} | {row['x_rms']:.4f} "
            f"| {p['sigma_rms']:.4f} | {row['sigma_rms']:.2e} |"
        )
    lines += [
        "",
        "x_RMS = sqrt(1/n_s sum_{i=1..n_s} sum_j x_ji^2), Sigma_RMS = sqrt(1/n_s sum_i "
        "Sigma_i^2) over the physics steps, n_up = state transmissions, t = 0 included.",
        "",
        "| trigger | state sent / lost / delivered | plan sent / lost / delivered "
        "| MPC solves | fallbacks | max state / input violation |",
        "| --- | --- | --- | --- | --- | --- |",
    ]
    for name, row in rows.items():
        state = " / ".join(str(row[f"state_packets_{k}"]) for k in ("sent", "lost", "delivered"))
        plan = " / ".join(str(row[f"plan_packets_{k}"]) for k in ("sent", "lost", "delivered"))
        lines.append(
            f"| {name} | {state} | {plan} | {row['n_mpc_solves']} | {row['mpc_fallbacks']} "
            f"| {row['max_state_violation']:g} / {row['max_input_violation']:g} |"
        )
    on_times = ", ".join(f"{t:g}" for t in rows["on"]["update_times"]) if "on" in rows else ""
    lines += ["", f"Transmission times with the trigger on [s]: {on_times}", ""]
    lines += ["## Diagnostics (not Table 1's metrics; they help explain the differences)", ""]
    for name, row in rows.items():
        text = ", ".join(f"{k} {v:.4g}" for k, v in row["diagnostics"].items())
        lines.append(f"* trigger {name}: {text}")
    for force, value in bounds.items():
        lines.append(
            f"* smallest x_RMS any force |F| <= {force:g} N on the cart could reach on the "
            f"nominal model from x(0) over the run (10 ms grid, no constraints): {value:.4f}"
        )
    return "\n".join(lines) + "\n"


def table1(
    out: Path, overrides: list[str] | None = None, progress: bool = False, with_sweeps: bool = False
) -> str:
    """Run both rows (and, ``with_sweeps``, the sweeps) and write them into ``out`` (must not
    exist or be empty); return the table (markdown, followed by the sweeps if any).

    Every input is checked (both configs loaded, both stacks built) before anything runs,
    and everything is computed before anything is written, into a folder that appears only
    when complete: bad input raises ``ConfigError`` with nothing on disk.
    """
    overrides = list(overrides or [])
    configs = {
        name: config_mod.load(CONFIG, [*overrides, f"trigger.enabled={str(name == 'on').lower()}"])
        for name in ROWS
    }
    results.check_target(out)
    stacks = {name: build(cfg) for name, cfg in configs.items()}
    runs: dict[str, tuple[Any, Any, dict[str, Any]]] = {}
    rows: dict[str, dict[str, Any]] = {}
    for name, stack in stacks.items():
        result = simulate(stack, progress=progress)
        metrics = metrics_mod.compute(stack, result)
        runs[name] = (stack, result, metrics)
        rows[name] = _row(stack, result, metrics)
    # u alone (|u| <= u_bar), and u plus the largest matched disturbance helping it.
    cfg, d = configs["on"], stacks["on"].design
    stack_on = stacks["on"]
    u_max = float(stack_on.u_bounds[0, 1])
    matched = float(stack_on.plant.disturbances.bounds(1, 1).matched[0])
    forces = (u_max, u_max + matched)
    bounds = {
        f: min_x_rms(d.A_c, d.B_c, stacks["on"].x0, f, cfg.sim.duration, 0.01) for f in forces
    }
    duration = cfg.sim.duration
    # the flags as a shell would take them back (quoted: a pasted $(...) is not run)
    sets = shlex.join([word for text in overrides for word in ("--set", text)])
    title = f"{CONFIG}, {duration:g} s" + (f", {sets}" if overrides else "")
    text = format_table(rows, bounds, title)
    payload = {
        "config": CONFIG,
        "overrides": overrides,
        "paper": PAPER,
        "this": rows,
        "diagnostics": {"min_x_rms_for_force_bound": {f"{f:g}": v for f, v in bounds.items()}},
        "provenance": {
            **provenance.record(),
            "config_hash": {
                name: run[2]["provenance"]["config_hash"] for name, run in runs.items()
            },
        },
    }
    extra = sweeps(overrides) if with_sweeps else ""
    with results.atomic_folder(out) as folder:
        for name, (stack, result, metrics) in runs.items():
            (folder / f"trigger_{name}").mkdir()
            results.write_into(folder / f"trigger_{name}", stack, result, metrics)
        (folder / "table1.md").write_text(text)
        results.write_json(folder / "table1.json", payload)
        if extra:
            (folder / "sweeps.md").write_text(extra)
    return text + extra


def failed_rows(out: Path) -> list[str]:
    """The rows of a written Table 1 whose run was not 'ok' (diverged, violated, NaN)."""
    data = json.loads((out / "table1.json").read_text())
    bad = []
    for name, row in data["this"].items():
        values = [row.get(k) for k in ("x_rms", "sigma_rms")]
        if row.get("status") != "ok" or any(v is None or v != v for v in values):
            bad.append(f"trigger {name}: {row.get('status')}")
    return bad


def _sweep_table(title: str, header: list[str], rows: list[list[Any]]) -> list[str]:
    lines = [f"### {title}", "", "| " + " | ".join(header) + " |"]
    lines.append("| " + " | ".join("---" for _ in header) + " |")
    for row in rows:
        cells = [f"{v:.4g}" if isinstance(v, float) else str(v) for v in row]
        lines.append("| " + " | ".join(cells) + " |")
    return [*lines, ""]


def sweeps(overrides: list[str] | None = None) -> str:
    """Diagnostics beyond Table 1 (markdown): seeds, nominal input, ISM period, network.

    Every number is a run of ``cart_event_triggered`` with the overrides shown; none of them
    replaces Table 1's metrics.
    """
    from mpcism_mj.api import run  # the loop's own entry point; imported here, used here only

    base = list(overrides or [])

    def metrics(*extra: str) -> dict[str, Any]:
        return run(CONFIG, [*base, *extra])[2]

    lines = ["## Sweeps (diagnostics, `mpcism-mj reproduce table1 --sweeps`)", ""]
    rows = []
    for seed in range(10):
        on = metrics(f"sim.seed={seed}")
        mpc = metrics(f"sim.seed={seed}", "trigger.nominal_input='mpc'")
        off = metrics(f"sim.seed={seed}", "trigger.enabled=false")
        rows.append(
            [
                seed,
                on["n_up"],
                on["x_rms"],
                mpc["n_up"],
                mpc["x_rms"],
                off["x_rms"],
                on["sigma_rms"],
                off["sigma_rms"],
            ]
        )
    lines += _sweep_table(
        "Seeds: trigger on with nominal_input 'total' and 'mpc', trigger off",
        [
            "seed",
            "n_up total",
            "x_RMS total",
            "n_up mpc",
            "x_RMS mpc",
            "x_RMS off",
            "Sigma_RMS total",
            "Sigma_RMS off",
        ],
        rows,
    )
    rows = []
    for period in (0.0005, 0.001, 0.002, 0.005, 0.01):
        on = metrics(f"rates.ism_period={period}")
        off = metrics(f"rates.ism_period={period}", "trigger.enabled=false")
        rows.append(
            [
                period,
                off["sigma_rms"],
                on["sigma_rms"],
                on["n_up"],
                off["x_rms"],
                off["max_state_violation"],
            ]
        )
    lines += _sweep_table(
        "ISM period (sampled sign ISM): Sigma_RMS scales with it",
        [
            "ism_period [s]",
            "Sigma_RMS off",
            "Sigma_RMS on",
            "n_up on",
            "x_RMS off",
            "max state violation off",
        ],
        rows,
    )
    rows = []
    faults = {
        "20 % loss, both links": ["network.state_loss=0.2", "network.plan_loss=0.2"],
        "fixed 20 ms + 20 ms": ["network.state_delay=0.02", "network.plan_delay=0.02"],
        "uniform 0-50 ms both, 20 % loss": [
            "network.delay='uniform'",
            "network.state_delay_max=0.05",
            "network.plan_delay_max=0.05",
            "network.state_loss=0.2",
            "network.plan_loss=0.2",
        ],
    }
    for label, extra in faults.items():
        for enabled in ("true", "false"):
            for seed in range(3):
                m = metrics(f"sim.seed={seed}", f"trigger.enabled={enabled}", *extra)
                rows.append(
                    [
                        label,
                        "on" if enabled == "true" else "off",
                        seed,
                        m["n_up"],
                        m["x_rms"],
                        f"{m['state_packets_lost']} / {m['plan_packets_lost']}",
                        m["sensor_timeouts"],
                        m["mpc_fallbacks"],
                        f"{m['max_state_violation']:g} / {m['max_input_violation']:g}",
                    ]
                )
    lines += _sweep_table(
        "Network faults",
        [
            "network",
            "trigger",
            "seed",
            "n_up",
            "x_RMS",
            "lost state / plan",
            "timeouts",
            "fallbacks",
            "max violation state / input",
        ],
        rows,
    )
    return "\n".join(lines)
