"""Paper-style figures (Figs. 3-6) from a run's trace; headless (Agg backend).

Plotting reads a trace and the bounds; it never reaches back into a controller.
"""

from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt
import numpy as np


def _finish(fig, path: Path) -> Path:
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
    return path


def states(trace: dict, x_max: np.ndarray, path: Path) -> Path:
    """Plant states (solid) and the nominal model (dashed), with the state bounds (Fig. 3)."""
    t, x, xn = trace["t"], trace["x"], trace["x_nom"]
    n = x.shape[1]
    fig, axes = plt.subplots(n, 1, figsize=(7, 2.2 * n), sharex=True)
    for j, ax in enumerate(np.atleast_1d(axes)):
        ax.plot(t, x[:, j], "k-", lw=1.2, label=f"$x_{j + 1}$ plant")
        ax.plot(t, xn[:, j], "--", color="0.55", lw=1.2, label=f"$\\hat x_{j + 1}$ nominal")
        for sign in (1, -1):
            ax.axhline(sign * x_max[j], color="r", lw=0.8, ls=":")
        ax.set_ylabel(f"$x_{j + 1}$")
        ax.legend(loc="upper right", fontsize=8)
        ax.grid(alpha=0.3)
    np.atleast_1d(axes)[-1].set_xlabel("t [s]")
    return _finish(fig, path)


def inputs(trace: dict, u_max: float, path: Path) -> Path:
    """u with its MPC and ISM components and the bound |u| <= u_bar (Fig. 4)."""
    t = trace["t"]
    fig, ax = plt.subplots(figsize=(7, 3))
    ax.plot(t, trace["u_ism"], color="tab:green", lw=0.6, label="$u_{ISM}$")
    ax.plot(t, trace["u"], "k-", lw=0.8, label="u")
    ax.plot(t, trace["u_mpc"], color="tab:blue", lw=1.4, label="$u_{MPC}$")
    for sign in (1, -1):
        ax.axhline(sign * u_max, color="r", lw=0.8, ls=":")
    ax.set_xlabel("t [s]")
    ax.set_ylabel("u [N]")
    ax.legend(loc="upper right", fontsize=8)
    ax.grid(alpha=0.3)
    return _finish(fig, path)


def sliding(trace: dict, G: np.ndarray, path: Path, window: int = 40) -> Path:
    """Sigma with s = G x and phi = s - Sigma; u_ISM (averaged) against -w_m (Fig. 6)."""
    t, sigma = trace["t"], trace["sigma"]
    s = trace["x"] @ G
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    ax1.plot(t, s, color="tab:green", lw=1.2, label="s = G x")
    ax1.plot(t, s - sigma, color="0.55", lw=1.2, ls="--", label="$\\varphi$")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.plot(t, sigma, "k-", lw=0.8, label="$\\Sigma$")
    ax2.set_ylabel("$\\Sigma$")
    ax2.legend(loc="upper right", fontsize=8)
    ax2.grid(alpha=0.3)
    window = max(1, min(window, len(t)))
    kernel = np.ones(window) / window
    u_eq = np.convolve(trace["u_ism"], kernel, mode="same")
    ax3.plot(t, trace["u_ism"], color="tab:green", lw=0.3, alpha=0.5, label="$u_{ISM}$")
    ax3.plot(t, u_eq, color="tab:green", lw=1.4, label=f"$u_{{ISM}}$ mean over {window} steps")
    ax3.plot(t, -trace["w_m"], "k--", lw=1.0, label="$-w_m$")
    ax3.set_xlabel("t [s]")
    ax3.set_ylabel("[N]")
    ax3.legend(loc="upper right", fontsize=8)
    ax3.grid(alpha=0.3)
    return _finish(fig, path)


def discrete_sliding(trace: dict, path: Path) -> Path:
    """Multirate scheme: s = C (x - x_hat) (24); u_ISM within +-U_ism against -w_m; the
    observed one-step residual |d - d_hat| against its design bound (the monitor)."""
    t = trace["t"]
    fig, (ax1, ax2, ax3) = plt.subplots(3, 1, figsize=(7, 7), sharex=True)
    ax1.plot(t, trace["sigma"], "k-", lw=0.8, label="s = C (x - $\\hat x$) (24)")
    ax1.set_ylabel("s")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.plot(t, trace["u_ism"], color="tab:green", lw=1.0, label="$u_{ISM}$")
    ax2.plot(t, -trace["w_m"], "k--", lw=1.0, label="$-w_m$")
    for sign in (1, -1):
        ax2.plot(t, sign * trace["u_ism_bound"], color="r", lw=0.8, ls=":")
    ax2.set_ylabel("[N]")
    ax2.legend(loc="upper right", fontsize=8)
    ax2.grid(alpha=0.3)
    observed = np.where(trace["residual"] > 0, trace["residual"], np.nan)  # none before t_1
    ax3.semilogy(t, observed, color="tab:blue", lw=0.8,
                 label="observed $|d - \\hat d|$")  # fmt: skip
    ax3.semilogy(t, trace["residual_bound"], "r:", lw=1.0, label="design bound")
    ax3.set_ylabel("residual")
    ax3.set_xlabel("t [s]")
    ax3.legend(loc="upper right", fontsize=8)
    ax3.grid(alpha=0.3)
    return _finish(fig, path)


def updates(trace: dict, path: Path) -> Path:
    """Deviation |x - x_nom| and the update (transmission) flags (Fig. 5).

    An event-triggered trace carries the sensor's ``trigger_error`` |e| and its
    ``threshold`` max(eps1 |x|, eps2) of (29): those are drawn instead.
    """
    t = trace["t"]
    fig, (ax1, ax2) = plt.subplots(2, 1, figsize=(7, 4), sharex=True)
    if "trigger_error" in trace and "threshold" in trace:
        err = np.maximum(trace["trigger_error"], 1e-6)  # 0 at a reset: keep it on the log axis
        ax1.plot(t, trace["threshold"], color="tab:red", lw=1.0, ls="--",
                 label="$\\max(\\varepsilon_1|x|, \\varepsilon_2)$")  # fmt: skip
        ax1.set_yscale("log")
    else:
        err = np.linalg.norm(trace["x"] - trace["x_nom"], axis=1)
    ax1.plot(t, err, "k-", lw=1.0, label="$|x - \\hat x|$")
    ax1.set_ylabel("|e|")
    ax1.legend(loc="upper right", fontsize=8)
    ax1.grid(alpha=0.3)
    ax2.stem(t[trace["update"] > 0], np.ones(int(trace["update"].sum())), basefmt=" ")
    ax2.set_ylabel("update")
    ax2.set_xlabel("t [s]")
    ax2.set_ylim(0, 1.2)
    return _finish(fig, path)


def all_figures(trace: dict, x_max: np.ndarray, u_max: float, G: np.ndarray, folder: Path):
    """Write the four figures into ``folder``; return their paths."""
    return [
        states(trace, x_max, folder / "states.png"),
        inputs(trace, u_max, folder / "input.png"),
        updates(trace, folder / "updates.png"),
        discrete_sliding(trace, folder / "sliding.png")
        if "u_ism_bound" in trace
        else sliding(trace, G, folder / "sliding.png"),
    ]
