"""Nominal model (2), x' = h(x) + B(x) u, from Pinocchio built from the plant's MJCF.

State x = [q, v] (n = nq + nv). Pinocchio gives the rigid-body terms M(q) and the bias
b(q, v); the joint damping it reads from the MJCF; the springs it does not read (joint
``stiffness``), so they come from MuJoCo's compiled model. Friction (``frictionloss``) and
anything the run adds to the plant (payload, extra damping, injected forces) is left out:
that is what the ISM and the robust MPC must cope with.

What Pinocchio's MJCF parser does not read is taken from MuJoCo's compiled model, the
plant's: the gravity vector of ``<option>`` (Pinocchio keeps its default -9.81 z), and
the armature and damping an actuator adds to its joint (MuJoCo 4's actuator ``armature``
and ``damping``, times gear^2). Several chains attached to the world body: Pinocchio's
parser reads the first one only, so it is given the model with the world's children
wrapped in one fixed, massless body (``pinocchio_source``). ``mpcism_mj.nominal.parity``
checks the result against MuJoCo at sampled states.
"""

from __future__ import annotations

import contextlib
import tempfile
import xml.etree.ElementTree as ET
from collections.abc import Iterator
from pathlib import Path

import numpy as np
import pinocchio as pin

from mpcism_mj._mujoco import mujoco
from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal.linear import zoh
from mpcism_mj.plant.mjcf import actuation_matrix, load_mujoco

WORLD_ROOT = "mpcism_world_root"  # the fixed body that carries the world's chains for Pinocchio


@contextlib.contextmanager
def pinocchio_source(path: Path, mj: mujoco.MjModel) -> Iterator[Path]:
    """The MJCF file Pinocchio is to read: ``path`` itself when the world body carries at
    most one body, else a temporary copy (MuJoCo's own export of the file, includes resolved)
    whose world's bodies hang from one fixed, massless body: the same tree, one root."""
    roots = int(np.count_nonzero(mj.body_parentid[1:] == 0))
    if roots <= 1:
        yield path
        return
    tree = ET.fromstring(mujoco.MjSpec.from_file(str(path)).to_xml())
    world = tree.find("worldbody")
    root = ET.Element("body", {"name": WORLD_ROOT})
    for child in list(world):
        if child.tag in ("body", "frame"):
            world.remove(child)
            root.append(child)
    world.append(root)
    with tempfile.TemporaryDirectory(prefix="mpcism-pinocchio-") as folder:
        wrapped = Path(folder) / path.name
        wrapped.write_text(ET.tostring(tree, encoding="unicode"))
        yield wrapped


class NominalModel:
    """x' = h(x) + B(x) u for the MJCF at ``path``, unmodelled terms left out.

    ``mj``: the compiled MuJoCo model of the plant before the run's own changes (with
    ``plant.actuation = 'torque'``, the converted one; Pinocchio ignores actuators, so the
    file gives it the same rigid-body model).
    """

    def __init__(self, path: Path, mj=None) -> None:
        mj = mj if mj is not None else load_mujoco(path)
        source = path
        try:
            with pinocchio_source(path, mj) as source:
                self.pin_model = pin.buildModelFromMJCF(str(source))
        except Exception as exc:  # Pinocchio raises bare RuntimeErrors / ValueErrors
            reason = str(exc).replace(str(source), str(path))
            raise ConfigError(f"{path}: Pinocchio cannot build the model: {reason}") from None
        if (self.pin_model.nq, self.pin_model.nv) != (mj.nq, mj.nv):
            raise ConfigError(
                f"{path}: Pinocchio and MuJoCo disagree on the joints "
                f"(nq, nv) = {(self.pin_model.nq, self.pin_model.nv)} vs {(mj.nq, mj.nv)}"
            )
        mj_names = [mujoco.mj_id2name(mj, mujoco.mjtObj.mjOBJ_JOINT, j) for j in range(mj.njnt)]
        pin_names = list(self.pin_model.names)[1:]
        if all(mj_names) and pin_names != mj_names:
            raise ConfigError(
                f"{path}: Pinocchio orders the joints {pin_names}, MuJoCo {mj_names}; the "
                f"state x = [q, v] needs one order"
            )
        self._read_from_mujoco(mj)
        self.pin_data = self.pin_model.createData()
        self.nq, self.nv, self.nu = mj.nq, mj.nv, mj.nu
        self.n = self.nq + self.nv
        self.stiffness = np.array([mj.jnt_stiffness[mj.dof_jntid[i]] for i in range(mj.nv)])
        self.springref = mj.qpos_spring.copy()
        self.damping = np.asarray(self.pin_model.damping, dtype=float).copy()
        self.actuation = actuation_matrix(mj, path)
        self.A, self.B0 = self._linearize()
        self.is_linear = self._check_linear()

    def _read_from_mujoco(self, mj: mujoco.MjModel) -> None:
        """Gravity and the actuators' armature and damping, which Pinocchio does not read
        (each changed only where it differs: a model without them keeps Pinocchio's bits)."""
        gravity = np.array(mj.opt.gravity, dtype=float)
        if mj.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY:
            gravity = np.zeros(3)
        if not np.array_equal(self.pin_model.gravity.linear, gravity):
            self.pin_model.gravity.linear = gravity
        for a in range(mj.nu):
            if mj.actuator_trntype[a] != mujoco.mjtTrn.mjTRN_JOINT:
                continue
            dof = int(mj.jnt_dofadr[mj.actuator_trnid[a, 0]])
            gear2 = float(mj.actuator_gear[a, 0]) ** 2
            if mj.actuator_armature[a]:
                armature = self.pin_model.armature.copy()
                armature[dof] += gear2 * float(mj.actuator_armature[a])
                self.pin_model.armature = armature
            if mj.actuator_damping[a]:
                damping = self.pin_model.damping.copy()
                damping[dof] += gear2 * float(mj.actuator_damping[a])
                self.pin_model.damping = damping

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
