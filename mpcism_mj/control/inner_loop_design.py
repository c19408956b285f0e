"""The manipulator's inner-loop design: eta's bound over the box, the v box, the U_max checks.

Ferrara, Incremona & Magni (2013), docs/manipulator.md. The scheme is designed on the double
integrators qddot = v; the runtime (``mpcism_mj.control.inner_loop``) applies the torques
tau = M_hat(q) v + n_hat(q, qdot). On the plant, M(q) qddot + n(q, qdot) + D qdot + f = tau
(M, n with the payload, D the extra damping, f the joint friction, unknown to the model), so

    qddot = v + eta,   eta = -M(q)^-1 (dM(q) v + dn(q, qdot) + D qdot + f),

dM = M - M_hat, dn = n - n_hat (the payload): the matched uncertainty, in v units.

The design (``design``, at build time; docs/manipulator.md gives the derivation) reads only
the belief (``[assume]``) and the nominal model, never the truth:

* The v box |v_j| <= v_bar_j keeps the true torque limits on the reachable states: with
  M_bar = max over the joint box of |M_hat(q)| (entrywise) and n_bar_j = max |n_hat_j| over the
  joint box and |qdot| <= qd_max (gravity + Coriolis + modelled passive forces),
  sum_k M_bar_jk v_bar_k + n_bar_j <= tau_max_j. ``inner_loop.v_max`` given: checked; else
  the box leaving the MPC the most after eta (max-min of v_bar_j - eta_bar_j, a linear
  programme, ``_largest_share_box``). v is v_MPC + v_ISM: the MPC gets v_bar - U_max (18).
* eta's bound (the disturbance ``Bounds`` the scheme sees, in v units): friction and damping
  through |Mp^-1|, the input-gain error |Mp^-1 dM| v_bar, the payload's gravity and Coriolis
  through Mp^-1, for every payload up to ``assume.payload_mass`` (``EtaBound``); and its
  change between two ISM steps (the multirate design's Delta_m).

All bounds are maxima over a grid of the joint box plus the grid-neighbour margin
(``mpcism_mj.nominal.inverse_dynamics.grid_bound``).
"""

from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import scipy.optimize

from mpcism_mj.config import Config
from mpcism_mj.control.belief import Belief
from mpcism_mj.control.guarantees import residual_bound
from mpcism_mj.control.reference import Reference
from mpcism_mj.errors import ConfigError, how_many
from mpcism_mj.nominal.inverse_dynamics import (
    DoubleIntegrator,
    grid_bound,
    invariant_joints,
    joint_grid,
    quadratic_bound,
    sample_box,
)
from mpcism_mj.nominal.pinocchio_model import NominalModel
from mpcism_mj.plant.disturbances import Bounds
from mpcism_mj.plant.mjcf import ModelInfo
from mpcism_mj.plant.mujoco_plant import PlantModel
from mpcism_mj.rates import Schedule


def _per_joint(key: str, values: tuple[float, ...], nq: int) -> np.ndarray:
    if len(values) == 1:
        return np.full(nq, float(values[0]))
    if len(values) != nq:
        raise ConfigError(f"{key} must have {how_many(nq, 'joint')}, got {len(values)}")
    return np.array(values, dtype=float)


