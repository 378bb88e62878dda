"""Tangent fields (paper eq. 8) and their inverse, exact for integrable fields.

``t_u = F_u / sqrt(|F_u|)`` lives on u-edges ``(..., H-1, W, 3)`` and
``t_v = F_v / sqrt(|F_v|)`` on v-edges ``(..., H, W, 3)``, with the forward
differences of :mod:`treegen.geometry.grid`. The inverse squares the fields
back (``F_u = t_u |t_u|``) and finds the surface whose differences are
closest to them in the weighted L2 norm of the tangent space. For the fields
of a real surface that surface is the original one (to rounding error); for
fields that are not integrable (means, samples, geodesic points) it is the
least-squares surface.

The least-squares problem is separable: the periodic difference operator in
``v`` is diagonal in the Fourier basis, so after one real FFT around every
ring, each frequency is an ``H x H`` linear system whose inverse is
precomputed once per grid. The whole inverse is one FFT, one batched matrix
product and one inverse FFT, for any number of branches.
"""

from __future__ import annotations

import math
from functools import lru_cache

import torch

from .grid import d_u, d_v, grid_steps, interpolate_axis, medial_axis
from .srnf import sqrt_scaled

__all__ = ["tangent", "surface_from_derivatives", "surface_from_tangent", "place_branches", "from_tangent"]


