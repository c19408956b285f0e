"""Continuous-time Integral Sliding Mode, Sec. 3.1 and 4 of the paper, for m inputs.

Sigma = G x - phi (10)-(11), G (m, n), phi(t0) = G x(t0), phi' = G (h(x) + B u_MPC) on the
measured x (12), u_ISM = -U_max sgn(Sigma) (13), componentwise with U_max (m,). Sampled:
Sigma, phi and u_ISM are updated once per ISM period (explicit Euler for phi). Because
Sigma' = G B (u_ISM + w_m) + G B_perp w_u, the sign is taken of (G B)^-1 Sigma, which
decouples the channels and pushes Sigma towards 0 whatever the sign of G B; G B must be
invertible.

One input (the cart) is the hot path of every run: it is computed in Python floats and
written into the (1,) output arrays, bit for bit the arithmetic of the scalar law. Decoupled
channels (G B and so (G B)^-1 diagonal, as the arm's joints behind the inverse dynamics with
G = B') are computed the same way, one channel at a time: the general NumPy path's values,
whose matrix products then only add exact zeros.
"""

from __future__ import annotations

import math

import numpy as np

from mpcism_mj.errors import ConfigError

# G B is refused as singular when its smallest singular value is below this fraction of its
# largest (cond(G B) > 1e12) or of ||G|| ||B|| (G nearly orthogonal to B's columns; for one
# input the only test). Both ratios are scale-free, so a well-conditioned G B is accepted
# however small its entries (7 inputs at G B = 1e-3 I; a determinant test scaled with m).
SINGULAR_RATIO = 1e-12


def sliding_rows(G: np.ndarray | tuple, B: np.ndarray, key: str = "ism.G") -> np.ndarray:
    """G (m, n) from a config value: empty -> B' (does not amplify unmatched terms); one flat
    row for one input; checked for shape and for G B invertible (a ConfigError naming ``key``).
    """
    n, m = B.shape
    G = np.asarray(G, dtype=float)
    if G.size == 0:
        G = B.T.copy()
    if G.ndim == 1:
        G = G[None, :]
    if G.shape != (m, n):
        raise ConfigError(
            f"{key} must be {m} row(s) of {n} entries (one per state), got shape {list(G.shape)}"
        )
    problem = invertibility_problem(G, B, "G", "B", "is not invertible", "ism.G")
    if problem:
        raise ConfigError(f"{key}: {problem}")
    return G


def is_singular(G: np.ndarray, B: np.ndarray) -> bool:
    """Whether G B (m, m) is numerically singular (``SINGULAR_RATIO``); no division, so no
    RuntimeWarning for G B = 0 or a NaN."""
    s = np.linalg.svd(G @ B, compute_uv=False)
    scale = float(np.linalg.norm(G, 2) * np.linalg.norm(B, 2))
    return not (s[-1] > SINGULAR_RATIO * s[0] and s[-1] > SINGULAR_RATIO * scale)


def invertibility_problem(
    G: np.ndarray, B: np.ndarray, g: str, b: str, singular: str, key: str
) -> str | None:
    """None when G (m, n) B (n, m) is invertible, else what is wrong and a G that works.

    ``g``, ``b``: the names in the message ('G', 'B' or 'C', 'B_d'); ``singular`` the verb
    phrase ('is not invertible'); ``key``: the config key whose empty value is the nominal
    input matrix's transpose (the default). The suggestion is never the G that failed: that
    default only when B' B passes, else the pseudo-inverse (B'B)^-1 B' (G B = I); when B
    itself has rank < m no G can work, and the message says that instead.
    """
    if not is_singular(G, B):
        return None
    m = B.shape[1]
    GB = G @ B
    text = f"{GB[0, 0]:.3g}" if m == 1 else _matrix_text(GB)
    head = f"{g} {b} = {text} {singular}"
    rank = int(np.sum(np.linalg.svd(B, compute_uv=False) > SINGULAR_RATIO * np.abs(B).max()))
    if not np.any(B) or rank < m:
        return (
            f"{head}, and no {g} makes it so: {b} has rank {rank} for {m} inputs (inputs that "
            f"act along the same direction)"
        )
    if not is_singular(B.T, B):
        return f"{head}; choose {g} with {g} {b} invertible, e.g. {g} = B' (leave {key} empty)"
    return (
        f"{head}; choose {g} with {g} {b} invertible, e.g. {g} = ({b}'{b})^-1 {b}', the "
        f"pseudo-inverse of {b} ({g} {b} = I; {g} = {b}' is singular too, its columns are "
        f"scaled too differently)"
    )


