"""Strict JSON for the result files (metrics.json, comparison.json, campaign.json)."""

from __future__ import annotations

import math
from typing import Any

import numpy as np


def json_safe(value: Any) -> Any:
    """``value`` with NumPy scalars as Python ones and non-finite floats as None (JSON has no
    NaN or infinity); dicts, lists and tuples are converted throughout (tuples as lists)."""
    if isinstance(value, dict):
        return {k: json_safe(v) for k, v in value.items()}
    if isinstance(value, list | tuple):
        return [json_safe(v) for v in value]
    if isinstance(value, float) and not math.isfinite(value):
        return None
    if isinstance(value, np.generic):
        return json_safe(value.item())
    return value
