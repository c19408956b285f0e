"""The sections of a controller file that make the plant and the run.

``[plant]``, ``[disturbance]``, ``[sensing]`` and ``[actuation]`` make the plant (the truth:
the design never reads them); ``[sim]``, ``[rates]``, ``[constraints]``, ``[reference]`` and
``[video]`` set up the run. Each is a frozen dataclass checked in ``__post_init__``
(``mpcism_mj.config.fields``); the keys and their units are in README.md and docs/*.md.
"""

from __future__ import annotations

from dataclasses import dataclass

from mpcism_mj.config.fields import (
    nonnegative,
    nonnegative_channels,
    one_of,
    positive,
    whole_steps,
)
from mpcism_mj.errors import ConfigError

REFERENCE_KINDS = ("none", "setpoint", "step", "sinusoid", "min_jerk")
VIDEO_KINDS = ("auto", "mp4", "filmstrip", "none")
MAX_FPS = 240.0  # [1/s] video.fps: beyond a display's rate a replay only costs render time
NOISE_KINDS = ("gaussian", "uniform")
VELOCITY_ESTIMATES = ("true", "difference", "filtered")
ACTUATIONS = ("as_is", "torque")


@dataclass(frozen=True)
class PlantConfig:
    """The MuJoCo plant: ``model`` is a name in ``models/`` or a path to an MJCF file.

    ``payload_mass`` [kg]: a point mass at the model's site ``payload_site`` (default
    ``tip``), added to the plant's MjModel only (the nominal model does not know it); 0 = none.
    ``actuation``: ``as_is`` (the MJCF's actuators, which must be plain motors) or ``torque``
    (position and velocity servos and affine ``<general>`` actuators become torque motors on
    the same joints, their ``forcerange``, else the joint's ``actuatorfrcrange``, the new
    ``ctrlrange``; edited in memory, the file is not touched: ``mpcism_mj.plant.mjcf``).
    """

    model: str = "cart_spring_damper"
    payload_mass: float = 0.0  # manipulator (issue 9)
    payload_site: str = "tip"
    actuation: str = "as_is"

    def __post_init__(self) -> None:
        nonnegative("plant.payload_mass", self.payload_mass)
        one_of("plant.actuation", self.actuation, ACTUATIONS)
        if not self.payload_site:
            raise ConfigError("plant.payload_site must name a site of the model, got ''")


@dataclass(frozen=True)
class SimConfig:
    """Run length [s], random seed, initial state x0 (n,) [q, v] and progress display.

    ``x0`` empty: the origin. An x0 outside the true state bounds is refused unless
    ``allow_infeasible_x0`` (a run that starts violating its constraints says nothing about
    the controller).
    """

    duration: float = 10.0
    seed: int = 0
    x0: tuple[float, ...] = ()
    progress: bool = True
    allow_infeasible_x0: bool = False

    def __post_init__(self) -> None:
        positive("sim.duration", self.duration)
        nonnegative("sim.seed", self.seed)


@dataclass(frozen=True)
class RatesConfig:
    """Periods [s]. ``ism_period`` 0 means every physics step; the physics step is the MJCF's."""

    ism_period: float = 0.0
    mpc_period: float = 0.2

    def __post_init__(self) -> None:
        nonnegative("rates.ism_period", self.ism_period)
        positive("rates.mpc_period", self.mpc_period)


@dataclass(frozen=True)
class ConstraintsConfig:
    """True constraints (6)-(7), per state and per input.

    States: ``x_min[j] <= x_j <= x_max[j]``; ``x_max`` empty takes the MJCF's ``jnt_range``
    for the positions (velocities must then be bounded by the file); ``x_min`` empty is
    -x_max. Inputs: ``u_min[j] <= u_j <= u_max[j]`` [N, N m], one value for every input or
    one per input; empty takes the MJCF's ``actuator_ctrlrange``; ``u_min`` empty is
    -u_max. The file may tighten the MJCF's limits, never loosen them.
    """

    x_max: tuple[float, ...] = ()
    x_min: tuple[float, ...] = ()
    u_max: tuple[float, ...] = ()
    u_min: tuple[float, ...] = ()


