"""References the MPC tracks: functions of time x_ref(t) (n,), with their derivatives.

Kinds (``[reference]`` section): 'none' (regulation to the origin, the paper's problem),
'setpoint', 'step', 'sinusoid' and 'min_jerk' (point to point, q = q0 + (q1 - q0)(10 s^3 -
15 s^4 + 6 s^5), s = (t - t0) / T). The state is x = [q, v]: a value given per position
(nq entries) sets q_ref, and v_ref is its time derivative; a value per state (n entries)
sets both (setpoint and step only). The MPC's input reference is the nominal input that
holds the reference, u_ref = B^+ (x_ref' - A x_ref) (least squares), so that a setpoint
of the cart against its spring costs no input offset.

A reference enters the QP as parameters (a window of N + 1 states and N inputs), never by
rebuilding the problem (``mpcism_mj.control.mpc.LinearMPC``): ``ReferenceWindow`` forms that
window at each MPC instant.
"""

from __future__ import annotations

from typing import Any

import numpy as np

from mpcism_mj.errors import ConfigError


def _values(key: str, values: tuple[float, ...], nq: int, n: int, allow_state: bool) -> np.ndarray:
    """A per-position (nq) or per-state (n) list as (n,); one entry is broadcast to q."""
    v = np.asarray(values, dtype=float)
    if v.size == 1 and nq > 1:
        v = np.full(nq, v[0])
    if v.size == nq:
        return np.concatenate([v, np.zeros(n - nq)])
    if allow_state and v.size == n:
        return v
    sizes = f"{nq} (one per position) or {n} (one per state)" if allow_state else f"{nq}"
    raise ConfigError(f"{key} must have {sizes} entries, got {v.size}")


