"""A lossy, delaying network link between the plant side and the model-based controller.

Time is counted in physics steps: a packet sent at step i with a delay of d steps is
received at step i + d (d = 0: in the same step). Delays must be whole multiples of the
physics step (checked where the stack is built, ``delay_steps``); a random delay is a whole
number of steps drawn uniformly in [d_min, d_max]. A packet is lost with probability
``loss``. Each link draws from its own random stream, so switching the network on never
changes the plant's disturbance sequence; with loss 0 and fixed delays no number is drawn.

``links`` builds the two links of the event-triggered scheme from the ``[network]``
section: ``state`` (sensor -> controller) and ``plan`` (controller -> actuator).
"""

from __future__ import annotations

import heapq
import sys
from dataclasses import dataclass
from typing import TYPE_CHECKING, Any

import numpy as np

from mpcism_mj.errors import ConfigError
from mpcism_mj.rates import whole_steps

if TYPE_CHECKING:
    from mpcism_mj.config import NetworkConfig

NEVER = sys.maxsize  # "no packet in flight"


def delay_steps(key: str, delay: float, dt: float) -> int:
    """A delay [s] as a whole number (>= 0) of physics steps dt [s], or ConfigError."""
    return whole_steps(key, delay, dt, "physics step", minimum=0)


class Channel:
    """One direction of the network: delays and loses packets, counts them.

    ``min_steps``/``max_steps``: delay bounds in physics steps (equal for a fixed delay);
    ``loss``: probability in [0, 1]; ``rng``: the link's own generator.
    """

    def __init__(
        self, name: str, min_steps: int, max_steps: int, loss: float, rng: np.random.Generator
    ) -> None:
        self.name = name
        self.min_steps, self.max_steps = min_steps, max_steps
        self.loss = loss
        self.rng = rng
        self.sent = 0
        self.lost = 0
        self.delivered = 0
        self.next_arrival = NEVER  # step of the earliest packet in flight
        self._queue: list[tuple[int, int, Any]] = []  # (arrival step, send order, payload)

    def send(self, i: int, payload: Any) -> None:
        """Send ``payload`` at step i; it arrives at i + delay unless it is lost."""
        self.sent += 1
        if self.loss and self.rng.random() < self.loss:
            self.lost += 1
            return
        delay = self.min_steps
        if self.max_steps > self.min_steps:
            delay = int(self.rng.integers(self.min_steps, self.max_steps + 1))
        heapq.heappush(self._queue, (i + delay, self.sent, payload))
        self.next_arrival = self._queue[0][0]

    def receive(self, i: int) -> list[Any]:
        """The payloads that arrive at or before step i, in arrival order."""
        out = []
        while self._queue and self._queue[0][0] <= i:
            out.append(heapq.heappop(self._queue)[2])
        self.delivered += len(out)
        self.next_arrival = self._queue[0][0] if self._queue else NEVER
        return out

    def counters(self) -> dict[str, int]:
        """Packets sent, lost and delivered so far (sent - lost - delivered are in flight)."""
        return {
            f"{self.name}_packets_sent": self.sent,
            f"{self.name}_packets_lost": self.lost,
            f"{self.name}_packets_delivered": self.delivered,
        }


@dataclass(frozen=True)
class Links:
    """The event-triggered scheme's two links and their worst round trip [physics steps]."""

    state: Channel  # sensor -> model-based controller
    plan: Channel  # model-based controller -> actuator
    round_trip: int  # max state delay + max plan delay: the sensor's timeout


def links(net: NetworkConfig, dt: float, seed: int) -> Links:
    """The ``state`` and ``plan`` links of the ``[network]`` section ``net`` for the physics
    step dt [s]; ``seed`` is ``sim.seed``. ConfigError when a delay is not a whole number of
    steps, or ``*_delay_max`` is given with a fixed delay."""
    bounds = {}
    for link in ("state", "plan"):
        low = delay_steps(f"network.{link}_delay", getattr(net, f"{link}_delay"), dt)
        high = low
        if net.delay == "uniform":
            high = delay_steps(f"network.{link}_delay_max", getattr(net, f"{link}_delay_max"), dt)
        elif getattr(net, f"{link}_delay_max"):
            raise ConfigError(
                f"network.{link}_delay_max applies to network.delay = 'uniform' only, not "
                f"'{net.delay}'"
            )
        bounds[link] = (low, high)
    state, plan = (
        # Each link's own stream: switching the network on leaves the plant's draws alone.
        Channel(
            link,
            min_steps=bounds[link][0],
            max_steps=bounds[link][1],
            loss=getattr(net, f"{link}_loss"),
            rng=np.random.default_rng([seed, 1, k]),
        )
        for k, link in enumerate(("state", "plan"))
    )
    return Links(state, plan, round_trip=bounds["state"][1] + bounds["plan"][1])
