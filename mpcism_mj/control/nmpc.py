"""Nonlinear MPC on the nominal (Pinocchio) dynamics: multiple shooting, CasADi ``nlpsol``.

The baseline on the arm (issue 17, docs/nmpc.md): no inverse-dynamics
linearisation and no ISM in the optimiser; it sees the rigid-body dynamics of the nominal
model (``mpcism_mj.nominal.symbolic``: armature and joint damping included) and commands the
motor torques u (m,) [N m] directly:

    min   sum_{k<N} (x_k - r_k)' Q (x_k - r_k) + (a_k - v_k)' R (a_k - v_k)
            + (x_N - r_N)' P (x_N - r_N)
    s.t.  x_0 = x(t),   x_{k+1} = F(x_k, u_k),
          u_lo <= u_k <= u_hi (k = 0..N-1),   x_lo <= x_k <= x_hi (k = 1..N)

F: ``substeps`` classical Runge-Kutta steps of the nominal x' = f(x, u) over the MPC period T
with u held (zero-order hold, as the plant receives it). a_k = f_qd(x_k, u_k) is the nominal
joint acceleration at the start of period k, so the input cost is the linear MPC's on the
same Q, R: on the acceleration the torque causes, against v_k, the double integrators'
reference input of the window; P is the DARE solution of those integrators (the linear
MPC's terminal weight). The state box is the true one, untightened: this MPC is nominal (a
robust one would need eta's bound through the nonlinear map).

Layout: decision variables stagewise, w = (x_0, u_0, x_1, u_1, ..., x_N), constraints
g = (x_0 - x(t), x_1 - F(x_0, u_0), ..., x_N - F(x_{N-1}, u_{N-1})), all equalities: the
form fatrop's structure detection needs (gap-closing constraints x_{k+1} - F(x_k, u_k));
IPOPT solves the same problem. Built once with parameters p = (x(t), r_0..r_N,
v_0..v_{N-1}); each solve starts from the previous solution and its multipliers shifted by
one period (``warm_start_init_point``, a small initial barrier parameter, little push off
the bounds), or, the first time and after a failure, from the reference (cold: x_k = r_k,
u_k the nominal inverse dynamics of the reference, clipped to the box) with the solver's
default start. The two starts need different solver options, so two solvers of the one
problem are built.
"""

from __future__ import annotations

import contextlib
import time
from dataclasses import dataclass

import casadi as ca
import numpy as np

from mpcism_mj.control.base import MPCSupervisor
from mpcism_mj.control.mpc import MPCSolution, dlqr
from mpcism_mj.errors import SolverError
from mpcism_mj.nominal.inverse_dynamics import InverseDynamics
from mpcism_mj.nominal.linear import zoh
from mpcism_mj.nominal.symbolic import SymbolicDynamics, rk4

DYNAMICS_TOL = 1e-6  # largest |g| (the shooting gaps) a solution may keep [rad, rad/s]


@dataclass(frozen=True)
class NMPCDesign:
    """What the nonlinear FHOCP is built with. Shapes: n = 2 nq states, m motors, N steps."""

    period: float  # T [s]
    horizon: int  # N
    Q: np.ndarray  # (n, n)
    R: np.ndarray  # (nq, nq) on the joint accelerations [rad/s^2]
    P: np.ndarray  # (n, n) terminal weight: DARE of the double integrators at T
    K: np.ndarray  # (nq, n) their LQR gain, v = v_ref - K (x - x_ref): the safe law
    x_bounds: np.ndarray  # (n, 2) the true state box, untightened
    u_bounds: np.ndarray  # (m, 2) the NMPC's torque box [N m] (the true one less the ISM's)
    solver: str = "fatrop"  # 'fatrop' or 'ipopt'
    substeps: int = 1  # RK4 steps per period
    max_iter: int = 100
    tol: float = 1e-8
    warm_start: bool = True
    terminal: str = "none"  # no terminal set (tracking), as the arm's linear MPC

    @property
    def box(self) -> bool:
        return False

    def x_box(self, k: int) -> tuple[np.ndarray, np.ndarray]:
        """The state box at step k: the true one at every k (no tightening), each (n,)."""
        return self.x_bounds[:, 0].copy(), self.x_bounds[:, 1].copy()

    def clip_input(self, u: np.ndarray) -> np.ndarray:
        """u (m,) clipped to the NMPC's torque box."""
        return np.clip(u, self.u_bounds[:, 0], self.u_bounds[:, 1])


