"""Argument checks shared by the public functions: errors name the argument, the expectation and the value."""

from __future__ import annotations

import numbers


def check_int(name: str, value, low: int, allow_none: bool = False) -> None:
    """Refuse anything but an integer ``>= low`` (or ``None`` when allowed); bools are not integers here."""
    if value is None and allow_none:
        return
    if isinstance(value, bool) or not isinstance(value, numbers.Integral) or value < low:
        none = " or None" if allow_none else ""
        raise ValueError(f"{name} must be an integer >= {low}{none}, got {value!r}")