class Reference:
    """x_ref(t) for one run: ``states(t)`` (k, n) and ``rates(t)`` (k, n) for times t (k,)."""

    def __init__(self, section, nq: int, n: int, x0: np.ndarray) -> None:
        self.kind = section.kind
        self.nq, self.n = nq, n
        self.start, self.duration = section.start, section.duration
        # Per (MPC, first interval): its ``ReferenceWindow`` (``window``).
        self.window_cache: dict[tuple[Any, float], ReferenceWindow] = {}
        k = self.kind
        if k == "none":
            self.is_zero = True
            return
        self.is_zero = False
        if k in ("setpoint", "step"):
            self.value = _values("reference.value", section.value, nq, n, allow_state=True)
            initial = section.initial or (0.0,) * nq
            self.initial = _values("reference.initial", initial, nq, n, allow_state=True)
        elif k == "sinusoid":
            self.amplitude = _values("reference.amplitude", section.amplitude, nq, n, False)[:nq]
            freq = section.frequency or (0.0,)
            self.omega = 2 * np.pi * _values("reference.frequency", freq, nq, n, False)[:nq]
            self.phase = _values("reference.phase", section.phase or (0.0,), nq, n, False)[:nq]
            self.offset = _values("reference.offset", section.offset or (0.0,), nq, n, False)[:nq]
        elif k == "min_jerk":
            self.q1 = _values("reference.value", section.value, nq, n, False)[:nq]
            if section.initial:
                self.q0 = _values("reference.initial", section.initial, nq, n, False)[:nq]
            else:
                self.q0 = np.asarray(x0[:nq], dtype=float)
            self._powers = np.array([3.0, 4.0, 5.0, 2.0, 3.0, 4.0])
            self._coefficients = np.array([10.0, 15.0, 6.0, 30.0, 60.0, 30.0])

    def states(self, t: np.ndarray) -> np.ndarray:
        """x_ref at the times t (k,) [s]: (k, n)."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self.is_zero:
            return np.zeros((t.size, self.n))
        if self.kind == "setpoint":
            return np.tile(self.value, (t.size, 1))
        if self.kind == "step":
            return np.where((t >= self.start)[:, None], self.value, self.initial)
        if self.kind == "min_jerk":
            return self._min_jerk_states(t)
        q, v = self._positions(t)
        return np.hstack([q, v])

    def held(self, t_first: float, t_last: float) -> int | None:
        """The constant piece ``states`` returns, bit for bit, at every time in [t_first,
        t_last] [s] (0: the value before the motion, or the only one; 1: the one after it), or
        None when the reference may change there. A window of MPC instants that lies in one
        piece can reuse what was computed from it (``ReferenceWindow``)."""
        k = self.kind
        if self.is_zero or k == "setpoint":
            return 0
        if k == "step":
            return 0 if t_last < self.start else 1 if t_first >= self.start else None
        if k == "min_jerk":
            if t_last < self.start:  # s = 0, outside
                return 0
            end = self.start + self.duration
            # s = clip((t - start) / T) is exactly 1 once t - start >= T in floats, as in states
            if t_first > end and t_first - self.start >= self.duration:
                return 1
        return None

    def rates(self, t: np.ndarray) -> np.ndarray:
        """d/dt x_ref at the times t (k,): (k, n); 0 for setpoints and steps."""
        t = np.atleast_1d(np.asarray(t, dtype=float))
        if self.is_zero or self.kind in ("setpoint", "step"):
            return np.zeros((t.size, self.n))
        _, v = self._positions(t)
        return np.hstack([v, self._accelerations(t)])

    def _min_jerk_states(self, t: np.ndarray) -> np.ndarray:
        """``np.hstack(self._positions(t))`` for 'min_jerk' with fewer array operations (the
        MPC asks for a window at every instant), the same floating-point operations on every
        element: the powers of s in one call (s**2 as the square NumPy uses for it), the
        polynomials as in ``_positions``; (k, n)."""
        nq = self.nq
        s = t - self.start
        s /= self.duration
        np.clip(s, 0.0, 1.0, out=s)
        inside = (t >= self.start) & (t <= self.start + self.duration)
        terms = s[:, None] ** self._powers  # s^3, s^4, s^5, s^2, s^3, s^4
        terms[:, 3] = s**2
        terms *= self._coefficients
        terms = terms.reshape(t.size, 2, 3)
        shapes = terms[:, :, 0] - terms[:, :, 1]  # (k, 2): shape, dshape * T
        shapes += terms[:, :, 2]
        dshape = shapes[:, 1]
        dshape /= self.duration
        dshape *= inside
        out = np.empty((t.size, 2, nq))
        np.multiply(shapes[:, :, None], self.q1 - self.q0, out=out)
        out[:, 0] += self.q0
        return out.reshape(t.size, 2 * nq)

    def _phase(self, t: np.ndarray) -> np.ndarray:
        return np.clip((t - self.start) / self.duration, 0.0, 1.0)[:, None]

    def _positions(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        if self.kind == "sinusoid":
            arg = self.omega * t[:, None] + self.phase
            return self.offset + self.amplitude * np.sin(arg), self.amplitude * self.omega * np.cos(
                arg
            )
        s = self._phase(t)
        inside = ((t >= self.start) & (t <= self.start + self.duration))[:, None]
        shape = 10 * s**3 - 15 * s**4 + 6 * s**5
        dshape = (30 * s**2 - 60 * s**3 + 30 * s**4) / self.duration * inside
        return self.q0 + (self.q1 - self.q0) * shape, (self.q1 - self.q0) * dshape

    def _accelerations(self, t: np.ndarray) -> np.ndarray:
        if self.kind == "sinusoid":
            arg = self.omega * t[:, None] + self.phase
            return -self.amplitude * self.omega**2 * np.sin(arg)
        s = self._phase(t)
        inside = ((t >= self.start) & (t <= self.start + self.duration))[:, None]
        ddshape = (60 * s - 180 * s**2 + 120 * s**3) / self.duration**2 * inside
        return (self.q1 - self.q0) * ddshape

    def inputs(self, t: np.ndarray, A: np.ndarray, B: np.ndarray) -> np.ndarray:
        """u_ref (k, m) = B^+ (x_ref' - A x_ref) for the nominal x' = A x + B u."""
        residual = self.rates(t) - self.states(t) @ A.T
        return residual @ np.linalg.pinv(B).T

    def window(self, mpc: Any, first_period: float, dt: float) -> ReferenceWindow:
        """The ``ReferenceWindow`` of ``mpc`` with the first interval ``first_period`` [s] on
        the physics step ``dt`` [s], made once and kept in ``window_cache``."""
        key = (mpc, first_period)
        window = self.window_cache.get(key)
        if window is None:
            window = self.window_cache[key] = ReferenceWindow(self, mpc, first_period, dt)
        return window

    def peak_speed(self, t: np.ndarray) -> np.ndarray:
        """max |v_ref| over the times t, per position (nq,)."""
        return np.abs(self.states(t)[:, self.nq :]).max(axis=0) if t.size else np.zeros(self.nq)


class ReferenceWindow:
    """The reference over one MPC's horizon from an MPC instant: x_ref (N + 1, n), u_ref (N, m).

    x_ref is the reference at t0, t0 + first, t0 + first + T, ..., t0 + first + (N - 1) T;
    the input reference is the one the QP's own (zero-order-hold) model needs to go from r_k
    to r_{k+1}: v_k = B_k^+ (r_{k+1} - A_k r_k), least squares. Exact for a reference the
    nominal model can follow, and the steady input for a setpoint (against the cart's
    spring, for instance); the continuous u_ref = B^+ (r' - A r) would leave a sampling error
    that the cost then trades against the input.

    ``mpc``: the ``LinearMPC`` (its ``design``, ``first_step_map``, ``input_inverse``);
    ``first_period`` [s]: the first interval; ``dt`` [s]: the physics step. The time offsets
    and the maps are computed once, here; the whole window is kept when it lies in one
    constant piece of the reference (``Reference.held``: the same r, hence the same v). Where
    it moves, instants on the physics grid (t0 = i dt) that come at a steady stride (the
    periodic schemes) take r from a block of the next ``BLOCK`` such windows evaluated in one
    call: the reference is evaluated entry by entry, so each window holds the values a call
    of its own gives. Kept windows and blocks are returned read-only.
    """

    BLOCK = 32  # windows evaluated in one call at a steady stride

    def __init__(self, reference: Reference, mpc: Any, first_period: float, dt: float) -> None:
        d = mpc.design
        N, T = d.horizon, d.period
        self.reference = reference
        self.dt = dt
        self.horizon = N
        self.m = d.B_d.shape[1]
        self.offsets = np.concatenate([[0.0], first_period + T * np.arange(N)])  # (N + 1,) [s]
        self.last = float(self.offsets[-1])
        self.A0 = mpc.first_step_map(first_period)[0]  # (n, n) the first interval's
        self.B0_inv = mpc.input_inverse(first_period)  # (m, n)
        self.A_T = d.A_d.T  # (n, n) one period's, transposed
        self.B_inv_T = mpc.input_inverse().T  # (n, m)
        self.pieces: dict[int, tuple[np.ndarray, np.ndarray]] = {}  # held piece -> window
        self.previous: int | None = None  # the last instant's physics step i
        self.stride = 0  # steps between the last two instants
        self.block_start = 0  # the block's first step i
        self.block_stride = 0  # its stride
        self.block: np.ndarray | None = None  # (BLOCK, N + 1, n) its windows' r

    def at(self, t0: float) -> tuple[np.ndarray, np.ndarray]:
        """x_ref (N + 1, n) and u_ref (N, m) for the MPC instant t0 [s]."""
        ref, N = self.reference, self.horizon
        # The first and last of times = t0 + offsets, in floats (the same sums)
        piece = ref.held(t0 + 0.0, t0 + self.last)
        if piece is not None and piece in self.pieces:
            return self.pieces[piece]
        dt = self.dt
        i = round(t0 / dt)
        r = None
        if i * dt == t0:
            step = i - self.previous if self.previous is not None else 0
            last_stride = self.stride
            self.previous, self.stride = i, step
            block, start, stride = self.block, self.block_start, self.block_stride
            if block is not None and i >= start and (i - start) % stride == 0:
                j = (i - start) // stride
                r = block[j] if j < len(block) else None
            if r is None and step > 0 and step == last_stride:  # a steady stride: the next ones
                starts = (i + step * np.arange(self.BLOCK)) * dt  # i dt, as the schemes form t0
                times = (starts[:, None] + self.offsets).ravel()
                block = ref.states(times).reshape(self.BLOCK, N + 1, -1)
                block.flags.writeable = False
                self.block_start, self.block_stride, self.block = i, step, block
                r = block[0]
        if r is None:
            r = ref.states(t0 + self.offsets)
        v = np.empty((N, self.m))
        v[0] = self.B0_inv @ (r[1] - self.A0 @ r[0])
        if N > 1:
            v[1:] = (r[2:] - r[1:-1] @ self.A_T) @ self.B_inv_T
        if piece is not None:
            r.flags.writeable = v.flags.writeable = False
            self.pieces[piece] = (r, v)
        return r, v


def reference_key(kind: str, position: bool) -> str:
    """The ``reference.*`` key that sets a reference's positions (``position``) or its
    speeds: the amplitude or the frequency of a sinusoid, the value or the duration of a
    min-jerk move, the value otherwise."""
    if position:
        return {"sinusoid": "reference.amplitude"}.get(kind, "reference.value")
    return {"sinusoid": "reference.frequency", "min_jerk": "reference.duration"}.get(
        kind, "reference.value"
    )


def check_reference(
    reference: Reference, x_bounds: np.ndarray, times: np.ndarray, names: tuple[str, ...]
) -> None:
    """Refuse a reference that leaves the true state box at one of ``times`` (k,) [s]:
    x_bounds (n, 2), ``names`` (n,) the states'. The key named is the one that sets the
    offending value (the amplitude for a position, the frequency or duration for a speed)."""
    if reference.is_zero:
        return
    nq = reference.nq
    x_ref = reference.states(times)
    position_key, speed_key = (
        reference_key(reference.kind, True),
        reference_key(reference.kind, False),
    )
    for j in range(x_ref.shape[1]):
        lo, hi = x_bounds[j]
        outside = (x_ref[:, j] < lo) | (x_ref[:, j] > hi)
        if outside.any():
            k = int(np.flatnonzero(outside)[0])
            what = "position bound" if j < nq else "velocity bound"
            key = position_key if j < nq else speed_key
            raise ConfigError(
                f"{key}: the reference of {names[j]} reaches {x_ref[k, j]:.4g} at t = "
                f"{times[k]:.3f} s, outside the {what} [{lo:g}, {hi:g}]"
            )


def continuation_margins(
    reference: Reference, design: Any, times: np.ndarray
) -> tuple[np.ndarray, np.ndarray]:
    """How far the reference lies inside what following it as the shifted plan's last step
    needs (docs/guarantees.md, section 8): (state margin (n,), input margin (m,)), the
    smallest over the periods [t, t + T] that start at ``times`` (k,) [s]; < 0 where it
    leaves.

    ``design``: the ``MPCDesign`` (A_d, B_d, the horizon N and period T, its radii, gamma,
    intersample margin and boxes). The feedforward of a period is v = B_d^+ (r(t + T) - A_d
    r(t)) (the QP's own, ``ReferenceWindow``), e_ff = r(t + T) - A_d r(t) - B_d v what it
    leaves. Appending v after the shifted plan puts the candidate's last state at r + e_ff
    + A_d^N e (|e| <= gamma), which lies in X_N when r lies in X_N less |A_d^N| gamma (the
    ball: gamma L^N) less max |e_ff|; v must lie in the MPC's input box.
    """
    d = design
    N, T = d.horizon, d.period
    r = reference.states(times)
    r_next = reference.states(times + T)
    drift = r_next - r @ d.A_d.T
    v = drift @ np.linalg.pinv(d.B_d).T
    residual = np.abs(drift - v @ d.B_d.T).max(axis=0, initial=0.0)
    if d.box:
        step = np.abs(np.linalg.matrix_power(d.A_d, N)) @ d.gamma
    else:
        step = np.full(r.shape[1], d.gamma * d.lipschitz**N)
    lo, hi = d.x_box(N)
    need = step + residual
    state = np.minimum(hi - need - r.max(axis=0), r.min(axis=0) - (lo + need))
    u_lo, u_hi = d.u_bounds[:, 0], d.u_bounds[:, 1]
    inputs = np.minimum(u_hi - v.max(axis=0), v.min(axis=0) - u_lo)
    return state, inputs
