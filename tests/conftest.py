"""Shared factories: random batches of trees with null branches."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

import treegen
from treegen import TreeBatch


def make_batch(n_trees: int = 3, seed: int = 0, dtype=torch.float64, grid=(12, 10), nulls: bool = True) -> TreeBatch:
    """Trees of 2-4 levels with bent, tapered, ridged branches; one leaf per tree made null."""
    rng = np.random.default_rng(seed)
    trees = []
    for i in range(n_trees):
        t = treegen.example_tree(
            depth=int(rng.integers(2, 5)), children=int(rng.integers(2, 4)), grid=grid, seed=seed * 100 + i, dtype=dtype
        )
        trees.append(t)
    batch = TreeBatch.cat(trees)
    if nulls:
        mask = batch.mask.clone()
        points = batch.points.clone()
        has_child = batch.num_children() > 0
        for b in range(batch.batch_size):
            leaves = torch.nonzero(batch.mask[b] & ~has_child[b] & (batch.parent[b] >= 0)).flatten()
            k = int(leaves[rng.integers(len(leaves))])
            mask[b, k] = False
            points[b, k] = 0
        batch = TreeBatch(points, batch.parent, batch.s, mask)
    return batch


@pytest.fixture
def batch() -> TreeBatch:
    return make_batch()


def permute_siblings(tree: TreeBatch, seed: int = 0) -> tuple[TreeBatch, np.ndarray]:
    """The same tree with the children of every branch stored in a random order.

    Returns the new tree (B = 1) and ``old_slot (N,)``: the original slot of
    each new slot. Slots are laid out depth-first, so parents precede children.
    """
    rng = np.random.default_rng(seed)
    parent = tree.parent[0].numpy()
    kids = {k: [] for k in range(len(parent))}
    for k in range(1, len(parent)):
        kids[int(parent[k])].append(k)
    order, stack = [], [0]
    while stack:
        k = stack.pop()
        order.append(k)
        ch = kids[k]
        stack.extend(rng.permutation(ch).tolist() if ch else [])
    old = np.array(order)
    new_of_old = np.empty_like(old)
    new_of_old[old] = np.arange(len(old))
    new_parent = np.where(parent[old] >= 0, new_of_old[parent[old].clip(min=0)], -1)
    out = TreeBatch(tree.points[:, old], torch.as_tensor(new_parent)[None], tree.s[:, old], tree.mask[:, old])
    return out, old


def reparameterize(tree: TreeBatch, seed: int = 0, amplitude: float = 0.05, shift: bool = True):
    """Every branch resampled through a random smooth diffeomorphism of the cylinder (and a random shift)."""
    from treegen.registration.reparam import ReparamBasis, jacobian_det, sample_surface

    g = torch.Generator().manual_seed(seed)
    basis = ReparamBasis(3, 2)  # the warp's basis, fixed apart from the registration's default
    N = tree.num_slots
    H, W = tree.grid_size
    coef = amplitude * (2 * torch.rand(N, basis.num_coefficients, generator=g, dtype=tree.dtype) - 1)
    coef = coef / torch.arange(1, basis.num_coefficients + 1, dtype=tree.dtype).sqrt()
    assert bool((jacobian_det(coef, basis, H, W) > 0.2).all())
    k = torch.randint(0, W, (N,), generator=g) if shift else torch.zeros(N, dtype=torch.int64)
    pts = sample_surface(tree.points[0], coef, k, basis)
    return tree.with_points(pts[None]), coef, k


def smooth_pair(depth: int = 3, children: int = 3, factor: int = 4, seed: int = 0, amplitude: float = 0.05, rotation_seed: int = 3, ridges: float = 0.0, copy_seed: int = 0, basis=None):
    """A tree on a 33x32 grid and a rotated, sibling-permuted, reparameterised copy.

    Both are sampled from one fine (1 + 32 factor) x (32 factor) surface, so
    the copy's resampling error is ``factor^2`` times smaller than resampling
    the coarse grid itself would give. Returns ``(target, source, truth)``
    with ``truth`` holding the rotation, the slot permutation ``old_slot``,
    the coefficients and shifts, and the fine tree. ``copy_seed`` draws
    another copy (reparameterisation and permutation) of the same tree;
    ``basis`` is the warp's basis (default ``(3, 2)``).
    """
    from treegen.geometry import place_branches
    from treegen.registration.reparam import ReparamBasis, jacobian_det

    fine = treegen.example_tree(depth=depth, children=children, grid=(32 * factor + 1, 32 * factor), seed=seed, dtype=torch.float64, ridges=ridges)
    coarse_pts = fine.points[:, :, ::factor, ::factor]
    target = fine.with_points(place_branches(coarse_pts, fine.parent, fine.s, fine.mask))
    g = torch.Generator().manual_seed(seed + 1 + 1000 * copy_seed)
    basis = ReparamBasis(3, 2) if basis is None else basis  # the warp's basis, fixed apart from the registration's
    N = fine.num_slots
    coef = amplitude * (2 * torch.rand(N, basis.num_coefficients, generator=g, dtype=torch.float64) - 1)
    coef = coef / torch.arange(1, basis.num_coefficients + 1, dtype=torch.float64).sqrt()
    assert bool((jacobian_det(coef, basis, 33, 32) > 0.2).all())
    shift = torch.randint(0, 32, (N,), generator=g)
    # gamma on the coarse nodes, evaluated on the fine surface (shift in fine steps)
    from treegen.registration.reparam import gamma_at, _sample

    gu, gv, _ = gamma_at(coef, shift, basis, "node", 33, 32)
    src_pts = _sample(fine.points[0], gu, gv, on_cells=False)
    src = target.with_points(src_pts[None])
    R = treegen.random_rotation(generator=torch.Generator().manual_seed(rotation_seed), dtype=torch.float64)
    src, old = permute_siblings(src, seed=seed + 2 + 1000 * copy_seed)
    src = treegen.normalize(src.with_points(src.points @ R.T))
    truth = {"rotation": R, "old_slot": old, "coef": coef, "shift": shift, "gu": gu, "gv": gv, "fine": fine}
    return target, src, truth


def mapped_and_true_points(target: TreeBatch, source: TreeBatch, truth: dict, result):
    """Every source grid point mapped by a registration ``result``, and where it truly came from on the target.

    For a pair of :func:`smooth_pair`. Returns ``(got (M, 3), true (M, 3),
    right_branch (M,) bool, mapped (M,) bool)``, ``M = N H W`` points.
    """
    from treegen.registration.reparam import _sample

    H, W = source.grid_size
    N = source.num_slots
    u = torch.arange(H, dtype=torch.float64) / (H - 1)
    v = torch.arange(W, dtype=torch.float64) * (2 * math.pi / W)
    uu, vv = (x.flatten() for x in torch.meshgrid(u, v, indexing="ij"))
    branch = torch.arange(N).repeat_interleave(H * W)
    tb, tu, tv, ok = result.map_points(branch, uu.repeat(N), vv.repeat(N))
    old = torch.as_tensor(truth["old_slot"])
    true_pts = _sample(truth["fine"].points[0][old], truth["gu"][old], truth["gv"][old], on_cells=False).reshape(-1, 3)
    got = _sample(target.points[0][tb.clamp(min=0).reshape(N, -1)[:, 0]], tu.reshape(N, H, W), tv.reshape(N, H, W),
                  on_cells=False).reshape(-1, 3)
    return got, true_pts, ok & (tb == old[branch]), ok