def design_nmpc(
    period: float,
    horizon: int,
    Q: np.ndarray,
    R: np.ndarray,
    x_bounds: np.ndarray,
    u_bounds: np.ndarray,
    **options,
) -> NMPCDesign:
    """The design: P and K from the double integrators qddot = v at T with Q (n, n) and
    R (nq, nq); ``options``: ``NMPCDesign``'s solver settings."""
    nq = Q.shape[0] // 2
    A = np.zeros((2 * nq, 2 * nq))
    A[:nq, nq:] = np.eye(nq)
    B = np.vstack([np.zeros((nq, nq)), np.eye(nq)])
    P, K = dlqr(*zoh(A, B, period), Q, R)
    return NMPCDesign(
        period=period,
        horizon=horizon,
        Q=np.asarray(Q, dtype=float),
        R=np.asarray(R, dtype=float),
        P=P,
        K=K,
        x_bounds=np.asarray(x_bounds, dtype=float),
        u_bounds=np.asarray(u_bounds, dtype=float),
        **options,
    )


def _solver_options(design: NMPCDesign, n_gaps: int, warm: bool) -> dict:
    """nlpsol options; ``warm``: for starts from the shifted previous solution."""
    common = {"expand": True, "print_time": False, "error_on_fail": False}
    if design.solver == "ipopt":
        options = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "ipopt.tol": design.tol,
            "ipopt.max_iter": design.max_iter,
        }
        if warm:
            # Warm start from the shifted primal-dual point: a small barrier parameter and
            # little push off the bounds, or IPOPT moves the guess back into the interior.
            options.update(
                {
                    "ipopt.warm_start_init_point": "yes",
                    "ipopt.mu_init": 1e-5,
                    "ipopt.warm_start_bound_push": 1e-9,
                    "ipopt.warm_start_mult_bound_push": 1e-9,
                }
            )
        return {**common, **options}
    options = {
        "structure_detection": "auto",
        "equality": [True] * n_gaps,
        "debug": False,
        "fatrop.print_level": 0,
        "fatrop.tol": design.tol,
        "fatrop.max_iter": design.max_iter,
    }
    if warm:  # the same as IPOPT's
        options.update(
            {
                "fatrop.warm_start_init_point": True,
                "fatrop.mu_init": 1e-5,
                "fatrop.warm_start_mult_bound_push": 1e-9,
                "fatrop.bound_push": 1e-9,
            }
        )
    return {**common, **options}


