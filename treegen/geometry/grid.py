"""The cylinder grid: discrete derivatives, quadrature weights and medial axes.

A branch is sampled at ``H`` rings ``u_i = i / (H - 1)`` (ends included) and
``W`` points ``v_j = 2 pi j / W`` around each ring (periodic). One derivative
scheme is used everywhere, forward differences, so that fields live where
the scheme defines them:

- ``d_u F`` on *u-edges* ``(i + 1/2, j)``: shape ``(..., H-1, W, 3)``;
- ``d_v F`` on *v-edges* ``(i, j + 1/2)``: shape ``(..., H, W, 3)``;
- normals and SRNFs on *cells* ``(i + 1/2, j + 1/2)``: shape ``(..., H-1, W, 3)``.

Cumulative sums invert the scheme exactly, and the quadrature weights match
where each field lives (midpoint in ``u`` on edges and cells, trapezoid in
``u`` on rings, uniform in ``v``).
"""

from __future__ import annotations

import math

import torch

from ._cache import tensor_cache

__all__ = [
    "grid_steps",
    "d_u",
    "d_v",
    "cell_weights",
    "u_edge_weights",
    "v_edge_weights",
    "medial_axis",
    "interpolate_axis",
]


def check_grids(points, name: str = "points") -> None:
    """Refuse anything but a floating-point tensor of grids ``(..., H, W, 3)`` with ``H >= 2``, ``W >= 3``."""
    if not isinstance(points, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor of grids (..., H, W, 3), got {type(points).__name__}")
    if points.dim() < 3 or points.shape[-1] != 3 or points.shape[-3] < 2 or points.shape[-2] < 3:
        raise ValueError(f"{name} must have shape (..., H, W, 3) with H >= 2 and W >= 3, got {tuple(points.shape)}")
    if not points.is_floating_point():
        raise ValueError(f"{name} must be a floating-point tensor, got dtype {points.dtype}")


def grid_steps(H: int, W: int) -> tuple[float, float]:
    """Parameter steps ``(du, dv) = (1 / (H - 1), 2 pi / W)``."""
    return 1.0 / (H - 1), 2.0 * math.pi / W


def d_u(points: torch.Tensor) -> torch.Tensor:
    """Forward difference along ``u``: ``(..., H, W, 3)`` -> ``(..., H-1, W, 3)``."""
    H = points.shape[-3]
    return (points[..., 1:, :, :] - points[..., :-1, :, :]) * (H - 1)


def d_v(points: torch.Tensor) -> torch.Tensor:
    """Periodic forward difference around ``v``: ``(..., H, W, 3)`` -> ``(..., H, W, 3)``."""
    W = points.shape[-2]
    return (torch.roll(points, -1, dims=-2) - points) * (W / (2.0 * math.pi))


@tensor_cache(64)
def _weights(kind: str, H: int, W: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    du, dv = grid_steps(H, W)
    if kind in ("cell", "u_edge"):
        return torch.full((H - 1, W), du * dv, dtype=dtype, device=device)
    rows = torch.full((H,), du * dv, dtype=torch.float64)
    rows[0] = rows[-1] = 0.5 * du * dv
    return rows[:, None].expand(H, W).to(dtype=dtype, device=device).contiguous()


def cell_weights(H: int, W: int, dtype=torch.float32, device="cpu") -> torch.Tensor:
    """Area element of each grid cell: ``(H-1, W)``; sums to ``2 pi``."""
    return _weights("cell", H, W, dtype, torch.device(device))


def u_edge_weights(H: int, W: int, dtype=torch.float32, device="cpu") -> torch.Tensor:
    """Quadrature weights of ``u``-edge fields (midpoint in ``u``): ``(H-1, W)``."""
    return _weights("u_edge", H, W, dtype, torch.device(device))


def v_edge_weights(H: int, W: int, dtype=torch.float32, device="cpu") -> torch.Tensor:
    """Quadrature weights of ``v``-edge fields (trapezoid in ``u``): ``(H, W)``."""
    return _weights("v_edge", H, W, dtype, torch.device(device))


def medial_axis(points: torch.Tensor) -> torch.Tensor:
    """Ring centroids ``f(u_i) = mean_j F(u_i, v_j)``: ``(..., H, W, 3)`` -> ``(..., H, 3)``."""
    check_grids(points)
    return points.mean(-2)


def interpolate_axis(axis: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Linear interpolation of medial axes at parameters ``s``.

    Args:
        axis: ``(..., H, 3)`` medial axes.
        s: ``(...)`` parameters in ``[0, 1]`` (same leading shape).

    Returns:
        ``(..., 3)`` points ``f(s)``; differentiable in ``axis`` and ``s``.
    """
    H = axis.shape[-2]
    x = s.to(axis.dtype) * (H - 1)
    i0 = x.detach().floor().clamp(0, H - 2).long()
    t = (x - i0.to(axis.dtype))[..., None]
    p0 = torch.gather(axis, -2, i0[..., None, None].expand(*i0.shape, 1, 3)).squeeze(-2)
    p1 = torch.gather(axis, -2, (i0 + 1)[..., None, None].expand(*i0.shape, 1, 3)).squeeze(-2)
    return p0 + t * (p1 - p0)
