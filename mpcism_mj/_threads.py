"""One BLAS thread for the small matrices of a build and a run (README, Speed).

``threadpoolctl.threadpool_limits`` scans the process's shared libraries at every call
(about 2 ms in a campaign worker, as much as the rest of a cart's build); ``one_blas_thread``
keeps one ``ThreadpoolController`` and scans again only when modules were imported since
(a library loaded later, a solver plugin, is then found).
"""

from __future__ import annotations

import sys
from contextlib import AbstractContextManager

from threadpoolctl import ThreadpoolController

_controller: ThreadpoolController | None = None
_modules = 0  # len(sys.modules) when the controller scanned


def one_blas_thread() -> AbstractContextManager:
    """A context in which the BLAS libraries run one thread (``threadpool_limits(1)``)."""
    global _controller, _modules
    if _controller is None or len(sys.modules) != _modules:
        _controller, _modules = ThreadpoolController(), len(sys.modules)
    return _controller.limit(limits=1, user_api="blas")


__all__ = ["one_blas_thread"]
