"""How a campaign stops: the stop signals' handlers and the two ways out that are not bad
input (``docs/campaigns.md``).

While the campaign plans, checks and writes its report, SIGINT / SIGTERM / SIGHUP stop it at
once (``Stopper.immediate``: nothing to finish); while runs are in flight the first signal
stops submitting and lets the local pool's running runs finish and be stored, a second stops
at once. Exit status 128 + the signal's number.
"""

from __future__ import annotations

import contextlib
import signal
import threading
from collections.abc import Iterator
from typing import Any


class Interrupted(BaseException):
    """A stop signal arrived. A ``BaseException``, as ``KeyboardInterrupt`` is, so that no
    ``except Exception`` on its way (a probe run's, a solver's) takes it for a failure."""

    def __init__(self, signum: int) -> None:
        super().__init__(signum)
        self.signum = signum


class CampaignFailure(RuntimeError):
    """Something outside the runs failed (a worker process died, a full disk): exit 1."""


STOP_SIGNALS = tuple(
    getattr(signal, name) for name in ("SIGINT", "SIGTERM", "SIGHUP") if hasattr(signal, name)
)


class Stopper:
    """SIGINT / SIGTERM / SIGHUP handlers for the campaign's duration (main thread only).

    Inside ``immediate()`` (planning, checks, the report) a signal raises ``Interrupted`` at
    once; elsewhere (runs in flight) the first signal only asks to stop, which the waiting
    loop reads, and a second one stops without waiting for the runs in flight.
    """

    def __init__(self) -> None:
        self.signum: int | None = None
        self.hard = False
        self._immediate = False
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> Stopper:
        if threading.current_thread() is threading.main_thread():
            for signum in STOP_SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)

    def _handle(self, signum: int, frame: object) -> None:
        if self.signum is not None:
            self.hard = True
            return
        self.signum = signum
        if self._immediate:
            self._immediate = False  # a second signal, during the clean-up, only marks
            raise Interrupted(signum)

    @contextlib.contextmanager
    def immediate(self) -> Iterator[None]:
        """A block that a stop signal ends at once (``Interrupted``), also one that came just
        before it."""
        if self.signum is not None:
            raise Interrupted(self.signum)
        self._immediate = True
        try:
            yield
        finally:
            self._immediate = False

    @property
    def requested(self) -> bool:
        """Whether a stop signal has arrived."""
        return self.signum is not None


def signal_name(signum: int | None) -> str:
    """'SIGINT' for ``signal.SIGINT``; 'a signal' when none is known."""
    return signal.Signals(signum).name if signum else "a signal"


__all__ = ["STOP_SIGNALS", "CampaignFailure", "Interrupted", "Stopper", "signal_name"]
