"""The MPC's solver: the FHOCP (28) of an ``MPCDesign`` as a CasADi QP, built once.

Solve (every MPC instant, ``LinearMPC.solve``): the condensed QP over U = (u_0..u_{N-1})
with a CasADi ``conic`` built once. The first prediction step may span a shorter interval
(asynchronous MPC, Sec. 6.2): its map is an input of the same build. A tracking MPC
(``reference=True``) takes the reference window x_ref (N + 1, n), u_ref (N, m) as further
inputs of the same build (do-mpc's time-varying parameters): no rebuild per step. A
solver's failure is raised as ``SolverError``; what it prints from C is held back.
"""

from __future__ import annotations

import contextlib
import ctypes
import math
import os
import sys
import time
from collections.abc import Iterator
from dataclasses import dataclass

import casadi as ca
import numpy as np
import scipy.linalg

from mpcism_mj._memo import digest, shared
from mpcism_mj.control.mpc_design import MPCDesign
from mpcism_mj.errors import ConfigError, SolverError
from mpcism_mj.nominal.linear import zoh


@dataclass(frozen=True)
class MPCSolution:
    """A solved FHOCP: the plan u_0..u_{N-1} (N, m), its cost and the solve time [us]."""

    plan: np.ndarray
    cost: float
    solve_us: float
    predicted: np.ndarray  # (N + 1, n) nominal prediction x_0..x_N


# Backends that print from C at every solve whatever their options say: OSQP's polish step
# writes "Polishing not needed - no active set detected at optimal point" with verbose off.
_PRINTS_AT_SOLVE = ("osqp",)


def _solver_options(name: str) -> dict:
    quiet = {
        "qrqp": {"print_iter": False, "print_header": False, "print_info": False},
        "osqp": {"osqp": {"verbose": False, "eps_abs": 1e-9, "eps_rel": 1e-9, "polish": True}},
        "qpoases": {"printLevel": "none", "sparse": False},
        "daqp": {},
        "proxqp": {"proxqp": {"eps_abs": 1e-9}},
        "highs": {"highs": {"output_flag": False}},
    }[name]
    return {"error_on_fail": False, **quiet}


