"""Differentiable elastic distance between trees in a common layout.

For two trees in one common layout (same ``N`` and ``parent``, slot ``k``
of one matching slot ``k`` of the other), the elastic energy of the
registration objective, without the reparameterisations, is

    d(T1, T2) = lambda_m * sum_slots ||q1 - q2||^2  +  lambda_p * sum_slots (s1 - s2)^2

with ``q`` the SRNF of each branch (zero on null slots) and ``||.||`` the
cell-quadrature L2 norm of :func:`treegen.geometry.srnf_inner`. The ``s``
term runs over every slot: in a common layout a null slot carries the ``s``
it borrowed from its counterpart, so a real/null pair costs only its SRNF
term (``||q_real||^2``, the branch's area). Trees from elsewhere should give
null slots the ``s`` of the matching real slot (or equal values).

Invariances
-----------
The loss compares the two trees slot by slot and point by point, as they
stand. It does not change when

- any branch of either tree is translated on its own (the SRNF sees a
  branch's shape, not where it is): optimising points with it lets children
  drift off their parents; fit :class:`treegen.TreeParameters` instead, whose
  branches stay attached by construction;
- both trees are rotated by the same rotation, shifted by the same number of
  points around every ring, or have their slots permuted alike.

It changes when one tree alone is rotated or reparameterised (register the
trees first: :func:`treegen.register`'s ``layout``), and scaling both trees
by ``c`` scales the SRNF term by ``c^2`` (the ``s`` term not at all).
``tests/test_parameters.py`` checks each of these.

Features for downstream models
------------------------------
:func:`elastic_features` maps each tree to one vector ``f (D_e,)``,
``D_e = N * ((H-1) W 3 + 1)``, such that ``||f(T1) - f(T2)||^2 == d(T1, T2)``
exactly: the SRNF scaled by ``sqrt(lambda_m * cell weight)``, then
``sqrt(lambda_p) * s``. A network can regress these vectors with a plain
mean-squared error, or the loss can be taken against precomputed target
features. (:meth:`treegen.models.PCAGaussian.features` gives the
tangent-space features, and :meth:`~treegen.models.PCAGaussian.encode`
their ``k`` PCA coordinates, the compact input for a downstream model.)
"""

from __future__ import annotations

import math

import torch

from .geometry import cell_weights, srnf_inner
from .stats.features import _as_float
from .structures import TreeBatch

__all__ = ["ElasticTreeLoss", "elastic_distance", "elastic_features"]

_REDUCTIONS = ("mean", "sum", "none")


def _check_weights(lambda_m, lambda_p) -> tuple[float, float]:
    lm, lp = _as_float(lambda_m), _as_float(lambda_p)
    for name, v, given in (("lambda_m", lm, lambda_m), ("lambda_p", lp, lambda_p)):
        if not (v >= 0 and math.isfinite(v)):
            raise ValueError(f"{name} must be a finite number >= 0, got {given!r}")
    return lm, lp


def _check_pair(t1: TreeBatch, t2: TreeBatch) -> None:
    for name, t in (("t1", t1), ("t2", t2)):
        if not isinstance(t, TreeBatch):
            raise TypeError(f"{name} must be a TreeBatch, got {type(t).__name__}")
    B1, B2 = t1.batch_size, t2.batch_size
    if B1 != B2 and 1 not in (B1, B2):
        raise ValueError(f"t1 and t2 must hold the same number of trees (or one of them 1), got {B1} and {B2}")
    if t1.grid_size != t2.grid_size:
        raise ValueError(f"t1 and t2 must share a grid, got {t1.grid_size} and {t2.grid_size}")
    if t1.dtype != t2.dtype:
        raise ValueError(f"t1 and t2 must share a dtype, got {t1.dtype} and {t2.dtype}: convert one with .to(dtype)")
    if t1.num_slots != t2.num_slots:
        raise ValueError(
            f"t1 and t2 are not in a common layout: N={t1.num_slots} and N={t2.num_slots} slots; "
            "register them first (treegen.karcher_mean puts a dataset in one common layout)"
        )
    diff = t1.parent != t2.parent.to(t1.device)
    if bool(diff.any()):
        b, k = torch.nonzero(diff)[0].tolist()
        raise ValueError(
            f"t1 and t2 are not in a common layout: pair {b} has parents {int(t1.parent[min(b, B1 - 1), k])} and "
            f"{int(t2.parent[min(b, B2 - 1), k])} at slot {k}; register them first "
            "(treegen.karcher_mean puts a dataset in one common layout)"
        )