class NonlinearMPC:
    """The nonlinear FHOCP of the module docstring, built once with CasADi ``nlpsol``.

    ``dynamics``: the nominal model's ``SymbolicDynamics``; ``inverse``: its numeric inverse
    dynamics (the cold guess's torques, the safe law). ``step_function`` F(x, u) is the
    prediction's map over one period. The interface of ``LinearMPC`` that the supervisor
    and the schemes use: ``design``, ``tracking``, ``set_reference``, ``x_ref``, ``u_ref``
    (here the reference accelerations v_k [rad/s^2]), ``solve``. After a solve:
    ``last_iterations`` (the solver's iteration count) and ``last_gap`` (the largest
    shooting gap |x_{k+1} - F(x_k, u_k)| and |x_0 - x(t)| of the solution).
    """

    tracking = True

    def __init__(
        self, design: NMPCDesign, dynamics: SymbolicDynamics, inverse: InverseDynamics
    ) -> None:
        self.design = d = design
        self.solver_name = d.solver
        self.dynamics, self.inverse = dynamics, inverse
        nq, m, N = dynamics.nq, dynamics.nu, d.horizon
        n = 2 * nq
        self.n, self.m, self.nq = n, m, nq
        x, u = ca.SX.sym("x", n), ca.SX.sym("u", m)
        self.step_function = ca.Function(
            "F", [x, u], [rk4(dynamics.dynamics_function, x, u, d.period, d.substeps)]
        )
        self.acceleration_function = ca.Function("a", [x, u], [dynamics.acceleration(x, u)])
        X = [ca.SX.sym(f"x{k}", n) for k in range(N + 1)]
        U = [ca.SX.sym(f"u{k}", m) for k in range(N)]
        x_now = ca.SX.sym("x_now", n)
        r = ca.SX.sym("r", n, N + 1)
        v = ca.SX.sym("v", nq, N)
        Q, R, P = ca.DM(d.Q), ca.DM(d.R), ca.DM(d.P)
        w, g, cost = [], [X[0] - x_now], 0
        for k in range(N):
            w += [X[k], U[k]]
            accel = self.acceleration_function(X[k], U[k])
            cost += ca.bilin(Q, X[k] - r[:, k]) + ca.bilin(R, accel - v[:, k])
            g.append(X[k + 1] - self.step_function(X[k], U[k]))
        w.append(X[N])
        cost += ca.bilin(P, X[N] - r[:, N])
        problem = {
            "x": ca.vertcat(*w),
            "p": ca.vertcat(x_now, ca.vec(r), ca.vec(v)),
            "f": cost,
            "g": ca.vertcat(*g),
        }
        self._n_w, self._n_g = problem["x"].numel(), problem["g"].numel()
        # Two solvers of the one problem: the warm one's small barrier start suits a start
        # near the optimum only (from the reference it fails or takes longer: docs/nmpc.md).
        self._cold = ca.nlpsol("nmpc", d.solver, problem, _solver_options(d, self._n_g, False))
        self._warm = None
        if d.warm_start:
            options = _solver_options(d, self._n_g, True)
            self._warm = ca.nlpsol("nmpc_warm", d.solver, problem, options)
        inf = np.full(n, np.inf)
        lower = [-inf, d.u_bounds[:, 0]] + [d.x_bounds[:, 0], d.u_bounds[:, 0]] * (N - 1)
        upper = [inf, d.u_bounds[:, 1]] + [d.x_bounds[:, 1], d.u_bounds[:, 1]] * (N - 1)
        self._lbx = np.concatenate([*lower, d.x_bounds[:, 0]])
        self._ubx = np.concatenate([*upper, d.x_bounds[:, 1]])
        self._zeros_g = np.zeros(self._n_g)
        self.x_ref = np.zeros((N + 1) * n)
        self.u_ref = np.zeros(N * nq)
        self._p = np.zeros(n + (N + 1) * n + N * nq)
        self.last_iterations = 0
        self.last_gap = 0.0
        self.iterations: list[int] = []  # every solve's, successful or not
        self.reset_warm_start()
        # The first call allocates a solver's memory: at build time, not in the loop.
        with contextlib.suppress(SolverError):
            self.solve(np.zeros(n))
            self.solve(np.zeros(n))  # the warm solver
        self.reset_warm_start()
        self.iterations.clear()

    def reset_warm_start(self) -> None:
        """Forget the previous solution: the next solve starts cold (from the reference)."""
        self._guess: np.ndarray | None = None
        self._lam_x: np.ndarray | None = None
        self._lam_g: np.ndarray | None = None

    def set_reference(self, x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        """The window for the next solve: x_ref (N + 1, n) at k = 0..N, u_ref (N, nq) the
        reference accelerations v_k [rad/s^2]."""
        self.x_ref[:] = x_ref.ravel()
        self.u_ref[:] = u_ref.ravel()

    def cold_guess(self, x0: np.ndarray) -> np.ndarray:
        """w (x_0 = x0, then x_k = r_k; u_k = the nominal inverse dynamics of the reference,
        clipped to the torque box): the start without a previous solution."""
        d, n, N = self.design, self.n, self.design.horizon
        r = self.x_ref.reshape(N + 1, n)
        v = self.u_ref.reshape(N, self.nq)
        blocks = []
        for k in range(N):
            tau = d.clip_input(self.inverse.command(r[k], v[k]).copy())
            blocks += [x0 if k == 0 else r[k], tau]
        blocks.append(r[N])
        return np.concatenate(blocks).astype(float)

    def shifted_guess(self, x0: np.ndarray) -> np.ndarray | None:
        """The previous solution shifted by one period (x_0 = x0, the last stage repeated),
        None without one."""
        if self._guess is None:
            return None
        n, m, N = self.n, self.m, self.design.horizon
        stages = self._guess[:-n].reshape(N, n + m)
        x_N = self._guess[-n:]
        shifted = np.vstack([stages[1:], np.concatenate([x_N, stages[-1, n:]])])
        w = np.concatenate([shifted.ravel(), x_N])
        w[:n] = x0
        return w

    def _shifted_multipliers(self) -> tuple[np.ndarray, np.ndarray]:
        n, m, N = self.n, self.m, self.design.horizon
        stages = self._lam_x[:-n].reshape(N, n + m)
        lam_x = np.concatenate(
            [
                np.vstack([stages[1:], np.concatenate([self._lam_x[-n:], stages[-1, n:]])]).ravel(),
                self._lam_x[-n:],
            ]
        )
        # g's multipliers: x_0's becomes the old x_1's (the costate of stage 1), and so on
        lam_g = np.concatenate([self._lam_g[n:], self._lam_g[-n:]])
        return lam_x, lam_g

    def solve(
        self, x0: np.ndarray, first_period: float | None = None, guess: np.ndarray | None = None
    ) -> MPCSolution:
        """Solve the FHOCP from x0 (n,); the plan u_0..u_{N-1} (N, m) [N m]. ``guess``: a
        start w of your own (else the shifted previous solution, or the cold guess).
        Raises SolverError when the solver fails, stops at its iteration cap, or leaves a
        shooting gap above ``DYNAMICS_TOL``."""
        d, n, m, N = self.design, self.n, self.m, self.design.horizon
        if first_period is not None and abs(first_period - d.period) > 1e-12:
            raise ValueError("the nonlinear MPC is periodic: first_period must be its period")
        warm = guess is None and d.warm_start and self._guess is not None
        if guess is None:
            guess = self.shifted_guess(x0) if warm else self.cold_guess(x0)
        p = self._p
        p[:n] = x0
        p[n : n + (N + 1) * n] = self.x_ref
        p[n + (N + 1) * n :] = self.u_ref
        args = {
            "x0": guess,
            "p": p,
            "lbx": self._lbx,
            "ubx": self._ubx,
            "lbg": self._zeros_g,
            "ubg": self._zeros_g,
        }
        if warm:
            args["lam_x0"], args["lam_g0"] = self._shifted_multipliers()
        solver = self._warm if warm else self._cold
        start = time.perf_counter()
        try:
            res = solver(**args)
        except RuntimeError as exc:  # fatrop raises on some numerical failures
            self.reset_warm_start()
            raise SolverError(f"{d.solver}: {str(exc).splitlines()[-1]}") from None
        solve_us = (time.perf_counter() - start) * 1e6
        stats = solver.stats()
        self.last_iterations = int(stats.get("iter_count", -1))
        self.iterations.append(self.last_iterations)
        w = np.asarray(res["x"]).ravel()
        gap = np.abs(np.asarray(res["g"]).ravel())
        self.last_gap = float(gap.max(initial=0.0))
        if not stats.get("success", False) or not np.all(np.isfinite(w)):
            self.reset_warm_start()
            status = stats.get("return_status", "failed")
            raise SolverError(f"{d.solver}: {status} after {self.last_iterations} iteration(s)")
        if self.last_gap > DYNAMICS_TOL:
            self.reset_warm_start()
            raise SolverError(f"{d.solver}: shooting gap {self.last_gap:.2e} after the solve")
        self._guess = w
        self._lam_x = np.asarray(res["lam_x"]).ravel()
        self._lam_g = np.asarray(res["lam_g"]).ravel()
        stages = w[:-n].reshape(N, n + m)
        predicted = np.vstack([stages[:, :n], w[-n:]])
        # Interior-point solvers meet a bound to a relative 1e-8 (IPOPT's bound_relax_factor):
        # the plan is clipped to the box, so that the ISM's share keeps the true limits.
        return MPCSolution(
            plan=d.clip_input(stages[:, n:]),
            cost=float(res["f"]),
            solve_us=solve_us,
            predicted=predicted,
        )


class NMPCSupervisor(MPCSupervisor):
    """``MPCSupervisor`` for the nonlinear MPC: the shifted plan, then the safe law

        u = clip(M_hat(q) v + n_hat(q, qdot)),   v = v_0 - K (x - r_0)

    the linear stack's auxiliary law on the double integrators (K their LQR gain at T) mapped
    through the nominal inverse dynamics and clipped to the NMPC's torque box."""

    def safe_input(self, x: np.ndarray) -> np.ndarray:
        mpc = self.mpc
        d, n, nq = mpc.design, mpc.n, mpc.nq
        v = mpc.u_ref[:nq] - d.K @ (x - mpc.x_ref[:n])
        return d.clip_input(mpc.inverse.command(x, v).copy())


__all__ = ["NMPCDesign", "NMPCSupervisor", "NonlinearMPC", "design_nmpc"]