@dataclass(frozen=True)
class InnerLoopDesign:
    """What the build needs from the inner-loop design, and what the run reports of it.

    Shapes: nq joints = m motors. Units: v [rad/s^2], torques [N m], masses [kg].
    """

    model: DoubleIntegrator  # the nominal the scheme is designed on
    nominal: NominalModel  # the Pinocchio model the inverse dynamics uses
    v_bounds: np.ndarray  # (m, 2) the v box for v = v_MPC + v_ISM
    bounds: Bounds  # eta's bounds (v units) and the unmatched ones, for the scheme's design
    u_bounds: np.ndarray  # (m, 2) true torque limits (actuator units)
    mass_bound: np.ndarray  # (nv, nv) M_bar
    bias_bound: np.ndarray  # (nv,) n_bar
    payload_bound: float  # [kg]
    sign_ism_gamma: float  # a sampled sign ISM's worst one-period residual (reported, docs)
    open_loop_gamma: float  # eta's effect over one period without the ISM (reported)
    outer: str  # 'scheme' or 'pd'
    pd_kp: np.ndarray  # (nq,)
    pd_kd: np.ndarray  # (nq,)
    path: Path  # the MJCF the nominal model was built from
    plant_model: PlantModel  # how the design loads it (actuation, payload site)
    samples: Any  # the nominal M, g, Coriolis on the joint grid (``sample_box``)
    grid: np.ndarray  # the joint grid
    qd_max: np.ndarray  # (nv,) the velocity bounds [rad/s]
    x_bounds: np.ndarray  # (n, 2) the true state bounds [lo, hi] (the run's joint metrics)

    @property
    def eta_bound(self) -> np.ndarray:
        return self.bounds.matched

    def eta_for(self, payload: float, friction: np.ndarray, damping: np.ndarray) -> np.ndarray:
        """eta's bound (nv,) [rad/s^2] over the box for one plant: ``payload`` [kg] at the
        payload site, joint ``friction`` [N m] and extra ``damping`` [N m s/rad] (nv,), at the
        design's v box; the truth's, for ``within_assumption``."""
        rate = np.asarray(friction, dtype=float) + np.asarray(damping, dtype=float) * self.qd_max
        eta = EtaBound(
            self.plant_model, self.samples, self.grid, payload, rate, self.qd_max, (1.0,)
        )
        return eta.at(self.v_bounds[:, 1])

    def describe(self) -> dict[str, Any]:
        """JSON-able design numbers for metrics.json (prefix ``inner_loop_``)."""
        return {
            "inner_loop_v_max": self.v_bounds[:, 1].tolist(),
            "inner_loop_eta_bound": self.eta_bound.tolist(),
            "inner_loop_eta_change_bound": np.asarray(self.bounds.matched_change).tolist(),
            "inner_loop_bias_bound": self.bias_bound.tolist(),
            "inner_loop_mass_bound": self.mass_bound.tolist(),
            "inner_loop_payload_bound": self.payload_bound,
            "inner_loop_sign_ism_gamma": self.sign_ism_gamma,
            "inner_loop_open_loop_gamma": self.open_loop_gamma,
        }


def one_line(message: str) -> str:
    """A message on one line: Pinocchio's parser errors carry the C++ location over several
    lines ("From file: ... message:\n<what>"); keep the first line and the what."""
    lines = [line.strip() for line in message.splitlines() if line.strip()]
    if len(lines) <= 1:
        return message
    if "message:" in lines:
        what = " ".join(lines[lines.index("message:") + 1 :])
        head = lines[0].split("From file:")[0].rstrip(": ")
        return f"{head}: {what}"
    return " ".join(lines)


def fully_actuated(info: ModelInfo) -> bool:
    """One motor per joint: nu = nv and every joint driven by exactly one actuator."""
    dofs = sorted(int(np.flatnonzero(info.S[:, a])[0]) for a in range(info.nu))
    return info.nu == info.nv and dofs == list(range(info.nv))


def check_actuators(info: ModelInfo, path: Path) -> None:
    """One motor per joint (``fully_actuated``), or a ConfigError saying why it is needed."""
    if not fully_actuated(info):
        dofs = sorted(int(np.flatnonzero(info.S[:, a])[0]) for a in range(info.nu))
        raise ConfigError(
            f"{path}: the inverse-dynamics inner loop needs one motor per joint; the model has "
            f"{info.nu} actuator(s) on dofs {dofs} for {info.nv} joint(s): it is not fully "
            f"actuated, and its nonlinear dynamics cannot be made the double integrators the "
            f"linear QP MPC is designed on"
        )


def _ism_umax(config: Config, m: int) -> np.ndarray:
    values = config.ism.Umax
    if len(values) not in (1, m):
        raise ConfigError(f"ism.Umax must have {how_many(m, 'input')}, got {len(values)}")
    return np.full(m, values[0]) if len(values) == 1 else np.array(values, dtype=float)


