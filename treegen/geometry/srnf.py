"""Normals and square-root normal fields (SRNF) of branch surfaces."""

from __future__ import annotations

import math

import torch

from ._chunks import blockwise, planes
from .grid import check_grids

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


def _sqrt_scaled_planes(x: torch.Tensor, factor: float = 1.0) -> torch.Tensor:
    """:func:`sqrt_scaled` of ``factor * x`` for ``x`` laid out as ``(3, ...)``.

    Where ``x = 0`` the squared norm is replaced by infinity, so the scale and
    every gradient are exactly zero there (no ``0 * inf``).
    """
    sq = (x * x).sum(0)
    sq = torch.where(sq > 0, sq, torch.inf)
    norm = sq.sqrt() if factor == 1.0 else sq.sqrt() * (1.0 / factor)
    return x * torch.rsqrt(norm)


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
    check_grids(points)
    return blockwise(_normals, points)[0]


def _normals(points: torch.Tensor) -> tuple[torch.Tensor]:
    H, W = points.shape[-3], points.shape[-2]
    return (_normals_planes(planes(points)) * _normal_scale(H, W),)


def srnf(points: torch.Tensor) -> torch.Tensor:
    """Square-root normal field ``q = n / sqrt(|n|)``: ``(..., H, W, 3)`` -> ``(..., H-1, W, 3)``.

    Zero where ``n = 0`` (so on null branches), with finite gradients.
    ``||q||^2`` with :func:`~treegen.geometry.grid.cell_weights` is the area
    of the polyhedral surface spanned by the grid.
    """
    check_grids(points)
    return blockwise(_srnf, points)[0]


def _srnf(points: torch.Tensor) -> tuple[torch.Tensor]:
    H, W = points.shape[-3], points.shape[-2]
    return (_sqrt_scaled_planes(_normals_planes(planes(points)), _normal_scale(H, W)),)
