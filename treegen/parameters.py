"""A tree as learnable parameters: fit a tree by gradient descent and keep it a tree.

Optimising the points of a :class:`~treegen.TreeBatch` directly with
:class:`~treegen.ElasticTreeLoss` lets branches drift off their parents: the
SRNF of a branch does not see where the branch is, so moving one branch
changes the loss by exactly 0. :class:`TreeParameters` holds what a tree is
made of instead (each branch's tangent fields, the bifurcation parameters
``s`` and where the root stands) and builds the points with
:func:`~treegen.geometry.from_tangent`, which places every child's base on
its parent's medial axis at ``s``: branches stay attached by construction,
whatever the optimiser does.

    params = TreeParameters(start)                  # start: TreeBatch
    opt = torch.optim.Adam(params.parameters(), lr=1e-2)
    for step in range(200):
        opt.zero_grad()
        loss = ElasticTreeLoss()(params(), target)  # target in the same layout
        loss.backward()
        opt.step()
    fitted = params().detach()
"""

from __future__ import annotations

import torch

from .geometry import from_tangent
from .geometry.transforms import normalization
from .structures import TreeBatch

__all__ = ["TreeParameters"]


class TreeParameters(torch.nn.Module):
    """Trees parameterised by their tangent fields, ``s`` and root positions; ``forward()`` returns the ``TreeBatch``.

    Args:
        trees: the starting trees, ``TreeBatch (B, N, H, W, 3)``; their layout
            (``parent``, ``mask``) is kept fixed.
        learn_s: make ``s`` a parameter (clamped to ``[0, 1]`` in ``forward``;
            roots keep 0); else it stays as given.
        learn_origin: make each root's base centroid a parameter (``(B, 3)``);
            else it stays where the trees' roots start.

    Parameters: ``t_u (B, N, H-1, W, 3)``, ``t_v (B, N, H, W, 3)``, ``s (B, N)``,
    ``origin (B, 3)``. Null slots stay exactly zero (their gradients are zero).
    ``forward()`` returns ``TreeBatch(from_tangent(t_u, t_v, parent, s, mask, origin), ...)``:
    the least-squares surfaces of the fields, each child's base on its parent.
    """

    def __init__(self, trees: TreeBatch, learn_s: bool = True, learn_origin: bool = True) -> None:
        super().__init__()
        if not isinstance(trees, TreeBatch):
            raise TypeError(f"trees must be a TreeBatch, got {type(trees).__name__}")
        for name, flag in (("learn_s", learn_s), ("learn_origin", learn_origin)):
            if not isinstance(flag, bool):
                raise ValueError(f"{name} must be a bool, got {flag!r}")
        if not trees.points.is_floating_point():
            raise ValueError(f"trees must have floating points, got {trees.dtype}")
        trees = trees.detach()
        t_u, t_v = trees.tangent()
        origin = -normalization(trees.points, trees.parent, trees.mask)[0]  # (B, 3) root base centroids
        self.t_u = torch.nn.Parameter(t_u.clone())
        self.t_v = torch.nn.Parameter(t_v.clone())
        # learned: parameters; held: buffers of the same name (saved alike, not optimised)
        for name, value, learn in (("s", trees.s.clone(), learn_s), ("origin", origin, learn_origin)):
            if learn:
                setattr(self, name, torch.nn.Parameter(value))
            else:
                self.register_buffer(name, value)
        self.register_buffer("parent", trees.parent.clone())
        self.register_buffer("mask", trees.mask.clone())

    def forward(self) -> TreeBatch:
        s = torch.where(self.parent < 0, 0.0, self.s.clamp(0.0, 1.0))
        points = from_tangent(self.t_u, self.t_v, self.parent, s, self.mask, self.origin)
        return TreeBatch(points, self.parent, s, self.mask, validate=False)

    def extra_repr(self) -> str:
        B, N, H, W, _ = self.t_v.shape
        return f"trees={B}, slots={N}, grid={H}x{W}, learn_s={isinstance(self.s, torch.nn.Parameter)}, " \
               f"learn_origin={isinstance(self.origin, torch.nn.Parameter)}"
