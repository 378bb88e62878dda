"""Geodesics between trees: straight lines in the tangent representation of registered trees."""

from __future__ import annotations

from dataclasses import dataclass

import torch

from ._checks import check_int
from .geometry import from_tangent, tangent_inner
from .registration.register import LARGE_BATCH
from .runtime import torch_threads
from .structures import TreeBatch

__all__ = ["GeodesicPath", "geodesic", "interpolate_layout"]


@dataclass
class GeodesicPath:
    """Trees along a geodesic, in the common layout of its endpoints.

    Attributes:
        trees: ``TreeBatch`` of ``steps`` trees, ``trees[0]`` the target, ``trees[-1]`` the
            registered source; a branch present at one end only grows from (or
            shrinks to) its bifurcation point.
        tau: ``(steps,)`` path parameters in ``[0, 1]``.
        fields: tangent fields ``(t_u (steps, N, H-1, W, 3), t_v (steps, N, H, W, 3))`` along the path.
        s: ``(steps, N)`` bifurcation parameters along the path.
        registration: the :class:`~treegen.registration.RegistrationResult` (``None`` when the inputs were a layout).
    """

    trees: TreeBatch
    tau: torch.Tensor
    fields: tuple[torch.Tensor, torch.Tensor]
    s: torch.Tensor
    registration: object = None
    lambda_m: float = 1.0
    lambda_p: float = 1.0
    lambda_s: float = 1.0

    def step_lengths(self) -> torch.Tensor:
        """Tangent-space length of each step of the path: ``(steps - 1,)``.

        The metric of the registration: each slot weighted by ``lambda_s ** depth``.
        """
        t_u, t_v = self.fields
        du, dv = t_u[1:] - t_u[:-1], t_v[1:] - t_v[:-1]
        nonroot = (self.trees.parent[0] >= 0).to(self.s.dtype)
        ds = (self.s[1:] - self.s[:-1]).square() * nonroot
        slot = self.lambda_m * tangent_inner((du, dv), (du, dv)) + self.lambda_p * ds  # (steps - 1, N)
        depth_weight = float(self.lambda_s) ** self.trees[:1].depth()[0].to(self.s.dtype)
        return (slot * depth_weight).sum(-1).clamp(min=0).sqrt()

    @property
    def length(self) -> float:
        """Length of the path in the tangent-space metric."""
        return float(self.step_lengths().sum())


def interpolate_layout(layout: TreeBatch, tau: torch.Tensor) -> tuple[TreeBatch, tuple, torch.Tensor]:
    """Trees at ``tau (T,)`` on the straight line between the two trees of a common layout ``(2, N, ...)``."""
    t_u, t_v = layout.tangent()
    tau = tau.to(layout.dtype)
    w = tau[:, None, None, None, None]
    f_u = (1 - w) * t_u[0] + w * t_u[1]
    f_v = (1 - w) * t_v[0] + w * t_v[1]
    s = (1 - tau[:, None]) * layout.s[0] + tau[:, None] * layout.s[1]
    T, N = len(tau), layout.num_slots
    mask = (layout.mask[0] | layout.mask[1]).expand(T, N).clone()
    mask[tau == 0] = layout.mask[0]  # the ends are exactly the inputs
    mask[tau == 1] = layout.mask[1]
    parent = layout.parent[:1].expand(T, N).contiguous()
    points = from_tangent(f_u, f_v, parent, s, mask)
    return TreeBatch(points, parent, s, mask, validate=False), (f_u, f_v), s


def geodesic(t1: TreeBatch, t2: TreeBatch | None = None, steps: int = 7, **options) -> GeodesicPath:
    """The geodesic from ``t1`` to ``t2``, ``steps`` trees including both ends.

    Args:
        t1, t2: trees (``B = 1`` each), registered first with :func:`treegen.register`
            (``options`` are passed on). Or ``t1`` alone: a ``TreeBatch`` of two
            trees already in a common layout (e.g. ``RegistrationResult.layout``).
        steps: number of trees along the path (at least 2).
    """
    check_int("steps", steps, 2)  # (both ends)
    steps = int(steps)
    registration = None
    if t2 is None:
        if not isinstance(t1, TreeBatch) or t1.batch_size != 2 or not torch.equal(t1.parent[0], t1.parent[1]):
            raise ValueError("with one argument, t1 must be a TreeBatch of 2 trees in one common layout (same parent rows)")
        extra = sorted(set(options) - {"lambda_m", "lambda_p", "lambda_s"})
        if extra:
            raise TypeError(f"geodesic() of a layout takes only the weights lambda_m, lambda_p, lambda_s as options "
                            f"(it registers nothing), got {', '.join(map(repr, extra))}")
        layout = t1
    else:
        from .registration import register
        from .registration.register import check_one_tree, check_registration_options

        check_one_tree(t1, "t1")
        check_one_tree(t2, "t2")
        check_registration_options(options, "geodesic")
        registration = register(t1, t2, **options)
        layout = registration.layout
    tau = torch.linspace(0.0, 1.0, steps, dtype=layout.dtype, device=layout.device)
    # many small tensors: one thread unless the layout is large (as registration does; see runtime.torch_threads)
    with torch_threads(None if layout.num_slots >= LARGE_BATCH else 1):
        trees, fields, s = interpolate_layout(layout, tau)
    weights = (options.get(name, 1.0) for name in ("lambda_m", "lambda_p", "lambda_s"))
    return GeodesicPath(trees, tau, fields, s, registration, *weights)
