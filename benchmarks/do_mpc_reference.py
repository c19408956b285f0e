"""do-mpc reference implementation of the MPC problem, used by the benchmark.

This module rebuilds, with do-mpc (v5.x), the same discrete-time finite-horizon optimal control
problem (OCP) that our CasADi MPC solves, so that the benchmark can compare solutions and solve
times against an independent, widely used MPC toolbox:

    minimise    sum_{k=0}^{N-1} (x_k' Q x_k + u_k' R u_k) + x_N' P x_N
    subject to  x_{k+1} = A_d x_k + B_d u_k,                 k = 0..N-1
                |u_k|     <= u_bound,                         k = 0..N-1
                |x_k[j]|  <= x_bounds_per_step[k-1][j],       k = 1..N  (tightened, per step)
                terminal_H @ x_N <= terminal_h.

Only :func:`build_do_mpc` is meant to be imported; running the module performs a self-check on
the cart numbers (first move against the LQR move and against a plain CasADi transcription of the
same OCP) and times ``make_step``.
"""

from __future__ import annotations

import warnings
from collections.abc import Sequence
from typing import Any

import casadi as ca
import numpy as np
from numpy.typing import ArrayLike, NDArray

with warnings.catch_warnings():
    # do-mpc's __init__ warns that its optional ONNX / opcua / approximateMPC extras are missing.
    warnings.simplefilter("ignore", UserWarning)
    import do_mpc

__all__ = ["build_do_mpc"]

#: IPOPT / CasADi options that silence all solver printing (same as
#: ``MPCSettings.supress_ipopt_output()``).
IPOPT_QUIET_OPTS: dict[str, Any] = {"ipopt.print_level": 0, "ipopt.sb": "yes", "print_time": 0}


