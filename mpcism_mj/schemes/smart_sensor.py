"""The smart sensor of the event-triggered scheme: nominal copies and the trigger (29), Sec. 6.

The sensor keeps a copy x_hat of the nominal model (2), advanced by one exact zero-order-hold
step at the physics step dt under the input held over it, and checks the triggering
condition (29) |x_hat - x| <= max(eps1 |x|, eps2) (Euclidean norms) every check period.
When it is violated it transmits x over the state link; with the trigger off it transmits
at every MPC instant; it always transmits at t = 0.

Two copies (``docs/event_triggered.md``, "Packet loss"): the *confirmed* copy is the
actuator's (one storage, they cannot differ); a transmission starts a *candidate* copy
from the transmitted x(t_j), checked against while that state is in flight (nothing else
is sent: at most one state in flight). The plan stamped t_j confirms the candidate
(``acknowledge``); at the timeout (worst round trip) it is dropped (``expire``).

The copies' arithmetic is a kernel chosen once, at construction: ``_TwoStateKernel`` (Python
floats: the paper's two states and one input, the hot path of Table 1) or ``_GeneralKernel``
(NumPy, any n states and m inputs). Both apply the same law (``tests/test_fast_paths.py``
checks them against each other live).
"""

from __future__ import annotations

import numpy as np

from mpcism_mj.nominal.linear import zoh
from mpcism_mj.schemes.network import NEVER


class _TwoStateKernel:
    """The copies of a two-state, one-input model in Python floats.

    A_dt (2, 2), B_dt (2, 1): one exact ZOH step of the nominal model. The input ``u`` is a
    float [input unit]; the records of the copy checked are two lists of floats.
    """

    floats = True  # copies and input in Python floats

    def __init__(self, A_dt: np.ndarray, B_dt: np.ndarray) -> None:
        # (a11, a12, a21, a22, b1, b2): one tuple, unpacked at once on the hot path
        self.coefficients = (*A_dt.ravel().tolist(), *B_dt[:, 0].tolist())
        self.confirmed_1 = self.confirmed_2 = 0.0
        self.candidate_1 = self.candidate_2 = 0.0
        self.checked_1: list[float] = []
        self.checked_2: list[float] = []

    def zero_input(self) -> float:
        return 0.0

    def input_of(self, u: np.ndarray) -> float:
        """The kernel's form of an input u (1,)."""
        return float(u[0])

    def reset(self, x0: np.ndarray, n_rows: int) -> None:
        self.confirmed_1, self.confirmed_2 = (float(v) for v in x0)
        self.candidate_1, self.candidate_2 = self.confirmed_1, self.confirmed_2
        self.checked_1 = [0.0] * n_rows
        self.checked_2 = [0.0] * n_rows

    def advance(self, i: int, x: np.ndarray, u: float, in_flight: bool) -> tuple[float, float]:
        """Step i: the copies from step i - 1 under u, the copy checked recorded; returns
        (|x_hat - x|^2, |x|^2) with x_hat the candidate while a state is in flight."""
        x1, x2 = x.tolist()
        if i:
            a11, a12, a21, a22, b1, b2 = self.coefficients
            prev1, prev2 = self.confirmed_1, self.confirmed_2
            self.confirmed_1 = h1 = a11 * prev1 + a12 * prev2 + b1 * u
            self.confirmed_2 = h2 = a21 * prev1 + a22 * prev2 + b2 * u
            if in_flight:
                prev1, prev2 = self.candidate_1, self.candidate_2
                self.candidate_1 = h1 = a11 * prev1 + a12 * prev2 + b1 * u
                self.candidate_2 = h2 = a21 * prev1 + a22 * prev2 + b2 * u
        elif in_flight:
            h1, h2 = self.candidate_1, self.candidate_2
        else:
            h1, h2 = self.confirmed_1, self.confirmed_2
        self.checked_1[i] = h1
        self.checked_2[i] = h2
        e1, e2 = h1 - x1, h2 - x2  # h: the copy checked, x_hat of (29)
        return e1 * e1 + e2 * e2, x1 * x1 + x2 * x2

    def start_candidate(self, i: int, x: np.ndarray) -> None:
        """x (2,) was transmitted at step i: the candidate starts from it."""
        self.candidate_1, self.candidate_2 = x.tolist()
        self.checked_1[i], self.checked_2[i] = self.candidate_1, self.candidate_2

    def confirm(self) -> None:
        self.confirmed_1, self.confirmed_2 = self.candidate_1, self.candidate_2

    @property
    def confirmed(self) -> np.ndarray:
        return np.array([self.confirmed_1, self.confirmed_2])

    @property
    def candidate(self) -> np.ndarray:
        return np.array([self.candidate_1, self.candidate_2])

    def write_checked(self, out: np.ndarray) -> None:
        """The copy checked at each of the first len(out) steps into out (rows, 2)."""
        out[:, 0] = self.checked_1[: len(out)]
        out[:, 1] = self.checked_2[: len(out)]


