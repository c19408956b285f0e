"""The region of attraction of an MPC over a fixed grid of initial states (docs/tube.md,
section "Region of attraction").

A start x0 is in the region when the first FHOCP from it is feasible: the guarantees of
``docs/guarantees.md`` and ``docs/tube.md`` hold from such a start and say nothing
otherwise. ``region_of_attraction`` measures the fraction of a grid (``state_grid``) for
any of the project's MPCs (the ISM schemes', the multirate scheme's levels, the tube's
nominal), each solved on a fresh copy of its QP so that a controller's warm start is left
as it was. A tracking MPC is taken as a regulator (reference 0): the region of a reference
depends on the reference.

``free_start_region`` is the region of the tube formulation with z_0 free (Mayne, Seron &
Rakovic 2005): x0 is a feasible start when some z_0 with x0 - z_0 in F has a feasible
nominal problem. That formulation is not run by ``tube_mpc`` (its z_0 = x_0,
``control.tube``); its region is a linear programme per grid point, computed here to put
beside it.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
import scipy.optimize

from mpcism_mj.control.mpc import LinearMPC, MPCDesign
from mpcism_mj.control.tube import TubeDesign
from mpcism_mj.errors import SolverError


@dataclass(frozen=True)
class Region:
    """Which starts of ``grid`` (k, n) are feasible (``feasible`` (k,) bool)."""

    grid: np.ndarray
    feasible: np.ndarray

    @property
    def fraction(self) -> float:
        """The feasible share of the grid, in [0, 1]."""
        return float(np.mean(self.feasible)) if self.feasible.size else 0.0


def state_grid(x_bounds: np.ndarray, points: int | list[int]) -> np.ndarray:
    """Every combination of ``points`` evenly spaced values per state (faces included) of
    the box ``x_bounds`` (n, 2): (prod(points), n), in a fixed order."""
    x_bounds = np.asarray(x_bounds, dtype=float)
    n = x_bounds.shape[0]
    counts = [points] * n if np.ndim(points) == 0 else list(points)
    axes = [np.linspace(lo, hi, int(c)) for (lo, hi), c in zip(x_bounds, counts, strict=True)]
    return np.array(list(itertools.product(*axes)), dtype=float).reshape(-1, n)


def _problems(target) -> list[LinearMPC]:
    """Fresh QPs of ``target``'s first problem: one, or one per allocation level."""
    if isinstance(target, TubeDesign):
        return [LinearMPC(target.mpc)]
    if isinstance(target, MPCDesign):
        return [LinearMPC(target)]
    target = getattr(target, "controller", target)  # a built stack
    supervisor = getattr(target, "supervisor", None)
    mpc = supervisor.mpc if supervisor is not None else target
    levels = getattr(mpc, "levels", None)
    mpcs = [level.mpc for level in levels] if levels is not None else [mpc]
    if not all(isinstance(m, LinearMPC) for m in mpcs):
        raise TypeError(f"region_of_attraction: no MPC in {type(target).__name__}")
    fresh = []
    for m in mpcs:
        solver = m.solver_name if m.solver_name != "ipopt" else "daqp"
        fresh.append(LinearMPC(m.design, solver))
    return fresh


def region_of_attraction(target, grid: np.ndarray) -> Region:
    """The starts of ``grid`` (k, n) whose first FHOCP is feasible for ``target``: a built
    stack, a controller with an MPC supervisor, a ``LinearMPC``, an ``MPCDesign`` or a
    ``TubeDesign``. With allocation levels (multirate) a start is feasible when one level is.
    """
    problems = _problems(target)
    grid = np.asarray(grid, dtype=float)
    feasible = np.zeros(len(grid), dtype=bool)
    for i, x0 in enumerate(grid):
        for mpc in problems:
            try:
                mpc.solve(x0)
            except SolverError:
                continue
            feasible[i] = True
            break
    return Region(grid, feasible)


def free_start_region(tube: TubeDesign, grid: np.ndarray) -> Region:
    """The region of the tube with z_0 free in x0 - F (Mayne et al. 2005), by LP.

    Variables lam (n s,) in [-1, 1] and U (N m,) in the nominal's input box; z_0 = x0 - G lam
    (G the generators of F), z_k = A_d^k z_0 + Gamma_k U in X' (-) F for k = 1..N and the
    terminal polytope; x0 itself in X' (the intersample margin). z_0 = x0 (lam = 0) is one
    choice, so this region contains ``region_of_attraction(tube, grid)``'s.
    """
    d, G = tube.mpc, tube.rpi.generators
    n, m, N = d.A_d.shape[0], d.B_d.shape[1], d.horizon
    p = G.shape[1]
    Phi = np.zeros((N * n, n))
    Gamma = np.zeros((N * n, N * m))
    power = np.eye(n)
    for k in range(N):
        Phi[k * n : (k + 1) * n] = power = d.A_d @ power
        for j in range(k + 1):
            Gamma[k * n : (k + 1) * n, j * m : (j + 1) * m] = (
                np.linalg.matrix_power(d.A_d, k - j) @ d.B_d
            )
    # rows in y = [lam; U]:  z = Phi x0 - Phi G lam + Gamma U
    rows = np.hstack([-Phi @ G, Gamma])
    lo = np.concatenate([d.x_box(k)[0] for k in range(1, N + 1)])
    hi = np.concatenate([d.x_box(k)[1] for k in range(1, N + 1)])
    Hf = d.terminal_H
    last = slice((N - 1) * n, N * n)
    A_ub = np.vstack([rows, -rows, Hf @ rows[last]])
    bounds = [(-1.0, 1.0)] * p + [tuple(b) for b in np.tile(d.u_bounds, (N, 1))]
    x0_lo, x0_hi = d.x_box(0)
    feasible = np.zeros(len(grid), dtype=bool)
    for i, x0 in enumerate(np.asarray(grid, dtype=float)):
        if np.any(x0 < x0_lo - 1e-9) or np.any(x0 > x0_hi + 1e-9):
            continue
        free = Phi @ x0
        b_ub = np.concatenate([hi - free, free - lo, d.terminal_h - Hf @ free[last]])
        res = scipy.optimize.linprog(
            np.zeros(p + N * m), A_ub=A_ub, b_ub=b_ub, bounds=bounds, method="highs"
        )
        feasible[i] = res.status == 0
    return Region(np.asarray(grid, dtype=float), feasible)


__all__ = ["Region", "free_start_region", "region_of_attraction", "state_grid"]