def build_do_mpc(
    A_d: ArrayLike,
    B_d: ArrayLike,
    Q: ArrayLike,
    R: ArrayLike,
    P: ArrayLike,
    horizon: int,
    u_bound: float | ArrayLike,
    x_bounds_per_step: Sequence[ArrayLike] | ArrayLike,
    terminal_H: ArrayLike,
    terminal_h: ArrayLike,
    t_step: float,
) -> do_mpc.controller.MPC:
    """Return a do-mpc MPC object ready for ``make_step(x0)``.

    Builds exactly the OCP of the module docstring on a ``do_mpc.model.Model('discrete')`` with
    dynamics ``x+ = A_d x + B_d u``.

    How each part is mapped onto do-mpc, and why it reproduces the problem exactly:

    * **Cost.** ``lterm = x'Qx + u'Ru`` and ``mterm = x'Px``.  do-mpc (non-robust, so all
      scenario weights are 1) adds ``lterm(x_k, u_k)`` for ``k = 0..N-1`` and ``mterm(x_N)``
      once, which is the cost above with no extra factor.  do-mpc's ``rterm`` penalises input
      *increments* ``(u_k - u_{k-1})^2`` (``u_{-1}`` = previous applied input); we set it to
      zero with ``set_rterm(u=0.0)``.  It must still be *called*: otherwise ``setup()`` warns
      and sleeps for 2 s.
    * **Input bound.** ``bounds['lower'/'upper', '_u', 'u'] = -/+ u_bound``; do-mpc puts it on
      every ``u_k``, ``k = 0..N-1``.
    * **Per-step (tightened) state bounds.** ``bounds[..., '_x', ...]`` is one constant box for
      ``x_1..x_{N-1}`` (plus optional ``terminal_bounds`` at ``N``), so per-step bounds are not
      expressible with it.  They are imposed with time-varying parameters (tvp) and
      ``set_nl_cons``.  For a *discrete* model do-mpc evaluates ``nl_cons`` at the stage
      ``(x_k, u_k, tvp_k)`` for ``k = 0..N-1`` only: never at ``x_N``, and
      ``nl_cons_check_colloc_points`` has no effect because a discrete model has no
      collocation points.  So the constraints are written on the *successor* state
      ``x+ = A_d x_k + B_d u_k`` (the model RHS, which equals ``x_{k+1}`` by the dynamics
      equality constraint):
      ``x+ - xb_k <= 0`` and ``-x+ - xb_k <= 0``, with ``tvp_k['xb'] = x_bounds_per_step[k]``.
      This bounds exactly ``x_1..x_N``, with the step-dependent bound, and leaves ``x_0``
      unconstrained (it is the measured state).  Stage ``k`` constrains ``x_{k+1}``, which is
      why ``x_bounds_per_step[k-1]`` bounds ``x_k``.
    * **Terminal polytope.** The same successor trick, switched on only at the last stage by a
      0/1 tvp flag ``w_k`` (``w_{N-1} = 1``, else 0): ``w_k * (terminal_H @ x+ - terminal_h) <=
      0``.  At ``k = N-1`` this is ``terminal_H @ x_N <= terminal_h``.  At every other stage the
      row is identically ``0 <= 0``, which is always satisfied and adds nothing, so no big-M
      constant is needed.
    * **t_step.** Mandatory in do-mpc, but for a discrete model it does not enter the NLP at
      all.  The discrete "integrator" is the RHS function itself.  ``t_step`` only advances
      do-mpc's internal clock ``t0`` that is passed to ``tvp_fun``.  Our ``tvp_fun`` ignores
      time, so the problem is the same at every call.

    Other settings: ``n_robust = 0``, ``store_full_solution = False``,
    ``store_lagr_multiplier = False`` (less logging per step), and IPOPT printing suppressed
    through ``nlpsol_opts`` (:data:`IPOPT_QUIET_OPTS`).  The returned object has
    ``set_initial_guess()`` already called (with ``x0 = 0``, ``u0 = 0``).  Without it the first
    ``make_step`` warns and sleeps 5 s.  After each call do-mpc warm-starts IPOPT from the
    previous primal solution and multipliers.

    Args:
        A_d: (n, n) discrete-time state matrix.
        B_d: (n, m) discrete-time input matrix.
        Q: (n, n) stage state weight.
        R: (m, m) stage input weight (a scalar is accepted for m = 1).
        P: (n, n) terminal weight.
        horizon: prediction horizon N >= 1.
        u_bound: symmetric input bound, a scalar or an (m,) array.
        x_bounds_per_step: N rows of n *finite* positive bounds; row ``k-1`` bounds ``|x_k|``,
            ``k = 1..N``.
        terminal_H: (p, n) terminal polytope matrix (p = 0 allowed: no terminal constraint).
        terminal_h: (p,) terminal polytope right-hand side.
        t_step: sampling time in seconds (required by do-mpc, no effect on the discrete NLP).

    Returns:
        A set-up ``do_mpc.controller.MPC``.  ``mpc.make_step(x0)`` returns ``u_0`` as an (m, 1)
        array.
    """
    A = np.atleast_2d(np.asarray(A_d, dtype=float))
    n = A.shape[0]
    B = np.asarray(B_d, dtype=float).reshape(n, -1)
    m = B.shape[1]
    Qm = np.asarray(Q, dtype=float).reshape(n, n)
    Rm = np.asarray(R, dtype=float).reshape(m, m)
    Pm = np.asarray(P, dtype=float).reshape(n, n)
    N = int(horizon)
    if A.shape != (n, n):
        raise ValueError(f"A_d must be square, got shape {A.shape}")
    if N < 1:
        raise ValueError(f"horizon must be >= 1, got {horizon}")
    ub_u = np.broadcast_to(np.asarray(u_bound, dtype=float), (m,)).copy()
    xb = np.asarray(x_bounds_per_step, dtype=float)
    if xb.shape != (N, n):
        raise ValueError(f"x_bounds_per_step must have shape ({N}, {n}), got {xb.shape}")
    if not np.all(np.isfinite(xb)):
        raise ValueError("x_bounds_per_step must be finite (they enter nl_cons as parameters)")
    ht = np.asarray(terminal_h, dtype=float).reshape(-1)
    Ht = np.asarray(terminal_H, dtype=float)
    if Ht.size != ht.size * n:
        raise ValueError(f"terminal_H {Ht.shape} / terminal_h {ht.shape} do not match n={n}")
    Ht = Ht.reshape(ht.size, n)  # also accepts an empty (0, n) polytope

    # --- model -------------------------------------------------------------------------------
    model = do_mpc.model.Model("discrete", "SX")
    x_raw = model.set_variable(var_type="_x", var_name="x", shape=(n, 1))
    u_raw = model.set_variable(var_type="_u", var_name="u", shape=(m, 1))
    model.set_variable(var_type="_tvp", var_name="xb", shape=(n, 1))
    model.set_variable(var_type="_tvp", var_name="w_term", shape=(1, 1))
    model.set_rhs("x", ca.mtimes(ca.DM(A), x_raw) + ca.mtimes(ca.DM(B), u_raw))
    model.setup()
    # model.setup() replaces the symbols by fresh struct symbols: every expression handed to the
    # controller must be built from model.x / model.u / model.tvp *after* setup (an expression
    # built from the set_variable() return values fails with "variables ... are free").
    x = model.x["x"]
    u = model.u["u"]
    xb_tvp = model.tvp["xb"]
    w_term = model.tvp["w_term"]
    x_next = ca.mtimes(ca.DM(A), x) + ca.mtimes(ca.DM(B), u)  # == x_{k+1} at stage k

    # --- controller ----------------------------------------------------------------------------
    mpc = do_mpc.controller.MPC(model)
    params: dict[str, Any] = {
        "n_horizon": N,
        "t_step": float(t_step),
        "n_robust": 0,
        "store_full_solution": False,
        "store_lagr_multiplier": False,
        "nlpsol_opts": dict(IPOPT_QUIET_OPTS),
    }
    mpc.set_param(**params)
    for key, val in params.items():  # set_param only *prints* on a misspelt key
        if getattr(mpc.settings, key) != val:
            raise RuntimeError(f"do-mpc did not accept setting {key!r}")

    lterm = ca.bilin(ca.DM(Qm), x, x) + ca.bilin(ca.DM(Rm), u, u)
    mterm = ca.bilin(ca.DM(Pm), x, x)
    mpc.set_objective(mterm=mterm, lterm=lterm)
    mpc.set_rterm(u=0.0)  # plain u'Ru lives in lterm; no increment penalty

    mpc.bounds["lower", "_u", "u"] = -ub_u
    mpc.bounds["upper", "_u", "u"] = ub_u

    # Stage k constrains the successor x_{k+1} (see docstring).
    mpc.set_nl_cons("x_upper", x_next - xb_tvp, ub=0.0)
    mpc.set_nl_cons("x_lower", -x_next - xb_tvp, ub=0.0)
    if ht.size:  # an empty polytope (p = 0, "no terminal set") adds no constraint
        mpc.set_nl_cons("terminal", w_term * (ca.mtimes(ca.DM(Ht), x_next) - ca.DM(ht)), ub=0.0)

    tvp_template = mpc.get_tvp_template()
    for k in range(N + 1):  # the template has N+1 entries; entry N is never used by an MPC
        tvp_template["_tvp", k, "xb"] = xb[min(k, N - 1)]
        tvp_template["_tvp", k, "w_term"] = 1.0 if k == N - 1 else 0.0

    def tvp_fun(t_now: float) -> object:  # time-invariant: ignores do-mpc's clock
        return tvp_template

    mpc.set_tvp_fun(tvp_fun)
    with warnings.catch_warnings():
        # casadi >= 3.8 emits a one-off FutureWarning for do-mpc's np.any() on a DM (in
        # MPC._check_validity); harmless, and silenced locally instead of via a global casadi
        # numpy-mode switch that would affect the rest of the process.
        warnings.filterwarnings(
            "ignore", message=r"\s*casadi: a numpy function", category=FutureWarning
        )
        mpc.setup()

    mpc.x0 = np.zeros((n, 1))
    mpc.u0 = np.zeros((m, 1))
    mpc.set_initial_guess()
    return mpc


