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


def _planes(x: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` -> contiguous ``(3, ...)``: elementwise work on whole planes is much faster."""
    return x.movedim(-1, 0).contiguous()


def _unplanes(x: torch.Tensor) -> torch.Tensor:
    return x.movedim(0, -1).contiguous()


def _sqrt_scaled_planes(x: torch.Tensor, factor: float = 1.0) -> torch.Tensor:
    """:func:`sqrt_scaled` of ``factor * x`` for ``x`` laid out as ``(3, ...)``."""
    sq = x[0] * x[0] + x[1] * x[1] + x[2] * x[2]
    scale = torch.where(sq > 0, sq, torch.ones_like(sq)).pow(-0.25) * math.sqrt(factor)
    return torch.where(sq > 0, x * scale, torch.zeros_like(x))


def _normals_planes(pc: torch.Tensor) -> torch.Tensor:
    """Unscaled cell normals of ``(3, ..., H, W)`` surfaces: ``(3, ..., H-1, W)``."""
    nxt = torch.roll(pc, -1, dims=-1)
    a0, a1, a2 = nxt[..., 1:, :] - pc[..., :-1, :]  # F(i+1, j+1) - F(i, j)
    b0, b1, b2 = nxt[..., :-1, :] - pc[..., 1:, :]  # F(i, j+1) - F(i+1, j)
    return torch.stack([a1 * b2 - a2 * b1, a2 * b0 - a0 * b2, a0 * b1 - a1 * b0])


def _normal_scale(H: int, W: int) -> float:
    # n = F_u x F_v of the cell-averaged differences = (diagonal cross product) / (2 du dv)
    return 0.5 * (H - 1) * W / (2.0 * math.pi)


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
    return _unplanes(_normals_planes(_planes(points)) * _normal_scale(H, W))


def srnf(points: torch.Tensor) -> torch.Tensor:
    """Square-root normal field ``q = n / sqrt(|n|)``: ``(..., H, W, 3)`` -> ``(..., H-1, W, 3)``.

    Zero where ``n = 0`` (so on null branches), with finite gradients.
    ``||q||^2`` with :func:`~treegen.geometry.grid.cell_weights` is the area
    of the polyhedral surface spanned by the grid.
    """
    H, W = points.shape[-3], points.shape[-2]
    n = _normals_planes(_planes(points))
    return _unplanes(_sqrt_scaled_planes(n, _normal_scale(H, W)))
