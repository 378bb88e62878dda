"""The paper's registration metrics: geodesic length before and after registration, cycle consistency."""

from __future__ import annotations

import math

import torch

from ..geometry import normalize, tangent_inner
from ..structures import TreeBatch

__all__ = ["layout_tangent_distance", "geodesic_lengths", "cycle_consistency", "evaluate_points"]

EPSILONS = (0.1, 0.05, 0.02, 0.01)


def layout_tangent_distance(layout: TreeBatch, lambda_m: float = 1.0, lambda_p: float = 1.0, lambda_s: float = 1.0) -> float:
    """Length of the straight line in tangent space between the two trees of a common layout.

    ``sqrt(sum_slots lambda_s^depth (lambda_m ||t1 - t2||^2 + lambda_p (s1 - s2)^2))``
    with the tangent fields of paper eq. 8 (the geodesic of the tangent
    representation, so also the length of :func:`treegen.geodesic`'s path).
    """
    t_u, t_v = layout.tangent()
    diff = (t_u[0] - t_u[1], t_v[0] - t_v[1])
    lam = float(lambda_s) ** layout.depth()[0].to(layout.dtype)
    nonroot = (layout.parent[0] >= 0).to(layout.dtype)
    e = lam * (lambda_m * tangent_inner(diff, diff) + lambda_p * (layout.s[0] - layout.s[1]).square() * nonroot)
    return float(e.sum().clamp(min=0).sqrt())


def geodesic_lengths(target: TreeBatch, source: TreeBatch, **options) -> tuple[float, float]:
    """Geodesic length between two trees before and after registration: ``(before, after)``.

    Before: no rotation, children matched in their stored order, no
    reparameterisation (the unregistered correspondence). After: the layout
    found by :func:`treegen.register`. Both in the tangent-space metric.
    """
    from ..registration.register import register, unregistered_layout

    w = {k: options[k] for k in ("lambda_m", "lambda_p", "lambda_s") if k in options}
    before = layout_tangent_distance(unregistered_layout(target, source, scale=options.get("scale", False)), **w)
    after = layout_tangent_distance(register(target, source, **options).layout, **w)
    return before, after


def evaluate_points(points: torch.Tensor, branch: torch.Tensor, u: torch.Tensor, v: torch.Tensor) -> torch.Tensor:
    """Bilinear surface points: ``points (N, H, W, 3)`` at ``(branch, u, v)`` ``(M,)`` -> ``(M, 3)``.

    ``u`` in ``[0, 1]``, ``v`` in radians (periodic).
    """
    N, H, W, _ = points.shape
    x = u.clamp(0, 1) * (H - 1)
    i0 = x.floor().clamp(0, H - 2).long()
    a = (x - i0.to(x.dtype))[:, None]
    y = torch.remainder(v / (2 * math.pi), 1.0) * W
    j0 = y.floor().long() % W
    b = (y - y.floor())[:, None]
    j1 = (j0 + 1) % W
    p = points
    return ((1 - a) * ((1 - b) * p[branch, i0, j0] + b * p[branch, i0, j1])
            + a * ((1 - b) * p[branch, i0 + 1, j0] + b * p[branch, i0 + 1, j1]))


def cycle_consistency(t1: TreeBatch, t2: TreeBatch, eps=EPSILONS, **options) -> dict:
    """Share of points ``x`` of ``t2`` with ``||x - x'|| > eps`` after ``t2 -> t1 -> t2``.

    Both trees are scaled into the unit sphere; ``t2`` is registered onto
    ``t1`` and ``t1`` onto ``t2``; every grid node of every ``t2`` branch that
    has a counterpart is mapped through both correspondences and compared in
    3-D on the scaled ``t2``.

    Returns:
        ``{"errors": {eps: share of the mapped points}, "errors_all": {eps: share
        of all of t2's points, those without a counterpart counted as errors},
        "mean": mean distance, "mapped": share of t2's points mapped both ways}``.
    """
    from ..registration.register import register

    options = dict(options, scale=True)
    forward = register(t1, t2, **options)  # t2 (source) -> t1 (target)
    backward = register(t2, t1, **options)  # t1 (source) -> t2 (target)
    src = normalize(t2, scale=True)
    H, W = src.grid_size
    slots = torch.nonzero(src.mask[0]).flatten()
    u = torch.arange(H, dtype=src.dtype, device=src.device) / (H - 1)
    v = torch.arange(W, dtype=src.dtype, device=src.device) * (2 * math.pi / W)
    uu, vv = (g.flatten() for g in torch.meshgrid(u, v, indexing="ij"))
    branch = slots.repeat_interleave(H * W)
    uu, vv = uu.repeat(len(slots)), vv.repeat(len(slots))
    b1, u1, v1, ok1 = forward.map_points(branch, uu, vv)
    b2, u2, v2, ok2 = backward.map_points(b1.clamp(min=0), u1, v1)
    ok = ok1 & ok2 & (b2 >= 0)
    x = evaluate_points(src.points[0], branch[ok], uu[ok], vv[ok])
    x_back = evaluate_points(src.points[0], b2[ok], u2[ok], v2[ok])
    dist = (x - x_back).norm(dim=1)
    n = max(int(ok.sum()), 1)
    unmapped = int((~ok).sum())
    return {
        "errors": {float(e): float((dist > e).sum()) / n for e in eps},
        "errors_all": {float(e): float((dist > e).sum() + unmapped) / max(len(ok), 1) for e in eps},
        "mean": float(dist.mean()) if dist.numel() else 0.0,
        "mapped": float(ok.float().mean()),
    }
