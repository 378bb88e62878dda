"""A small built-in tree: bent, tapered branches with non-circular, ridged sections over several levels."""

from __future__ import annotations

import numbers

import numpy as np
import torch

from ..structures import TreeBatch
from .tubes import tube_surface

__all__ = ["example_tree"]


def _bent_axis(start, direction, length, bend, H):
    """Axis that starts along ``direction`` and turns towards ``bend`` (a vector) with arc length."""
    u = np.linspace(0.0, 1.0, H)[:, None]
    d = np.asarray(direction, float)
    d = d / np.linalg.norm(d)
    drift = np.asarray(bend, float)
    pts = start + length * (u * d + 0.5 * u**2 * drift)
    return pts


MAX_DEPTH = 40


def example_tree(
    depth: int = 3,
    children: int = 3,
    grid: tuple[int, int] = (32, 32),
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    ridges: float = 0.05,
) -> TreeBatch:
    """A deterministic example tree (one tree, ``B = 1``).

    Args:
        depth: number of levels (1 = a trunk only, at most ``MAX_DEPTH`` = 40).
        children: side branches per branch at the first level (one fewer per level below, at least 1).
        grid: ``(H, W)`` grid of every branch.
        seed: seed of the random choices (positions, angles, bends, section shapes).
        ridges: relative amplitude of the bark ridges (7 around each ring).

    Returns:
        a ``TreeBatch`` with ``+z`` up, the trunk's base centroid at the origin,
        every child's base centroid on its parent's medial axis.
    """
    if isinstance(depth, bool) or not isinstance(depth, numbers.Integral) or not 1 <= depth <= MAX_DEPTH:
        raise ValueError(f"depth must be an integer in [1, {MAX_DEPTH}] (each level is about half as long as the one "
                         f"above, so deeper twigs shrink below float precision), got {depth!r}")
    H, W = grid
    rng = np.random.default_rng(seed)
    v = 2.0 * np.pi * np.arange(W) / W
    u = np.linspace(0.0, 1.0, H)[:, None]
    surfaces: list[np.ndarray] = []
    parents: list[int] = []
    params: list[float] = []

    def section(r0, r1, flare):
        taper = r0 + (r1 - r0) * u
        base = 1.0 + flare * np.exp(-12.0 * u)
        phase = rng.uniform(0, 2 * np.pi)
        ellipse = 0.18 * np.cos(2 * (v[None, :] - phase))
        ridge = ridges * np.cos(7 * v[None, :] + 3.0 * u)
        return taper * base * (1.0 + ellipse + ridge)

    def grow(start, direction, length, r0, level, parent, s):
        bend = np.array([0.0, 0.0, -0.25 * level]) + rng.normal(0, 0.15, 3)
        axis = _bent_axis(start, direction, length, bend, H)
        surf = tube_surface(axis, section(r0, 0.35 * r0, 0.3 if level == 0 else 0.1))
        if parent >= 0:  # put the base ring's centroid exactly on the parent's medial axis
            pax = surfaces[parent].mean(1)
            x = s * (H - 1)
            i0 = min(int(np.floor(x)), H - 2)
            target = pax[i0] + (x - i0) * (pax[i0 + 1] - pax[i0])
            surf = surf + (target - surf[0].mean(0))
        else:
            surf = surf - surf[0].mean(0)
        me = len(surfaces)
        surfaces.append(surf)
        parents.append(parent)
        params.append(s)
        if level + 1 >= depth:
            return
        n_kids = max(1, children - level)
        ax = surf.mean(1)
        for k in range(n_kids):
            s_k = float(np.clip(0.3 + 0.6 * (k + rng.uniform(0.1, 0.9)) / n_kids, 0.05, 0.95))
            x = s_k * (H - 1)
            i0 = min(int(np.floor(x)), H - 2)
            tangent = ax[i0 + 1] - ax[i0]
            tangent /= np.linalg.norm(tangent)
            side = np.cross(tangent, rng.normal(size=3))
            side /= np.linalg.norm(side)
            d = np.cos(0.9) * tangent + np.sin(0.9) * side + np.array([0, 0, 0.2])
            grow(ax[i0], d, length * rng.uniform(0.45, 0.65), r0 * (1 - 0.5 * s_k) * 0.6, level + 1, me, s_k)

    grow(np.zeros(3), np.array([0.05, 0.0, 1.0]), 4.0, 0.25, 0, -1, 0.0)
    points = torch.as_tensor(np.stack(surfaces), dtype=dtype)[None]
    parent = torch.as_tensor(parents, dtype=torch.int64)[None]
    s = torch.as_tensor(params, dtype=dtype)[None]
    return TreeBatch(points, parent, s)