def tangent(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Tangent representation of surfaces.

    Args:
        points: ``(..., H, W, 3)`` branch surfaces.

    Returns:
        ``(t_u, t_v)`` with ``t_u: (..., H-1, W, 3)`` and ``t_v: (..., H, W, 3)``;
        zero (with finite gradients) where a difference vanishes, so on null branches.
    """
    return sqrt_scaled(d_u(points)), sqrt_scaled(d_v(points))


def _unsquare(t: torch.Tensor) -> torch.Tensor:
    return t * torch.linalg.vector_norm(t, dim=-1, keepdim=True)


@lru_cache(maxsize=32)
def _solver(H: int, W: int, dtype: torch.dtype, device: torch.device) -> torch.Tensor:
    """Per-frequency inverses ``(K, H, H)``, ``K = W // 2 + 1``, of the normal equations.

    Minimises ``sum |D_u F - A|^2 + sum_i c_i |D_v F - B|^2`` (``c`` the
    trapezoid weights in ``u``). For frequency 0 the operator is singular
    (translations); its pseudo-inverse is shifted so that the base ring's
    centroid is zero.
    """
    du, dv = grid_steps(H, W)
    D = torch.zeros(H - 1, H, dtype=torch.float64)
    idx = torch.arange(H - 1)
    D[idx, idx] = -1.0 / du
    D[idx, idx + 1] = 1.0 / du
    L_u = D.T @ D
    c = torch.ones(H, dtype=torch.float64)
    c[0] = c[-1] = 0.5
    k = torch.arange(W // 2 + 1, dtype=torch.float64)
    lam = (2.0 - 2.0 * torch.cos(2.0 * math.pi * k / W)) / dv**2
    ops = L_u[None] + lam[:, None, None] * torch.diag(c)[None]
    inv = torch.empty_like(ops)
    inv[1:] = torch.linalg.inv(ops[1:])
    zero = torch.linalg.pinv(ops[0])
    inv[0] = zero - zero[0:1, :]
    return inv.to(dtype=dtype, device=device)


def surface_from_derivatives(f_u: torch.Tensor, f_v: torch.Tensor) -> torch.Tensor:
    """Least-squares surface with given differences, base ring centred at the origin.

    Args:
        f_u: ``(..., H-1, W, 3)`` target ``u``-differences.
        f_v: ``(..., H, W, 3)`` target ``v``-differences.

    Returns:
        ``(..., H, W, 3)`` surface ``F`` minimising the weighted misfit of
        ``(d_u F, d_v F)`` to ``(f_u, f_v)``, with ``mean_j F(0, v_j) = 0``.
        Exact inverse of :func:`~treegen.geometry.grid.d_u` /
        :func:`~treegen.geometry.grid.d_v` on integrable fields.
    """
    H, W = f_v.shape[-3], f_v.shape[-2]
    if f_u.shape[-3:] != (H - 1, W, 3) or f_u.shape[:-3] != f_v.shape[:-3]:
        raise ValueError(
            f"f_u must have shape (..., H-1, W, 3) = {(*f_v.shape[:-3], H - 1, W, 3)} to match f_v, "
            f"got {tuple(f_u.shape)}"
        )
    du, dv = grid_steps(H, W)
    # Right-hand side of the normal equations: D_u^T f_u + C D_v^T f_v.
    pad = torch.nn.functional.pad(f_u, (0, 0, 0, 0, 1, 1))
    rhs = (pad[..., :-1, :, :] - pad[..., 1:, :, :]) / du
    rv = (torch.roll(f_v, 1, dims=-2) - f_v) / dv
    rv = torch.cat([0.5 * rv[..., :1, :, :], rv[..., 1:-1, :, :], 0.5 * rv[..., -1:, :, :]], -3)
    rhs = rhs + rv
    spec = torch.fft.rfft(rhs, dim=-2)  # (..., H, K, 3) complex
    solver = _solver(H, W, f_v.dtype, f_v.device)  # (K, H, H)
    lead = spec.shape[:-3]
    K = spec.shape[-2]
    # (K, H, M) with M = batch * 3 * 2 (real and imaginary parts).
    flat = torch.view_as_real(spec).reshape(-1, H, K, 6).permute(2, 1, 0, 3).reshape(K, H, -1)
    sol = torch.bmm(solver, flat)
    sol = sol.reshape(K, H, -1, 3, 2).permute(2, 1, 0, 3, 4).contiguous()
    sol = torch.view_as_complex(sol).reshape(*lead, H, K, 3)
    return torch.fft.irfft(sol, n=W, dim=-2)


def surface_from_tangent(t_u: torch.Tensor, t_v: torch.Tensor) -> torch.Tensor:
    """Invert tangent fields of single branches: ``(..., H-1, W, 3), (..., H, W, 3)`` -> ``(..., H, W, 3)``.

    The base ring is centred at the origin (the tangent fields do not see
    translations).
    """
    return surface_from_derivatives(_unsquare(t_u), _unsquare(t_v))


def place_branches(
    local: torch.Tensor,
    parent: torch.Tensor,
    s: torch.Tensor,
    mask: torch.Tensor | None = None,
    origin: torch.Tensor | None = None,
) -> torch.Tensor:
    """Translate branches so each child's base centroid sits on its parent's medial axis.

    Args:
        local: ``(..., N, H, W, 3)`` branch surfaces in any position.
        parent: ``(..., N) int64`` parent slots (``-1`` for the root), parents before children.
        s: ``(..., N)`` bifurcation parameters in ``[0, 1]``.
        mask: ``(..., N) bool`` real branches; null branches come out as zeros.
        origin: ``(..., 3)`` where the root's base centroid goes (default the origin).

    Returns:
        ``(..., N, H, W, 3)`` placed surfaces. Uses pointer jumping over the
        parent chains: ``O(log depth)`` batched gathers, no loop over branches.
    """
    H = local.shape[-3]
    axis = medial_axis(local)  # (..., N, H, 3)
    base = axis[..., 0, :]  # (..., N, 3)
    # Attachment on the parent's (unplaced) axis, relative to the parent's base.
    safe_parent = parent.clamp(min=0)
    s_pos = s.to(local.dtype) * (H - 1)
    i0 = s_pos.detach().floor().clamp(0, H - 2).long()
    flat_axis = axis.flatten(-3, -2)  # (..., N*H, 3)
    idx = safe_parent * H + i0
    p0 = torch.gather(flat_axis, -2, idx[..., None].expand(*idx.shape, 3))
    p1 = torch.gather(flat_axis, -2, (idx + 1)[..., None].expand(*idx.shape, 3))
    t = (s_pos - i0.to(local.dtype))[..., None]
    attach = p0 + t * (p1 - p0)
    parent_base = torch.gather(base, -2, safe_parent[..., None].expand(*parent.shape, 3))
    is_root = (parent < 0)[..., None]
    root_at = torch.zeros_like(base) if origin is None else origin[..., None, :].expand_as(base)
    # offset of a child = offset of its parent + (attachment - parent base) - own base,
    # so placed base = placed parent axis at s.
    step = torch.where(is_root, root_at, attach - parent_base)
    total = step
    ptr = parent
    while bool((ptr >= 0).any()):
        has = ptr >= 0
        safe = ptr.clamp(min=0)
        total = total + torch.where(has[..., None], torch.gather(total, -2, safe[..., None].expand(*safe.shape, 3)), 0.0)
        ptr = torch.where(has, torch.gather(ptr, -1, safe), ptr)
    placed = local + (total - base)[..., None, None, :]
    if mask is not None:
        placed = placed * mask[..., None, None, None].to(placed.dtype)
    return placed


def from_tangent(
    t_u: torch.Tensor,
    t_v: torch.Tensor,
    parent: torch.Tensor,
    s: torch.Tensor,
    mask: torch.Tensor | None = None,
    origin: torch.Tensor | None = None,
) -> torch.Tensor:
    """Invert the tangent fields of trees and assemble them.

    Args:
        t_u: ``(..., N, H-1, W, 3)`` and ``t_v``: ``(..., N, H, W, 3)`` tangent fields.
        parent: ``(..., N) int64``, ``s``: ``(..., N)``, ``mask``: ``(..., N) bool``.
        origin: ``(..., 3)`` position of the root's base centroid (default 0).

    Returns:
        ``(..., N, H, W, 3)`` surfaces: each branch the least-squares surface of
        its fields, each child's base centroid on its parent's medial axis at
        ``s``; zeros on null branches.
    """
    return place_branches(surface_from_tangent(t_u, t_v), parent, s, mask, origin)