def design(
    config: Config,
    path: Path,
    info: ModelInfo,
    nominal: NominalModel,
    x_bounds: np.ndarray,
    u_bounds: np.ndarray,
    reference: Reference,
    torque_bounds: Bounds,
    schedule: Schedule,
    belief: Belief,
) -> InnerLoopDesign:
    """The inner-loop design of the module docstring; a ConfigError for bad input.

    ``torque_bounds``: the design's bounds (``control.belief.design_bounds``: the matched
    torque the design assumes, friction included, in actuator units; the unmatched bound on
    the position derivatives); ``belief``: the declared payload and damping.
    """
    cfg = config.inner_loop
    check_actuators(info, path)
    nq = nv = info.nv
    q_box = x_bounds[:nq]
    qd_max = np.max(np.abs(x_bounds[nq:]), axis=1)
    # The MJCF as the plant reads it (servos converted with plant.actuation = "torque"),
    # without the plant's changes; its parity with Pinocchio was checked by the build.
    plant_model = PlantModel(path, config.plant.actuation, config.plant.payload_site)
    mj = plant_model.load()
    belief.need("payload_mass", "damping", why="eta's bound, the v box")
    payload = belief.payload_mass
    dofs = np.array([int(np.flatnonzero(info.S[:, a])[0]) for a in range(info.nu)])
    gains = np.abs(info.S[dofs, np.arange(info.nu)])
    tau_max = np.zeros(nv)
    tau_max[dofs] = gains * np.minimum(-u_bounds[:, 0], u_bounds[:, 1])

    grid = joint_grid(q_box, cfg.grid, invariant_joints(mj))
    hat = sample_box(mj, grid)
    # n_hat: gravity, Coriolis at |qdot| <= qd_max, modelled damping and springs.
    spring = nominal.stiffness * np.max(np.abs(q_box - nominal.springref[:, None]), axis=1)
    n_samples = np.abs(hat.g) + quadratic_bound(hat.gamma, qd_max)
    bias_bound = grid_bound(n_samples, nq) + np.abs(nominal.damping) * qd_max + np.abs(spring)
    mass_bound = grid_bound(np.abs(hat.M), nq)
    slack = tau_max - bias_bound
    if np.any(slack <= 0):
        j = int(np.argmin(slack))
        raise ConfigError(
            f"constraints.u_max: the torque limit {tau_max[j]:g} N m of joint "
            f"'{info.state_names[j].split()[0]}' does not cover the nominal bias forces "
            f"(gravity, Coriolis at the velocity bound, modelled damping) of up to "
            f"{bias_bound[j]:.4g} N m over the joint box; lower the velocity bound in "
            f"constraints.x_max or raise the limit"
        )
    # f_bar: the disturbances' matched torque bound (the friction's frictionloss, a user's)
    friction = np.zeros(nv)
    friction[dofs] = gains * np.asarray(torque_bounds.matched, dtype=float)
    damping = belief.damping
    eta = EtaBound(plant_model, hat, grid, payload, friction + damping * qd_max, qd_max)
    if cfg.v_max:
        v_bar = _per_joint("inner_loop.v_max", cfg.v_max, nq)
        need = mass_bound @ v_bar + bias_bound
        over = need > tau_max * (1 + 1e-12)
        if over.any():
            j = int(np.flatnonzero(over)[0])
            raise ConfigError(
                f"inner_loop.v_max: the box {v_bar.tolist()} rad/s^2 needs up to "
                f"{need[j]:.4g} N m on joint '{info.state_names[j].split()[0]}' over the "
                f"reachable states, more than its limit {tau_max[j]:g} N m"
            )
    else:
        v_bar = _largest_share_box(mass_bound, slack, eta, info.state_names)
    eta_bar = eta.at(v_bar)
    if config.ism.enabled and cfg.outer == "scheme":
        Umax = _ism_umax(config, nq)
        if np.any(Umax >= v_bar):
            j = int(np.flatnonzero(Umax >= v_bar)[0])
            raise ConfigError(
                f"ism.Umax must be < the v box {v_bar[j]:.4g} rad/s^2 of joint "
                f"'{info.state_names[j].split()[0]}' (inner_loop.v_max, from the torque "
                f"limits), got {Umax[j]:g}: the MPC would have no input left (18)"
            )
    change = eta.change(v_bar, eta_bar, friction, damping, schedule.dt)
    unmatched = np.asarray(torque_bounds.unmatched, dtype=float)
    eta_bounds = Bounds(eta_bar, unmatched, change, kind="custom")

    model = DoubleIntegrator(nq)
    sign_gamma, open_gamma = _residuals(config, model, schedule, eta_bar, v_bar, unmatched)
    return InnerLoopDesign(
        model=model,
        nominal=nominal,
        v_bounds=np.column_stack([-v_bar, v_bar]),
        bounds=eta_bounds,
        u_bounds=np.asarray(u_bounds, dtype=float),
        mass_bound=mass_bound,
        bias_bound=bias_bound,
        payload_bound=float(payload),
        sign_ism_gamma=sign_gamma,
        open_loop_gamma=open_gamma,
        outer=cfg.outer,
        pd_kp=_per_joint("inner_loop.pd_kp", cfg.pd_kp, nq),
        pd_kd=_per_joint("inner_loop.pd_kd", cfg.pd_kd, nq),
        path=path,
        plant_model=plant_model,
        samples=hat,
        grid=grid,
        qd_max=qd_max,
        x_bounds=x_bounds,
    )