def _matrix_text(M: np.ndarray) -> str:
    """A matrix on one line, three significant digits per entry."""
    return "[" + ", ".join("[" + ", ".join(f"{v:.3g}" for v in row) + "]" for row in M) + "]"


class ContinuousISM:
    """u_ISM for a nominal model with linear drift h(x) = A x and constant B.

    A: (n, n), B: (n, m), G: (m, n) sliding rows, Umax (m,) [N, N m], period [s].
    ``variant``: 'sign' (13); 'boundary' -Umax sat((G B)^-1 Sigma / delta); 'filtered' a
    first-order filter (time constant ``filter_tau`` [s]) of the sign: its output is the
    equivalent control, the average of the switching, applied instead of the switching.
    After ``update`` the arrays ``sigma`` (m,) and ``u_ism`` (m,) hold this step's values.
    """

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        G: np.ndarray,
        Umax: np.ndarray,
        period: float,
        variant: str = "sign",
        delta: float = 0.01,
        filter_tau: float = 0.005,
    ) -> None:
        self.G = sliding_rows(G, B)
        m = B.shape[1]
        self.m = m
        GB = self.G @ B
        self.GB = GB
        self.Umax = np.broadcast_to(np.asarray(Umax, dtype=float), (m,)).copy()
        self.period = period
        self.variant = variant
        # One product gives both G x and the phi increment period * G A x (12).
        self._rows = np.vstack([self.G, period * (self.G @ A)])
        self._phi_input = period * GB  # (m, m): phi increment per unit u_MPC
        # The law acts on (G B)^-1 Sigma: fold the inverse and the layer width in once.
        self._scale = np.linalg.inv(GB if variant != "boundary" else GB * delta)
        self.alpha = 1.0 - math.exp(-period / filter_tau)
        self.phi = np.zeros(m)
        self._realign_next = False
        self.sigma = np.zeros(m)
        self.u_ism = np.zeros(m)
        self._scalar = m == 1
        if self._scalar:  # the floats of the one-input law
            self._s_scale = float(self._scale[0, 0])
            self._s_phi_input = float(self._phi_input[0, 0])
            self._s_umax = float(self.Umax[0])
            self._s_phi = 0.0
            self._s_u = 0.0
        self.last_sigma = 0.0
        self._decoupled = m > 1 and _is_diagonal(self._scale) and _is_diagonal(self._phi_input)
        if self._decoupled:  # per channel: (G B)^-1 (with delta), U_max, period G B
            self._channels = list(
                zip(
                    np.diag(self._scale).tolist(),
                    self.Umax.tolist(),
                    np.diag(self._phi_input).tolist(),
                    strict=True,
                )
            )
            self._d_phi = [0.0] * m
            self._d_u = [0.0] * m
        self.last_sigmas = [0.0] * m

    @property
    def decoupled(self) -> bool:
        """Whether ``update_floats`` applies: more than one input and G B diagonal."""
        return self._decoupled

    def reset(self, x0: np.ndarray) -> None:
        """phi(t0) = G x(t0), hence Sigma(t0) = 0 (12)."""
        self._realign_next = False
        self.phi[:] = self.G @ x0
        self.sigma[:] = 0.0
        self.u_ism[:] = 0.0
        if self._scalar:
            self._s_phi = float(self.G[0].dot(x0))
            self._s_u = 0.0
        if self._decoupled:
            self._d_phi = self.phi.tolist()
            self._d_u = [0.0] * self.m
        self.last_sigma = 0.0
        self.last_sigmas = [0.0] * self.m

    def update_float(self, x: np.ndarray, u_mpc: float) -> float:
        """One input: ``update`` in Python floats (the hot path of every cart run); returns
        u_ISM and leaves Sigma in ``last_sigma``. NumPy scalars are kept out on purpose: a
        float64 in these few lines costs twice the arithmetic."""
        Gx, phi_rate = self._rows.dot(x).tolist()
        sigma = Gx - self._s_phi
        z = sigma * self._s_scale
        U = self._s_umax
        if self.variant == "sign":
            u = -U if z > 0.0 else (U if z < 0.0 else 0.0)
        elif self.variant == "boundary":
            u = -U * (1.0 if z > 1.0 else (-1.0 if z < -1.0 else z))
        else:
            switching = -U if z > 0.0 else (U if z < 0.0 else 0.0)
            u = self._s_u + self.alpha * (switching - self._s_u)
        self.last_sigma = sigma
        self._s_u = u
        if self._realign_next:
            self._realign_next = False
            self._s_phi = Gx + phi_rate + self._s_phi_input * u_mpc
        else:
            self._s_phi += phi_rate + self._s_phi_input * u_mpc
        return u

    def update_floats(self, x: np.ndarray, u_mpc: list[float]) -> list[float]:
        """Decoupled channels: ``update`` in Python floats, channel by channel, with the held
        u_MPC as m floats; returns u_ISM as a new list of m floats and leaves Sigma in
        ``last_sigmas`` (a new list too: the caller may keep both)."""
        rows = self._rows.dot(x).tolist()
        m, variant, alpha = self.m, self.variant, self.alpha
        phi, previous = self._d_phi, self._d_u
        realign = self._realign_next
        self._realign_next = False
        sigmas, us = [], []
        for j, (scale, U, phi_input) in enumerate(self._channels):
            Gx = rows[j]
            sigma = Gx - phi[j]
            z = sigma * scale
            if variant == "sign":
                u = -U if z > 0.0 else (U if z < 0.0 else 0.0)
            elif variant == "boundary":
                u = -U * (1.0 if z > 1.0 else (-1.0 if z < -1.0 else z))
            else:
                switching = -U if z > 0.0 else (U if z < 0.0 else 0.0)
                u = previous[j] + alpha * (switching - previous[j])
            sigmas.append(sigma)
            us.append(u)
            if realign:  # (G x + period G A x) + period G B u_MPC, as the NumPy path sums it
                phi[j] = Gx + rows[m + j] + phi_input * u_mpc[j]
            else:
                phi[j] += rows[m + j] + phi_input * u_mpc[j]
        self._d_u = us
        self.last_sigmas = sigmas
        return us

    def realign(self, x: np.ndarray) -> None:
        """An MPC instant of the robust design: phi <- G x, so that Sigma restarts from 0 at
        the measured state the MPC plans from. Without it, Sigma keeps the memory of earlier
        periods (a deficit phase where U_max could not hold the sliding mode), and the ISM's
        recovery of it acts on the next period's prediction as an input error of up to
        U_max + |u_eq| (``docs/guarantees.md``). The filtered variant's state is kept.

        Applied by the next ``update`` (the same physics step) after it has computed u_ISM
        from the Sigma it had: the input stays continuous (a Sigma of exactly 0 would make
        the sign law output 0 for one ISM step), and phi restarts as if Sigma were 0 at x."""
        self._realign_next = True

    def update(self, x: np.ndarray, u_mpc: np.ndarray) -> np.ndarray:
        """One ISM period at measured x (n,) with the held u_MPC (m,); returns u_ISM (m,)."""
        if self._scalar:
            self.sigma[0] = self.last_sigma  # set by update_float
            self.u_ism[0] = self.update_float(x, float(u_mpc[0]))
            self.sigma[0] = self.last_sigma
            return self.u_ism
        if self._decoupled:
            self.u_ism[:] = self.update_floats(x, u_mpc.tolist())
            self.sigma[:] = self.last_sigmas
            return self.u_ism
        rows = self._rows @ x
        m = self.m
        sigma = rows[:m] - self.phi
        z = self._scale @ sigma
        U = self.Umax
        if self.variant == "sign":
            u = -U * np.sign(z)
        elif self.variant == "boundary":
            u = -U * np.clip(z, -1.0, 1.0)
        else:
            u = self.u_ism + self.alpha * (-U * np.sign(z) - self.u_ism)
        self.sigma[:] = sigma
        self.u_ism[:] = u
        if self._realign_next:
            self._realign_next = False
            self.phi[:] = rows[:m] + rows[m:] + self._phi_input @ u_mpc
        else:
            self.phi += rows[m:] + self._phi_input @ u_mpc
        return self.u_ism

    @property
    def phi_now(self) -> np.ndarray:
        """phi (m,) after the last update."""
        if self._scalar:
            return np.array([self._s_phi])
        return np.array(self._d_phi) if self._decoupled else self.phi.copy()


def _is_diagonal(M: np.ndarray) -> bool:
    """Whether the square M has exact zeros off its diagonal."""
    return not np.any(M - np.diag(np.diag(M)))
