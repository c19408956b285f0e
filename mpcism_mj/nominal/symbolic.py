"""The nominal model's rigid-body dynamics in CasADi: a recursive Newton-Euler over Pinocchio.

The pip wheel of Pinocchio has no CasADi bindings, so the recursion is written here once,
over the parameters of the Pinocchio model that ``NominalModel`` builds from the MJCF (the
same model the inverse dynamics uses): the joint placements ``model.jointPlacements``, the
body inertias ``model.inertias``, the joints' motion subspaces, ``model.gravity`` and
``model.armature``. Spatial vectors in Pinocchio's convention, linear part first: a motion
(v, w), a force (f, n); every quantity in the joint's local frame.

RNEA (Featherstone 2008, Table 5.1), for the joints i = 1..nj with parent lambda(i):

    X_i   = placement_i * XJ(q_i)                 (parent <- i; XJ a rotation or a slide)
    v_i   = X_i^-1 v_lambda + S_i qd_i
    a_i   = X_i^-1 a_lambda + S_i qdd_i + v_i x S_i qd_i,      a_0 = -gravity
    f_i   = I_i a_i + v_i x* I_i v_i
    tau_i = S_i' f_i + armature_i qdd_i,          f_lambda += X_i f_i   (backwards)

so ``rnea(q, qd, qdd)`` is ``pin.rnea``: M(q) qdd + b(q, qd), armature included in M.
``mass_matrix(q)`` is its Jacobian in qdd (exact: rnea is affine in qdd), ``bias(q, qd)``
its value at qdd = 0, and ``forward(q, qd, tau)`` = M^-1 (tau - b) is ``pin.aba``.

The nominal vector field of (2) adds the actuation S (nv, nu) and the modelled passive
forces p(q, qd) = -K (q - q_ref) - D qd (joint stiffness from MuJoCo, damping from
Pinocchio), as ``NominalModel.f`` does:

    x = [q, qd],   x' = f(x, u) = [qd, M(q)^-1 (S u + p(q, qd) - b(q, qd))]

Joints: one degree of freedom each (hinge or slide, any axis); others are refused.
"""

from __future__ import annotations

import casadi as ca
import numpy as np
import pinocchio as pin

from mpcism_mj.errors import ConfigError
from mpcism_mj.nominal.pinocchio_model import NominalModel


def _rotation(axis: np.ndarray, angle):
    """Rodrigues: the rotation by ``angle`` about the unit ``axis`` (3,), a 3x3 expression."""
    k = ca.DM(
        np.array([[0.0, -axis[2], axis[1]], [axis[2], 0.0, -axis[0]], [-axis[1], axis[0], 0.0]])
    )
    return ca.DM.eye(3) + ca.sin(angle) * k + (1.0 - ca.cos(angle)) * ca.mtimes(k, k)


class _Joint:
    """One joint of the tree: parent index, fixed placement, axis, kind, body inertia."""

    def __init__(self, model: pin.Model, data: pin.Data, i: int) -> None:
        joint = model.joints[i]
        if joint.nq != 1 or joint.nv != 1:
            raise ConfigError(
                f"the symbolic dynamics handle one-dof joints only; joint "
                f"'{model.names[i]}' is {joint.shortname()} (nq = {joint.nq}, nv = {joint.nv})"
            )
        S = np.asarray(data.joints[i].S, dtype=float).ravel()
        linear, angular = S[:3], S[3:]
        if np.linalg.norm(angular) > 0 and np.linalg.norm(linear) == 0:
            self.revolute, self.axis = True, angular
        elif np.linalg.norm(linear) > 0 and np.linalg.norm(angular) == 0:
            self.revolute, self.axis = False, linear
        else:
            raise ConfigError(
                f"the symbolic dynamics handle hinges and slides; joint '{model.names[i]}' "
                f"({joint.shortname()}) is neither"
            )
        self.parent = int(model.parents[i])
        self.idx = int(joint.idx_v)
        placement = model.jointPlacements[i]
        self.R0 = np.asarray(placement.rotation, dtype=float).copy()
        self.p0 = np.asarray(placement.translation, dtype=float).copy()
        inertia = model.inertias[i]
        self.mass = float(inertia.mass)
        self.com = np.asarray(inertia.lever, dtype=float).copy()
        self.inertia_com = np.asarray(inertia.inertia, dtype=float).copy()  # about the CoM
        self.S = S