@dataclass(frozen=True)
class DisturbanceConfig:
    """What the controller does not know (``mpcism_mj.plant.disturbances``).

    ``kind``: a registered disturbance kind ('paper': matched w_m_j = matched_amplitude_j *
    sin(v_j) as a generalized force through the actuation; 'friction': MuJoCo Coulomb
    friction ``frictionloss`` [N, N m] per joint as the matched disturbance; 'constant': a
    constant matched force w_m = matched_amplitude; 'none'). Every kind but 'none' adds the
    unmatched |w_u| <= unmatched_bound [m/s, rad/s] on each position derivative, uniform
    random per physics step from ``sim.seed``. ``damping`` [N s/m, N m s/rad] is extra
    viscous damping on the joints, in the plant only. Each value: one for every channel or
    one per channel. Adversarial kinds, at the declared bounds matched_amplitude and
    unmatched_bound (``docs/guarantees.md``): 'constant_sign' (both constant, sign
    ``sign``), 'aligned' (w_m with the velocity, w_u outward from the origin), 'switching'
    (bang-bang every ``switch_period`` [s], first with ``sign``), 'worst_margin' (both push
    the state with the smallest constraint margin towards its bound). A kind that does not
    read ``sign`` refuses sign = -1 when the disturbances are built.
    """

    kind: str = "paper"
    matched_amplitude: tuple[float, ...] = (1.0,)
    unmatched_bound: tuple[float, ...] = (0.02,)
    frictionloss: tuple[float, ...] = (0.3,)
    damping: tuple[float, ...] = (0.0,)
    sign: float = 1.0
    switch_period: float = 0.5

    def __post_init__(self) -> None:
        if self.sign not in (1.0, -1.0):
            raise ConfigError(f"disturbance.sign must be 1 or -1, got {self.sign}")
        positive("disturbance.switch_period", self.switch_period)
        for key in ("matched_amplitude", "unmatched_bound", "frictionloss", "damping"):
            values = getattr(self, key)
            if not values:
                raise ConfigError(f"disturbance.{key} must be a number or a list, got []")
            for value in values:
                nonnegative(f"disturbance.{key}", value)


@dataclass(frozen=True)
class SensingConfig:
    """How the controller measures the state: the truth of the sensors, never the design's.

    ``noise``: white noise on each measured state, per state (n,) or one for all [m, rad,
    m/s, rad/s]: the standard deviation (``noise_kind = 'gaussian'``) or the half-width of a
    uniform (``'uniform'``); with an estimated velocity only the positions are measured, so
    the noise is on them. ``quantization`` (nq,) [m, rad]: encoder resolution, q_meas = res
    round(q / res) (0: none). ``velocity``: 'true' (measured with the noise), 'difference'
    (backward difference of the measured positions over one physics step) or 'filtered' (its
    first-order low-pass, time constant ``velocity_tau`` [s]). ``delay``: whole physics steps
    between measuring and the controller seeing it. Own random stream from ``sim.seed``.
    Default: the exact, undelayed state (``mpcism_mj.plant.sensing``).
    """

    noise: tuple[float, ...] = (0.0,)
    noise_kind: str = "gaussian"
    quantization: tuple[float, ...] = (0.0,)
    velocity: str = "true"
    velocity_tau: float = 0.01
    delay: int = 0

    @property
    def on(self) -> bool:
        """Whether any non-ideality is set (the loop then has a sensing stage)."""
        return (
            any(self.noise) or any(self.quantization) or self.velocity != "true" or self.delay > 0
        )

    def __post_init__(self) -> None:
        nonnegative_channels("sensing.noise", self.noise)
        one_of("sensing.noise_kind", self.noise_kind, NOISE_KINDS)
        nonnegative_channels("sensing.quantization", self.quantization)
        one_of("sensing.velocity", self.velocity, VELOCITY_ESTIMATES)
        positive("sensing.velocity_tau", self.velocity_tau)
        if self.velocity != "filtered" and self.velocity_tau != 0.01:
            raise ConfigError(
                f"sensing.velocity_tau applies to sensing.velocity = 'filtered' only, not "
                f"'{self.velocity}'"
            )
        whole_steps("sensing.delay", self.delay)


