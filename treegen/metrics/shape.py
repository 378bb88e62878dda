"""Per-tree shape statistics: what a botanist reads off a tree at a glance.

Each statistic is one number per tree of a ``TreeBatch`` (batched, no loop
over branches), computed on the real branches only, in the tree's own units:

- ``branches``: real branches;
- ``depth``: the largest branching depth (the root is 0);
- ``height``: ``max z - min z`` of the surface points;
- ``crown_width``: twice the largest horizontal distance of a surface point
  from the vertical through the root's base centroid (unchanged by a turn
  about ``z``);
- ``total_length``: the summed lengths of the medial axes;
- ``mean_radius``: the mean over branches of each branch's area over
  ``2 pi`` times its length (the radius of the cylinder of that area and
  length: unchanged by a reparameterisation, where distances from ring
  centroids are not).

They compare collections (generated against real trees, see
:mod:`treegen.metrics.generation`) where a tangent-space distance would
need a registration.
"""

from __future__ import annotations

import math

import torch

from ..structures import TreeBatch

__all__ = ["TREE_STATISTICS", "tree_statistics", "branch_lengths", "branch_radii"]

TREE_STATISTICS = ("branches", "depth", "height", "crown_width", "total_length", "mean_radius")


def _check_trees(trees) -> TreeBatch:
    if not isinstance(trees, TreeBatch):
        raise TypeError(f"trees must be a TreeBatch, got {type(trees).__name__}")
    return trees


def branch_lengths(trees: TreeBatch) -> torch.Tensor:
    """Length of every slot's medial axis (polyline of the ring centroids): ``(B, N)``, 0 on null slots."""
    axis = _check_trees(trees).medial_axis()  # (B, N, H, 3)
    length = (axis[:, :, 1:] - axis[:, :, :-1]).norm(dim=-1).sum(-1)
    return torch.where(trees.mask, length, torch.zeros_like(length))


def branch_radii(trees: TreeBatch) -> torch.Tensor:
    """Every slot's area over ``2 pi`` times its length: ``(B, N)``, 0 on null slots."""
    from ..geometry import surface_area

    area = surface_area(_check_trees(trees).points)
    radius = area / (2.0 * math.pi * branch_lengths(trees).clamp(min=torch.finfo(area.dtype).tiny))
    return torch.where(trees.mask, radius, torch.zeros_like(radius))


def tree_statistics(trees: TreeBatch) -> dict[str, torch.Tensor]:
    """The statistics of :data:`TREE_STATISTICS` for every tree: each ``(B,) float64``.

    A tree without real branches gets zeros.
    """
    trees = _check_trees(trees).detach().to(torch.float64)
    pts = trees.points
    mask = trees.mask
    real = mask[:, :, None, None]
    big = torch.finfo(torch.float64).max
    z = pts[..., 2]
    top = torch.where(real, z, -big).flatten(1).amax(1)
    bottom = torch.where(real, z, big).flatten(1).amin(1)
    root = (mask & (trees.parent < 0)).to(torch.float64)  # (B, N)
    base = torch.einsum("bn,bnwc->bc", root, pts[:, :, 0]) / pts.shape[3]  # (B, 3) root base centroid
    horizontal = (pts[..., :2] - base[:, None, None, None, :2]).norm(dim=-1)
    reach = torch.where(real, horizontal, 0.0).flatten(1).amax(1)
    count = mask.sum(1)
    lengths, radii = branch_lengths(trees), branch_radii(trees)
    depth = torch.where(mask, trees.depth(), 0).amax(1) if trees.num_slots else count * 0
    some = count > 0
    return {
        "branches": count.to(torch.float64),
        "depth": depth.to(torch.float64),
        "height": torch.where(some, top - bottom, 0.0),
        "crown_width": 2.0 * reach,
        "total_length": lengths.sum(1),
        "mean_radius": radii.sum(1) / count.clamp(min=1),
    }
