"""Compact trees for registration and the matching of branches at every node.

A ``Tree`` holds one tree with its null branches removed, its SRNFs and the
per-level structure the matchings need. Two matchings are provided, both
recursive over any depth and batched level by level:

- :func:`match_exhaustive`: dynamic programming from the leaves up over every
  pair of branches at the same depth, with the exact recursive cost of every
  pair of subtrees (paper eq. 7) and an optimal assignment at every node.
  Cost grows with the product of the level sizes: for small trees.
- :func:`match_pruned`: from the roots down, the children of matched pairs
  only, with a cheap cost per candidate pair (the branch term, the
  bifurcation term and a lower bound of the subtree term). Cost grows with
  the number of branches times the number of children: for large trees.
"""

from __future__ import annotations

import math
import numbers
from dataclasses import dataclass

import numpy as np
import torch

from ..geometry import normalize, srnf
from .assignment import solve_assignments
from .costs import all_shift_costs, candidate_costs, coarse_spectra, shift_costs, spectra, srnf_sq_norms

__all__ = ["Tree", "Matching", "match_exhaustive", "match_pruned", "match_pruned_rotations", "match_in_order"]


@dataclass
class Weights:
    lambda_m: float = 1.0
    lambda_p: float = 1.0
    lambda_s: float = 1.0

    def __post_init__(self):
        for name in ("lambda_m", "lambda_p", "lambda_s"):
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(value, numbers.Real) or not 0 <= float(value) < math.inf:
                raise ValueError(f"{name} must be a finite number >= 0, got {value!r}")


class Tree:
    """One tree without null branches, translated so its root's base centroid is the origin.

    Attributes:
        points: ``(N, H, W, 3)``; q: ``(N, H-1, W, 3)`` SRNFs; sq: ``(N,)`` ``||q||^2``.
        parent: ``(N,) int64 numpy``; s: ``(N,)`` tensor; depth: ``(N,) numpy``.
        children: ``(N, C) int64 numpy``, children slots padded with ``-1``; n_children ``(N,)``.
        slots: ``(N,)`` slot of each branch in the input batch; num_input_slots: that batch's ``N``, null slots included.
    """

    def __init__(self, trees, index: int = 0, scale: bool = False):
        one = normalize(trees[index], scale=scale)
        keep = torch.nonzero(one.mask[0]).flatten()
        compact = one.tree_list()[0]
        self.slots = keep.cpu().numpy()
        self.num_input_slots = one.num_slots  # null ones included
        self.points = compact.points[0]
        self.s = compact.s[0]
        self.parent = compact.parent[0].cpu().numpy()
        self.depth = compact.depth()[0].cpu().numpy()
        self.q = srnf(self.points)
        self.sq = srnf_sq_norms(self.q)
        self.spec = spectra(self.q)
        self.coarse = coarse_spectra(self.spec)
        self.W = self.q.shape[2]
        n = len(self.parent)
        counts = np.bincount(self.parent[1:], minlength=n) if n > 1 else np.zeros(n, dtype=np.int64)
        self.n_children = counts
        width = int(counts.max()) if n > 1 else 0
        self.children = np.full((n, max(width, 1)), -1, dtype=np.int64)
        if n > 1:
            kids = np.arange(1, n)
            order = np.argsort(self.parent[1:], kind="stable")
            par = self.parent[1:][order]
            start = np.concatenate([[0], np.cumsum(counts)])[par]
            rank = np.arange(len(order)) - start
            self.children[par, rank] = kids[order]
        self.levels = [np.nonzero(self.depth == d)[0] for d in range(int(self.depth.max()) + 1)]

    def __len__(self) -> int:
        return len(self.parent)

    def subtree_costs(self, w: Weights) -> tuple[torch.Tensor, torch.Tensor]:
        """``null (N,)``: cost of matching each subtree with nothing, ``lambda_m ||q||^2 + lambda_s * sum over children``;
        ``desc (N,)``: the children's part alone (a lower-bound ingredient)."""
        null = w.lambda_m * self.sq.clone()
        desc = torch.zeros_like(null)
        par = torch.as_tensor(self.parent, device=null.device)
        for d in range(len(self.levels) - 1, 0, -1):  # one batched step per level
            lv = torch.as_tensor(self.levels[d], device=null.device)
            desc.index_add_(0, par[lv], null[lv])
            up = torch.as_tensor(self.levels[d - 1], device=null.device)
            null[up] = w.lambda_m * self.sq[up] + w.lambda_s * desc[up]
        return null, desc