# ------------------------------------------------------------------------------------------------
# Self-check (cart numbers)
# ------------------------------------------------------------------------------------------------


def _zoh(
    A_c: NDArray[np.float64], B_c: NDArray[np.float64], T: float
) -> tuple[NDArray[np.float64], NDArray[np.float64]]:
    """Zero-order-hold discretisation via the matrix exponential of the augmented matrix."""
    from scipy.linalg import expm

    n, m = B_c.shape
    M = np.zeros((n + m, n + m))
    M[:n, :n] = A_c
    M[:n, n:] = B_c
    E = expm(M * T)
    return E[:n, :n], E[:n, n:]


def _casadi_reference(
    A: NDArray[np.float64],
    B: NDArray[np.float64],
    Q: NDArray[np.float64],
    R: NDArray[np.float64],
    P: NDArray[np.float64],
    N: int,
    u_bound: float,
    xb: NDArray[np.float64],
    H: NDArray[np.float64],
    h: NDArray[np.float64],
    x0: NDArray[np.float64],
) -> NDArray[np.float64]:
    """Plain CasADi Opti transcription of the same OCP (independent cross-check)."""
    n, m = B.shape
    opti = ca.Opti()
    X = opti.variable(n, N + 1)
    U = opti.variable(m, N)
    opti.subject_to(X[:, 0] == x0)
    cost = 0
    for k in range(N):
        opti.subject_to(X[:, k + 1] == ca.mtimes(A, X[:, k]) + ca.mtimes(B, U[:, k]))
        opti.subject_to(opti.bounded(-u_bound, U[:, k], u_bound))
        opti.subject_to(opti.bounded(-xb[k], X[:, k + 1], xb[k]))
        cost += ca.bilin(Q, X[:, k], X[:, k]) + ca.bilin(R, U[:, k], U[:, k])
    cost += ca.bilin(P, X[:, N], X[:, N])
    opti.subject_to(ca.mtimes(H, X[:, N]) <= h)
    opti.minimize(cost)
    opti.solver("ipopt", dict(IPOPT_QUIET_OPTS))
    sol = opti.solve()
    return np.atleast_2d(sol.value(U)).reshape(m, N)


