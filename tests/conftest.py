"""Shared factories: random batches of trees with null branches."""

from __future__ import annotations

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
