"""Trees in a common layout as fixed-length feature vectors, and back.

A tree in a common layout (every tree shares ``N`` slots and one ``parent``
row; slot ``k`` of one tree corresponds to slot ``k`` of every other) is one
point of the tangent space: its tangent fields ``(t_u, t_v)`` on every slot
(zero on null slots) and its bifurcation parameters ``s``. The feature
vector scales the fields by the square roots of their quadrature weights,
so the Euclidean inner product of two feature vectors *is* the tangent-space
inner product (:func:`treegen.geometry.tangent_inner`, summed over slots)
plus ``lambda_p * <s1, s2>``. Statistics on trees (means, PCA, Gaussians)
are then plain linear algebra on these vectors.

Layout of a feature vector ``x (D,)``, ``D = N * ((H-1) W 3 + H W 3 + 1)``::

    [ sqrt(w_u) t_u  (N, H-1, W, 3) | sqrt(w_v) t_v  (N, H, W, 3) | sqrt(lambda_p) s  (N,) ]
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch
from torch.utils.data import IterableDataset

from ..geometry import u_edge_weights, v_edge_weights
from ..structures import TreeBatch

__all__ = [
    "Layout",
    "as_tree_batch",
    "check_common_layout",
    "check_feature_matrix",
    "feature_dim",
    "features_to_tangent",
    "layout_of",
    "slot_energy",
    "tangent_features",
    "tree_features",
]

REGISTER_HINT = (
    "register them first (treegen.karcher_mean registers a dataset to its mean and "
    "returns it in one common layout)"
)


class Layout(NamedTuple):
    """The common layout of a dataset.

    Attributes:
        parent: ``(N,) int64`` parent slot of every slot (``-1`` for roots and free slots).
        mask: ``(N,) bool`` union of the trees' masks: slots real in at least one tree.
        grid: ``(H, W)`` rings along each branch and points around each ring.
    """

    parent: torch.Tensor
    mask: torch.Tensor
    grid: tuple[int, int]

    @property
    def num_slots(self) -> int:
        return int(self.parent.shape[0])


def feature_dim(N: int, H: int, W: int) -> int:
    """Length ``D`` of the feature vector of a tree with ``N`` slots on an ``H x W`` grid."""
    return N * ((H - 1) * W * 3 + H * W * 3 + 1)


def check_feature_matrix(x: torch.Tensor, mean: torch.Tensor) -> torch.Tensor:
    """Feature vectors ``(B, D)`` for a model whose mean is ``(D,)``, on its dtype and device; else a ValueError."""
    D = mean.shape[0]
    if x.dim() != 2 or x.shape[1] != D:
        raise ValueError(f"feature tensor must have shape (B, D) with D = {D}, got {tuple(x.shape)}")
    return x.to(mean)


def _as_float(value) -> float:
    """``float(value)``, or NaN for what is not a number (then refused by the caller's range check)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return math.nan


def _check_lambda_p(lambda_p) -> float:
    lp = _as_float(lambda_p)
    if not (lp > 0 and math.isfinite(lp)):
        raise ValueError(
            f"lambda_p must be a finite number > 0 (the weight of s in the features; "
            f"0 would lose s), got {lambda_p!r}"
        )
    return lp


def tangent_features(t_u: torch.Tensor, t_v: torch.Tensor, s: torch.Tensor, lambda_p: float = 1.0) -> torch.Tensor:
    """Feature vectors of tangent fields and bifurcation parameters.

    Args:
        t_u: ``(..., N, H-1, W, 3) float`` tangent fields on u-edges.
        t_v: ``(..., N, H, W, 3) float`` tangent fields on v-edges.
        s: ``(..., N) float`` bifurcation parameters.
        lambda_p: weight of ``s`` (the feature holds ``sqrt(lambda_p) * s``).

    Returns:
        ``(..., D) float``, ``D = feature_dim(N, H, W)``; see the module docstring
        for the layout. Differentiable.
    """
    lp = _check_lambda_p(lambda_p)
    H, W = t_v.shape[-3], t_v.shape[-2]
    N = t_v.shape[-4]
    if t_u.shape[-4:] != (N, H - 1, W, 3) or t_u.shape[:-4] != t_v.shape[:-4] or s.shape != t_v.shape[:-3]:
        raise ValueError(
            f"t_u, t_v and s must have shapes (..., N, H-1, W, 3), (..., N, H, W, 3) and (..., N) with "
            f"one leading shape, got {tuple(t_u.shape)}, {tuple(t_v.shape)} and {tuple(s.shape)}"
        )
    wu = u_edge_weights(H, W, t_u.dtype, t_u.device).sqrt()[..., None]
    wv = v_edge_weights(H, W, t_v.dtype, t_v.device).sqrt()[..., None]
    return torch.cat(  # flatten, not reshape(..., -1): a batch of 0 trees has no size to infer
        [(t_u * wu).flatten(-4), (t_v * wv).flatten(-4), (s.to(t_v.dtype) * math.sqrt(lp)).flatten(-1)],
        dim=-1,
    )


def tree_features(trees: TreeBatch, lambda_p: float = 1.0) -> torch.Tensor:
    """Feature vectors of trees: ``TreeBatch (B, N, H, W, 3)`` -> ``(B, D) float`` (the points' dtype).

    ``||tree_features(a) - tree_features(b)||^2`` equals the tangent-space
    distance ``sum_slots tangent_inner(t_a - t_b, t_a - t_b) + lambda_p * sum (s_a - s_b)^2``.
    Null slots have zero tangent fields; their ``s`` is kept (in a common
    layout a null slot carries the ``s`` it borrowed from its counterpart).
    The caller is responsible for the trees being in a common layout
    (see :func:`check_common_layout`). Differentiable in the points.
    """
    if not isinstance(trees, TreeBatch):
        raise TypeError(f"trees must be a TreeBatch, got {type(trees).__name__}")
    t_u, t_v = trees.tangent()
    return tangent_features(t_u, t_v, trees.s, lambda_p)


def features_to_tangent(
    x: torch.Tensor, N: int, H: int, W: int, lambda_p: float = 1.0
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Exact inverse of :func:`tangent_features`.

    Args:
        x: ``(..., D) float`` feature vectors, ``D = feature_dim(N, H, W)``.
        N, H, W: slots and grid.
        lambda_p: the weight the features were made with.

    Returns:
        ``(t_u (..., N, H-1, W, 3), t_v (..., N, H, W, 3), s (..., N))``, the
        same dtype as ``x`` (``s`` is not clamped to ``[0, 1]``).
    """
    lp = _check_lambda_p(lambda_p)
    D = feature_dim(N, H, W)
    if x.shape[-1] != D:
        raise ValueError(f"x must have shape (..., D) with D = feature_dim(N={N}, H={H}, W={W}) = {D}, got {tuple(x.shape)}")
    lead = x.shape[:-1]
    nu, nv = N * (H - 1) * W * 3, N * H * W * 3
    wu = u_edge_weights(H, W, x.dtype, x.device).rsqrt()[..., None]
    wv = v_edge_weights(H, W, x.dtype, x.device).rsqrt()[..., None]
    t_u = x[..., :nu].reshape(*lead, N, H - 1, W, 3) * wu
    t_v = x[..., nu : nu + nv].reshape(*lead, N, H, W, 3) * wv
    s = x[..., nu + nv :] * (1.0 / math.sqrt(lp))
    return t_u, t_v, s


def slot_energy(x: torch.Tensor, N: int, H: int, W: int) -> torch.Tensor:
    """Tangent-space norm^2 of every slot's fields: ``(..., D)`` -> ``(..., N)`` (the ``s`` part excluded)."""
    lead = x.shape[:-1]
    nu, nv = N * (H - 1) * W * 3, N * H * W * 3
    eu = x[..., :nu].reshape(*lead, N, -1).square().sum(-1)
    ev = x[..., nu : nu + nv].reshape(*lead, N, -1).square().sum(-1)
    return eu + ev


def check_common_layout(trees: TreeBatch, layout: Layout | None = None, what: str = "trees") -> None:
    """Raise ``ValueError`` unless all trees share one ``parent`` row (and ``layout``'s, if given).

    Args:
        trees: the batch to check.
        layout: a fitted layout the trees must match (slots, ``parent`` and grid).
        what: how the message names the trees.
    """
    if not isinstance(trees, TreeBatch):
        raise TypeError(f"{what} must be a TreeBatch, got {type(trees).__name__}")
    parent = trees.parent
    if layout is not None:
        if tuple(trees.grid_size) != tuple(layout.grid):
            raise ValueError(
                f"{what} are on a {trees.grid_size[0]}x{trees.grid_size[1]} grid but the model was fitted "
                f"on {layout.grid[0]}x{layout.grid[1]}; resample them to the model's grid"
            )
        if trees.num_slots != layout.num_slots:
            raise ValueError(
                f"{what} are not in the model's common layout: they have N={trees.num_slots} slots, "
                f"the model has N={layout.num_slots}; {REGISTER_HINT} and register them to the model's mean"
            )
        ref = layout.parent.to(parent.device)
        diff = parent != ref[None]
        if bool(diff.any()):
            b, k = torch.nonzero(diff)[0].tolist()
            raise ValueError(
                f"{what} are not in the model's common layout: tree {b} has parent {int(parent[b, k])} "
                f"at slot {k}, the model has {int(ref[k])}; {REGISTER_HINT} and register them to the model's mean"
            )
        root = layout.mask.to(parent.device) & (ref < 0)
        moved = (trees.mask & (parent < 0) & ~root[None]).any(1)
        if bool(moved.any()):
            b = int(torch.nonzero(moved)[0])
            raise ValueError(
                f"{what} are not in the model's common layout: tree {b} has its root at slot "
                f"{int(torch.nonzero(trees.mask[b] & (parent[b] < 0))[0])}, the model at slot "
                f"{int(torch.nonzero(root)[0])}; {REGISTER_HINT} and register them to the model's mean"
            )
        return
    diff = parent != parent[:1]
    if bool(diff.any()):
        b, k = torch.nonzero(diff)[0].tolist()
        raise ValueError(
            f"{what} are not in a common layout: tree {b} has parent {int(parent[b, k])} at slot {k} "
            f"but tree 0 has {int(parent[0, k])} (all trees must share N and the parent row, slot k of one "
            f"matching slot k of every other); {REGISTER_HINT}"
        )
    roots = trees.mask & (parent < 0)
    moved = (roots != roots[:1]).any(1)
    if bool(moved.any()):
        b = int(torch.nonzero(moved)[0])
        raise ValueError(
            f"{what} are not in a common layout: tree {b} has its root at slot "
            f"{int(torch.nonzero(roots[b])[0])} but tree 0 at slot {int(torch.nonzero(roots[0])[0])}; "
            f"{REGISTER_HINT}"
        )


def layout_of(trees: TreeBatch) -> Layout:
    """The :class:`Layout` of trees already checked by :func:`check_common_layout`."""
    return Layout(trees.parent[0].clone(), trees.mask.any(0), tuple(trees.grid_size))


def as_tree_batch(X, what: str = "X") -> TreeBatch:
    """A ``TreeBatch`` from a ``TreeBatch``, a ``torch.utils.data.Dataset`` of ``TreeBatch`` items, or an iterable of them.

    Items are concatenated with :meth:`TreeBatch.cat` (which pads ``N`` with
    null slots; items already in one common layout share ``N``).
    """
    if isinstance(X, TreeBatch):
        return X
    # an IterableDataset inherits a __getitem__ that raises: iterate it
    if hasattr(X, "__len__") and hasattr(X, "__getitem__") and not isinstance(X, IterableDataset):
        items = [X[i] for i in range(len(X))]
    else:
        try:
            items = list(X)
        except TypeError:
            raise TypeError(
                f"{what} must be a TreeBatch or a Dataset/iterable of TreeBatch items, got {type(X).__name__}"
            ) from None
    if not items:
        raise ValueError(f"{what} holds no trees (an empty dataset)")
    for i, item in enumerate(items):
        if not isinstance(item, TreeBatch):
            raise TypeError(f"{what}[{i}] must be a TreeBatch, got {type(item).__name__}")
    return TreeBatch.cat(items)