@dataclass
class Matching:
    """Matched branch pairs (compact indices), with the best cyclic shift of each pair."""

    pairs: np.ndarray  # (P, 2) int64: (target branch, source branch), roots first
    shift: torch.Tensor  # (P,) int64
    branch_cost: torch.Tensor  # (P,) shift-optimal ||q1 - q2||^2


def _children_block(tree: Tree, nodes: np.ndarray, K: int) -> np.ndarray:
    """Children of ``nodes`` padded to ``K`` columns with ``-1``: ``(len(nodes), K)``."""
    out = np.full((len(nodes), K), -1, dtype=np.int64)
    width = min(K, tree.children.shape[1])
    out[:, :width] = tree.children[nodes, :width]
    return out


def _assign(ch1, ch2, pair_cost, null1, null2, device, dtype):
    """Batched assignment of children. ``ch1 (G, K)``, ``ch2 (G, K)`` children (``-1`` pads);
    ``pair_cost(r1, r2)`` -> costs for real children pairs. Returns ``cols (G, K)``, ``total (G,)``."""
    G, K = ch1.shape
    c1 = torch.as_tensor(ch1, device=device)
    c2 = torch.as_tensor(ch2, device=device)
    real1, real2 = c1 >= 0, c2 >= 0
    cost = torch.zeros(G, K, K, dtype=dtype, device=device)
    both = real1[:, :, None] & real2[:, None, :]
    g, i, j = torch.nonzero(both, as_tuple=True)
    if g.numel():
        cost[g, i, j] = pair_cost(c1[g, i], c2[g, j])
    n1 = torch.where(real1, null1[c1.clamp(min=0)], torch.zeros((), dtype=dtype, device=device))
    n2 = torch.where(real2, null2[c2.clamp(min=0)], torch.zeros((), dtype=dtype, device=device))
    cost = torch.where(real1[:, :, None] & ~real2[:, None, :], n1[:, :, None], cost)
    cost = torch.where(~real1[:, :, None] & real2[:, None, :], n2[:, None, :], cost)
    return solve_assignments(cost)


def _group_by_width(k1: np.ndarray, k2: np.ndarray):
    K = np.maximum(k1, k2)
    for width in np.unique(K):
        if width > 0:
            yield int(width), np.nonzero(K == width)[0]


def _rotated(spec: torch.Tensor, O: torch.Tensor) -> torch.Tensor:
    return spec @ O.T.to(spec.dtype)


def _rotated_each(spec: torch.Tensor, rotations: torch.Tensor) -> torch.Tensor:
    """``spec (N, ..., 3)`` under each of ``rotations (S, 3, 3)``: ``(S, N, ..., 3)``."""
    flat = spec.reshape(1, -1, 3).expand(rotations.shape[0], -1, 3)
    return torch.bmm(flat, rotations.transpose(1, 2).to(spec.dtype)).reshape(rotations.shape[0], *spec.shape)


