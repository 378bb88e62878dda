"""Rigid motions and normalisation of trees."""

from __future__ import annotations

import torch

from .._checks import check_int

__all__ = ["normalization", "normalize", "rotate", "random_rotation"]


def normalization(points: torch.Tensor, parent: torch.Tensor, mask: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Translation and scale that normalise trees.

    Args:
        points: ``(B, N, H, W, 3)``, ``parent``: ``(B, N) int64``, ``mask``: ``(B, N) bool``.

    Returns:
        ``shift (B, 3)``: minus the root's base centroid; ``scale (B,)``: one
        over the largest distance of a real point from that centroid, so that
        ``(points + shift) * scale`` fits in the unit sphere.
    """
    root = (mask & (parent < 0)).float().argmax(1)  # (B,)
    b = torch.arange(points.shape[0], device=points.device)
    shift = -points[b, root, 0].mean(-2)  # (B, 3)
    centred = points + shift[:, None, None, None, :]
    radius = torch.linalg.vector_norm(centred, dim=-1).masked_fill(~mask[:, :, None, None], 0)
    radius = radius.flatten(1).amax(1)
    scale = 1.0 / radius.clamp(min=torch.finfo(points.dtype).tiny)
    return shift, scale


def normalize(trees, scale: bool = False):
    """Translate each tree so its root's base centroid is the origin; optionally scale into the unit sphere.

    Args:
        trees: a :class:`~treegen.TreeBatch`.
        scale: also scale each tree so its farthest point is at distance 1.

    Returns:
        a new ``TreeBatch``; null branches stay zero.
    """
    from ..structures import TreeBatch

    if not isinstance(trees, TreeBatch):
        raise TypeError(f"trees must be a TreeBatch, got {type(trees).__name__}")
    shift, factor = normalization(trees.points, trees.parent, trees.mask)
    points = trees.points + shift[:, None, None, None, :]
    if scale:
        points = points * factor[:, None, None, None, None]
    return trees.with_points(points)


def rotate(points: torch.Tensor, rotation: torch.Tensor) -> torch.Tensor:
    """Apply rotations ``(B, 3, 3)`` (or one ``(3, 3)``) to ``points (B, ..., 3)``: ``x -> R x``."""
    if rotation.dim() == 2:
        return points @ rotation.T
    shape = points.shape
    flat = points.reshape(shape[0], -1, 3)
    return (flat @ rotation.transpose(-1, -2)).reshape(shape)


def random_rotation(n: int | None = None, generator: torch.Generator | None = None, dtype=torch.float32, device="cpu") -> torch.Tensor:
    """Uniform random rotations in SO(3): ``(n, 3, 3)``, or ``(3, 3)`` when ``n`` is None.

    Drawn on the ``generator``'s device (a CUDA generator draws on the GPU), then moved to ``device``.
    """
    check_int("n", n, 0, allow_none=True)
    m = 1 if n is None else int(n)
    a = torch.randn(m, 3, 3, generator=generator, dtype=torch.float64, device=None if generator is None else generator.device)
    q, r = torch.linalg.qr(a)
    q = q * torch.sign(torch.diagonal(r, dim1=-2, dim2=-1))[:, None, :]
    flip = torch.det(q) < 0
    q[flip, :, 0] = -q[flip, :, 0]
    q = q.to(dtype=dtype, device=device)
    return q[0] if n is None else q
