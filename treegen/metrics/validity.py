"""Is a tree a valid tree? Checks any ``TreeBatch``: data, means, modes and samples alike.

A tree is valid when every real branch is

- finite (its points and ``s``);
- an outward tube: the closed mesh of the branch (grid quads and both end
  caps, as :func:`treegen.io.mesh.tree_to_mesh` builds it) has positive
  signed volume, so its normals ``F_u x F_v`` point out;
- not a stub: its medial axis is at least ``min_length`` times the tree's
  size long (the size is the largest distance of a surface point from the
  root's base centroid);
- attached: its base-ring centroid lies on its parent's medial axis at
  ``s``, to ``attach_tol`` times the tree's size;
- above the ground, when ``ground`` is given (plants): no point lies more
  than ``ground`` times the tree's size below the root's base centroid.

Every check is batched over all branches of all trees.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch

from ..geometry import interpolate_axis
from ..structures import TreeBatch

__all__ = ["ValidityReport", "tree_validity", "branch_measures", "branch_volumes", "faults_of", "DEFAULT_MIN_LENGTH",
           "DEFAULT_GROUND"]

DEFAULT_MIN_LENGTH = 0.02  # the shortest generated branch of any built-in species is 0.049 of its tree's size
DEFAULT_GROUND = 0.02  # plants: how far below the root base (per tree size) a point may lie
_ATTACH_TOL = 1e-3


@dataclass
class ValidityReport:
    """Per tree ``(B,)`` counts of faulty branches, and per branch ``(B, N) bool`` flags.

    Attributes:
        valid: ``(B,) bool``, no fault of any kind.
        non_finite, inverted, stubs, detached, below_ground: ``(B,) int64`` branches with that fault.
        branch_faults: ``(B, N) bool``, real branches with any fault.
    """

    valid: torch.Tensor
    non_finite: torch.Tensor
    inverted: torch.Tensor
    stubs: torch.Tensor
    detached: torch.Tensor
    below_ground: torch.Tensor
    branch_faults: torch.Tensor

    KINDS = ("non_finite", "inverted", "stubs", "detached", "below_ground")

    def counts(self) -> dict[str, int]:
        """Trees with each kind of fault, and ``invalid`` (trees with any), over the batch."""
        out = {k: int((getattr(self, k) > 0).sum()) for k in self.KINDS}
        out["invalid"] = int((~self.valid).sum())
        return out

    def describe(self, i: int) -> str:
        """One line of tree ``i``'s faults (``"valid"`` when it has none)."""
        parts = [f"{int(getattr(self, k)[i])} {k.replace('_', ' ')}" for k in self.KINDS if int(getattr(self, k)[i])]
        return "valid" if not parts else ", ".join(parts)


def branch_volumes(points: torch.Tensor) -> torch.Tensor:
    """Signed volume of each branch's closed tube (quads and end caps): ``(..., H, W, 3)`` -> ``(...)``.

    Positive when ``F_u x F_v`` points out of the branch. By the divergence
    theorem with the field ``(0, 0, z)``, exact on every flat triangle of
    :func:`treegen.io.mesh.grid_faces`: the sum over triangles of the mean
    ``z`` of their corners times the ``z`` part of their vector area (no 3-D
    cross product needed).
    """
    p = points - points.mean((-3, -2), keepdim=True)  # about the branch's own centre: less rounding
    x, y, z = p.unbind(-1)

    def tri(i, j, k):  # 6 * (mean z) * (z-area) of triangles with corners i, j, k
        (xi, yi, zi), (xj, yj, zj), (xk, yk, zk) = i, j, k
        return (zi + zj + zk) * ((xj - xi) * (yk - yi) - (yj - yi) * (xk - xi))

    def corners(t):
        nxt = torch.roll(t, -1, dims=-1)
        return t[..., :-1, :], t[..., 1:, :], nxt[..., 1:, :], nxt[..., :-1, :]

    (ax, bx, cx, dx), (ay, by, cy, dy), (az, bz, cz, dz) = corners(x), corners(y), corners(z)
    A, Bc, C, D = (ax, ay, az), (bx, by, bz), (cx, cy, cz), (dx, dy, dz)
    sides = (tri(A, Bc, C) + tri(A, C, D)).sum((-2, -1))

    def fan(i, reverse):
        ring = (x[..., i, :], y[..., i, :], z[..., i, :])
        centre = tuple(t.mean(-1, keepdim=True).expand_as(t) for t in ring)
        nxt = tuple(torch.roll(t, -1, dims=-1) for t in ring)
        return (tri(centre, nxt, ring) if reverse else tri(centre, ring, nxt)).sum(-1)

    return (sides + fan(0, False) + fan(-1, True)) / 6.0


def _check_fraction(name: str, value, allow_none: bool = False):
    if value is None and allow_none:
        return None
    if isinstance(value, bool) or not isinstance(value, (int, float)) or not 0 <= float(value) < math.inf:
        none = " or None" if allow_none else ""
        raise ValueError(f"{name} must be a finite number >= 0 (a fraction of the tree's size){none}, got {value!r}")
    return float(value)