def _residuals(
    config: Config,
    model: DoubleIntegrator,
    schedule: Schedule,
    eta_bar: np.ndarray,
    v_bar: np.ndarray,
    unmatched: np.ndarray,
) -> tuple[float, float]:
    """Two one-period residual bounds on the double integrators, reported with the design.

    Without the ISM, eta acts on the velocities: gamma_open = sum_j eta_bar_j
    int_0^T |e^{A s} B e_j| ds (+ the unmatched part), ``residual_bound``. A sign ISM sampled
    every tau with U_max >= eta_bar keeps Sigma = qdot - phi within tau (U_max + eta_bar) of
    0, so over one period the velocity residual is at most 2 tau (U_max + eta_bar) per
    joint, the position residual T times that plus the integrator's 0.5 T dt v_bar and
    the unmatched T w_u; gamma_sign is their Euclidean norm (0 with the ISM off).
    """
    T, dt = schedule.mpc_period, schedule.dt
    nq = model.nq
    rate = np.concatenate([unmatched, eta_bar])
    open_loop = residual_bound(model.A, rate, T)
    if not config.ism.enabled:
        return 0.0, open_loop
    band = 2.0 * schedule.ism_period * (_ism_umax(config, nq) + eta_bar)
    position = T * band + 0.5 * T * dt * v_bar + T * unmatched
    return float(np.sqrt(np.sum(band**2) + np.sum(position**2))), open_loop


PAYLOAD_FRACTIONS = (0.0, 0.25, 0.5, 0.75, 1.0)  # of the design bound, where eta is bounded


