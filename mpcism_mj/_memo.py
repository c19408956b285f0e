"""The design's pure functions remembered within a process: a campaign's runs share a design.

A campaign's runs differ mostly in what the design never reads (the seed, x0, the plant's
truth, the disturbance's truth), so their designs (gamma, the tightening and terminal set,
the allocation's bounds, the inverse dynamics on the joint grid, the MPC's CasADi functions)
are the same computation repeated. ``design_memo`` remembers a function's result by the
exact content of its arguments and hands each caller its own deep copy: a run gets the
object a fresh computation would have given, bit for bit, and cannot change another run's.

The key is a BLAKE2 digest of every argument: arrays by dtype, shape and bytes, floats by
``repr`` (exact: -0.0 and NaN are told apart), dataclasses by their fields, an ``MjModel`` by
its saved bytes. An argument of any other type makes the call uncached (computed as if
there were no memo). A call that raises is not remembered. At most ``SIZE`` results per
function, the least recently used dropped first; ``clear()`` forgets them all, and
``MPCISM_MJ_NO_MEMO=1`` in the environment switches the memo off (every call computed). A
design function patched at run time (a test's monkeypatch) is not seen by the results
remembered before it: ``clear()`` first.

Decision: remembered per process, not on disk: a worker's first run pays for the design
(tens of milliseconds), every other run of the same design about 1 ms of hashing and copying
(``benchmarks/bench_campaign.py``).
"""

from __future__ import annotations

import copy
import dataclasses
import functools
import hashlib
import os
from collections import OrderedDict
from collections.abc import Callable
from typing import Any, TypeVar

import numpy as np

from mpcism_mj._mujoco import mujoco

SIZE = 32  # results kept per function
F = TypeVar("F", bound=Callable[..., Any])
_MEMOS: list[OrderedDict] = []


class _Unkeyable(Exception):
    """An argument the digest cannot take: the call goes uncached."""


def _feed(h: Any, value: Any) -> None:
    if isinstance(value, np.ndarray):
        h.update(f"a{value.dtype.str}{value.shape}".encode())
        h.update(np.ascontiguousarray(value).tobytes())
    elif value is None or isinstance(value, bool | int | float | str | np.generic):
        h.update(f"{type(value).__name__}:{value!r};".encode())
    elif isinstance(value, tuple | list):
        h.update(f"{type(value).__name__}{len(value)}(".encode())
        for item in value:
            _feed(h, item)
        h.update(b")")
    elif isinstance(value, dict):
        h.update(f"dict{len(value)}(".encode())
        for key in sorted(value, key=repr):
            _feed(h, key)
            _feed(h, value[key])
        h.update(b")")
    elif dataclasses.is_dataclass(value) and not isinstance(value, type):
        h.update(f"{type(value).__module__}.{type(value).__qualname__}(".encode())
        for f in dataclasses.fields(value):
            h.update(f.name.encode())
            _feed(h, getattr(value, f.name))
        h.update(b")")
    elif isinstance(value, mujoco.MjModel):
        buffer = np.empty(mujoco.mj_sizeModel(value), dtype=np.uint8)
        mujoco.mj_saveModel(value, None, buffer)
        h.update(b"MjModel")
        h.update(buffer.tobytes())
    else:
        raise _Unkeyable(type(value).__name__)


def digest(*args: Any, **kwargs: Any) -> bytes | None:
    """The key of a call's arguments, or None when one of them cannot be keyed."""
    h = hashlib.blake2b(digest_size=20)
    try:
        _feed(h, args)
        _feed(h, kwargs)
    except _Unkeyable:
        return None
    return h.digest()


def design_memo(function: F) -> F:
    """``function`` remembered by its arguments' content; each call returns its own copy."""
    memo: OrderedDict[bytes, Any] = OrderedDict()
    _MEMOS.append(memo)

    @functools.wraps(function)
    def remembered(*args: Any, **kwargs: Any) -> Any:
        key = None if os.environ.get("MPCISM_MJ_NO_MEMO") else digest(*args, **kwargs)
        if key is None:
            return function(*args, **kwargs)
        if key in memo:
            memo.move_to_end(key)
        else:
            memo[key] = function(*args, **kwargs)
            if len(memo) > SIZE:
                memo.popitem(last=False)
        return copy.deepcopy(memo[key])

    remembered.memo = memo  # type: ignore[attr-defined]
    return remembered  # type: ignore[return-value]


_SHARED: OrderedDict[tuple, Any] = OrderedDict()
_MEMOS.append(_SHARED)  # type: ignore[arg-type]


def shared(name: str, key: bytes | None, make: Callable[[], Any]) -> Any:
    """``make()`` once per (``name``, ``key``), the same object to every caller: for results
    nobody changes (a CasADi ``Function``); a ``key`` of None (``digest`` could not key the
    arguments) makes it every time. At most ``SIZE`` kept."""
    if key is None or os.environ.get("MPCISM_MJ_NO_MEMO"):
        return make()
    entry = (name, key)
    if entry in _SHARED:
        _SHARED.move_to_end(entry)
        return _SHARED[entry]
    _SHARED[entry] = made = make()
    if len(_SHARED) > SIZE:
        _SHARED.popitem(last=False)
    return made


def clear() -> None:
    """Forget every remembered result."""
    for memo in _MEMOS:
        memo.clear()


__all__ = ["SIZE", "clear", "design_memo", "digest", "shared"]
