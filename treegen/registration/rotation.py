"""Rotations: Procrustes on SRNFs under a matching, and starting rotations."""

from __future__ import annotations

import math

import torch

from ..geometry import normals

__all__ = ["procrustes", "principal_axes", "start_rotations", "stands_upright", "suited_rotation"]


def _rolled(q: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """``q (P, R, W, 3)`` with each pair's source index ``j + shift`` moved to ``j``."""
    W = q.shape[2]
    idx = (torch.arange(W, device=q.device)[None, :] + shift[:, None]) % W  # (P, W)
    return torch.gather(q, 2, idx[:, None, :, None].expand(-1, q.shape[1], -1, 3))


def procrustes(
    q1: torch.Tensor, q2: torch.Tensor, shift: torch.Tensor, upright: bool = False, weights: torch.Tensor | None = None
) -> torch.Tensor:
    """Rotation ``O`` maximising ``sum_p w_p <q1_p, O q2_p>`` over matched pairs ``(P, R, W, 3)``.

    ``weights (P,)`` (default 1) are the pairs' weights in the energy, the
    ``lambda_s^depth`` of the tree metric. The SVD of the cross-covariance,
    with the sign of the last singular vector fixed so that ``det O = +1``.
    With ``upright``, only rotations about ``z`` (the 2-D problem in the
    ``xy`` plane).
    """
    if weights is None:
        M = torch.einsum("prwi,prwj->ij", q1, _rolled(q2, shift))
    else:
        M = torch.einsum("p,prwi,prwj->ij", weights.to(q1), q1, _rolled(q2, shift))
    if upright:
        a = M[0, 0] + M[1, 1]
        b = M[1, 0] - M[0, 1]
        theta = torch.atan2(b, a)
        c, s = torch.cos(theta), torch.sin(theta)
        O = torch.eye(3, dtype=q1.dtype, device=q1.device)
        O[0, 0], O[0, 1], O[1, 0], O[1, 1] = c, -s, s, c
        return O
    U, _, Vh = torch.linalg.svd(M)
    d = torch.sign(torch.det(U @ Vh))
    D = torch.diag(torch.stack([torch.ones_like(d), torch.ones_like(d), d]))
    return U @ D @ Vh


def principal_axes(points: torch.Tensor) -> torch.Tensor:
    """Area-weighted principal axes of a tree's surfaces ``(N, H, W, 3)`` about the origin: ``(3, 3)`` columns."""
    n = normals(points)
    area = torch.linalg.vector_norm(n, dim=-1)
    nxt = torch.roll(points, -1, dims=-2)
    centre = 0.25 * (points[:, :-1] + points[:, 1:] + nxt[:, :-1] + nxt[:, 1:])
    C = torch.einsum("nrw,nrwi,nrwj->ij", area, centre, centre)
    _, vecs = torch.linalg.eigh(C)
    if torch.det(vecs) < 0:
        vecs = vecs.clone()
        vecs[:, 0] = -vecs[:, 0]
    return vecs


def start_rotations(points1: torch.Tensor, points2: torch.Tensor, upright: bool = False, extra: int = 0) -> list[torch.Tensor]:
    """Starting rotations of the source: identity, the principal-axis alignments, and ``extra`` turns.

    With ``upright``, turns about ``z`` by multiples of 90 degrees (plus ``extra``
    more). Otherwise the four proper alignments of the principal axes of the
    two trees (axis signs flipped in pairs).
    """
    dtype, device = points1.dtype, points1.device
    eye = torch.eye(3, dtype=dtype, device=device)
    starts = [eye]
    if upright:
        for k in range(1, 4 + extra):
            t = 2 * math.pi * k / (4 + extra)
            R = eye.clone()
            R[0, 0], R[0, 1], R[1, 0], R[1, 1] = math.cos(t), -math.sin(t), math.sin(t), math.cos(t)
            starts.append(R)
        return starts
    E1, E2 = principal_axes(points1), principal_axes(points2)
    for signs in ((1, 1, 1), (1, -1, -1), (-1, 1, -1), (-1, -1, 1)):
        S = torch.diag(torch.tensor(signs, dtype=dtype, device=device))
        starts.append(E1 @ S @ E2.T)
    return starts


UPRIGHT_TILT_DEGREES = 30.0  # the most a root may lean from +z in a tree that stands upright
UPRIGHT_GROUND = 0.05  # and the most a point may lie below its base, as a share of the tree's size


def stands_upright(trees) -> torch.Tensor:
    """Whether each tree stands as a plant does: ``(B,) bool``.

    Its root branch points up (within ``UPRIGHT_TILT_DEGREES`` of ``+z``, from
    its base ring's centroid to its tip ring's) and no point lies below the
    root's base by more than ``UPRIGHT_GROUND`` of the tree's size. Trees
    generated or converted by treegen are ``+z`` up; a neuron, whose
    branches leave the soma in every direction, is not upright.
    """
    from ..metrics.validity import branch_measures

    root = (trees.parent < 0) & trees.mask  # (B, N): one root per tree
    axis = trees.medial_axis().double()  # (B, N, H, 3)
    has_root = root.any(1)
    first = root.double().argmax(1)
    rows = torch.arange(trees.batch_size, device=axis.device)
    rise = axis[rows, first, -1] - axis[rows, first, 0]  # (B, 3)
    leaning = rise[:, 2] < math.cos(math.radians(UPRIGHT_TILT_DEGREES)) * torch.linalg.vector_norm(rise, dim=1)
    m = branch_measures(trees)
    real = trees.mask & m["finite"]
    size = torch.where(real, m["reach"], 0.0).amax(1)
    lowest = torch.where(real, m["low"], math.inf).amin(1)
    return has_root & ~leaning & (lowest >= -UPRIGHT_GROUND * size)


def suited_rotation(*trees) -> str:
    """``"upright"`` (rotations about ``z``) when every given tree stands upright (:func:`stands_upright`),
    else ``"so3"``: what ``rotation="auto"`` of the command line picks."""
    from ..structures import TreeBatch

    for i, t in enumerate(trees):
        if not isinstance(t, TreeBatch):
            raise TypeError(f"trees[{i}] must be a TreeBatch, got {type(t).__name__}")
        if not bool(stands_upright(t).all()):
            return "so3"
    return "upright"
