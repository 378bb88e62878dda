"""Elastic distances between trees and pairwise distance matrices."""

from __future__ import annotations

import numpy as np
import torch

from ..structures import TreeBatch
from .register import register, register_pairs

__all__ = ["distance", "pairwise_distances"]


def distance(t1: TreeBatch, t2: TreeBatch, **options) -> float:
    """Registered elastic distance between two trees (``B = 1`` each); options as :func:`~treegen.register`."""
    return register(t1, t2, **options).distance


def _as_list(trees) -> list[TreeBatch]:
    if isinstance(trees, TreeBatch):
        return [trees[i] for i in range(trees.batch_size)]
    out = []
    for i, t in enumerate(trees):
        if not isinstance(t, TreeBatch):
            raise TypeError(f"trees[{i}] must be a TreeBatch, got {type(t).__name__}")
        out.extend(t[j] for j in range(t.batch_size))
    return out


def pairwise_distances(trees, *, pairs_per_batch: int = 16, progress: bool = True, symmetric: bool = True, **options) -> torch.Tensor:
    """Distance matrix ``(n, n)`` of a collection (a ``TreeBatch`` or a list of them).

    Pairs are registered ``pairs_per_batch`` at a time, their local
    reparameterisations optimised in one batched graph. With ``symmetric``
    only ``i < j`` is registered (``d(j, i)`` is taken as ``d(i, j)``);
    otherwise every ordered pair is, the source onto the target.
    """
    items = _as_list(trees)
    n = len(items)
    D = torch.zeros(n, n, dtype=torch.float64)
    todo = [(i, j) for i in range(n) for j in range(n) if (i < j if symmetric else i != j)]
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=len(todo), desc="distances", unit="pair")
    for start in range(0, len(todo), pairs_per_batch):
        chunk = todo[start : start + pairs_per_batch]
        results = register_pairs([items[i] for i, _ in chunk], [items[j] for _, j in chunk], **options)
        for (i, j), r in zip(chunk, results):
            D[i, j] = r.distance
            if symmetric:
                D[j, i] = r.distance
        if bar is not None:
            bar.update(len(chunk))
    if bar is not None:
        bar.close()
    return D
