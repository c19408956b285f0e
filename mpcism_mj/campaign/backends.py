"""Where a campaign's runs execute: a local process pool or an existing Dask cluster.

Both are a ``concurrent.futures.Executor`` (Dask's through ``Client.get_executor``), so the
campaign submits, waits and cancels the same way on either, and the table does not depend on
which one ran it (every run is deterministic for its overrides and seed).

- Local: ``ProcessPoolExecutor`` with the ``forkserver`` start method where the platform has
  it (``spawn`` elsewhere); the fork server imports the package once and every worker is
  forked from it, so a worker's import cost is paid once per campaign, not once per run.
  Each worker watches the campaign process and ends with it, even after a SIGKILL
  (``worker.die_with``).
- Dask: ``tcp://HOST:PORT`` only (``tls://`` needs certificates this command does not take,
  ``inproc://`` is a cluster inside this process). Before ``distributed.Client`` the address
  is checked in three steps, all within ``--scheduler-timeout`` and all interruptible: a TCP
  connect, Dask's handshake, and the scheduler's ``identity`` (a server that accepts and
  stays silent, or answers in another protocol, is one line, not a hang or a traceback).
  The workers need the package installed in the same version and, with ``--keep-traces``, a
  file system shared with the client (the run files are written by the client). Start them
  with ``--nthreads 1``: MuJoCo's warning callback is per process, so two runs must not
  share a process. A cluster left without workers for ``--scheduler-timeout`` seconds ends
  the campaign (``Backend.lost``), finished runs kept.
"""

from __future__ import annotations

import asyncio
import concurrent.futures as cf
import math
import multiprocessing
import os
import socket
import time
from dataclasses import dataclass, field
from typing import Any
from urllib.parse import urlsplit

from mpcism_mj.campaign.worker import init_worker
from mpcism_mj.errors import ConfigError

EXTRA = "pip install 'mpcism-mj[campaign]'"
SCHEMES = ("tcp",)  # the Dask protocols --scheduler takes
HEALTH_S = 1.0  # how often the campaign asks a Dask scheduler how many workers it has [s]


@dataclass
class Backend:
    """An executor, its number of parallel slots and how to release it.

    ``patience`` [s]: how long a Dask cluster may have no workers before ``lost`` says so.
    """

    name: str
    executor: cf.Executor
    slots: int
    client: Any = None
    patience: float = math.inf
    _without_workers_since: float | None = field(default=None, repr=False)
    _asked: float = field(default=-math.inf, repr=False)

    def lost(self) -> str | None:
        """Why the runs cannot go on (a Dask cluster without workers for ``patience`` s, or
        a closed client), else None. Local pools report a dead worker through their futures
        (``BrokenProcessPool``) instead."""
        if self.client is None:
            return None
        now = time.monotonic()
        if now - self._asked < HEALTH_S:
            return None
        self._asked = now
        if self.client.status in ("closing", "closed", "failed"):
            return "the connection to the Dask scheduler was lost"
        try:
            workers = len(self.client.nthreads(callback_timeout=HEALTH_S))
        except Exception:  # a scheduler that does not answer has no workers for us
            workers = 0
        if workers:
            self._without_workers_since = None
            return None
        if self._without_workers_since is None:
            self._without_workers_since = now
        if now - self._without_workers_since >= self.patience:
            return f"the Dask cluster has had no workers for {self.patience:g} s"
        return None

    def stop_now(self) -> None:
        """Cancel what has not started and end the workers without waiting (a second
        Ctrl-C, or a failure)."""
        if isinstance(self.executor, cf.ProcessPoolExecutor):
            processes = list(getattr(self.executor, "_processes", {}).values())
            self.executor.shutdown(wait=False, cancel_futures=True)
            for process in processes:
                process.terminate()
        else:
            self.executor.shutdown(wait=False)

    def close(self) -> None:
        """Release the executor (a local pool: after its running runs) and the client."""
        if isinstance(self.executor, cf.ProcessPoolExecutor):
            self.executor.shutdown(wait=True, cancel_futures=True)
        else:
            self.executor.shutdown(wait=False)
        if self.client is not None:
            self.client.close()


def local(workers: int | None) -> Backend:
    """A pool of ``workers`` processes (default ``os.cpu_count()``)."""
    if workers is None:
        workers = os.cpu_count() or 1
    if workers < 1:
        raise ConfigError(f"--workers must be >= 1, got {workers}")
    methods = multiprocessing.get_all_start_methods()
    context = multiprocessing.get_context("forkserver" if "forkserver" in methods else "spawn")
    if context.get_start_method() == "forkserver":
        context.set_forkserver_preload(["mpcism_mj.campaign.worker", "mpcism_mj.api"])
    executor = cf.ProcessPoolExecutor(
        workers, mp_context=context, initializer=init_worker, initargs=(os.getpid(),)
    )
    return Backend(f"local pool ({workers} workers)", executor, workers)