def match_exhaustive(t1: Tree, t2: Tree, O: torch.Tensor, w: Weights) -> Matching:
    """Optimal recursive matching by dynamic programming over all same-depth pairs (leaves up).

    ``O``: the rotation applied to the source.
    """
    device, dtype = t1.q.device, t1.q.dtype
    f2 = _rotated(t2.spec, O)
    null1, _ = t1.subtree_costs(w)
    null2, _ = t2.subtree_costs(w)
    depth = min(len(t1.levels), len(t2.levels))
    pos1 = np.zeros(len(t1), dtype=np.int64)
    pos2 = np.zeros(len(t2), dtype=np.int64)
    for lv in t1.levels:
        pos1[lv] = np.arange(len(lv))
    for lv in t2.levels:
        pos2[lv] = np.arange(len(lv))
    pos1_t, pos2_t = torch.as_tensor(pos1, device=device), torch.as_tensor(pos2, device=device)
    zero_cost = lambda r1, r2: torch.zeros(r1.shape, dtype=dtype, device=device)  # noqa: E731
    D_next = None
    matched_children: list = [None] * depth  # per level: (pairs, C) children matched under each pair
    shifts: list = [None] * depth
    costs: list = [None] * depth
    for d in range(depth - 1, -1, -1):
        a, b = t1.levels[d], t2.levels[d]
        ia, ib = np.repeat(a, len(b)), np.tile(b, len(a))
        ta, tb = torch.as_tensor(ia, device=device), torch.as_tensor(ib, device=device)
        la, lb = torch.as_tensor(a, device=device), torch.as_tensor(b, device=device)
        bc, sh = (x.flatten() for x in all_shift_costs(t1.spec[la], f2[lb], t1.sq[la], t2.sq[lb], t1.W))
        D = w.lambda_m * bc
        if d > 0:
            D = D + w.lambda_p * (t1.s[ta] - t2.s[tb]).square()
        if d + 1 < depth:
            Dn = D_next
            pair_cost = lambda r1, r2, Dn=Dn: Dn[pos1_t[r1], pos2_t[r2]]  # noqa: E731
        else:  # no deeper level on one side: every child is unmatched
            pair_cost = zero_cost
        k1, k2 = t1.n_children[ia], t2.n_children[ib]
        width = int(max(k1.max(initial=0), k2.max(initial=0)))
        M1 = np.full((len(ia), max(width, 1)), -1, dtype=np.int64)
        M2 = np.full_like(M1, -1)
        A = torch.zeros_like(D)
        for K, idx in _group_by_width(k1, k2):  # one batched assignment per children count
            ch1 = _children_block(t1, ia[idx], K)
            ch2 = _children_block(t2, ib[idx], K)
            cols, total = _assign(ch1, ch2, pair_cost, null1, null2, device, dtype)
            A[torch.as_tensor(idx, device=device)] = total
            picked = np.take_along_axis(ch2, cols.cpu().numpy(), 1)
            both = (ch1 >= 0) & (picked >= 0)
            M1[idx, :K] = np.where(both, ch1, -1)
            M2[idx, :K] = np.where(both, picked, -1)
        D = D + w.lambda_s * A
        D_next = D.reshape(len(a), len(b))
        matched_children[d] = (M1, M2)
        shifts[d] = sh.reshape(len(a), len(b))
        costs[d] = bc.reshape(len(a), len(b))
    # backtrack from the roots, level by level, over the matched pairs only
    frontier = np.array([[t1.levels[0][0], t2.levels[0][0]]], dtype=np.int64)
    pairs, out_shift, out_cost = [frontier], [shifts[0][0, :1]], [costs[0][0, :1]]
    for d in range(depth - 1):
        M1, M2 = matched_children[d]
        gi = pos1[frontier[:, 0]] * len(t2.levels[d]) + pos2[frontier[:, 1]]
        c1, c2 = M1[gi].ravel(), M2[gi].ravel()
        keep = c1 >= 0
        frontier = np.stack([c1[keep], c2[keep]], 1)
        if not len(frontier):
            break
        r, c = torch.as_tensor(pos1[frontier[:, 0]]), torch.as_tensor(pos2[frontier[:, 1]])
        pairs.append(frontier)
        out_shift.append(shifts[d + 1][r, c])
        out_cost.append(costs[d + 1][r, c])
    return Matching(np.concatenate(pairs), torch.cat(out_shift), torch.cat(out_cost))


def match_pruned(t1: Tree, t2: Tree, O: torch.Tensor, w: Weights, max_depth: int | None = None) -> Matching:
    """Greedy recursive matching from the roots down, children of matched pairs only.

    The candidate cost of two children is their branch term from low-pass
    spectra (:func:`~treegen.registration.costs.candidate_costs`), their
    bifurcation term, and ``lambda_s (sqrt(desc1) - sqrt(desc2))^2``, a lower
    bound of the cost of matching their own children (triangle inequality on
    the stacked descendant SRNFs). Exact shift-optimal costs are computed for
    the matched pairs only.
    """
    return match_pruned_rotations(t1, t2, O[None], w, max_depth)[0]


