"""Plain JSON out of numbers that may not be finite: JSON has no NaN or infinity, so they are
written as null (a failed pose's error, an empty median)."""

from __future__ import annotations

import math


def finite_or_none(x: float) -> float | None:
    return float(x) if math.isfinite(x) else None


def json_default(value: object) -> object:
    """``json.dumps(default=...)``: non-finite floats as null, anything else as its string."""
    return None if isinstance(value, float) and not math.isfinite(value) else str(value)
