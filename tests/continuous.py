"""A tree of continuous branch surfaces, and copies sampled at warped, sub-cell shifted points.

Unlike :func:`conftest.smooth_pair`, nothing here comes from a grid: every
branch is a closed-form surface ``F(u, v)``, so a copy can be sampled at any
points and the true correspondence of every sample is known exactly. The
warps come from a family of their own (not the registration's basis) and
shift every ring by a fraction of a grid column.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["ContinuousTree", "continuous_pair", "mapped_point_errors", "rotation_error_degrees"]


class ContinuousTree:
    """Branches ``F_i(u, v) = c_i(u) + r_i(u, v) (cos v e1_i(u) + sin v e2_i(u))``.

    ``c_i`` a bent axis (quadratic), ``e1, e2`` a smooth frame normal to it,
    ``r_i`` a tapered radius with an elliptic and a three-lobed part.
    Depth 3: a trunk, ``children`` side branches, two twigs on each.
    """

    def __init__(self, seed: int = 0, children: int = 3):
        rng = np.random.default_rng(seed)
        self.parent, self.s = [-1], [0.0]
        self.axes = [(np.zeros(3), np.array([0.0, 0.0, 1.0]), rng.normal(0, 0.06, 3) * [1, 1, 0], 0.06)]
        self.phase = [rng.uniform(0, 2 * math.pi)]
        for level, (count, length, radius) in enumerate(((children, 0.5, 0.028), (2, 0.25, 0.013))):
            for p in [i for i, _ in enumerate(self.parent) if self._depth(i) == level]:
                for k in range(count):
                    s = float(rng.uniform(0.3, 0.85))
                    base = self._axis(p, np.array([s]))[0]
                    turn = 2 * math.pi * (k + rng.uniform(-0.2, 0.2)) / count
                    d = np.array([math.cos(turn), math.sin(turn), rng.uniform(0.4, 0.9)])
                    d = length * d / np.linalg.norm(d)
                    bend = rng.normal(0, 0.12, 3) * length + [0, 0, -0.1 * length]
                    self.parent.append(p)
                    self.s.append(s)
                    self.axes.append((base, d, bend, radius))
                    self.phase.append(rng.uniform(0, 2 * math.pi))

    def _depth(self, i: int) -> int:
        d = 0
        while self.parent[i] >= 0:
            i, d = self.parent[i], d + 1
        return d

    @property
    def num_branches(self) -> int:
        return len(self.parent)

    def _axis(self, i: int, u: np.ndarray) -> np.ndarray:
        base, d, bend, _ = self.axes[i]
        return base + u[..., None] * d + (u**2)[..., None] * bend

    def surface(self, i: int, u: np.ndarray, v: np.ndarray) -> np.ndarray:
        """Points ``(..., 3)`` of branch ``i`` at parameters ``u, v`` (arrays of one shape, float64)."""
        _, d, bend, r0 = self.axes[i]
        c = self._axis(i, u)
        t = d + 2 * u[..., None] * bend
        t = t / np.linalg.norm(t, axis=-1, keepdims=True)
        ref = np.eye(3)[int(np.argmin(np.abs(d)))]
        e1 = ref - (t @ ref)[..., None] * t
        e1 = e1 / np.linalg.norm(e1, axis=-1, keepdims=True)
        e2 = np.cross(t, e1)
        ph = self.phase[i]
        r = r0 * (1 - 0.55 * u) * (1 + 0.15 * np.cos(2 * (v - ph)) + 0.06 * np.cos(3 * v + 2 * u + ph))
        return c + r[..., None] * (np.cos(v)[..., None] * e1 + np.sin(v)[..., None] * e2)


def _grid(H: int, W: int):
    u = np.linspace(0.0, 1.0, H)[:, None] * np.ones((1, W))
    v = (2 * math.pi / W) * np.arange(W)[None, :] * np.ones((H, 1))
    return u, v


def warp(u: np.ndarray, v: np.ndarray, rng: np.random.Generator, W: int, amplitude: float = 1.0):
    """A smooth orientation-preserving warp of the cylinder with a sub-cell shift: ``(u', v')``.

    ``u' = u + a u (1 - u) (1 + 0.5 cos(v + p))`` keeps both end rings;
    ``v' = v + 2 pi (k + f) / W + b (1 + u) / 2 sin(v + q) + c u^2``, with
    ``f`` a fraction of a column in ``[0.2, 0.8]``.
    """
    a = amplitude * rng.uniform(-0.3, 0.3)
    b = amplitude * rng.uniform(-0.25, 0.25)
    c = amplitude * rng.uniform(-0.3, 0.3)
    p, q = rng.uniform(0, 2 * math.pi, 2)
    shift = rng.integers(0, W) + rng.uniform(0.2, 0.8)
    uu = u + a * u * (1 - u) * (1 + 0.5 * np.cos(v + p))
    vv = v + 2 * math.pi * shift / W + b * 0.5 * (1 + u) * np.sin(v + q) + c * u**2
    return uu, vv, a


def _unwarped_s(s: float, a: float) -> float:
    """The source parameter whose ring lies, on average over ``v``, at ``s``: ``x + a x (1 - x) = s``."""
    if abs(a) < 1e-12:
        return s
    return float(((1 + a) - math.sqrt((1 + a) ** 2 - 4 * a * s)) / (2 * a))


def _batch(tree: ContinuousTree, params, dtype, s=None):
    import treegen
    from treegen.geometry import place_branches

    pts = torch.as_tensor(np.stack([tree.surface(i, *params[i]) for i in range(tree.num_branches)]), dtype=torch.float64)
    parent = torch.as_tensor(tree.parent)
    s = torch.as_tensor(tree.s if s is None else s, dtype=torch.float64)
    mask = torch.ones(tree.num_branches, dtype=torch.bool)
    placed = place_branches(pts, parent, s, mask)
    offset = (placed - pts)[:, 0, 0]  # per branch: where placement moved it
    batch = treegen.TreeBatch(placed[None], parent[None], s[None], mask[None])
    return batch.to(dtype), offset


def continuous_pair(grid=(32, 24), seed: int = 0, rotation: str = "so3", amplitude: float = 1.0, permute: bool = True,
                    dtype=torch.float64, copy_seed: int = 0):
    """``(target, source, truth)``: a continuous tree on ``grid``, and a copy sampled at warped points.

    The copy is turned (any rotation for ``"so3"``, about ``z`` by a random
    angle for ``"upright"``, not at all for ``"none"``), its siblings stored
    in a random order, every branch sampled at a warp of its own with a
    sub-cell shift. ``truth`` holds the tree, the rotation, ``old_slot`` and
    the warped parameters of every source node. ``copy_seed`` draws another
    copy of the same tree.
    """
    from conftest import permute_siblings

    import treegen

    H, W = grid
    tree = ContinuousTree(seed)
    rng = np.random.default_rng(seed + 100 + 1000 * copy_seed)
    u, v = _grid(H, W)
    target, target_offset = _batch(tree, [(u, v)] * tree.num_branches, dtype)
    warps = [warp(u, v, rng, W, amplitude) for _ in range(tree.num_branches)]
    warped = [(wu, wv) for wu, wv, _ in warps]
    # a child sits where its parent's warped rings reach its bifurcation point
    s_source = [0.0] + [_unwarped_s(tree.s[i], warps[tree.parent[i]][2]) for i in range(1, tree.num_branches)]
    source, _ = _batch(tree, warped, dtype, s_source)
    if rotation == "so3":
        R = treegen.random_rotation(generator=torch.Generator().manual_seed(seed + 7 + 1000 * copy_seed), dtype=torch.float64)
    else:
        t = rng.uniform(-math.pi, math.pi) if rotation == "upright" else 0.0
        R = torch.tensor([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]],
                         dtype=torch.float64)
    if permute:
        source, old = permute_siblings(source, seed=seed + 3 + 1000 * copy_seed)
    else:
        old = np.arange(tree.num_branches)
    source = treegen.normalize(source.with_points(source.points @ R.T.to(dtype)))
    truth = {"tree": tree, "rotation": R, "old_slot": old, "warped": warped, "offset": target_offset}
    return target, source, truth


def mapped_point_errors(target, source, truth, result) -> np.ndarray:
    """Distance of every mapped source node from its true counterpart on the target, over the tree's size: ``(M,)``.

    A node mapped to the wrong branch, or not mapped, counts as ``inf``.
    """
    tree, old, offset = truth["tree"], truth["old_slot"], truth["offset"].numpy()
    H, W = source.grid_size
    u, v = _grid(H, W)
    N = source.num_slots
    branch = torch.arange(N).repeat_interleave(H * W)
    tb, tu, tv, ok = result.map_points(branch, torch.as_tensor(np.tile(u.ravel(), N)), torch.as_tensor(np.tile(v.ravel(), N)))
    tb, tu, tv = tb.numpy(), tu.double().numpy(), tv.double().numpy()
    size = float(np.linalg.norm(target.points[0][target.mask[0]].reshape(-1, 3).double().numpy(), axis=1).max())
    err = np.full(N * H * W, np.inf)
    for i in range(N):
        rows = slice(i * H * W, (i + 1) * H * W)
        t = int(old[i])
        wu, wv = truth["warped"][t]
        true = tree.surface(t, wu.ravel(), wv.ravel()) + offset[t]
        right = ok.numpy()[rows] & (tb[rows] == t)
        got = tree.surface(t, tu[rows], tv[rows]) + offset[t]
        err[rows] = np.where(right, np.linalg.norm(got - true, axis=1) / size, np.inf)
    return err


def rotation_error_degrees(result, truth) -> float:
    """Angle between the found rotation and the true one (the source was turned by ``R``; undoing it is ``R^T``)."""
    R = truth["rotation"].to(result.rotation.dtype)
    M = result.rotation @ R
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(M)) - 1) / 2))))
