"""Normals and square-root normal fields (SRNF) of branch surfaces."""

from __future__ import annotations

import math

import torch

__all__ = ["normals", "srnf", "sqrt_scaled"]


def sqrt_scaled(x: torch.Tensor) -> torch.Tensor:
    """``x / sqrt(|x|)`` over the last dimension, ``0`` where ``x = 0``.

    The gradient at ``x = 0`` is taken as zero, so null branches give finite
    gradients (the true derivative is unbounded there).
    """
    sq = (x * x).sum(-1, keepdim=True)
    nonzero = sq > 0
    scale = torch.where(nonzero, sq, torch.ones_like(sq)).pow(-0.25)
    return torch.where(nonzero, x * scale, torch.zeros_like(x))


def normals(points: torch.Tensor) -> torch.Tensor:
    """Normal field ``n = F_u x F_v`` on grid cells.

    Args:
        points: ``(..., H, W, 3)`` branch surfaces.

    Returns:
        ``(..., H-1, W, 3)``: at cell ``(i+1/2, j+1/2)``, the cross product of
        the cell-averaged forward differences, which equals half the cross
        product of the cell diagonals (the cell's vector area over ``du dv``).
        Points outward when the surface follows the project's orientation.
    """
    H, W = points.shape[-3], points.shape[-2]
    nxt = torch.roll(points, -1, dims=-2)
    diag_a = nxt[..., 1:, :, :] - points[..., :-1, :, :]  # F(i+1, j+1) - F(i, j)
    diag_b = nxt[..., :-1, :, :] - points[..., 1:, :, :]  # F(i, j+1) - F(i+1, j)
    scale = 0.5 * (H - 1) * W / (2.0 * math.pi)
    return torch.linalg.cross(diag_a, diag_b, dim=-1) * scale


def srnf(points: torch.Tensor) -> torch.Tensor:
    """Square-root normal field ``q = n / sqrt(|n|)``: ``(..., H, W, 3)`` -> ``(..., H-1, W, 3)``.

    Zero where ``n = 0`` (so on null branches), with finite gradients.
    ``||q||^2`` with :func:`~treegen.geometry.grid.cell_weights` is the area
    of the polyhedral surface spanned by the grid.
    """
    return sqrt_scaled(normals(points))
