"""Linear nominal maps: exact zero-order-hold discretisation of x' = A x + B u."""

from __future__ import annotations

import numpy as np
import scipy.linalg


def zoh(A: np.ndarray, B: np.ndarray, period: float) -> tuple[np.ndarray, np.ndarray]:
    """Exact zero-order-hold discretisation over ``period`` [s]: (A_d (n, n), B_d (n, m))."""
    n, m = B.shape
    block = np.zeros((n + m, n + m))
    block[:n, :n], block[:n, n:] = A, B
    phi = scipy.linalg.expm(block * period)
    return phi[:n, :n], phi[:n, n:]
