"""L2 inner products and norms of fields on the grid, with matching quadrature."""

from __future__ import annotations

import torch

from .grid import cell_weights, v_edge_weights

__all__ = ["srnf_inner", "srnf_norm", "tangent_inner", "tangent_norm", "surface_area"]


def _check_fields(name: str, a, b, trailing: str) -> None:
    """Two fields on one grid (``trailing`` dimensions equal), leading dimensions broadcastable."""
    for n, x in ((f"{name}1", a), (f"{name}2", b)):
        if not isinstance(x, torch.Tensor) or x.dim() < 3 or x.shape[-1] != 3:
            got = tuple(x.shape) if isinstance(x, torch.Tensor) else type(x).__name__
            raise ValueError(f"{n} must be a tensor of shape (..., {trailing}), got {got}")
    ok = a.shape[-3:] == b.shape[-3:]
    try:
        torch.broadcast_shapes(a.shape[:-3], b.shape[:-3])
    except RuntimeError:
        ok = False
    if not ok:
        raise ValueError(f"{name}1 and {name}2 must share a grid (..., {trailing}) with broadcastable leading "
                         f"dimensions, got {tuple(a.shape)} and {tuple(b.shape)}")


def _tangent_pair(name: str, t) -> tuple[torch.Tensor, torch.Tensor]:
    if not isinstance(t, (tuple, list)) or len(t) != 2 or not all(isinstance(x, torch.Tensor) for x in t):
        got = f"a {type(t).__name__} of {len(t)}" if isinstance(t, (tuple, list)) else type(t).__name__
        raise ValueError(f"{name} must be a pair of tangent fields (t_u, t_v), got {got}")
    t_u, t_v = t
    if t_v.dim() < 3 or t_v.shape[-1] != 3 or t_u.shape[-3:] != (t_v.shape[-3] - 1, *t_v.shape[-2:]):
        raise ValueError(f"{name} must be (t_u (..., H-1, W, 3), t_v (..., H, W, 3)), got shapes "
                         f"{tuple(t_u.shape)} and {tuple(t_v.shape)}")
    return t_u, t_v


def srnf_inner(q1: torch.Tensor, q2: torch.Tensor) -> torch.Tensor:
    """``<q1, q2>`` of cell fields: ``(..., H-1, W, 3)`` x2 -> ``(...)``."""
    _check_fields("q", q1, q2, "H-1, W, 3")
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
    (u1, v1), (u2, v2) = _tangent_pair("t1", t1), _tangent_pair("t2", t2)
    _check_fields("t_u", u1, u2, "H-1, W, 3")
    _check_fields("t_v", v1, v2, "H, W, 3")
    H, W = v1.shape[-3], v1.shape[-2]
    wu = cell_weights(H, W, u1.dtype, u1.device)
    wv = v_edge_weights(H, W, v1.dtype, v1.device)
    return ((u1 * u2).sum(-1) * wu).sum((-2, -1)) + ((v1 * v2).sum(-1) * wv).sum((-2, -1))


def tangent_norm(t: tuple[torch.Tensor, torch.Tensor]) -> torch.Tensor:
    """``||t||`` of tangent fields -> ``(...)``."""
    return tangent_inner(t, t).clamp(min=0).sqrt()
