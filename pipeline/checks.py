"""Argument checks shared by the numeric steps: one sentence naming the bad value.

Configuration and programmer errors raise ``ValueError`` (STYLE.md); these
helpers are the one place that decides what counts as a valid number.
"""

from __future__ import annotations

import math
import numbers


def finite_number(
    value: object, name: str, *, minimum: float | None = None, strict: bool = True
) -> float:
    """``value`` as a float if it is a real, finite number (not a bool) above ``minimum``.

    ``strict`` demands ``value > minimum``, otherwise ``value >= minimum``.
    """
    ok = isinstance(value, numbers.Real) and not isinstance(value, bool) and math.isfinite(value)
    if ok and minimum is not None:
        ok = value > minimum if strict else value >= minimum
    if not ok:
        bound = "" if minimum is None else f" {'>' if strict else '>='} {minimum:g}"
        raise ValueError(f"{name} must be a finite number{bound}, got {value!r}.")
    return float(value)


def sampling_rate_hz(fs: object) -> float:
    """A positive, finite sampling rate in Hz (the keyword ``fs`` of every step)."""
    return finite_number(fs, "fs (sampling rate, Hz)", minimum=0.0)