class _GeneralKernel:
    """The copies of any model in NumPy: A_dt (n, n), B_dt (n, m); the input u is (m,)."""

    floats = False

    def __init__(self, A_dt: np.ndarray, B_dt: np.ndarray) -> None:
        self.A_dt, self.B_dt = A_dt, B_dt
        n, self.m = B_dt.shape
        self._confirmed, self._candidate = np.zeros(n), np.zeros(n)
        self.checked = np.zeros((0, n))

    def zero_input(self) -> np.ndarray:
        return np.zeros(self.m)

    def input_of(self, u: np.ndarray) -> np.ndarray:
        return u

    def reset(self, x0: np.ndarray, n_rows: int) -> None:
        self._confirmed = np.array(x0, dtype=float)
        self._candidate = self._confirmed.copy()
        self.checked = np.zeros((n_rows, self._confirmed.size))

    def advance(self, i: int, x: np.ndarray, u: np.ndarray, in_flight: bool) -> tuple[float, float]:
        """As ``_TwoStateKernel.advance``, for x (n,) and u (m,)."""
        if i:
            drive = self.B_dt @ u
            self._confirmed = h = self.A_dt @ self._confirmed + drive
            if in_flight:
                self._candidate = h = self.A_dt @ self._candidate + drive
        else:
            h = self._candidate if in_flight else self._confirmed
        self.checked[i] = h
        e = h - x
        return float(e @ e), float(x @ x)

    def start_candidate(self, i: int, x: np.ndarray) -> None:
        self._candidate = x.copy()
        self.checked[i] = x

    def confirm(self) -> None:
        self._confirmed = self._candidate.copy()

    @property
    def confirmed(self) -> np.ndarray:
        return self._confirmed

    @property
    def candidate(self) -> np.ndarray:
        return self._candidate

    def write_checked(self, out: np.ndarray) -> None:
        out[:] = self.checked[: len(out)]