def tree_validity(
    trees: TreeBatch,
    *,
    min_length: float = DEFAULT_MIN_LENGTH,
    ground: float | None = None,
    attach_tol: float = _ATTACH_TOL,
) -> ValidityReport:
    """Check every real branch of every tree (see the module docstring).

    Args:
        trees: ``TreeBatch (B, N, H, W, 3)``.
        min_length: shortest allowed branch, a fraction of the tree's size.
        ground: for plants, how far below the root base a point may lie, a
            fraction of the tree's size (:data:`DEFAULT_GROUND` suits the
            built-in species); ``None`` skips the check (neurons, vessels).
        attach_tol: largest allowed gap between a child's base and its parent's axis.

    Returns:
        a :class:`ValidityReport`.
    """
    if not isinstance(trees, TreeBatch):
        raise TypeError(f"trees must be a TreeBatch, got {type(trees).__name__}")
    min_length = _check_fraction("min_length", min_length)
    ground = _check_fraction("ground", ground, allow_none=True)
    attach_tol = _check_fraction("attach_tol", attach_tol)
    kinds = faults_of(branch_measures(trees), trees.mask, min_length, ground, attach_tol)
    faults = torch.zeros_like(trees.mask)
    for flags in kinds.values():
        faults |= flags
    return ValidityReport(valid=~faults.any(1), branch_faults=faults, **{k: v.sum(1) for k, v in kinds.items()})


_BLOCK_POINTS = 1 << 21


def branch_measures(trees: TreeBatch, dtype: torch.dtype = torch.float64) -> dict[str, torch.Tensor]:
    """What validity is judged on, per slot ``(B, N)``, computed in ``dtype`` block by block (null slots: zeros).

    ``finite``, ``volume`` (:func:`branch_volumes`), ``length`` (of the medial
    axis), ``gap`` (of the base-ring centroid to the parent's axis at ``s``),
    ``low`` (the lowest point's height above the root's base centroid) and
    ``reach`` (the largest distance of a point from that centroid). A tree's
    size is the largest ``reach`` of its real branches, so the faults of any
    subset of a tree's branches follow from these without another pass.
    """
    B, N, H, W, _ = trees.points.shape
    step = max(1, _BLOCK_POINTS // max(N * H * W, 1))
    parts = [_measures(trees[i : i + step].to(dtype)) for i in range(0, B, step)]
    if not parts:
        return {k: trees.s.new_zeros(0, N) for k in ("volume", "length", "gap", "low", "reach")} | {
            "finite": torch.zeros(0, N, dtype=torch.bool)}
    return {k: torch.cat([p[k] for p in parts]) for k in parts[0]}


def _measures(trees: TreeBatch) -> dict[str, torch.Tensor]:
    trees = trees.detach()
    pts, mask, parent = trees.points, trees.mask, trees.parent
    out = _measures_of(pts, mask, parent, trees.s)
    finite = torch.isfinite(out["volume"]) & torch.isfinite(out["reach"]) & torch.isfinite(trees.s)
    if not bool(finite[mask].all()):  # a branch that is not finite: measure the others without it
        keep = (mask & finite)[:, :, None, None, None]
        out = _measures_of(torch.where(keep, pts, 0.0), mask & finite, parent, trees.s.nan_to_num(0.0))
    out["finite"] = finite
    return out


def _measures_of(pts, mask, parent, s) -> dict[str, torch.Tensor]:
    root = (mask & (parent < 0)).to(pts.dtype)
    base = torch.einsum("bn,bnwc->bc", root, pts[:, :, 0]) / pts.shape[3]
    rel = pts - base[:, None, None, None]
    axis = pts.mean(-2)  # (b, N, H, 3)
    anchor = interpolate_axis(axis[torch.arange(len(parent))[:, None], parent.clamp(min=0)], s.clamp(0, 1))
    return {
        "volume": branch_volumes(pts),
        "length": (axis[:, :, 1:] - axis[:, :, :-1]).norm(dim=-1).sum(-1),
        "gap": torch.where(parent >= 0, (axis[:, :, 0] - anchor).norm(dim=-1), 0.0),
        "low": rel[..., 2].flatten(2).amin(2),
        "reach": rel.square().sum(-1).flatten(2).amax(2).sqrt(),
    }


def faults_of(measures: dict[str, torch.Tensor], mask: torch.Tensor, min_length: float = DEFAULT_MIN_LENGTH,
              ground: float | None = None, attach_tol: float = _ATTACH_TOL,
              margin: bool = False) -> dict[str, torch.Tensor]:
    """The ``(B, N) bool`` faults of each kind of the trees made of the ``mask`` slots, from :func:`branch_measures`.

    ``margin``: judge with room for the rounding of measures taken in float32
    (a branch whose volume is below ``1e-7`` of its length cubed counts as
    inside out, every threshold is tighter by ``1e-4`` of itself), so that
    what passes here passes :func:`tree_validity` in float64.
    """
    tight = 1e-4 if margin else 0.0
    real = mask & measures["finite"]
    size = torch.where(real, measures["reach"], 0.0).amax(1, keepdim=True).clamp(min=torch.finfo(measures["reach"].dtype).tiny)
    below = torch.zeros_like(mask) if ground is None else real & (measures["low"] < -ground * (1 - tight) * size)
    flat = 1e-7 * measures["length"].pow(3) if margin else 0.0
    return {
        "non_finite": mask & ~measures["finite"],
        "inverted": real & ~(measures["volume"] > flat),
        "stubs": real & (measures["length"] < min_length * (1 + tight) * size),
        "detached": real & (measures["gap"] > attach_tol * (1 - tight) * size),
        "below_ground": below,
    }
