"""Trees from PCA coordinates: the linear decode and the inversion, fused slot by slot.

``x = mean + z @ components`` followed by the least-squares inverse of the
tangent fields and the placement of every branch. Decoding all of ``x``
first and inverting it afterwards moves every feature through main memory
several times; here each slot's columns of ``components`` are decoded
straight into the ring-major layout of
:func:`treegen.geometry.tangent.ring_spectrum` for a block of trees, while
they are in cache, inverted, placed on their parents (placed already: parents come first)
and written once into the output.
"""

from __future__ import annotations

import math
from functools import lru_cache
from typing import Callable

import torch

from ..geometry import grid_steps, interpolate_axis
from ..geometry.tangent import ring_spectrum, spectrum_to_surface, square_rows_, translate_spectrum
from ..structures import TreeBatch
from .features import Layout

__all__ = ["decode_trees"]

# trees per block: enough rows to keep each slot's columns of `components` in use
TREES_PER_BLOCK = 128


@lru_cache(maxsize=8)
def _ring_columns(H: int, W: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Feature columns of slot 0 in ring-major order, and the per-row weights.

    Returns ``(cols_u (H-1, 3, W), cols_v (H, 3, W), weight (2H-1,))``: the
    offsets of ``t_u[i, j, c]`` within the slot's ``t_u`` block and of
    ``t_v[i, j, c]`` within its ``t_v`` block, arranged ``(row, c, j)``; and
    the quadrature weight of each row (features are ``sqrt(weight) * t``).
    """
    i = torch.arange(H)[:, None, None]
    c = torch.arange(3)[None, :, None]
    j = torch.arange(W)[None, None, :]
    cols = (i * W + j) * 3 + c  # (H, 3, W)
    du, dv = grid_steps(H, W)
    ring = torch.ones(H, dtype=torch.float64)
    ring[0] = ring[-1] = 0.5
    weight = torch.cat([torch.full((H - 1,), du * dv, dtype=torch.float64), du * dv * ring])
    return cols[: H - 1].contiguous(), cols, weight


def decode_trees(
    z: torch.Tensor,
    mean: torch.Tensor,
    components: torch.Tensor,
    layout: Layout,
    lambda_p: float,
    prune: Callable[[torch.Tensor], torch.Tensor] | None = None,
) -> TreeBatch:
    """Trees of PCA coordinates: ``decode(mean + z @ components)``, inverted and placed (no autograd).

    Args:
        z: ``(B, k)`` coordinates.
        mean: ``(D,)`` and components: ``(k, D)``, in the feature layout of
            :mod:`treegen.stats.features` for ``layout``.
        layout: the common layout (``N`` slots, ``H x W`` grid).
        lambda_p: the weight of ``s`` in the features.
        prune: maps the slots' tangent norm^2 ``(B, N)`` to the sample masks
            ``(B, N) bool``; ``None`` keeps the union mask.

    Returns:
        ``TreeBatch (B, N, H, W, 3)``: the same trees as inverting the decoded
        features with :func:`treegen.geometry.from_tangent` (to rounding),
        ``s`` clamped to ``[0, 1]``, zeros on null slots.
    """
    B, k = z.shape
    N = layout.num_slots
    H, W = layout.grid
    R = 2 * H - 1
    dev, dt = mean.device, mean.dtype
    nu, nv = N * (H - 1) * W * 3, N * H * W * 3
    parent = layout.parent.to(dev)
    s = torch.addmm(mean[nu + nv :][None], z, components[:, nu + nv :])
    s = s.mul_(1.0 / math.sqrt(float(lambda_p))).clamp_(0.0, 1.0)
    cols_u, cols_v, weight = _ring_columns(H, W)
    cols_u, cols_v = cols_u.to(dev), cols_v.to(dev)
    scale = weight.rsqrt().to(dev, dt)[:, None, None]  # (R, 1, 1): features -> fields
    weight = weight.to(dev, dt)[:, None]  # (R, 1)
    points = torch.empty((B, N, H, W, 3), dtype=dt, device=dev)
    axes = torch.zeros((B, N, H, 3), dtype=dt, device=dev)  # placed medial axes
    energy = torch.zeros((B, N), dtype=dt, device=dev) if prune is not None else None
    bt = min(B, TREES_PER_BLOCK)
    # the mean as a last component with coordinate 1: one product, no broadcast copy of the mean
    z1 = torch.cat([z, z.new_ones(B, 1)], 1)
    comp = z.new_empty((R, k + 1, 3 * W))
    for n in torch.nonzero(layout.mask).flatten().tolist():  # parents before children
        cols = torch.cat([(cols_u + n * (H - 1) * W * 3).flatten(), (cols_v + nu + n * H * W * 3).flatten()])
        torch.mul(components[:, cols].view(k, R, 3 * W).transpose(0, 1), scale, out=comp[:, :k])
        torch.mul(mean[cols].view(R, 3 * W), scale[:, 0], out=comp[:, k])
        p = int(parent[n])
        for b0 in range(0, B, bt):
            b1 = min(B, b0 + bt)
            rows = torch.matmul(z1[b0:b1], comp).view(R, b1 - b0, 3, W)
            norm = square_rows_(rows)
            if energy is not None:
                energy[b0:b1, n] = (norm.square().sum(-1) * weight).sum(0)
            spec, axis = ring_spectrum(rows, squared=False)
            axis = axis.transpose(0, 1)  # (bt, H, 3)
            if p >= 0:
                shift = interpolate_axis(axes[b0:b1, p], s[b0:b1, n])
                translate_spectrum(spec, shift)
                axis = axis + shift[:, None]
            axes[b0:b1, n] = axis
            spectrum_to_surface(spec, out=points[b0:b1, n])
    mask = layout.mask.to(dev).expand(B, N) if prune is None else prune(energy)
    null = ~layout.mask.to(dev)
    if bool(null.any()):
        points[:, null] = 0  # slots never decoded
    if prune is not None:
        dropped = ~mask & layout.mask.to(dev)
        if bool(dropped.any()):
            points[dropped] = 0
    return TreeBatch(points, parent.expand(B, N).contiguous(), s, mask.contiguous(), validate=False)
