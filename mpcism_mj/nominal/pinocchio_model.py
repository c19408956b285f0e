"""Nominal model (2), x' = h(x) + B(x) u, from Pinocchio built from the plant's MJCF.

State x = [q, v] (n = nq + nv). Pinocchio gives the rigid-body terms M(q) and the bias
b(q, v); the joint damping it reads from the MJCF; the springs it does not read (joint
``stiffness``), so they come from MuJoCo's compiled model. Friction (``frictionloss``) and
anything the run adds to the plant (payload, extra damping, injected forces) is left out:
that is what the ISM and the robust MPC must cope with.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np
import pinocchio as pin

from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal.linear import zoh
from mpcism_mj.plant.mjcf import actuation_matrix, load_mujoco


class NominalModel:
    """x' = h(x) + B(x) u for the MJCF at ``path``, unmodelled terms left out."""

    def __init__(self, path: Path, mj=None) -> None:
        mj = mj if mj is not None else load_mujoco(path)
        try:
            self.pin_model = pin.buildModelFromMJCF(str(path))
        except Exception as exc:  # Pinocchio raises bare RuntimeErrors / ValueErrors
            raise ConfigError(f"{path}: Pinocchio cannot build the model: {exc}") from None
        self.pin_data = self.pin_model.createData()
        if (self.pin_model.nq, self.pin_model.nv) != (mj.nq, mj.nv):
            raise ConfigError(
                f"{path}: Pinocchio and MuJoCo disagree on the joints "
                f"(nq, nv) = {(self.pin_model.nq, self.pin_model.nv)} vs {(mj.nq, mj.nv)}"
            )
        self.nq, self.nv, self.nu = mj.nq, mj.nv, mj.nu
        self.n = self.nq + self.nv
        self.stiffness = np.array([mj.jnt_stiffness[mj.dof_jntid[i]] for i in range(mj.nv)])
        self.springref = mj.qpos_spring.copy()
        self.damping = np.asarray(self.pin_model.damping, dtype=float).copy()
        self.actuation = actuation_matrix(mj, path)
        self.A, self.B0 = self._linearize()
        self.is_linear = self._check_linear()

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M(q): (nv, nv) joint-space inertia [kg, kg m^2]."""
        return pin.crba(self.pin_model, self.pin_data, q).copy()

    def bias(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """b(q, v) = C(q, v) v + g(q): (nv,) generalized bias forces [N, N m]."""
        return pin.rnea(self.pin_model, self.pin_data, q, v, np.zeros(self.nv)).copy()

    def passive(self, q: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Modelled spring and damper forces: (nv,) [N, N m]."""
        return -self.stiffness * (q - self.springref) - self.damping * v

    def h(self, x: np.ndarray) -> np.ndarray:
        """Drift h(x) of (2): (n,) state derivative with u = 0."""
        q, v = x[: self.nq], x[self.nq :]
        a = pin.aba(self.pin_model, self.pin_data, q, v, self.passive(q, v))
        return np.concatenate([v, a])

    def B(self, x: np.ndarray) -> np.ndarray:
        """Input matrix B(x) of (2): (n, nu); [0; M(q)^-1 S] for actuation S."""
        q = x[: self.nq]
        lower = np.linalg.solve(self.mass_matrix(q), self.actuation)
        return np.vstack([np.zeros((self.nq, self.nu)), lower])

    def f(self, x: np.ndarray, u: np.ndarray) -> np.ndarray:
        """Nominal vector field (2): (n,)."""
        return self.h(x) + self.B(x) @ u

    def _linearize(self) -> tuple[np.ndarray, np.ndarray]:
        x0 = np.concatenate([self.springref, np.zeros(self.nv)])
        eps = 1e-6
        columns = []
        for j in range(self.n):
            dx = np.zeros(self.n)
            dx[j] = eps
            columns.append((self.h(x0 + dx) - self.h(x0 - dx)) / (2 * eps))
        return np.column_stack(columns), self.B(x0)

    def _check_linear(self) -> bool:
        rng = np.random.default_rng(0)
        for _ in range(5):
            x = rng.uniform(-2.0, 2.0, self.n)
            x[: self.nq] += self.springref
            if not np.allclose(self.h(x), self.A @ (x - self._origin()), atol=1e-8, rtol=1e-8):
                return False
            if not np.allclose(self.B(x), self.B0, atol=1e-12):
                return False
        return True

    def _origin(self) -> np.ndarray:
        return np.concatenate([self.springref, np.zeros(self.nv)])

    def discretize(self, period: float) -> tuple[np.ndarray, np.ndarray]:
        """Zero-order-hold discretisation of the linearisation: (A_d (n, n), B_d (n, nu))."""
        return zoh(self.A, self.B0, period)