def match_pruned_rotations(t1: Tree, t2: Tree, rotations: torch.Tensor, w: Weights,
                           max_depth: int | None = None, exact: bool = True) -> list[Matching]:
    """:func:`match_pruned` for each of ``rotations (S, 3, 3)`` of the source, all in one pass.

    The source's branches are taken ``S`` times over (branch ``b`` under
    rotation ``r`` is ``r * N2 + b``), so every level's assignments of every
    rotation are solved together. Without ``exact``, the matched pairs' costs
    are the low-pass ones of the candidates (and their shifts 0): a cheap
    energy to compare many rotations by.
    """
    device, dtype = t1.q.device, t1.q.dtype
    S, N2 = rotations.shape[0], len(t2)
    null1, desc1 = t1.subtree_costs(w)
    null2, desc2 = t2.subtree_costs(w)
    depth = min(len(t1.levels), len(t2.levels)) if max_depth is None else min(max_depth + 1, len(t1.levels), len(t2.levels))
    # the rotated low-pass spectra of the branches a candidate can be: those above the depth searched
    near = np.nonzero(t2.depth < depth)[0]
    place = np.zeros(N2, dtype=np.int64)
    place[near] = np.arange(len(near))
    near_t, place_t = torch.as_tensor(near, device=device), torch.as_tensor(place, device=device)
    c2 = _rotated_each(t2.coarse[near_t], rotations).flatten(0, 1)  # (S * len(near), ...)
    sq2, null2 = t2.sq[near_t].repeat(S), null2.repeat(S)  # sq2 as c2's rows
    s2, sd2 = t2.s.repeat(S), desc2.sqrt().repeat(S)
    r1, r2 = int(t1.levels[0][0]), int(t2.levels[0][0])
    frontier = np.stack([np.full(S, r1), np.arange(S) * N2 + r2], 1)
    pairs = [frontier]
    sd1 = desc1.sqrt()

    def pair_cost(a, b):
        nb = (b // N2) * len(near) + place_t[b % N2]
        c = candidate_costs(t1.coarse, c2, a, nb, t1.sq, sq2, t1.W)
        return w.lambda_m * c + w.lambda_p * (t1.s[a] - s2[b]).square() + w.lambda_s * (sd1[a] - sd2[b]).square()

    def source_children(nodes, K):
        block = _children_block(t2, nodes % N2, K)
        return np.where(block >= 0, block + (nodes - nodes % N2)[:, None], -1)

    for _ in range(depth - 1):
        k1, k2 = t1.n_children[frontier[:, 0]], t2.n_children[frontier[:, 1] % N2]
        new_pairs = []
        for K, idx in _group_by_width(k1, k2):  # one batched assignment per children count
            ch1 = _children_block(t1, frontier[idx, 0], K)
            ch2 = source_children(frontier[idx, 1], K)
            cols, _ = _assign(ch1, ch2, pair_cost, null1, null2, device, dtype)
            picked = np.take_along_axis(ch2, cols.cpu().numpy(), 1)
            keep = (ch1 >= 0) & (picked >= 0)
            if keep.any():
                new_pairs.append(np.stack([ch1[keep], picked[keep]], 1))
        if not new_pairs:
            break
        frontier = np.concatenate(new_pairs)
        pairs.append(frontier)
    pairs = np.concatenate(pairs)
    rotation_of = pairs[:, 1] // N2
    order = np.argsort(rotation_of, kind="stable")  # each rotation's pairs together, roots first
    pairs, rotation_of = pairs[order], rotation_of[order]
    b = torch.as_tensor(pairs[:, 1] % N2, device=device)
    bounds = np.searchsorted(rotation_of, np.arange(S + 1))
    a = torch.as_tensor(pairs[:, 0], device=device)
    if exact:
        spec = t2.spec[b]  # (P, R, K, 3), each rotated by its own rotation
        turn = rotations[torch.as_tensor(rotation_of, device=device)].transpose(1, 2).to(spec.dtype)
        turned = torch.bmm(spec.reshape(len(pairs), -1, 3), turn).reshape(spec.shape)
        cost, shift = shift_costs(t1.spec, turned, a, torch.arange(len(pairs), device=device), t1.sq, t2.sq[b], t1.W)
    else:
        nb = torch.as_tensor(rotation_of * len(near), device=device) + place_t[b]
        cost = candidate_costs(t1.coarse, c2, a, nb, t1.sq, sq2, t1.W)
        shift = torch.zeros(len(pairs), dtype=torch.int64, device=device)
    return [Matching(np.stack([pairs[i:j, 0], pairs[i:j, 1] % N2], 1), shift[i:j], cost[i:j])
            for i, j in zip(bounds[:-1], bounds[1:])]


def match_in_order(t1: Tree, t2: Tree) -> np.ndarray:
    """The unregistered correspondence: roots together, then the ``i``-th child with the ``i``-th child."""
    frontier = np.array([[t1.levels[0][0], t2.levels[0][0]]], dtype=np.int64)
    pairs = [frontier]
    K = max(t1.children.shape[1], t2.children.shape[1])
    while len(frontier):
        c1 = _children_block(t1, frontier[:, 0], K)
        c2 = _children_block(t2, frontier[:, 1], K)
        keep = (c1 >= 0) & (c2 >= 0)
        frontier = np.stack([c1[keep], c2[keep]], 1)
        pairs.append(frontier)
    return np.concatenate(pairs)