class EtaBound:
    """eta's bound over the box, for every payload p in [0, payload_bound].

    For each p of ``PAYLOAD_FRACTIONS`` x the bound (Mp = M_hat + dM the mass matrix with p at
    the tip, dg, dGamma the gravity and Coriolis terms p adds, r = f_bar + D qd_max):

        |eta_j| <= sum_k |Mp^-1|_jk r_k + |Mp^-1 dM|_jk v_bar_k + |Mp^-1 dg|_j
                   + sum_kl |Mp^-1 dGamma|_jkl qd_max_k qd_max_l

    at every grid point q, then ``grid_bound`` over the box; the maximum over the payloads.
    Friction and velocity range over boxes independent of q, so each term is the exact
    maximum at a q; gravity enters signed (a function of q). ``linear`` gives, per payload,
    a (nv,) + A (nv, nv) with eta_bar(v_bar) <= a + A v_bar (the maximum of a sum is at most
    the sum of the maxima), for choosing the v box by a linear programme.
    """

    def __init__(
        self,
        model: PlantModel,
        hat,
        grid: np.ndarray,
        payload: float,
        rate: np.ndarray,
        qd_max: np.ndarray,
        fractions: tuple[float, ...] = PAYLOAD_FRACTIONS,
    ) -> None:
        self.nq = grid.ndim - 1
        self.spacing = [
            float(np.ptp(grid[..., j])) / max(grid.shape[j] - 1, 1) for j in range(self.nq)
        ]
        self.qd_max = qd_max
        self.terms = []  # per payload: (fixed samples, gain samples, |Mp^-1| samples, gravity)
        base = model.load() if payload > 0 else None  # compiled once for every payload
        for fraction in fractions if payload > 0 else (0.0,):
            loaded = hat
            if fraction:
                loaded = model.samples(fraction * payload, grid, base)
            inv = np.linalg.inv(loaded.M)
            abs_inv = np.abs(inv)
            gain = np.abs(np.einsum("...jk,...kl->...jl", inv, loaded.M - hat.M))
            gravity = np.einsum("...jk,...k->...j", inv, loaded.g - hat.g)
            dgamma = np.einsum("...jk,...kab->...jab", inv, loaded.gamma - hat.gamma)
            fixed = (
                np.einsum("...jk,k->...j", abs_inv, rate)
                + np.abs(gravity)
                + quadratic_bound(dgamma, qd_max)
            )
            self.terms.append((fixed, gain, abs_inv, gravity))

    def at(self, v_bar: np.ndarray) -> np.ndarray:
        """eta_bar (nv,) [rad/s^2] for the v box |v| <= v_bar (nv,)."""
        bounds = [
            grid_bound(fixed + np.einsum("...jk,k->...j", gain, v_bar), self.nq)
            for fixed, gain, _, _ in self.terms
        ]
        return np.max(bounds, axis=0)

    def linear(self) -> list[tuple[np.ndarray, np.ndarray]]:
        """Per payload (a (nv,), A (nv, nv)): eta_bar(v_bar) <= a + A v_bar."""
        return [
            (grid_bound(fixed, self.nq), grid_bound(gain, self.nq))
            for fixed, gain, _, _ in self.terms
        ]

    def change(
        self,
        v_bar: np.ndarray,
        eta_bar: np.ndarray,
        friction: np.ndarray,
        damping: np.ndarray,
        dt: float,
    ) -> np.ndarray:
        """Bound of eta's change over one physics step (nv,): a friction reversal
        2 |Mp^-1| f, a jump of v by 2 v_bar through |Mp^-1 dM|, the damping over one step of
        acceleration (|qddot| <= v_bar + eta_bar) and the drift of the gravity term at the
        velocity bound."""
        out = np.zeros_like(eta_bar)
        for _, gain, abs_inv, gravity in self.terms:
            inv_bar, gain_bar = grid_bound(abs_inv, self.nq), grid_bound(gain, self.nq)
            drift = np.zeros_like(eta_bar)
            for j in range(self.nq):
                if gravity.shape[j] > 1:
                    slope = np.abs(np.diff(gravity, axis=j)).reshape(-1, gravity.shape[-1])
                    drift += slope.max(axis=0) / self.spacing[j] * self.qd_max[j] * dt
            per_step = (
                2.0 * inv_bar @ friction
                + gain_bar @ (2.0 * v_bar)
                + inv_bar @ (damping * (v_bar + eta_bar) * dt)
                + drift
            )
            out = np.maximum(out, per_step)
        return out


def _largest_share_box(
    mass_bound: np.ndarray, slack: np.ndarray, eta: EtaBound, names: tuple[str, ...]
) -> np.ndarray:
    """The v box leaving the MPC the most after the ISM's share: max t over v_bar with
    M_bar v_bar <= tau_max - n_bar (the torque rows) and v_bar_j - (a + A v_bar)_j >= t for
    every payload (eta's linear bound), a linear programme in (v_bar, t)."""
    nv = slack.size
    rows, rhs = [np.hstack([mass_bound, np.zeros((nv, 1))])], [slack]
    for a, A in eta.linear():
        rows.append(np.hstack([A - np.eye(nv), np.ones((nv, 1))]))
        rhs.append(-a)
    cost = np.zeros(nv + 1)
    cost[-1] = -1.0
    res = scipy.optimize.linprog(
        cost,
        A_ub=np.vstack(rows),
        b_ub=np.concatenate(rhs),
        bounds=[(0, None)] * nv + [(None, None)],
        method="highs",
    )
    if res.status != 0 or res.x[-1] <= 0:
        share = res.x[-1] if res.status == 0 else float("nan")
        raise ConfigError(
            f"constraints.u_max: no v box within the torque limits covers eta's bound and "
            f"leaves the MPC any input (best share {share:.4g} rad/s^2 on "
            f"{[n.split()[0] for n in names[:nv]]}); raise the torque limits, lower the "
            f"velocity bounds in constraints.x_max or the design payload "
            f"assume.payload_mass"
        )
    return res.x[:nv]


__all__ = [
    "PAYLOAD_FRACTIONS",
    "EtaBound",
    "InnerLoopDesign",
    "PlantModel",
    "check_actuators",
    "design",
    "fully_actuated",
    "one_line",
]
