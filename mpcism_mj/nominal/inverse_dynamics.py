"""Inverse dynamics of a manipulator's nominal model, and bounds of its terms over a box.

The inner loop of Ferrara, Incremona & Magni (2013) linearises the arm by feedback:

    tau = M_hat(q) v + n_hat(q, qdot),   n_hat = C_hat(q, qdot) qdot + g_hat(q) - p_hat(q, qdot)

with M_hat, C_hat, g_hat from Pinocchio (one RNEA: rnea(q, qdot, v) = M_hat v + C_hat qdot +
g_hat) and p_hat the modelled passive forces (joint damping read by Pinocchio, springs from
MuJoCo's compiled model). On the nominal model qddot = v exactly: the decoupled double
integrators, A = [[0, I], [0, 0]], B = [0; I] (``DoubleIntegrator``), which is what the
schemes design their MPC and ISM on. On the plant qddot = v + eta, eta the matched
uncertainty (``mpcism_mj.control.inner_loop``).

``RigidBodyTerms`` evaluates M(q), g(q) and the Coriolis tensor Gamma(q) (c(q, qdot) =
C(q, qdot) qdot, c_j = qdot' Gamma_j qdot) of an MjModel; ``sample_box`` samples them on a
grid over the joint box (``joint_grid``; a joint they do not depend on, ``invariant_joints``,
gets one point). A sampled maximum is made a bound of the continuous maximum by adding the
largest change between neighbouring grid points along each joint (summed over the joints):
a point of the box is within half a grid step of a sample along every joint. Shapes: nq = nv
joints, nu = nv motors. Pinocchio/MuJoCo parity: ``mpcism_mj.nominal.parity``.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass, field
from itertools import repeat

import numpy as np
import pinocchio as pin

from mpcism_mj._memo import design_memo
from mpcism_mj._mujoco import mujoco
from mpcism_mj.nominal.pinocchio_model import NominalModel


@dataclass(frozen=True)
class DoubleIntegrator:
    """qddot = v per joint: the nominal the schemes see behind the inverse-dynamics loop.

    State x = [q, qdot] (n = 2 nq), input v (nq,) [rad/s^2]; the attributes the schemes read
    from ``NominalModel``: ``A`` (n, n), ``B0`` (n, nq), ``n``, ``nq``, ``nv``, ``nu``,
    ``springref`` (nq,) and ``is_linear``.
    """

    nq: int
    A: np.ndarray = field(init=False)
    B0: np.ndarray = field(init=False)
    springref: np.ndarray = field(init=False)
    is_linear: bool = True

    def __post_init__(self) -> None:
        nq = self.nq
        A = np.zeros((2 * nq, 2 * nq))
        A[:nq, nq:] = np.eye(nq)
        B = np.vstack([np.zeros((nq, nq)), np.eye(nq)])
        object.__setattr__(self, "A", A)
        object.__setattr__(self, "B0", B)
        object.__setattr__(self, "springref", np.zeros(nq))

    @property
    def nv(self) -> int:
        return self.nq

    @property
    def nu(self) -> int:
        return self.nq

    @property
    def n(self) -> int:
        return 2 * self.nq


class InverseDynamics:
    """u = S^-1 (M_hat(q) v + n_hat(q, qdot)) on the nominal (Pinocchio) model.

    ``nominal``: the Pinocchio model with the actuation S (nv, nu), one motor per joint
    (checked by the caller). ``command(x, v)``: x (n,) [rad, rad/s], v (nv,) [rad/s^2] -> the
    motor commands (nu,) [N m]; the returned array is reused by the next call.
    """

    def __init__(self, nominal: NominalModel) -> None:
        self.nq, self.nv = nominal.nq, nominal.nv
        self._model = nominal.pin_model
        self._data = nominal.pin_model.createData()  # its own: the nominal's stays free
        S = nominal.actuation
        self.dofs = np.array([int(np.flatnonzero(S[:, a])[0]) for a in range(S.shape[1])])
        self.gains = S[self.dofs, np.arange(S.shape[1])]
        self._damping = nominal.damping.copy()
        self._stiffness = nominal.stiffness.copy()
        self._springref = nominal.springref.copy()
        self._has_damping = bool(np.any(self._damping))
        self._has_spring = bool(np.any(self._stiffness))
        self._direct = bool(
            np.array_equal(self.dofs, np.arange(self.nv)) and np.all(self.gains == 1)
        )
        self._u = np.zeros(S.shape[1])
        ones = np.ones((self.nv, self.nv), dtype=bool)
        self._triangles = (np.triu(ones), np.triu(ones, 1))
        # The arm's hot path (one motor per joint, unit gear, damping, no spring), in floats:
        # (joint, damping, index of its velocity in x) per joint, u_j = d_j qd_j + tau_j.
        self._float_terms = None
        if self._direct and self._has_damping and not self._has_spring:
            self._float_terms = [(j, float(self._damping[j]), self.nq + j) for j in range(self.nv)]

    def torque(self, q: np.ndarray, qd: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Generalized force M_hat(q) v + n_hat(q, qdot): (nv,) [N m] (a new array)."""
        tau = pin.rnea(self._model, self._data, q, qd, v).copy()
        if self._has_damping:
            tau += self._damping * qd
        if self._has_spring:
            tau += self._stiffness * (q - self._springref)
        return tau

    def mass_matrix(self, q: np.ndarray) -> np.ndarray:
        """M_hat(q) in motor units (nu, nv): the torque per unit v (a new array)."""
        M = pin.crba(self._model, self._data, q)
        # crba fills the upper triangle: np.triu(M) + np.triu(M, 1).T, with the masks made once
        upper, strict = self._triangles
        M = np.where(upper, M, 0.0) + np.where(strict, M, 0.0).T
        return M[self.dofs] / self.gains[:, None]

    def mass_matrices(self, q: np.ndarray) -> np.ndarray:
        """``mass_matrix`` of every row of q (rows, nq): (rows, nu, nv) (a new array). One
        ``crba`` per row; the symmetrisation and the motor units as ``mass_matrix`` does them,
        elementwise over the rows (the same operations, so the same bits)."""
        M = np.empty((len(q), self.nv, self.nv))
        if len(q):  # crba returns a new array per call
            M[:] = list(map(pin.crba, repeat(self._model), repeat(self._data), q))
        upper, strict = self._triangles
        M = np.where(upper, M, 0.0) + np.swapaxes(np.where(strict, M, 0.0), 1, 2)
        return M[:, self.dofs] / self.gains[:, None]

    def commands(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Like ``command`` for a whole trace: x (rows, n), v (rows, nv) -> (rows, nu). One
        ``rnea`` per row; ``torque``'s passive terms and the motor units elementwise over the
        rows (``torque``'s operations row by row, so the same bits)."""
        nq = self.nq
        tau = np.empty((len(x), self.nv))
        if len(x):  # rnea returns a new array per call
            model, data = repeat(self._model), repeat(self._data)
            tau[:] = list(map(pin.rnea, model, data, x[:, :nq], x[:, nq:], v))
        if self._has_damping:
            tau += self._damping * x[:, nq:]
        if self._has_spring:
            tau += self._stiffness * (x[:, :nq] - self._springref)
        return tau[:, self.dofs] / self.gains

    def command(self, x: np.ndarray, v: np.ndarray) -> np.ndarray:
        """The motor commands (nu,) that realise qddot = v on the nominal model at x (n,)."""
        nq, u = self.nq, self._u
        qd = x[nq:]
        tau = pin.rnea(self._model, self._data, x[:nq], qd, v)  # M_hat v + C_hat qd + g_hat
        if self._float_terms is not None:  # what the NumPy path below does, entry by entry
            ts, xs = tau.tolist(), x.tolist()
            for j, damping, k in self._float_terms:
                u[j] = damping * xs[k] + ts[j]
            return u
        if not self._direct:
            u[:] = self.torque(x[:nq], qd, v)[self.dofs] / self.gains
            return u
        if self._has_damping:  # the hot path: one motor per joint, unit gear
            np.multiply(self._damping, qd, out=u)
            u += tau
        else:
            u[:] = tau
        if self._has_spring:
            u += self._stiffness * (x[:nq] - self._springref)
        return u


class RigidBodyTerms:
    """M(q) (nv, nv), g(q) (nv,) and the Coriolis tensor Gamma(q) (nv, nv, nv) of an MjModel.

    c(q, qdot) = C(q, qdot) qdot is quadratic in qdot: c_j = sum_kl Gamma_jkl qdot_k qdot_l,
    Gamma_j symmetric, found by polarisation from MuJoCo's bias force at qdot = e_k and
    e_k + e_l. Passive forces are not included (MuJoCo's qfrc_bias has none).
    """

    def __init__(self, model: mujoco.MjModel) -> None:
        self.model = model
        self.data = mujoco.MjData(model)
        self.nv = nv = model.nv
        self._M = np.zeros((model.nv, model.nv))
        self._bias = np.zeros(model.nv)
        self._qpos, self._qvel = self.data.qpos, self.data.qvel  # views, fetched once
        # The velocities of the polarisation: 0, e_k, then e_k + e_l (k < l), and the index
        # pairs (k, l) of the last ones.
        eye = np.eye(nv)
        self._pairs = [(k, j) for k in range(nv) for j in range(k + 1, nv)]
        self._velocities = np.vstack(
            [np.zeros((1, nv)), eye, *(eye[[k]] + eye[[j]] for k, j in self._pairs)]
        )
        self._biases = np.zeros((len(self._velocities), nv))
        # (velocity, output row) per evaluation, views made once: the loop in ``at`` is
        # 1 + nv (nv + 1) / 2 MuJoCo calls a point (29 for seven joints), its overhead counts.
        self._evaluations = list(zip(list(self._velocities), list(self._biases), strict=True))
        self._diagonal = np.arange(nv)
        self._pair_index = np.array(self._pairs, dtype=int).reshape(-1, 2).T

    def _position(self, q: np.ndarray) -> None:
        m, d = self.model, self.data
        self._qpos[:] = q
        self._qvel[:] = 0.0
        mujoco.mj_kinematics(m, d)
        mujoco.mj_comPos(m, d)

    def _bias_at(self, qd: np.ndarray) -> np.ndarray:
        m, d = self.model, self.data
        self._qvel[:] = qd
        mujoco.mj_comVel(m, d)
        mujoco.mj_rne(m, d, 0, self._bias)
        return self._bias.copy()

    def at(self, q: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(M(q), g(q), Gamma(q)) at the joint positions q (nq,)."""
        m, d, nv = self.model, self.data, self.nv
        self._position(q)
        mujoco.mj_crb(m, d)
        mujoco.mj_fullM(m, d, self._M)
        qvel, biases = self._qvel, self._biases
        com_vel, rne = mujoco.mj_comVel, mujoco.mj_rne
        for qd, row in self._evaluations:
            qvel[:] = qd
            com_vel(m, d)
            rne(m, d, 0, row)
        g = biases[0].copy()
        single = biases[1 : nv + 1] - g  # (nv, nv): c(e_k) per row k
        gamma = np.zeros((nv, nv, nv))
        k_index = self._diagonal
        gamma[:, k_index, k_index] = single.T
        if self._pairs:
            ks, js = self._pair_index
            both = biases[nv + 1 :] - g  # c(e_k + e_l) per pair
            # 0.5 ((both - single_k) - single_l): the polarisation, pair by pair
            cross = 0.5 * (both - single[ks] - single[js])
            gamma[:, ks, js] = cross.T
            gamma[:, js, ks] = cross.T
        return self._M.copy(), g, gamma


def joint_grid(
    q_bounds: np.ndarray, points: int, invariant: np.ndarray | None = None
) -> np.ndarray:
    """The grid over the joint box q_bounds (nq, 2): (points,) * nq + (nq,) positions.

    ``invariant`` (nq,) bool: joints on which M, g and Gamma do not depend
    (``invariant_joints``) get one point (the box's centre) instead of ``points``: the
    maxima over the box are the same, ``grid_bound`` adds no margin along them.
    """
    if invariant is None:
        invariant = np.zeros(len(q_bounds), dtype=bool)
    axes = [
        np.array([0.5 * (lo + hi)]) if fixed else np.linspace(lo, hi, points)
        for (lo, hi), fixed in zip(q_bounds, invariant, strict=True)
    ]
    return np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)


def invariant_joints(model: mujoco.MjModel) -> np.ndarray:
    """(nq,) bool: the joints M(q), g(q) and the Coriolis tensor do not depend on.

    The first joint of a chain (its body hangs from the world through fixed bodies only) moves
    the whole chain rigidly: a slide translates it, which changes neither its kinetic energy
    nor its potential energy's gradient; a hinge turns it about a fixed axis, which changes
    neither when the axis is parallel to gravity (or there is none). The Panda's first joint
    (vertical, at the base) is one; the planar arms' shoulders (horizontal axes) are not.
    """
    data = mujoco.MjData(model)
    mujoco.mj_kinematics(model, data)
    gravity = np.array(model.opt.gravity, dtype=float)
    if model.opt.disableflags & mujoco.mjtDisableBit.mjDSBL_GRAVITY:
        gravity = np.zeros(3)
    out = np.zeros(model.nq, dtype=bool)
    for j in range(model.njnt):
        b = int(model.jnt_bodyid[j])
        if model.body_jntnum[b] != 1 or model.body_weldid[model.body_parentid[b]] != 0:
            continue
        if model.jnt_type[j] == mujoco.mjtJoint.mjJNT_SLIDE:
            out[model.jnt_qposadr[j]] = True
        elif model.jnt_type[j] == mujoco.mjtJoint.mjJNT_HINGE:
            axis = data.xaxis[j]
            parallel = np.linalg.norm(np.cross(axis, gravity)) <= 1e-12 * np.linalg.norm(gravity)
            out[model.jnt_qposadr[j]] = bool(parallel)
    return out


def grid_bound(values: np.ndarray, nq: int) -> np.ndarray:
    """Bound of a quantity's continuous maximum from its samples on the joint grid.

    ``values``: (points,) * nq + shape; returns (shape) = the sampled maximum plus the
    largest change between grid neighbours along each joint, summed over the joints.
    """
    flat = values.reshape(-1, *values.shape[nq:])
    bound = flat.max(axis=0)
    for axis in range(nq):
        if values.shape[axis] > 1:
            step = np.abs(np.diff(values, axis=axis))
            bound = bound + step.reshape(-1, *values.shape[nq:]).max(axis=0)
    return bound


@dataclass(frozen=True)
class BoxSamples:
    """M, g, Gamma of one model on the joint grid: (points,) * nq + (nv, nv) etc."""

    M: np.ndarray
    g: np.ndarray
    gamma: np.ndarray


@design_memo
def sample_box(model: mujoco.MjModel, grid: np.ndarray) -> BoxSamples:
    """M(q), g(q), Gamma(q) of ``model`` at every point of ``grid`` ((points,) * nq + (nq,))."""
    terms = RigidBodyTerms(model)
    shape = grid.shape[:-1]
    nv = model.nv
    M = np.zeros((*shape, nv, nv))
    g = np.zeros((*shape, nv))
    gamma = np.zeros((*shape, nv, nv, nv))
    for index in itertools.product(*(range(s) for s in shape)):
        M[index], g[index], gamma[index] = terms.at(grid[index])
    return BoxSamples(M, g, gamma)


def quadratic_bound(gamma: np.ndarray, qd_max: np.ndarray) -> np.ndarray:
    """|c_j| <= sum_kl |Gamma_jkl| qd_max_k qd_max_l for |qdot| <= qd_max (nv,): (..., nv)."""
    return np.einsum("...jkl,k,l->...j", np.abs(gamma), qd_max, qd_max)
