"""Elastic distances between trees and pairwise distance matrices."""

from __future__ import annotations

import torch

from .._checks import check_bool, check_int
from ..structures import TreeBatch, check_same_kind, tree_items
from .register import check_one_tree, check_registration_options, register, register_pairs

__all__ = ["distance", "pairwise_distances"]


def distance(t1: TreeBatch, t2: TreeBatch, **options) -> float:
    """Registered elastic distance between two trees (``B = 1`` each); options as :func:`~treegen.register`."""
    check_one_tree(t1, "t1")
    check_one_tree(t2, "t2")
    check_registration_options(options, "distance")
    return register(t1, t2, **options).distance


def _pairs_task(task):
    """Distances of one batch of pairs (module level, so worker processes can unpickle it)."""
    targets, sources, options = task
    return [r.distance for r in register_pairs(targets, sources, **options)]


def pairwise_distances(trees, *, pairs_per_batch: int = 16, progress: bool = True, symmetric: bool = True,
                       backend=None, **options) -> torch.Tensor:
    """Distance matrix ``(n, n)`` of a collection (a ``TreeBatch`` or a list of them).

    Pairs are registered ``pairs_per_batch`` at a time, their local
    reparameterisations optimised in one batched graph. With ``symmetric``
    only ``i < j`` is registered (``d(j, i)`` is taken as ``d(i, j)``);
    otherwise every ordered pair is, the source onto the target. ``backend``
    (a :mod:`treegen.parallel` backend or its name) spreads the batches over
    workers; the batches are the same, so the result is too. For collections
    that do not fit in memory, see :func:`treegen.parallel.distance_matrix`.
    """
    check_int("pairs_per_batch", pairs_per_batch, 1)
    check_bool("symmetric", symmetric)
    check_bool("progress", progress)
    check_registration_options(options, "pairwise_distances")
    items = tree_items(trees)
    check_same_kind(items)
    n = len(items)
    D = torch.zeros(n, n, dtype=torch.float64)
    todo = [(i, j) for i in range(n) for j in range(n) if (i < j if symmetric else i != j)]
    if backend is not None:
        from ..parallel import split_trees, using_backend

        items = split_trees(items)
        chunks = [todo[k : k + pairs_per_batch] for k in range(0, len(todo), pairs_per_batch)]
        tasks = [([items[i] for i, _ in c], [items[j] for _, j in c], options) for c in chunks]
        with using_backend(backend) as be:
            results = be.map(_pairs_task, tasks, progress="distances" if progress else None)
        for c, ds in zip(chunks, results):
            for (i, j), d in zip(c, ds):
                D[i, j] = d
                if symmetric:
                    D[j, i] = d
        return D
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