class LinearMPC:
    """The FHOCP (28) as a condensed QP in U, CasADi ``conic`` built once.

    min_U  sum_{k<N} (x_k - r_k)' Q (x_k - r_k) + (u_k - v_k)' R (u_k - v_k)
             + (x_N - r_N)' P (x_N - r_N)
    s.t.   x_{k+1} = A_k x_k + B_k u_k,  u_lo <= u_k <= u_hi,  x_k in X_k (k = 1..N),
           H_f x_N <= h_f,
    with the reference window r_0..r_N, v_0..v_{N-1} (0 without ``reference``: regulation).
    (A_0, B_0) is the map over the first interval: T for a periodic MPC, the time to the
    next sampling instant for the asynchronous one (Sec. 6.2). One CasADi Function of
    (x0, A_0, B_0, warm start[, x_ref, u_ref]) does the condensing symbolically and calls the
    QP, so every first-interval length and every reference share one build; it is evaluated
    through preallocated NumPy buffers (``Function.buffer``), which skips CasADi's per-call
    argument conversion (most of the cost of a call for a QP this small). With
    ``design.terminal == 'ellipsoid'`` the terminal constraint is the ellipsoid (19)
    x_N' Pi x_N <= rho_f instead of the polytope, which makes the problem an NLP, solved by
    IPOPT behind the same interface (regulation only).
    """

    def __init__(self, design: MPCDesign, solver: str = "daqp", reference: bool = False) -> None:
        self.design = d = design
        self.solver_name = "ipopt" if d.terminal == "ellipsoid" else solver
        self.tracking = reference
        n, m, N = d.A_d.shape[0], d.B_d.shape[1], d.horizon
        self.n, self.m = n, m
        if d.terminal == "ellipsoid" and reference:
            raise ConfigError("mpc.terminal: the ellipsoid (19) is for regulation only")
        # The symbolic build is the same for every run of one design: made once per process
        # and shared (a CasADi Function is not changed by its calls; each run has its own
        # buffers and solver memory below), ``mpcism_mj._memo``.
        self._function, self.fixed_function = shared(
            type(self).__qualname__, digest(d, solver, reference), lambda: self._symbolic(solver)
        )
        # Buffers: inputs and outputs are dense, column-major, owned here for the run.
        self._x0, self._warm = np.zeros(n), np.zeros(N * m)
        self._A0, self._B0 = np.zeros(n * n), np.zeros(n * m)
        self.x_ref, self.u_ref = np.zeros((N + 1) * n), np.zeros(N * m)
        self._U, self._states = np.zeros(N * m), np.zeros(N * n)
        self._excess, self._cost = np.zeros(1), np.zeros(1)
        self._quiet = _quiet_c_stdout if self.solver_name in _PRINTS_AT_SOLVE else None
        results = (self._U, self._excess, self._states, self._cost)
        tail_args = [self.x_ref, self.u_ref] if reference else []
        args = [self._x0, self._A0, self._B0, self._warm, *tail_args]
        self._buffer, self._evaluate = buffered_function(self._function, args, results)
        self._fixed = None
        if self.fixed_function is not None:  # (x0, warm[, x_ref, u_ref]) -> outputs
            fixed_args = [self._x0, self._warm, *tail_args]
            self._fixed = buffered_function(self.fixed_function, fixed_args, results)
        self._maps: dict[int, tuple[np.ndarray, np.ndarray]] = {}
        self._period_key = round(d.period * 1e12)
        # The intersample margin asks x_0 itself to lie in X' (recursive after the first
        # solve: docs/guarantees.md); a start outside it is infeasible for this design.
        self._x0_box = d.x_box(0) if d.x_margin.size else None
        if self._x0_box is not None:  # the same box in floats (up to 1e-9), for ``solve``
            lo, hi = self._x0_box
            self._x0_limits = ((lo - 1e-9).tolist(), (hi + 1e-9).tolist())
        # The first call allocates the solver's work memory (milliseconds): do it here, at
        # build time, so that no solve in the loop pays for it.
        self._set_first_step(d.period)
        with _quiet_c_stdout():
            self._evaluate()
            if self._fixed is not None:
                self._fixed[1]()
        self._warm[:] = 0.0

    def _symbolic(self, solver: str) -> tuple[ca.Function, ca.Function | None]:
        """The FHOCP step ``fhocp_step`` (x0, A0, B0, warm[, x_ref, u_ref]) and, for a QP, the
        same with the first map fixed at T, ``fhocp_step_T`` (x0, warm[, x_ref, u_ref])."""
        d, n, m, N = self.design, self.n, self.m, self.design.horizon
        x0, warm = ca.MX.sym("x0", n), ca.MX.sym("warm", N * m)
        A0, B0 = ca.MX.sym("A0", n, n), ca.MX.sym("B0", n, m)
        x_ref, u_ref = ca.MX.sym("x_ref", (N + 1) * n), ca.MX.sym("u_ref", N * m)
        terms = self._terms(A0, B0, x0)
        if d.terminal == "ellipsoid":
            U, excess, objective = self._nlp(terms, x0, A0, B0, warm)
            outputs = self._outputs(terms, U, excess, objective, x0, x_ref, u_ref)
        else:
            outputs = self._qp_outputs(terms, warm, solver, x0, x_ref, u_ref)
        tail = [x_ref, u_ref] if self.tracking else []
        function = ca.Function("fhocp_step", [x0, A0, B0, warm, *tail], outputs)
        if d.terminal == "ellipsoid":
            return function, None
        # The periodic MPC's first step is always T: the condensing (Gamma, Phi, the Hessian,
        # a few hundred kilo-flops for the arm of seven joints) depends on it only, so a
        # second function takes it as constants, evaluated once by CasADi from the same
        # expressions (bit for bit what the general function computes per call).
        fixed_terms = self._terms(A0, B0, x0, constant=(d.A_d, d.B_d))
        outputs = self._qp_outputs(fixed_terms, warm, solver, x0, x_ref, u_ref)
        return function, ca.Function("fhocp_step_T", [x0, warm, *tail], outputs)

    def _outputs(self, terms: tuple, U, excess, objective, x0, x_ref, u_ref) -> list:
        """[U, excess, x_1..x_N, cost (28)]: the solvers minimise U'(Gamma' Qb Gamma + Rb) U
        + 2 l' U; the FHOCP's cost adds the terms without U."""
        d, n, N = self.design, self.n, self.design.horizon
        Gamma, free, q_bar = terms[0], terms[1], terms[4]
        if self.tracking:
            e0, e_free = x0 - x_ref[:n], free - x_ref[n:]
            cost = objective + ca.bilin(ca.DM(d.Q), e0) + ca.bilin(q_bar, e_free)
            cost += ca.bilin(ca.DM(np.kron(np.eye(N), d.R)), u_ref)
        else:
            cost = objective + ca.bilin(ca.DM(d.Q), x0) + ca.bilin(q_bar, free)
        return [U, excess, free + ca.mtimes(Gamma, U), cost]

    def _qp_outputs(self, terms: tuple, warm, solver: str, x0, x_ref, u_ref) -> list:
        if self.tracking:
            terms = self._track(terms, x_ref, u_ref)
        U, excess, objective = self._qp(terms, warm, solver)
        return self._outputs(terms, U, excess, objective, x0, x_ref, u_ref)

    def _terms(self, A0, B0, x0, constant: tuple | None = None) -> tuple:
        """Symbolic condensed FHOCP with first step (A0, B0): X = free + Gamma U over x_1..x_N,
        free = Phi x0; the solvers minimise U' W U + 2 l' U. Returns (Gamma, free, W, l, Q_bar,
        Gamma' Q_bar). ``constant`` = (A0, B0) numeric: the parts that depend on the first
        step only (Gamma, Phi, W, Gamma' Q_bar) come as constants, evaluated by CasADi from
        the same expressions on the symbols A0, B0 (the same arithmetic, once)."""
        d = self.design
        n, m, N = self.n, self.m, d.horizon
        Ad, Bd = ca.DM(d.A_d), ca.DM(d.B_d)
        x_map, u_map = A0, ca.horzcat(B0, ca.DM.zeros(n, (N - 1) * m))
        phi_rows, gamma_rows = [x_map], [u_map]
        for k in range(1, N):
            x_map = ca.mtimes(Ad, x_map)
            u_map = ca.mtimes(Ad, u_map)
            u_map[:, k * m : (k + 1) * m] += Bd
            phi_rows.append(x_map)
            gamma_rows.append(u_map)
        Gamma, Phi = ca.vertcat(*gamma_rows), ca.vertcat(*phi_rows)
        q_bar = ca.DM(scipy.linalg.block_diag(*([d.Q] * (N - 1) + [d.P])))
        # Gamma' Qb once: mtimes of a list multiplies from the left, so this is the product
        # both the Hessian and the linear term start with.
        shaped = ca.mtimes(Gamma.T, q_bar)
        weight = ca.mtimes(shaped, Gamma) + ca.DM(np.kron(np.eye(N), d.R))
        if constant is not None:
            parts = ca.Function("fhocp_first_step", [A0, B0], [Gamma, Phi, weight, shaped])
            Gamma, Phi, weight, shaped = (ca.MX(v) for v in parts(*constant))
        free = ca.mtimes(Phi, x0)
        return Gamma, free, weight, ca.mtimes(shaped, free), q_bar, shaped

    def _track(self, terms: tuple, x_ref: ca.MX, u_ref: ca.MX) -> tuple:
        """The linear term of the tracking cost: Gamma' Qb (free - r_1..N) - Rb v."""
        Gamma, free, weight, _, q_bar, shaped = terms
        d, n, N = self.design, self.n, self.design.horizon
        r_bar = ca.DM(np.kron(np.eye(N), d.R))
        linear = ca.mtimes(shaped, free - x_ref[n:]) - ca.mtimes(r_bar, u_ref)
        return Gamma, free, weight, linear, q_bar, shaped

    def _x_limits(self) -> tuple[ca.DM, ca.DM]:
        """The tightened boxes X_1..X_N (15), stacked: (lower (N n,), upper (N n,))."""
        d = self.design
        boxes = [d.x_box(k) for k in range(1, d.horizon + 1)]
        return ca.DM(np.concatenate([b[0] for b in boxes])), ca.DM(
            np.concatenate([b[1] for b in boxes])
        )

    def _u_limits(self) -> tuple[ca.DM, ca.DM]:
        d = self.design
        return ca.DM(np.tile(d.u_bounds[:, 0], d.horizon)), ca.DM(
            np.tile(d.u_bounds[:, 1], d.horizon)
        )

    def _qp(self, terms: tuple, warm: ca.MX, solver: str):
        """The polytope (or no) terminal set: a QP with CasADi ``conic``."""
        d = self.design
        n, N, m = self.n, d.horizon, self.m
        Gamma, free, weight, linear = terms[:4]
        Hf = ca.DM(d.terminal_H)
        A = ca.vertcat(Gamma, ca.mtimes(Hf, Gamma[-n:, :]))
        x_lo, x_hi = self._x_limits()
        upper = ca.vertcat(x_hi - free, ca.DM(d.terminal_h) - ca.mtimes(Hf, free[-n:]))
        lower = ca.vertcat(x_lo - free, ca.DM.ones(d.terminal_h.size) * -ca.inf)
        try:
            with _quiet_c_stdout():
                sparsity = {
                    "h": ca.Sparsity.dense(N * m, N * m),
                    "a": ca.Sparsity.dense(A.shape[0], N * m),
                }
                qp = ca.conic("fhocp", solver, sparsity, _solver_options(solver))
        except RuntimeError as exc:
            raise ConfigError(f"mpc.solver: CasADi cannot load '{solver}': {exc}") from None
        u_lo, u_hi = self._u_limits()
        res = qp(
            h=2.0 * weight, g=2.0 * linear, a=A, lba=lower, uba=upper, lbx=u_lo, ubx=u_hi, x0=warm
        )
        U = res["x"]
        excess = ca.mmax(ca.vertcat(ca.mtimes(A, U) - upper, lower - ca.mtimes(A, U)))
        return U, excess, res["cost"]

    def _nlp(self, terms: tuple, x0: ca.MX, A0: ca.MX, B0: ca.MX, warm: ca.MX):
        """The ellipsoid x_N' Pi x_N <= rho_f (19): quadratic, so an NLP with IPOPT."""
        d = self.design
        n, N, m = self.n, d.horizon, self.m
        # nlpsol needs the problem on its own symbols, with p = (x0, A0, B0) packed.
        U_s, x0_s = ca.MX.sym("U", N * m), ca.MX.sym("x0", n)
        A0_s, B0_s = ca.MX.sym("A0", n, n), ca.MX.sym("B0", n, m)
        Gamma_s, free_s, weight_s, linear_s = self._terms(A0_s, B0_s, x0_s)[:4]
        X_s = free_s + ca.mtimes(Gamma_s, U_s)
        problem = {
            "x": U_s,
            "p": ca.vertcat(x0_s, ca.vec(A0_s), ca.vec(B0_s)),
            "f": ca.bilin(weight_s, U_s) + 2.0 * ca.dot(linear_s, U_s),
            "g": ca.vertcat(X_s, ca.bilin(ca.DM(d.P), X_s[-n:])),
        }
        options = {
            "ipopt.print_level": 0,
            "ipopt.sb": "yes",
            "print_time": False,
            "ipopt.tol": 1e-10,
            "error_on_fail": False,
        }
        nlp = ca.nlpsol("fhocp_ellipsoid", "ipopt", problem, options)
        x_lo, x_hi = self._x_limits()
        u_lo, u_hi = self._u_limits()
        res = nlp(
            x0=warm,
            p=ca.vertcat(x0, ca.vec(A0), ca.vec(B0)),
            lbx=u_lo,
            ubx=u_hi,
            lbg=ca.vertcat(x_lo, -ca.inf),
            ubg=ca.vertcat(x_hi, d.rho_f),
        )
        U = res["x"]
        Gamma, free = terms[0], terms[1]
        X = free + ca.mtimes(Gamma, U)
        terminal_excess = ca.bilin(ca.DM(d.P), X[-n:]) - d.rho_f
        excess = ca.mmax(ca.vertcat(X - x_hi, x_lo - X, terminal_excess))
        return U, excess, res["f"]

    def _set_first_step(self, first_period: float) -> None:
        key = round(first_period * 1e12)
        if key == self.__dict__.get("_loaded_key"):  # the buffers hold this map already
            return
        if key not in self._maps:
            d = self.design
            if abs(first_period - d.period) < 1e-12:
                A0, B0 = d.A_d, d.B_d
            else:
                A0, B0 = zoh(d.A_c, d.B_c, first_period)
            self._maps[key] = (A0.ravel(order="F").copy(), B0.ravel(order="F").copy())
        self._A0[:], self._B0[:] = self._maps[key]
        self._loaded_key = key

    def input_inverse(self, first_period: float | None = None) -> np.ndarray:
        """B^+ (m, n) of the map over ``first_period`` (default: T), cached: the reference
        window needs it at every MPC instant (``schemes.common.reference_window``)."""
        period = self.design.period if first_period is None else first_period
        key = round(period * 1e12)
        cache = self.__dict__.setdefault("_pinv", {})
        if key not in cache:
            cache[key] = np.linalg.pinv(self.first_step_map(period)[1])
        return cache[key]

    def first_step_map(self, first_period: float) -> tuple[np.ndarray, np.ndarray]:
        """(A_0 (n, n), B_0 (n, m)): the nominal map over the first interval, cached and
        returned read-only (the same arrays on every call)."""
        key = round(first_period * 1e12)
        cache = self.__dict__.setdefault("_first_maps", {})
        if key not in cache:
            self._set_first_step(first_period)
            n, m = self.n, self.m
            A0 = self._A0.reshape(n, n, order="F").copy()
            B0 = self._B0.reshape(n, m, order="F").copy()
            A0.flags.writeable = B0.flags.writeable = False
            cache[key] = (A0, B0)
        return cache[key]

    def set_reference(self, x_ref: np.ndarray, u_ref: np.ndarray) -> None:
        """The window for the next solve: x_ref (N + 1, n) at k = 0..N, u_ref (N, m)."""
        self.x_ref[:] = x_ref.ravel()
        self.u_ref[:] = u_ref.ravel()

    def solve(self, x0: np.ndarray, first_period: float | None = None) -> MPCSolution:
        """Solve the FHOCP from x0 (n,); the first step spans ``first_period`` [s] (default
        T). Raises SolverError when the solver fails or the problem is infeasible, and
        for a non-finite x0 (a NaN start is no feasible start: it would otherwise reach the
        solver, whose answer to NaN bounds depends on the backend).
        """
        d = self.design
        x = np.asarray(x0).tolist()
        if not all(map(math.isfinite, x)):
            raise SolverError(f"{self.solver_name}: infeasible (x0 is not finite: {x})")
        if self._x0_box is not None:
            # x0 in X' (up to 1e-9), in floats: n comparisons cost less than four array calls
            low, high = self._x0_limits
            for j in range(self.n):
                if not low[j] <= x[j] <= high[j]:
                    raise SolverError(
                        f"{self.solver_name}: infeasible (x0 outside X less the intersample "
                        f"margin {d.x_margin.max():.3g})"
                    )
        self._set_first_step(d.period if first_period is None else first_period)
        self._x0[:] = x0
        buffer, evaluate = self._buffer, self._evaluate
        if self._fixed is not None and self._loaded_key == self._period_key:
            buffer, evaluate = self._fixed
        quiet = self._quiet() if self._quiet is not None else contextlib.nullcontext()
        with quiet:  # its stdout held back around the timed solve, not in it
            start = time.perf_counter()
            try:
                evaluate()
            except RuntimeError as exc:  # some backends (qpOASES) raise instead of flagging
                raise SolverError(f"{self.solver_name}: {str(exc).splitlines()[-1]}") from None
            solve_us = (time.perf_counter() - start) * 1e6
        stats = buffer.stats()
        U = self._U.copy()
        # U'U < inf means every entry is finite; only when it is not (a NaN or an inf, or an
        # overflow of the sum) is the entrywise check needed to tell.
        finite = U.dot(U) < np.inf or bool(np.all(np.isfinite(U)))
        if not stats.get("success", False) or not finite:
            raise SolverError(f"{self.solver_name}: {stats.get('return_status', 'failed')}")
        if self._excess[0] > 1e-6:
            raise SolverError(
                f"{self.solver_name}: infeasible (constraint excess {self._excess[0]:.2e})"
            )
        m, N = self.m, d.horizon
        self._warm[:-m], self._warm[-m:] = U[m:], U[-m:]
        return MPCSolution(
            plan=U.reshape(N, m),
            cost=float(self._cost[0]),
            solve_us=solve_us,
            predicted=np.concatenate((x0, self._states)).reshape(N + 1, self.n),
        )


