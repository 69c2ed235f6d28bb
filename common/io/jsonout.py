"""Strict JSON for what triseek prints and writes: JSON has no NaN or Infinity, so a number that
is not finite is written ``null``, as for a value there is none of."""

from __future__ import annotations

import json
import math


def finite(value):
    """``value`` with every NaN or infinite float (in dicts, lists, tuples) replaced by ``None``."""
    if isinstance(value, float):
        return value if math.isfinite(value) else None
    if isinstance(value, dict):
        return {k: finite(v) for k, v in value.items()}
    if isinstance(value, (list, tuple)):
        return [finite(v) for v in value]
    return value


def dumps(value, indent: int | None = 2) -> str:
    """``value`` as strict JSON text (:func:`finite` first)."""
    return json.dumps(finite(value), indent=indent, allow_nan=False)
