"""The schemes of the paper, each registered by name in ``mpcism_mj.registry.SCHEMES``:
``ism_mpc`` (Sec. 4, ``periodic``), ``multirate`` (Sec. 5), ``event_triggered`` (Sec. 6, with
``network``), the baseline without ISM ``tube_mpc`` (``tube``, SPEC 4.9), and ``nmpc`` (the
nonlinear MPC baseline on the arm, issue 17). A scheme is a builder ``(config, parts) ->
Controller``; a user's own registers with ``@SCHEMES.add("name")`` and is named by
``scheme = "name"`` in a controller file."""

from mpcism_mj.schemes import event_triggered, multirate, nmpc, periodic, tube

__all__ = ["event_triggered", "multirate", "nmpc", "periodic", "tube"]
