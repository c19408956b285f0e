"""Continuous-sign ISM vs discrete ISM vs no ISM on one controller file, same seed and disturbance.

``mpcism-mj compare CONFIG [--out DIR] [--set KEY=VALUE ...]`` runs the variants below from
the same file (overrides applied to all), prints a table and writes ``comparison.md``,
``comparison.json`` and ``comparison.png`` into DIR. The variants differ only in the keys
listed; everything else (seed, x0, disturbance, MPC weights, rates) is the file's.

Columns. x_RMS and Sigma_RMS as in Sec. 7 (Sigma is G x - phi for the sign ISM, s of (24)
for the discrete one, 0 without ISM: not the same quantity across schemes). Chattering is
the total variation of the applied u per second. The one-period residual is the largest
|x(t_{k+1}) - (A_T x(t_k) + B_T u_MPC(t_k))| over the MPC instants, the gap between the
plant and the MPC's own one-step prediction, computed the same way for every variant: it
is what the tightening (27) has to cover. Margins are min_j (x_max_j - |x_j|) and
u_bar - max |u| over the run.
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np

from mpcism_mj import config as config_mod
from mpcism_mj.running import metrics as metrics_mod
from mpcism_mj.running import results
from mpcism_mj.running.build import build
from mpcism_mj.running.loop import Result, simulate
from mpcism_mj.running.stack import Stack

# (label, scheme, overrides): the file's multirate-only sections are dropped for 'ism_mpc'.
VARIANTS: tuple[tuple[str, str, tuple[str, ...]], ...] = (
    ("no ISM", "multirate", ("ism.enabled=false",)),
    ("sign ISM, physics step", "ism_mpc", ("ism.variant='sign'", "rates.ism_period=0.0")),
    ("sign ISM, T_ism", "ism_mpc", ("ism.variant='sign'",)),
    ("discrete ISM, U_ism = ism.Umax", "multirate", ("allocation.table=[]",)),
    ("discrete ISM, allocation", "multirate", ()),
)

COLUMNS = (
    ("x_rms", "x_RMS", "{:.4f}"),
    ("sigma_rms", "Sigma_RMS", "{:.2e}"),
    ("u_tv_per_s", "chattering [N/s]", "{:.3g}"),
    ("period_residual", "1-period residual", "{:.2e}"),
    ("min_state_margin", "state margin", "{:.3f}"),
    ("min_input_margin", "input margin [N]", "{:.3f}"),
    ("mpc_fallbacks", "fallbacks", "{}"),
)


@dataclass
class Row:
    """One variant's run."""

    label: str
    overrides: tuple[str, ...]
    stack: Stack
    result: Result
    metrics: dict[str, Any]


def period_residual(stack: Stack, result: Result) -> float:
    """max_k |x(t_{k+1}) - (A_T x(t_k) + B_T u_MPC(t_k))| over the run's MPC instants."""
    every = stack.schedule.mpc_every
    x = result.trace["x"][::every]
    u = result.trace["u_mpc"][::every]
    if len(x) < 2:
        return float("nan")
    d = stack.design
    predicted = x[:-1] @ d.A_d.T + u[:-1] @ d.B_d.T
    return float(np.linalg.norm(x[1:] - predicted, axis=1).max())


def run_variants(name_or_path: str, overrides: list[str] | None = None) -> list[Row]:
    """Build every variant first (so a bad input fails before any run), then run them."""
    stacks = []
    for label, scheme, extra in VARIANTS:
        config = config_mod.load(name_or_path, [*(overrides or []), *extra], scheme=scheme)
        stacks.append((label, (f"scheme='{scheme}'", *extra), build(config)))
    rows = []
    for label, extra, stack in stacks:
        result = simulate(stack)
        metrics = metrics_mod.compute(stack, result)
        metrics["period_residual"] = period_residual(stack, result)
        rows.append(Row(label, extra, stack, result, metrics))
    return rows


def table(rows: list[Row]) -> str:
    """A Markdown table of the comparison columns."""
    head = "| variant | " + " | ".join(title for _, title, _ in COLUMNS) + " |"
    rule = "| --- |" + " ---: |" * len(COLUMNS)
    lines = [head, rule]
    for row in rows:
        cells = [fmt.format(row.metrics[key]) for key, _, fmt in COLUMNS]
        lines.append(f"| {row.label} | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def figure(rows: list[Row], path: Path) -> Path:
    """Every state of every variant on shared axes, then each variant's applied inputs."""
    from mpcism_mj.running.plots import plt  # the package's headless (Agg) pyplot

    stack = rows[0].stack
    info, n = stack.info, stack.info.n
    panels = n + len(rows)
    fig, axes = plt.subplots(panels, 1, figsize=(8, 1.9 * panels), sharex=True,
                             layout="constrained")  # fmt: skip
    axes = np.atleast_1d(axes)
    for row in rows:
        t, x = row.result.trace["t"], row.result.trace["x"]
        for j in range(n):
            axes[j].plot(t, x[:, j], lw=1.0, label=row.label)
    for j in range(n):
        for bound in stack.x_bounds[j]:
            axes[j].axhline(bound, color="r", lw=0.8, ls=":")
        axes[j].set_ylabel(f"{info.state_names[j]} [{info.state_units[j]}]", fontsize=8)
        axes[j].grid(alpha=0.3)
    axes[0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
    u_lo, u_hi = stack.u_bounds[:, 0].min(), stack.u_bounds[:, 1].max()
    for ax, row in zip(axes[n:], rows, strict=True):
        tr = row.result.trace
        for j in range(tr["u"].shape[1]):
            name = info.input_names[j]
            ax.plot(tr["t"], tr["u"][:, j], lw=0.5, label=f"u[{name}]")
            ax.plot(tr["t"], tr["u_mpc"][:, j], lw=1.2, label=f"u_MPC[{name}]")
        for bound in (u_lo, u_hi):
            ax.axhline(bound, color="r", lw=0.8, ls=":")
        ax.set_ylim(1.1 * u_lo, 1.1 * u_hi)
        ax.set_ylabel(f"u [{info.input_units[0]}]", fontsize=8)
        ax.set_title(row.label, fontsize=8, loc="left")
        ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=7)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    fig.suptitle(f"{stack.config.name}: ISM variants, seed {stack.config.sim.seed}")
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def write(rows: list[Row], out: Path, command: str) -> list[Path]:
    """comparison.md (command + table), comparison.json, comparison.png in ``out``, written
    into a folder that appears only when complete."""
    data = {
        row.label: {"overrides": list(row.overrides), **{k: row.metrics[k] for k, _, _ in COLUMNS}}
        for row in rows
    }
    with results.atomic_folder(out) as folder:
        (folder / "comparison.md").write_text(f"```\n{command}\n```\n\n{table(rows)}\n")
        results.write_json(folder / "comparison.json", data)
        figure(rows, folder / "comparison.png")
    out = out.resolve()
    return [out / "comparison.md", out / "comparison.json", out / "comparison.png"]
