"""Continuous-time Integral Sliding Mode, Sec. 3.1 and 4 of the paper.

Sigma = G x - phi (10)-(11), phi(t0) = G x(t0), phi' = G (h(x) + B u_MPC) on the measured
x (12), u_ISM = -U_max sgn(Sigma) (13). Sampled: Sigma, phi and u_ISM are updated once per
ISM period (explicit Euler for phi). Because Sigma' = G B (u_ISM + w_m) + G B_perp w_u, the
sign is taken of (G B)^-1 Sigma so that the law pushes Sigma towards 0 whatever the sign of
G B.
"""

from __future__ import annotations

import math

import numpy as np

from mpcism_mj.errors import ConfigError


class ContinuousISM:
    """u_ISM for a nominal model with linear drift h(x) = A x and constant B.

    A: (n, n), B: (n, 1), G: (n,) sliding row, Umax [N], period [s].
    ``variant``: 'sign' (13); 'boundary' -Umax sat(Sigma / delta); 'filtered' a first-order
    filter (time constant ``filter_tau`` [s]) of the sign: its output is the equivalent
    control, the average of the switching, applied instead of the switching itself.
    """

    def __init__(
        self,
        A: np.ndarray,
        B: np.ndarray,
        G: np.ndarray,
        Umax: float,
        period: float,
        variant: str = "sign",
        delta: float = 0.01,
        filter_tau: float = 0.005,
    ) -> None:
        if B.shape[1] != 1:
            raise ConfigError(f"ism: the continuous ISM handles one input, got {B.shape[1]}")
        GB = float(G @ B[:, 0])
        if abs(GB) < 1e-9 * max(1.0, float(np.linalg.norm(G)) * float(np.linalg.norm(B))):
            raise ConfigError(
                f"ism.G: G B = {GB:.3g} is not invertible; choose G with G B != 0 (e.g. G = B')"
            )
        self.G = np.asarray(G, dtype=float)
        # One product gives both G x and the phi increment period * G A x (12).
        self._rows = np.vstack([self.G, period * (self.G @ A)])
        self._phi_input = period * GB
        self.GB = GB
        self.Umax = Umax
        self.period = period
        self.variant = variant
        # The law acts on (G B)^-1 Sigma: fold the sign of G B and the layer width in once.
        self._scale = 1.0 / GB if variant != "boundary" else 1.0 / (GB * delta)
        self.alpha = 1.0 - math.exp(-period / filter_tau)
        self.phi = 0.0
        self.sigma = 0.0
        self.u_ism = 0.0

    def reset(self, x0: np.ndarray) -> None:
        """phi(t0) = G x(t0), hence Sigma(t0) = 0 (12)."""
        self.phi = float(self.G.dot(x0))
        self.sigma = 0.0
        self.u_ism = 0.0

    def update(self, x: np.ndarray, u_mpc: float) -> float:
        """One ISM period at measured x (n,) with the held u_MPC [N]; returns u_ISM [N]."""
        Gx, phi_rate = self._rows.dot(x).tolist()
        sigma = Gx - self.phi
        z = sigma * self._scale
        if self.variant == "sign":
            u = -self.Umax if z > 0.0 else (self.Umax if z < 0.0 else 0.0)
        elif self.variant == "boundary":
            u = -self.Umax * (1.0 if z > 1.0 else (-1.0 if z < -1.0 else z))
        else:
            switching = -self.Umax if z > 0.0 else (self.Umax if z < 0.0 else 0.0)
            u = self.u_ism + self.alpha * (switching - self.u_ism)
        self.sigma = sigma
        self.u_ism = u
        self.phi += phi_rate + self._phi_input * u_mpc
        return u