def buffered_function(function: ca.Function, args: list[np.ndarray], results) -> tuple:
    """(buffer, evaluate) of ``function`` on preallocated arrays (``Function.buffer``).

    ``args``: one dense float array per input of ``function``, ``results`` one per output,
    each of the size CasADi expects (column-major); they are bound, not copied, so writing an
    input array and calling ``evaluate()`` fills the output arrays in place."""
    buffer, evaluate = function.buffer()
    for j, arg in enumerate(args):
        buffer.set_arg(j, memoryview(arg))
    for j, out in enumerate(results):
        buffer.set_res(j, memoryview(out))
    return buffer, evaluate


@contextlib.contextmanager
def _quiet_c_stdout() -> Iterator[None]:
    """Silence what solver libraries print from C (qpOASES' banner, OSQP's setup at build and
    its polish line at every solve): file descriptor 1 goes to /dev/null meanwhile, and C's
    own stdout buffer is flushed there before it comes back (or the text would follow)."""
    fd = 1  # C's stdout, whatever sys.stdout is now (pytest's capture, a notebook's stream)
    try:
        saved = os.dup(fd)
    except OSError:  # no file descriptor 1 at all: nothing can be printed there
        yield
        return
    with contextlib.suppress(AttributeError, OSError, ValueError):
        sys.stdout.flush()  # Python's own text first, where it belongs
    with open(os.devnull, "w") as devnull:
        os.dup2(devnull.fileno(), fd)
        try:
            yield
        finally:
            _flush_c_stdout()
            os.dup2(saved, fd)
            os.close(saved)


def _flush_c_stdout() -> None:
    """fflush(NULL): what C code wrote to stdout and the C library still holds."""
    global _LIBC
    if _LIBC is None:
        try:
            _LIBC = ctypes.CDLL(None)
        except (OSError, TypeError):  # no C library to ask this way (Windows)
            _LIBC = False
    if _LIBC:
        _LIBC.fflush(None)


_LIBC: ctypes.CDLL | bool | None = None