def _reduce(d: torch.Tensor, reduction: str) -> torch.Tensor:
    if reduction == "mean":
        return d.mean()
    if reduction == "sum":
        return d.sum()
    return d


def elastic_distance(
    t1: TreeBatch,
    t2: TreeBatch,
    lambda_m: float = 1.0,
    lambda_p: float = 1.0,
    reduction: str = "mean",
) -> torch.Tensor:
    """Elastic distance between trees in a common layout, squared (see the module docstring).

    This is the energy ``d``, without a square root: for the two trees of a
    ``RegistrationResult.layout`` with ``lambda_s = 1`` it is
    ``result.distance ** 2`` (``treegen.distance`` returns ``sqrt(E)``). A loss
    wants the square: its gradient stays finite where the trees agree.

    Args:
        t1, t2: ``TreeBatch`` of ``B`` trees each (or one of them a single tree,
            compared with every tree of the other), same ``N``, ``parent`` and grid.
        lambda_m: weight of the SRNF term; lambda_p: weight of the ``s`` term.
        reduction: ``"mean"`` or ``"sum"`` over the pairs, or ``"none"`` for ``(B,)``.

    Returns:
        ``() float`` or ``(B,) float`` for ``"none"``; differentiable in the
        points (and ``s``) of both trees, with finite gradients on null slots.
    """
    if reduction not in _REDUCTIONS:
        raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
    lm, lp = _check_weights(lambda_m, lambda_p)
    _check_pair(t1, t2)
    dq = t1.srnf() - t2.srnf().to(t1.points)
    shape = torch.broadcast_shapes(t1.s.shape, t2.s.shape)
    d = lm * srnf_inner(dq, dq).sum(-1) if lm else t1.points.new_zeros(shape[0])
    if lp:
        d = d + lp * (t1.s - t2.s.to(t1.s)).square().sum(-1)
    return _reduce(d.expand(shape[0]), reduction)


def elastic_features(trees: TreeBatch, lambda_m: float = 1.0, lambda_p: float = 1.0) -> torch.Tensor:
    """Vectors ``(B, D_e) float``, ``D_e = N ((H-1) W 3 + 1)``, whose squared distances are :func:`elastic_distance`.

    Layout: ``[sqrt(lambda_m * w) q (N, H-1, W, 3) | sqrt(lambda_p) s (N,)]``,
    ``w`` the cell weights; zero SRNF on null slots. Differentiable.
    """
    if not isinstance(trees, TreeBatch):
        raise TypeError(f"trees must be a TreeBatch, got {type(trees).__name__}")
    lm, lp = _check_weights(lambda_m, lambda_p)
    H, W = trees.grid_size
    w = cell_weights(H, W, trees.dtype, trees.device)[..., None]
    q = trees.srnf() * (w * lm).sqrt()
    return torch.cat([q.flatten(1), trees.s * math.sqrt(lp)], dim=1)


class ElasticTreeLoss(torch.nn.Module):
    """Module form of :func:`elastic_distance`.

    Args:
        lambda_m: weight of the SRNF term (``>= 0``).
        lambda_p: weight of the bifurcation-parameter term (``>= 0``).
        reduction: ``"mean"``, ``"sum"`` or ``"none"``.

    ``loss(t1, t2)`` returns the reduced squared distance; ``loss.features(trees)``
    returns :func:`elastic_features` with the same weights, whose squared
    Euclidean distances equal the per-pair loss.
    """

    def __init__(self, lambda_m: float = 1.0, lambda_p: float = 1.0, reduction: str = "mean") -> None:
        super().__init__()
        _check_weights(lambda_m, lambda_p)
        if reduction not in _REDUCTIONS:
            raise ValueError(f"reduction must be one of {_REDUCTIONS}, got {reduction!r}")
        self.lambda_m = float(lambda_m)
        self.lambda_p = float(lambda_p)
        self.reduction = reduction

    def forward(self, t1: TreeBatch, t2: TreeBatch) -> torch.Tensor:
        return elastic_distance(t1, t2, self.lambda_m, self.lambda_p, self.reduction)

    def features(self, trees: TreeBatch) -> torch.Tensor:
        """``(B, D_e)`` vectors whose squared distances are the per-pair loss."""
        return elastic_features(trees, self.lambda_m, self.lambda_p)

    def extra_repr(self) -> str:
        return f"lambda_m={self.lambda_m}, lambda_p={self.lambda_p}, reduction={self.reduction!r}"
