"""The one rule by which a stored trace or metric is held against today's run.

**Exact** when the numerical environment is the one the reference was recorded in: the same
versions of the packages that do the arithmetic (``NUMERIC``), the same Python, the same
machine architecture and the same SIMD extensions of the CPU (``cpu_features``: the same
versions on an AVX2-only AMD EPYC moved the cart's traces by up to 1.3e-14 against a
recording made on another x86_64 CPU, measured on 2026-12-22; an environment recorded without
them is another one). That is the case under the lock (``requirements-lock.txt``), which is
how the references are recorded (``tests/record_references.py``): any difference there is a
change of the code, and the code must not change a shipped run's numbers silently.

**Within ``RTOL`` of each field's largest magnitude** otherwise, for every float field;
integer and boolean fields (update flags, packet sources, counts) stay exact. Why 1e-9: a new
release of MuJoCo, NumPy or SciPy may reorder floating-point operations, which changes a
physics step by an ulp or so (1e-16 relative). The closed loops of the shipped files are
stable, so such a change does not grow: MuJoCo 4.1.0 moved ``cart_multirate_friction`` by
1.02e-14 relative over its 20,000 steps (measured on 2026-12-16, the change that made this
rule). 1e-9 leaves five orders of magnitude above that for growth, and lies five orders
below the smallest quantity the scientific tests look at (the ISM's residual of about 1e-4
of the state's scale, Sigma_RMS 3e-4). A switching law (the sign ISM, an event trigger) could
turn a rounding change into a switch one step earlier; that breaks this rule on purpose, and
the difference is then to be looked at, not the tolerance raised.
"""

from __future__ import annotations

import importlib.metadata
import math
import platform
from typing import Any

import numpy as np

NUMERIC = ("mujoco", "pin", "casadi", "numpy", "scipy")  # the distributions doing arithmetic
RTOL = 1e-9
# Metrics that measure the machine, not the run: never compared.
TIMING = ("wall_s", "rtf", "mpc_solve_us", "run_wall_s", "provenance")


def cpu_features() -> str:
    """The SIMD extensions this CPU offers, as NumPy detects them (``AVX2,AVX512F,...``): the
    kernels NumPy, OpenBLAS and MuJoCo dispatch to depend on them, and so does the last bit
    of a sum. '' where NumPy does not say."""
    try:
        from numpy._core._multiarray_umath import __cpu_features__ as found
    except ImportError:  # a NumPy that moved it: the CPU is then unknown, never "the same"
        return ""
    return ",".join(sorted(name for name, present in found.items() if present))


def environment() -> dict[str, str]:
    """The numerical environment of this process: what decides bit-exactness."""
    out = {name: importlib.metadata.version(name) for name in NUMERIC}
    out["python"] = platform.python_version()
    out["machine"] = platform.machine()
    out["cpu_features"] = cpu_features()
    return out


def same_environment(recorded: dict[str, str]) -> bool:
    """True when this process does arithmetic exactly as the recording one did."""
    return environment() == recorded


def assert_trace_matches(
    actual: dict[str, np.ndarray],
    stored: dict[str, np.ndarray],
    recorded: dict[str, str],
    what: str,
) -> None:
    """Every stored field equal (same environment) or within the rule (another one)."""
    exact = same_environment(recorded)
    for key, before in stored.items():
        after = np.asarray(actual[key])
        if before.ndim == 1 and after.ndim == 2 and after.shape[1] == 1:
            after = after[:, 0]  # single-input fields were (rows,) in the first references
        assert after.shape == before.shape, f"{what}: {key} shape {after.shape} != {before.shape}"
        if exact or not np.issubdtype(before.dtype, np.floating):
            np.testing.assert_array_equal(after, before, err_msg=f"{what}: {key}")
            continue
        scale = float(np.max(np.abs(before), initial=0.0))
        gap = float(np.max(np.abs(after - before), initial=0.0))
        assert gap <= RTOL * max(scale, 1e-300), (
            f"{what}: {key} differs by {gap:.3g} (scale {scale:.3g}) across versions "
            f"{recorded} -> {environment()}; the rule allows {RTOL:g} relative"
        )


def assert_metrics_match(
    actual: dict[str, Any], stored: dict[str, Any], recorded: dict[str, str], what: str
) -> None:
    """Every stored metric (timings aside) equal, or floats within the rule across versions."""
    exact = same_environment(recorded)
    for key, before in stored.items():
        if key in TIMING:
            continue
        assert key in actual, f"{what}: metric {key} is gone"
        _assert_value(actual[key], before, exact, f"{what}: {key}")


def _assert_value(after: Any, before: Any, exact: bool, where: str) -> None:
    if isinstance(before, dict):
        assert isinstance(after, dict) and set(after) >= set(before), where
        for k, v in before.items():
            _assert_value(after[k], v, exact, f"{where}.{k}")
    elif isinstance(before, list):
        assert isinstance(after, list | tuple) and len(after) == len(before), where
        for j, (a, b) in enumerate(zip(after, before, strict=True)):
            _assert_value(a, b, exact, f"{where}[{j}]")
    elif before is None:  # a non-finite float, stored as null
        assert after is None or (isinstance(after, float) and not math.isfinite(after)), where
    elif isinstance(before, float) and not isinstance(after, bool):
        if exact:
            assert after == before, f"{where}: {after!r} != {before!r}"
        else:
            assert abs(after - before) <= RTOL * max(abs(before), 1e-300), (
                f"{where}: {after!r} vs {before!r} across versions"
            )
    else:
        assert after == before, f"{where}: {after!r} != {before!r}"
