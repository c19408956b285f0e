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
import sys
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
        self._in_block = False  # inside ``immediate()``, whatever ``_immediate`` says now
        self._previous: dict[int, Any] = {}

    def __enter__(self) -> Stopper:
        if threading.current_thread() is threading.main_thread():
            for signum in STOP_SIGNALS:
                self._previous[signum] = signal.signal(signum, self._handle)
            _ACTIVE.append(self)
            self._unraisable = sys.unraisablehook
            sys.unraisablehook = self._unraisable_hook
        return self

    def __exit__(self, *exc: object) -> None:
        for signum, handler in self._previous.items():
            signal.signal(signum, handler)
        if self in _ACTIVE:
            _ACTIVE.remove(self)
            sys.unraisablehook = self._unraisable

    def _unraisable_hook(self, unraisable: Any) -> None:
        """Python's "Exception ignored" report, without the traceback of a stop signal's
        ``Interrupted`` it dropped (``check`` raises it again): the campaign says one line."""
        if not isinstance(unraisable.exc_value, Interrupted):
            self._unraisable(unraisable)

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
        self._immediate = self._in_block = True
        try:
            yield
        finally:
            self._immediate = self._in_block = False

    @property
    def requested(self) -> bool:
        """Whether a stop signal has arrived."""
        return self.signum is not None


_ACTIVE: list[Stopper] = []  # the Stoppers whose handlers are installed


def check() -> None:
    """Raise ``Interrupted`` when a stop signal arrived inside an ``immediate()`` block and
    its exception was lost: Python ignores an exception raised while it runs a weakref
    callback or a ``__del__`` (it prints "Exception ignored"), which is where a handler's
    raise lands when the signal comes during garbage collection. The per-run loops of
    planning and checking call this, so such a signal still stops within one run."""
    for stopper in _ACTIVE:
        if stopper._in_block and stopper.signum is not None:
            raise Interrupted(stopper.signum)


def signal_name(signum: int | None) -> str:
    """'SIGINT' for ``signal.SIGINT``; 'a signal' when none is known."""
    return signal.Signals(signum).name if signum else "a signal"


__all__ = ["STOP_SIGNALS", "CampaignFailure", "Interrupted", "Stopper", "check", "signal_name"]
