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


def check_bool(name: str, value) -> None:
    """Refuse anything but ``True`` or ``False`` (``"no"`` is truthy, so it is not taken as a flag)."""
    import numpy as np

    if not isinstance(value, (bool, np.bool_)):
        raise ValueError(f"{name} must be True or False, got {value!r}")


def check_float_dtype(name: str, dtype) -> None:
    """Refuse anything but a real floating-point ``torch.dtype``."""
    import torch

    if not (isinstance(dtype, torch.dtype) and dtype.is_floating_point and not dtype.is_complex):
        raise ValueError(f"{name} must be a floating-point torch dtype (e.g. torch.float64), got {dtype!r}")


def env_limit(name: str, default: int) -> int:
    """A documented bound, overridable by the environment variable ``name``: an integer >= 1 (``1e12`` spelling too)."""
    import os

    text = os.environ.get(name)
    if text is None:
        return default
    try:
        number = float(text)
        value = int(number) if number.is_integer() else 0
    except (ValueError, OverflowError):
        value = 0
    if value < 1:
        raise ValueError(f"{name} must be an integer >= 1, got {text!r}")
    return value
