"""Where a campaign's runs execute: a local process pool or an existing Dask cluster.

Both are a ``concurrent.futures.Executor`` (Dask's through ``Client.get_executor``), so the
campaign submits, waits and cancels the same way on either, and the table does not depend on
which one ran it (every run is deterministic for its overrides and seed).

- Local: ``ProcessPoolExecutor`` with the ``forkserver`` start method where the platform has
  it (``spawn`` elsewhere); the fork server imports the package once and every worker is
  forked from it, so a worker's import cost is paid once per campaign, not once per run.
  Each worker watches the campaign process and ends with it, even after a SIGKILL
  (``campaign_worker.die_with``).
- Dask: ``distributed.Client(address, timeout)``. The workers need the package installed in
  the same version and, with ``--keep-traces``, a file system shared with the client (the
  run files are written by the client). Start them with ``--nthreads 1``: MuJoCo's warning
  callback is per process, so two runs must not share a process.
"""

from __future__ import annotations

import concurrent.futures as cf
import multiprocessing
import os
import socket
from dataclasses import dataclass
from typing import Any
from urllib.parse import urlsplit

from mpcism_mj.errors import ConfigError
from mpcism_mj.running.campaign_worker import init_worker

EXTRA = "pip install 'mpcism-mj[campaign]'"


@dataclass
class Backend:
    """An executor, its number of parallel slots and how to release it."""

    name: str
    executor: cf.Executor
    slots: int
    client: Any = None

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
        context.set_forkserver_preload(["mpcism_mj.running.campaign_worker", "mpcism_mj.api"])
    executor = cf.ProcessPoolExecutor(
        workers, mp_context=context, initializer=init_worker, initargs=(os.getpid(),)
    )
    return Backend(f"local pool ({workers} workers)", executor, workers)


def check_reachable(address: str, timeout: float) -> None:
    """A quick TCP connect to a ``tcp://HOST:PORT`` scheduler (other protocols: skipped)."""
    parts = urlsplit(address if "://" in address else f"tcp://{address}")
    if parts.scheme != "tcp":
        return
    try:
        port = parts.port
    except ValueError:
        port = None
    if not parts.hostname or port is None:
        raise ConfigError(f"--scheduler {address}: expected tcp://HOST:PORT")
    try:
        with socket.create_connection((parts.hostname, port), timeout=min(timeout, 5.0)):
            pass
    except OSError as exc:
        reason = exc.strerror or type(exc).__name__
        raise ConfigError(f"--scheduler {address}: cannot connect ({reason})") from None


def dask(address: str, timeout: float) -> Backend:
    """An executor on the Dask cluster at ``address`` (``ConfigError`` if unreachable)."""
    try:
        import distributed
    except ImportError:
        raise ConfigError(f"--scheduler needs dask[distributed]: {EXTRA}") from None
    check_reachable(address, timeout)
    try:
        client = distributed.Client(address, timeout=f"{timeout}s", set_as_default=False)
    except (OSError, TimeoutError) as exc:
        reason = str(exc).strip().splitlines()[0] if str(exc).strip() else type(exc).__name__
        raise ConfigError(f"--scheduler {address}: cannot connect ({reason})") from None
    slots = sum(client.nthreads().values())
    if slots < 1:
        client.close()
        raise ConfigError(f"--scheduler {address}: the cluster has no workers")
    executor = client.get_executor(pure=False)
    return Backend(f"Dask cluster {address} ({slots} threads)", executor, slots, client)


__all__ = ["Backend", "check_reachable", "dask", "local"]