class SmartSensor:
    """Nominal copies and the triggering condition (29), for n states and m inputs.

    ``A_c`` (n, n), ``B_c`` (n, m): the continuous nominal model; ``dt`` [s] the physics
    step; ``eps1``, ``eps2`` of (29) [-, state units]; ``check_every``: physics steps between
    checks; ``periodic_every``: the MPC period in steps when the trigger is off (0 when it
    is on); ``round_trip``: worst-case steps from a transmission to the delivery of its plan
    (the timeout); ``refresh_every`` > 0: also transmit this many steps after the last
    transmission (before the plan runs out, for a design without a terminal set; counted in
    ``refreshes``). ``kernel``: the copies' arithmetic (``_TwoStateKernel`` or
    ``_GeneralKernel``); None picks the two-state one for n = 2, m = 1.

    ``u``: the input driving the copies over the current physics step, in the kernel's form
    (a float for the two-state kernel, (m,) otherwise; ``set_input`` converts an (m,) one).
    """

    def __init__(
        self,
        A_c: np.ndarray,
        B_c: np.ndarray,
        dt: float,
        eps1: float,
        eps2: float,
        check_every: int,
        periodic_every: int,
        round_trip: int,
        refresh_every: int = 0,
        kernel: type[_TwoStateKernel] | type[_GeneralKernel] | None = None,
    ) -> None:
        A_dt, B_dt = zoh(A_c, B_c, dt)
        if kernel is None:
            kernel = _TwoStateKernel if B_dt.shape == (2, 1) else _GeneralKernel
        self.kernel = kernel(A_dt, B_dt)
        self.eps1_sq, self.eps2_sq = eps1 * eps1, eps2 * eps2
        self.check_every = check_every
        self.periodic_every = periodic_every
        self.round_trip = round_trip
        self.refresh_every = refresh_every
        self.pending = -1  # stamp (step) of the state in flight, -1: none
        self.deadline = NEVER
        self.u = self.kernel.zero_input()
        self.timeouts = 0
        self.suppressed = 0  # transmissions due while a state was in flight
        self.last_sent = self.refreshes = 0
        self.error_sq: list[float] = []  # |e|^2 per sample
        self.threshold_sq: list[float] = []  # max(eps1 |x|, eps2)^2 per sample

    def reset(self, x0: np.ndarray, n_rows: int) -> None:
        """x_hat(0) = x(0) (n,); per-sample records for ``n_rows`` samples."""
        self.kernel.reset(x0, n_rows)
        self.pending, self.deadline = -1, NEVER
        self.timeouts = self.suppressed = 0
        self.last_sent = self.refreshes = 0
        self.u = self.kernel.zero_input()
        self.error_sq = [0.0] * n_rows
        self.threshold_sq = [0.0] * n_rows

    def set_input(self, u: np.ndarray) -> None:
        """The input u (m,) that drives the copies over the current physics step."""
        self.u = self.kernel.input_of(u)

    @property
    def confirmed(self) -> np.ndarray:
        """The confirmed copy (n,) (the actuator's)."""
        return self.kernel.confirmed

    @property
    def candidate(self) -> np.ndarray:
        """The candidate copy (n,) of the state in flight."""
        return self.kernel.candidate

    def check(self, i: int, x: np.ndarray) -> bool:
        """Step i with measured x (n,): True when x must be transmitted now.

        First advances the copies from step i - 1 under the input ``u`` held over it.
        """
        err, x_sq = self.kernel.advance(i, x, self.u, self.pending >= 0)
        # (29) on squares: |e|^2 > max(eps1^2 |x|^2, eps2^2); the roots are taken in bulk.
        thr = self.eps1_sq * x_sq
        if thr < self.eps2_sq:
            thr = self.eps2_sq
        self.error_sq[i] = err
        self.threshold_sq[i] = thr
        if self.periodic_every:
            due = i % self.periodic_every == 0
        else:
            due = i == 0 or (i % self.check_every == 0 and err > thr)
        refresh = not due and self.refresh_every and i - self.last_sent >= self.refresh_every
        if refresh:
            due = True
        if due and self.pending >= 0:
            self.suppressed += 1
            due = False
        if due:
            self.kernel.start_candidate(i, x)
            self.pending = self.last_sent = i
            self.deadline = i + self.round_trip
            if refresh:
                self.refreshes += 1
        return due

    def acknowledge(self, stamp: int) -> bool:
        """The plan for the state sent at step ``stamp`` reached the actuator: confirm it.

        False (nothing changes) when that state is not the one in flight.
        """
        if stamp != self.pending:
            return False
        self.kernel.confirm()
        self.pending, self.deadline = -1, NEVER
        return True

    def expire(self) -> None:
        """The state in flight can no longer be answered: fall back to the confirmed copy."""
        self.pending, self.deadline = -1, NEVER
        self.timeouts += 1

    def write_records(self, trace: dict[str, np.ndarray], samples: int) -> None:
        """The first ``samples`` rows of ``x_nom`` (the copy checked), ``trigger_error`` |e|
        and ``threshold`` max(eps1 |x|, eps2)."""
        self.kernel.write_checked(trace["x_nom"][:samples])
        trace["trigger_error"][:samples] = np.sqrt(self.error_sq[:samples])
        trace["threshold"][:samples] = np.sqrt(self.threshold_sq[:samples])