@dataclass(frozen=True)
class ActuationConfig:
    """How the command reaches the plant: the truth of the actuators, never the design's.

    ``delay``: whole physics steps between the command and the plant (the actuator applies 0
    until the first command arrives). ``lag`` (m,) [s]: a first-order actuator time constant
    per input, or one for all (0: none), MuJoCo's own actuator dynamics on the plant's model
    (``mpcism_mj.plant.actuation``). Default: the command acts at once.
    """

    delay: int = 0
    lag: tuple[float, ...] = (0.0,)

    @property
    def on(self) -> bool:
        """Whether any non-ideality is set (the loop then has an actuation stage)."""
        return self.delay > 0 or any(self.lag)

    def __post_init__(self) -> None:
        whole_steps("actuation.delay", self.delay)
        nonnegative_channels("actuation.lag", self.lag)


@dataclass(frozen=True)
class ReferenceConfig:
    """The reference the MPC tracks (regulation to the origin when ``kind = 'none'``).

    Values are per state (n entries) or per position (nq entries, velocities then follow):
    'setpoint': x_ref = ``value``; 'step': ``initial`` (default 0) until ``start`` [s], then
    ``value``; 'sinusoid': q_ref = ``offset`` + ``amplitude`` sin(2 pi ``frequency`` t +
    ``phase``) per position (frequency [Hz], phase [rad]), v_ref its derivative;
    'min_jerk': point to point from ``initial`` (default: the positions of sim.x0) to ``value``
    over [``start``, ``start`` + ``duration``], q = q0 + (q1 - q0)(10 s^3 - 15 s^4 + 6 s^5),
    v_ref its derivative. The MPC's input reference is the nominal input that holds x_ref.
    """

    kind: str = "none"
    value: tuple[float, ...] = ()
    initial: tuple[float, ...] = ()
    start: float = 0.0
    duration: float = 1.0
    amplitude: tuple[float, ...] = ()
    frequency: tuple[float, ...] = ()
    phase: tuple[float, ...] = ()
    offset: tuple[float, ...] = ()

    def __post_init__(self) -> None:
        one_of("reference.kind", self.kind, REFERENCE_KINDS)
        nonnegative("reference.start", self.start)
        positive("reference.duration", self.duration)
        for j, f in enumerate(self.frequency):
            nonnegative(f"reference.frequency[{j}]", f)


@dataclass(frozen=True)
class VideoConfig:
    """The run's video from MuJoCo's offscreen renderer (``mpcism_mj.running.video``).

        ``kind``: 'mp4' (imageio-ffmpeg), 'filmstrip' (one PNG of frames side by side), 'none',
        or 'auto' (mp4 if imageio-ffmpeg is installed, else a filmstrip, for a run with an inner
        loop; none otherwise). ``fps`` frames per second of the replay, in (0, ``MAX_FPS``];
    ``width``, ``height`` [px], 1280 x 720 by default.
    """

    kind: str = "auto"
    fps: float = 30.0
    width: int = 1280
    height: int = 720

    def __post_init__(self) -> None:
        one_of("video.kind", self.kind, VIDEO_KINDS)
        if not 0 < self.fps <= MAX_FPS:
            raise ConfigError(
                f"video.fps must be in (0, {MAX_FPS:g}] frames per second, got {self.fps}"
            )
        for key in ("width", "height"):
            if not 16 <= getattr(self, key) <= 4096:
                raise ConfigError(f"video.{key} must be in [16, 4096], got {getattr(self, key)}")