def _self_check() -> None:
    import time

    from scipy.linalg import solve_discrete_are

    T = 0.2
    A_c = np.array([[0.0, 1.0], [-0.33, -1.1]])
    B_c = np.array([[0.0], [1.0]])
    A_d, B_d = _zoh(A_c, B_c, T)
    Q = np.eye(2)
    R = np.array([[1.0]])
    P = solve_discrete_are(A_d, B_d, Q, R)
    K = np.linalg.solve(R + B_d.T @ P @ B_d, B_d.T @ P @ A_d)
    N = 3
    u_bound = 1.0
    xb = np.array([[3.0 - 0.004 * k] * 2 for k in range(1, N + 1)])
    H = np.vstack([np.eye(2), -np.eye(2)])
    h = np.full(4, 2.9)
    x0 = np.array([[-2.2], [1.7]])

    t_build = time.perf_counter()
    mpc = build_do_mpc(A_d, B_d, Q, R, P, N, u_bound, xb, H, h, T)
    t_build = time.perf_counter() - t_build

    u_lqr = float(-(K @ x0)[0, 0])
    u_first = float(mpc.make_step(x0)[0, 0])  # cold start (zero initial guess)
    u_ref = _casadi_reference(A_d, B_d, Q, R, P, N, u_bound, xb, H, h, x0)

    print(f"do-mpc {do_mpc.__version__}, casadi {ca.__version__}")
    print(f"K (LQR gain)          = {np.array2string(K.ravel(), precision=4)}")
    print(f"setup time            = {t_build * 1e3:.1f} ms")
    print(f"u0 do-mpc (cold)      = {u_first:.6f}")
    print(f"u0 plain CasADi/Opti  = {u_ref[0, 0]:.6f}")
    print(f"u0 LQR  -K x0         = {u_lqr:.6f}")
    assert mpc.solver_stats["success"], "do-mpc/IPOPT did not converge"
    assert abs(u_first - u_ref[0, 0]) < 1e-6, "do-mpc and the CasADi transcription disagree"
    assert abs(u_first - u_lqr) < 1e-4, "constraints inactive here: first move should be LQR"

    # Timing: same x0 every call, after a warm-up; do-mpc warm-starts from its last solution.
    n_warmup, n_calls = 20, 200
    for _ in range(n_warmup):
        mpc.make_step(x0)
    wall = np.empty(n_calls)
    iters = np.empty(n_calls)
    u_last = np.nan
    for i in range(n_calls):
        t0 = time.perf_counter()
        u_last = float(mpc.make_step(x0)[0, 0])
        wall[i] = time.perf_counter() - t0
        iters[i] = mpc.solver_stats["iter_count"]
    assert abs(u_last - u_first) < 1e-6
    # For reference: the bare NLP solve (make_step minus do-mpc's parameter packing / logging).
    # make_step above left opt_p_num at x0, so solve() re-solves the same problem.
    wall_solve = np.empty(n_calls)
    for i in range(n_calls):
        t0 = time.perf_counter()
        mpc.solve()
        wall_solve[i] = time.perf_counter() - t0
    print(f"u0 do-mpc (warm)      = {u_last:.6f}")
    print(
        f"make_step over {n_calls} calls: median {np.median(wall) * 1e3:.3f} ms, "
        f"p99 {np.percentile(wall, 99) * 1e3:.3f} ms, "
        f"median IPOPT iterations {np.median(iters):.0f}"
    )
    print(
        f"solve() only          : median {np.median(wall_solve) * 1e3:.3f} ms, "
        f"p99 {np.percentile(wall_solve, 99) * 1e3:.3f} ms"
    )


if __name__ == "__main__":
    _self_check()