class SymbolicDynamics:
    """CasADi expressions and Functions of the nominal model (module docstring).

    ``nominal``: the ``NominalModel`` (its Pinocchio model, actuation, damping, springs).
    Methods take and return CasADi SX or MX expressions (column vectors); the Functions
    ``rnea_function``, ``mass_function``, ``bias_function``, ``aba_function`` and
    ``dynamics_function`` are the same in SX, for NumPy inputs or other expressions.
    Shapes: q, qd, qdd, tau (nv,); u (nu,); x (2 nv,) = [q, qd].
    """

    def __init__(self, nominal: NominalModel) -> None:
        model = nominal.pin_model
        if model.nq != model.nv:
            raise ConfigError(f"the symbolic dynamics need nq = nv, got {model.nq}, {model.nv}")
        data = model.createData()
        pin.forwardKinematics(model, data, pin.neutral(model), np.zeros(model.nv))
        self.nq = self.nv = model.nv
        self.nu = nominal.nu
        self.joints = [_Joint(model, data, i) for i in range(1, model.njoints)]
        gravity = model.gravity
        self.gravity_linear = np.asarray(gravity.linear, dtype=float).copy()
        self.gravity_angular = np.asarray(gravity.angular, dtype=float).copy()
        self.armature = np.asarray(model.armature, dtype=float).copy()
        self.actuation = np.asarray(nominal.actuation, dtype=float).copy()
        self.damping = np.asarray(nominal.damping, dtype=float).copy()
        self.stiffness = np.asarray(nominal.stiffness, dtype=float).copy()
        self.springref = np.asarray(nominal.springref, dtype=float).copy()
        q, qd, qdd = (ca.SX.sym(name, self.nv) for name in ("q", "qd", "qdd"))
        tau, u = ca.SX.sym("tau", self.nv), ca.SX.sym("u", self.nu)
        x = ca.SX.sym("x", 2 * self.nv)
        self.rnea_function = ca.Function(
            "rnea", [q, qd, qdd], [self.rnea(q, qd, qdd)], ["q", "qd", "qdd"], ["tau"]
        )
        self.mass_function = ca.Function("crba", [q], [self.mass_matrix(q)], ["q"], ["M"])
        self.bias_function = ca.Function("bias", [q, qd], [self.bias(q, qd)], ["q", "qd"], ["b"])
        self.aba_function = ca.Function(
            "aba", [q, qd, tau], [self.forward(q, qd, tau)], ["q", "qd", "tau"], ["qdd"]
        )
        self.dynamics_function = ca.Function(
            "f", [x, u], [self.dynamics(x, u)], ["x", "u"], ["xdot"]
        )

    def _placement(self, joint: _Joint, qi):
        """(R, p) of X_i = placement_i * XJ(q_i): parent <- joint frame."""
        R0, p0 = ca.DM(joint.R0), ca.DM(joint.p0)
        if joint.revolute:
            return ca.mtimes(R0, _rotation(joint.axis, qi)), p0
        return R0, p0 + ca.mtimes(R0, ca.DM(joint.axis)) * qi

    def rnea(self, q, qd, qdd):
        """tau = M(q) qdd + b(q, qd) (nv,): Pinocchio's ``rnea``, armature included."""
        nv = self.nv
        frames, velocities, forces = [], [], []
        for j in self.joints:
            R, p = self._placement(j, q[j.idx])
            if j.parent == 0:
                v_par = (ca.DM.zeros(3), ca.DM.zeros(3))
                a_par = (ca.DM(-self.gravity_linear), ca.DM(-self.gravity_angular))
            else:
                v_par, a_par = velocities[j.parent - 1]
            Rt = R.T
            # X^-1 m for a motion m = (v, w) given in the parent: (R'(v - p x w), R' w)
            v_lin = ca.mtimes(Rt, v_par[0] - ca.cross(p, v_par[1]))
            v_ang = ca.mtimes(Rt, v_par[1])
            a_lin = ca.mtimes(Rt, a_par[0] - ca.cross(p, a_par[1]))
            a_ang = ca.mtimes(Rt, a_par[1])
            S_lin, S_ang = ca.DM(j.S[:3]), ca.DM(j.S[3:])
            vj_lin, vj_ang = S_lin * qd[j.idx], S_ang * qd[j.idx]
            v_lin, v_ang = v_lin + vj_lin, v_ang + vj_ang
            # v x (S qd): (w x vj_lin + v x vj_ang, w x vj_ang)
            a_lin = a_lin + S_lin * qdd[j.idx] + ca.cross(v_ang, vj_lin) + ca.cross(v_lin, vj_ang)
            a_ang = a_ang + S_ang * qdd[j.idx] + ca.cross(v_ang, vj_ang)
            f = self._inertia_times(j, a_lin, a_ang)
            h = self._inertia_times(j, v_lin, v_ang)
            # v x* h: (w x h_f, w x h_n + v x h_f)
            f_lin = f[0] + ca.cross(v_ang, h[0])
            f_ang = f[1] + ca.cross(v_ang, h[1]) + ca.cross(v_lin, h[0])
            frames.append((R, p))
            velocities.append(((v_lin, v_ang), (a_lin, a_ang)))
            forces.append([f_lin, f_ang])
        tau = [None] * nv
        for k in range(len(self.joints) - 1, -1, -1):
            j = self.joints[k]
            f_lin, f_ang = forces[k]
            tau[j.idx] = ca.dot(ca.DM(j.S[:3]), f_lin) + ca.dot(ca.DM(j.S[3:]), f_ang)
            tau[j.idx] += self.armature[j.idx] * qdd[j.idx]
            if j.parent > 0:
                R, p = frames[k]
                # X f for a force (f, n): (R f, R n + p x R f)
                Rf = ca.mtimes(R, f_lin)
                forces[j.parent - 1][0] += Rf
                forces[j.parent - 1][1] += ca.mtimes(R, f_ang) + ca.cross(p, Rf)
        return ca.vertcat(*tau)

    @staticmethod
    def _inertia_times(joint: _Joint, lin, ang):
        """I m for a spatial inertia (mass, CoM c, I_c) and a motion (v, w):
        f = m (v - c x w), n = I_c w + c x f."""
        c = ca.DM(joint.com)
        f = joint.mass * (lin - ca.cross(c, ang))
        n = ca.mtimes(ca.DM(joint.inertia_com), ang) + ca.cross(c, f)
        return f, n

    def mass_matrix(self, q):
        """M(q) (nv, nv), armature included: the Jacobian of ``rnea`` in qdd."""
        qdd = ca.SX.sym("qdd", self.nv) if isinstance(q, ca.SX) else ca.MX.sym("qdd", self.nv)
        zero = ca.DM.zeros(self.nv)
        tau = self.rnea(q, zero, qdd)
        M = ca.jacobian(tau, qdd)
        return ca.substitute(M, qdd, zero)  # exact: tau is affine in qdd

    def bias(self, q, qd):
        """b(q, qd) = C(q, qd) qd + g(q) (nv,)."""
        return self.rnea(q, qd, ca.DM.zeros(self.nv))

    def forward(self, q, qd, tau):
        """qdd = M(q)^-1 (tau - b(q, qd)) (nv,): Pinocchio's ``aba`` with generalized forces
        tau."""
        return ca.solve(self.mass_matrix(q), tau - self.bias(q, qd))

    def passive(self, q, qd):
        """p(q, qd) = -K (q - q_ref) - D qd (nv,): the modelled springs and dampers."""
        out = -ca.DM(self.damping) * qd
        if np.any(self.stiffness):
            out -= ca.DM(self.stiffness) * (q - ca.DM(self.springref))
        return out

    def acceleration(self, x, u):
        """The nominal qdd (nv,) at x = [q, qd] under the motor commands u (nu,)."""
        q, qd = x[: self.nq], x[self.nq :]
        return self.forward(q, qd, ca.mtimes(ca.DM(self.actuation), u) + self.passive(q, qd))

    def dynamics(self, x, u):
        """x' = f(x, u) (2 nv,) of the nominal model (2): ``NominalModel.f``."""
        return ca.vertcat(x[self.nq :], self.acceleration(x, u))


def rk4(f: ca.Function, x, u, period: float, substeps: int = 1):
    """x after ``period`` [s] under the held u: ``substeps`` classical Runge-Kutta steps of
    the vector field f(x, u)."""
    h = period / substeps
    for _ in range(substeps):
        k1 = f(x, u)
        k2 = f(x + 0.5 * h * k1, u)
        k3 = f(x + 0.5 * h * k2, u)
        k4 = f(x + h * k3, u)
        x = x + (h / 6.0) * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    return x


__all__ = ["SymbolicDynamics", "rk4"]
