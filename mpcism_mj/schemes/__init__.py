"""The schemes of the paper, each registered by name in ``mpcism_mj.registry.SCHEMES``:
``ism_mpc`` (Sec. 4, ``periodic``), ``multirate`` (Sec. 5), ``event_triggered`` (Sec. 6, with
``network``), the baseline without ISM ``tube_mpc`` (``tube``, docs/tube.md), and ``nmpc``
(the nonlinear MPC baseline on the arm, docs/nmpc.md). A scheme is a builder ``(config,
parts) -> Controller``; a user's own registers with ``@SCHEMES.add("name")`` (and
``sections={...}`` for settings sections of its own, docs/api.md) and is named by
``scheme = "name"`` in a controller file. ``mpcism_mj.shipped`` imports this package, so the
registry finds them on its first lookup."""

from mpcism_mj.schemes import event_triggered, multirate, nmpc, periodic, tube

__all__ = ["event_triggered", "multirate", "nmpc", "periodic", "tube"]
