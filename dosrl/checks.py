"""Checks of user-set values at the door: each failure is one :class:`ConfigError` naming the
field, the allowed range and the value received."""

from __future__ import annotations

import math

from .errors import ConfigError

__all__ = ["integer", "number", "choice"]


def integer(name: str, value, minimum: int = 1, maximum: int | None = None, *, allow_none: bool = False):
    """``value`` as an int in ``[minimum, maximum]`` (floats such as ``3e8`` are accepted when whole)."""
    if value is None and allow_none:
        return None
    ok = not isinstance(value, bool)
    try:
        ok = ok and float(value) == int(float(value))
        v = int(float(value))
    except (TypeError, ValueError, OverflowError):
        ok = False
    rng = f">= {minimum}" if maximum is None else f"in [{minimum}, {maximum}]"
    if not ok or v < minimum or (maximum is not None and v > maximum):
        raise ConfigError(f"{name} = {value!r} must be an integer {rng}")
    return v


def number(name: str, value, low: float = -math.inf, high: float = math.inf, *, low_open: bool = False,
           high_open: bool = False, allow_none: bool = False):
    """``value`` as a finite float in the interval ``low .. high`` (ends open or closed as asked)."""
    if value is None and allow_none:
        return None
    lo, hi = ("(" if low_open else "["), (")" if high_open else "]")
    rng = f"{lo}{low:g}, {high:g}{hi}"
    try:
        v = float(value)
    except (TypeError, ValueError):
        raise ConfigError(f"{name} = {value!r} must be a number in {rng}") from None
    if isinstance(value, bool) or math.isnan(v) or not (
        (v > low if low_open else v >= low) and (v < high if high_open else v <= high)
    ):
        raise ConfigError(f"{name} = {value!r} is outside the allowed range {rng}")
    return v


def choice(name: str, value, options) -> str:
    if value not in options:
        raise ConfigError(f"{name} = {value!r} is not one of {list(options)}")
    return value
