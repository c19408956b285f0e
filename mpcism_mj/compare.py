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
from mpcism_mj import metrics as metrics_mod
from mpcism_mj import results
from mpcism_mj.loop import Result, simulate
from mpcism_mj.stack import Stack, build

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
    predicted = x[:-1] @ d.A_d.T + np.outer(u[:-1], d.B_d[:, 0])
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
    """States of every variant on shared axes, then each variant's applied u."""
    from mpcism_mj.plots import plt  # the package's headless (Agg) pyplot

    fig, axes = plt.subplots(2 + len(rows), 1, figsize=(7, 2.0 * (2 + len(rows))), sharex=True)
    for row in rows:
        t, x = row.result.trace["t"], row.result.trace["x"]
        for j in range(2):
            axes[j].plot(t, x[:, j], lw=1.0, label=row.label)
    x_max = rows[0].stack.x_max
    for j in range(2):
        for sign in (1, -1):
            axes[j].axhline(sign * x_max[j], color="r", lw=0.8, ls=":")
        axes[j].set_ylabel(f"$x_{j + 1}$")
        axes[j].grid(alpha=0.3)
    axes[0].legend(loc="lower right", fontsize=7)
    u_max = rows[0].stack.u_max
    for ax, row in zip(axes[2:], rows, strict=True):
        tr = row.result.trace
        ax.plot(tr["t"], tr["u"], "k-", lw=0.5, label=f"u, {row.label}")
        ax.plot(tr["t"], tr["u_mpc"], color="tab:blue", lw=1.0, label="$u_{MPC}$")
        for sign in (1, -1):
            ax.axhline(sign * u_max, color="r", lw=0.8, ls=":")
        ax.set_ylim(-1.1 * u_max, 1.1 * u_max)
        ax.set_ylabel("u [N]")
        ax.legend(loc="upper right", fontsize=7)
        ax.grid(alpha=0.3)
    axes[-1].set_xlabel("t [s]")
    fig.tight_layout()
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