def check_address(address: str) -> tuple[str, int]:
    """``tcp://HOST:PORT`` (or ``HOST:PORT``) -> (host, port); ``ConfigError`` naming the
    scheme or the part that is wrong."""
    expected = f"expected tcp://HOST:PORT (supported schemes: {', '.join(SCHEMES)})"
    text = address if "://" in address else f"tcp://{address}"
    try:
        parts = urlsplit(text)
        port = parts.port
    except ValueError as exc:
        raise ConfigError(f"--scheduler {address}: {exc}; {expected}") from None
    if parts.scheme not in SCHEMES:
        unsupported = f"scheme '{parts.scheme}' is not supported"
        raise ConfigError(f"--scheduler {address}: {unsupported}; {expected}")
    if not parts.hostname or port is None or parts.path not in ("", "/"):
        raise ConfigError(f"--scheduler {address}: {expected}")
    return parts.hostname, port


def check_timeout(seconds: float) -> None:
    """``--scheduler-timeout``: a positive, finite number of seconds."""
    if not (math.isfinite(seconds) and seconds > 0):
        raise ConfigError(
            f"--scheduler-timeout must be a positive number of seconds, got {seconds:g}"
        )


def check_reachable(address: str, timeout: float) -> None:
    """A quick TCP connect to the scheduler (a refused port is one line at once)."""
    host, port = check_address(address)
    try:
        with socket.create_connection((host, port), timeout=timeout):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ConfigError(f"--scheduler {address}: cannot connect ({reason})") from None


async def _identity(address: str, timeout: float) -> Any:
    from distributed.comm import connect

    comm = await connect(address, timeout=timeout)  # the TCP connect and Dask's handshake
    try:
        await comm.write({"op": "identity", "reply": True})
        return await comm.read()
    finally:
        comm.abort()


def identify(address: str, timeout: float) -> dict[str, Any]:
    """The scheduler's ``identity`` reply, within ``timeout`` seconds in all.

    Dask's own ``connect`` waits for the handshake without a deadline, so a server that
    accepts and stays silent would hang ``distributed.Client``. Here the whole exchange runs
    under ``asyncio.wait_for`` in a thread of its own (whatever event loop the caller's
    thread runs); the caller waits on it in small steps, so a stop signal still ends it.
    """
    target = address if "://" in address else f"tcp://{address}"
    pool = cf.ThreadPoolExecutor(1, thread_name_prefix="scheduler-probe")
    try:
        future = pool.submit(asyncio.run, asyncio.wait_for(_identity(target, timeout), timeout))
        try:
            reply = future.result()
        except TimeoutError:
            raise ConfigError(
                f"--scheduler {address}: no answer from a Dask scheduler within {timeout:g} s "
                f"(--scheduler-timeout); the address takes connections but does not speak Dask"
            ) from None
        except Exception as exc:  # whatever another protocol's bytes raise
            raise ConfigError(
                f"--scheduler {address}: not a Dask scheduler ({_reason(exc)})"
            ) from None
    finally:
        pool.shutdown(wait=False, cancel_futures=True)
    if not isinstance(reply, dict) or reply.get("type") != "Scheduler":
        kind = reply.get("type") if isinstance(reply, dict) else type(reply).__name__
        raise ConfigError(f"--scheduler {address}: not a Dask scheduler (it says {kind!r})")
    return reply


def _reason(exc: BaseException) -> str:
    text = str(exc).strip().splitlines()
    return f"{type(exc).__name__}: {text[0]}"[:200] if text else type(exc).__name__


def dask(address: str, timeout: float) -> Backend:
    """An executor on the Dask cluster at ``address`` (``ConfigError`` if the address is not
    a reachable Dask scheduler with workers)."""
    check_timeout(timeout)
    check_address(address)
    try:
        import distributed
    except ImportError:
        raise ConfigError(f"--scheduler needs dask[distributed]: {EXTRA}") from None
    check_reachable(address, timeout)
    identify(address, timeout)
    try:
        client = distributed.Client(address, timeout=f"{timeout}s", set_as_default=False)
    except Exception as exc:  # the scheduler went away since, or refused us
        raise ConfigError(f"--scheduler {address}: cannot connect ({_reason(exc)})") from None
    slots = sum(client.nthreads().values())
    if slots < 1:
        client.close()
        raise ConfigError(f"--scheduler {address}: the cluster has no workers")
    executor = client.get_executor(pure=False)
    name = f"Dask cluster {address} ({slots} threads)"
    return Backend(name, executor, slots, client, patience=timeout)


__all__ = [
    "SCHEMES",
    "Backend",
    "check_address",
    "check_reachable",
    "check_timeout",
    "dask",
    "identify",
    "local",
]
