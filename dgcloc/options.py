"""Typed ranges of numeric settings: declared once on a config field, checked on construction.

A config dataclass declares a field with :func:`bounded` and calls :func:`check_fields` in
``__post_init__``; the CLI builds the same configs, so ``dgcloc`` and a Python caller get the
same one-line error (naming the command-line option) for ``--topk -1`` or ``topk=-1``.
"""

from __future__ import annotations

import math
from dataclasses import dataclass, field, fields
from typing import Any

from .errors import DgclocError


@dataclass(frozen=True)
class Bounds:
    """An interval of allowed values; ``integer`` also refuses fractional numbers."""

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    integer: bool = False

    def describe(self) -> str:
        if self.low is not None and self.high is not None:
            left, right = "(" if self.low_open else "[", ")" if self.high_open else "]"
            return f"in {left}{_num(self.low)}, {_num(self.high)}{right}"
        if self.low is not None:
            return f"{'>' if self.low_open else '≥'} {_num(self.low)}"
        if self.high is not None:
            return f"{'<' if self.high_open else '≤'} {_num(self.high)}"
        return "a finite number"

    def contains(self, value: Any) -> bool:
        if isinstance(value, bool) or not isinstance(value, int | float):
            return False
        if not math.isfinite(value) or (self.integer and value != int(value)):
            return False
        if self.low is not None and (value <= self.low if self.low_open else value < self.low):
            return False
        return not (self.high is not None
                    and (value >= self.high if self.high_open else value > self.high))


def _num(value: float) -> str:
    return str(int(value)) if float(value).is_integer() else repr(value)


def check_number(option: str, value: Any, bounds: Bounds) -> None:
    """Raise a one-line :class:`DgclocError` unless ``value`` lies within ``bounds``."""
    if not bounds.contains(value):
        kind = "an integer " if bounds.integer else ""
        raise DgclocError(f"{option} must be {kind}{bounds.describe()}, got {value}")


def bounded(default: Any, bounds: Bounds, option: str | None = None) -> Any:
    """A dataclass field with a range; ``option`` is how error messages name it (default:
    the field name as a command-line option, ``max_error_px`` → ``--max-error-px``)."""
    return field(default=default, metadata={"bounds": bounds, "option": option})


def check_fields(config: Any) -> None:
    """Check every :func:`bounded` field of a dataclass instance (``None`` = not set)."""
    for f in fields(config):
        bounds = f.metadata.get("bounds")
        value = getattr(config, f.name)
        if bounds is not None and value is not None:
            check_number(f.metadata.get("option") or "--" + f.name.replace("_", "-"), value,
                         bounds)


POSITIVE = Bounds(low=0, low_open=True)
COUNT = Bounds(low=1, integer=True)
NON_NEGATIVE_INT = Bounds(low=0, integer=True)
PROBABILITY_OPEN = Bounds(low=0, high=1, low_open=True, high_open=True)
UNIT_INTERVAL = Bounds(low=0, high=1)
