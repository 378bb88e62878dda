"""L2 inner products and norms of fields on the grid, with matching quadrature."""

from __future__ import annotations

import torch

from .grid import cell_weights, v_edge_weights

__all__ = ["srnf_inner", "srnf_norm", "tangent_inner", "tangent_norm", "surface_area"]


def srnf_inner(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """``<q1, q2>`` of cell fields: ``(..., H-1, W, 3)`` x2 -> ``(...)``."""
    H, W = q1.shape[-3] + 1, q1.shape[-2]
    w = cell_weights(H, W, q1.dtype, q1.device)
    return ((q1 * q2).sum(-1) * w).sum((-2, -1))


def srnf_norm(q: torch.Tensor) -> torch.Tensor:
    """``||q||`` of cell fields ``(..., H-1, W, 3)`` -> ``(...)``; ``||q||^2`` is the surface area."""
    return srnf_inner(q, q).clamp(min=0).sqrt()


def surface_area(points: torch.Tensor) -> torch.Tensor:
    """Area of the polyhedral surface on the grid, ``(..., H, W, 3)`` -> ``(...)``."""
    from .srnf import normals

    n = normals(points)
    H, W = points.shape[-3], points.shape[-2]
    return (torch.linalg.vector_norm(n, dim=-1) * cell_weights(H, W, n.dtype, n.device)).sum((-2, -1))


def tangent_inner(t1: tuple[torch.Tensor, torch.Tensor], t2: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """``<t1, t2>`` of tangent fields ``(t_u (..., H-1, W, 3), t_v (..., H, W, 3))`` -> ``(...)``.

    Midpoint weights in ``u`` on u-edges, trapezoid weights in ``u`` on v-edges,
    uniform in ``v``.
    """
    (u1, v1), (u2, v2) = t1, t2
    H, W = v1.shape[-3], v1.shape[-2]
    wu = cell_weights(H, W, u1.dtype, u1.device)
    wv = v_edge_weights(H, W, v1.dtype, v1.device)
    return ((u1 * u2).sum(-1) * wu).sum((-2, -1)) + ((v1 * v2).sum(-1) * wv).sum((-2, -1))


def tangent_norm(t: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """``||t||`` of tangent fields -> ``(...)``."""
    return tangent_inner(t, t).clamp(min=0).sqrt()
