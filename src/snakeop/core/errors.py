"""The one user-error type and the range checks every config class shares.

A `SpecError` is what a user did wrong (a parameter out of range, an unknown key, a
malformed file): the CLI prints its message as one line and exits non-zero. It
subclasses `ValueError` so generic callers can still catch it.
"""

from __future__ import annotations

import math
import numbers
from typing import Any

__all__ = ["SpecError", "check_range", "check_int", "check_positive", "check_nonnegative", "check_choice"]


class SpecError(ValueError):
    """A parameter is out of its valid range or a file/config is malformed (a user error)."""


def _fmt(lo: float, hi: float, lo_open: bool, hi_open: bool = False) -> str:
    return f"{'(' if lo_open else '['}{lo}, {hi}{')' if hi_open else ']'}"


def check_range(name: str, value: Any, lo: float, hi: float, *, lo_open: bool = False, hi_open: bool = False) -> float:
    """Return ``value`` as a float after checking it is a finite number in [lo, hi] (or open ends).

    Raises:
        SpecError: naming the parameter, the value and the valid range.
    """
    if not isinstance(value, numbers.Real) or isinstance(value, bool):  # numpy scalars are Real too
        raise SpecError(f"{name} must be a number, got {value!r}")
    if not math.isfinite(value):
        raise SpecError(f"{name} must be finite, got {value!r} (valid range {_fmt(lo, hi, lo_open, hi_open)})")
    ok = (value > lo if lo_open else value >= lo) and (value < hi if hi_open else value <= hi)
    if not ok:
        raise SpecError(f"{name}={value!r} is outside its valid range {_fmt(lo, hi, lo_open, hi_open)}")
    return float(value)


def check_positive(name: str, value: Any) -> float:
    """A finite number > 0."""
    return check_range(name, value, 0.0, math.inf, lo_open=True, hi_open=True)


def check_nonnegative(name: str, value: Any) -> float:
    """A finite number >= 0."""
    return check_range(name, value, 0.0, math.inf, hi_open=True)


def check_int(name: str, value: Any, lo: int, hi: int) -> int:
    """An integer in [lo, hi] (bools are refused)."""
    if not isinstance(value, int) or isinstance(value, bool):
        raise SpecError(f"{name} must be an integer, got {value!r}")
    if not lo <= value <= hi:
        raise SpecError(f"{name}={value!r} is outside its valid range [{lo}, {hi}]")
    return int(value)


def check_choice(name: str, value: Any, choices: tuple | list) -> Any:
    """One of ``choices``."""
    if value not in choices:
        raise SpecError(f"{name}={value!r} must be one of {', '.join(map(repr, choices))}")
    return value
