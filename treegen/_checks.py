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


# documented bounds of what a command or file may ask for: environment variable -> (default, unit)
LIMITS = {
    "TREEGEN_MAX_GRID_POINTS": (65536, "points per branch"),
    "TREEGEN_MAX_SLOTS": (32768, "branch slots per tree"),
    "TREEGEN_MAX_STEPS": (1000, "trees along a path"),
    "TREEGEN_MAX_TREES": (100_000, "trees per command"),
}


def check_limit(variable: str, value: int, given: str) -> int:
    """``value`` within the bound ``variable`` of :data:`LIMITS`, or a ValueError that starts with ``given``
    (how the user asked for it, e.g. ``"--steps 100000"``) and names the variable that allows more."""
    default, unit = LIMITS[variable]
    bound = env_limit(variable, default)
    if value > bound:
        raise ValueError(f"{given} is above the limit of {bound} {unit} (set {variable} to allow more)")
    return value


def check_grid_limit(grid, given: str) -> tuple[int, int]:
    """``(H, W)`` within ``TREEGEN_MAX_GRID_POINTS``; ``given`` names the argument (``"--grid"``, ``"grid"``)."""
    H, W = (int(v) for v in grid)
    check_limit("TREEGEN_MAX_GRID_POINTS", H * W, f"{given} {H} {W} ({H * W} points per branch)")
    return H, W
