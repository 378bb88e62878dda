"""Registration of two trees: rotation, shifts, local reparameterisations and branch matching.

Minimises over the source's rotation ``O`` in SO(3), a matching of branches
at every node (null branches padding the smaller side), a cyclic shift and a
local reparameterisation ``gamma`` of every matched branch:

    E = sum over matched pairs  lambda_s^depth (lambda_m ||q1 - (O q2, gamma)||^2 + lambda_p (s1 - s2)^2)
      + sum over unmatched branches  lambda_s^depth lambda_m ||q||^2

(paper eq. 7 unrolled from the leaves up; a null branch borrows its
counterpart's ``s``, so an unmatched branch costs exactly its own SRNF
norm). The distance is ``sqrt(E)`` between the two trees of the resulting
common layout.

Stages, each batched over branches (and over tree pairs in
:func:`register_pairs`):

1. rotation search: from several starts (identity and the principal-axis
   alignments), alternate the matching with closed-form Procrustes on the
   matched SRNFs; keep the best;
2. matching: exact dynamic programming when the trees are small enough,
   else the pruned top-down matching (``strategy``);
3. local reparameterisation of every matched pair and the rotation,
   jointly (one batched Levenberg-Marquardt problem);
4. the common layout: target slots first, then the source's unmatched
   branches; the source moved onto the target (rotated, shifted,
   reparameterised, re-attached).

Every pair is registered in one canonical order (the smaller tree as the
target) and the result inverted where the caller's order is the other:
``register(b, a)`` is the inverse of ``register(a, b)``, at the same distance.
"""

from __future__ import annotations

import math
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from .._checks import check_bool, check_int
from ..geometry import place_branches, srnf
from ..metrics.registration import layout_tangent_distance
from ..runtime import torch_threads
from ..structures import TreeBatch
from .costs import srnf_sq_norms
from .reparam import (ReparamBasis, apply_gamma, invert_gamma, mean_u_at, mean_u_map, optimize_registration,
                      sample_surface, sample_surface_inverse, small_product, warp_srnf)
from .rotation import procrustes, start_rotations
from .tree import Matching, Tree, Weights, match_exhaustive, match_in_order, match_pruned, match_pruned_rotations

__all__ = ["register", "register_pairs", "RegistrationResult", "layout_energy", "unregistered_layout"]

STRATEGIES = ("auto", "exhaustive", "pruned")
LARGE_BATCH = 2000  # matched pairs from which the reparameterisation uses every intra-op thread
LARGE_TREE = 2000  # matched pairs of one registration from which the large-tree settings apply
LARGE_TREE_STEPS = 3  # Levenberg-Marquardt steps at most for such trees
ROTATIONS = ("so3", "upright", "none")


@dataclass
class RegistrationResult:
    """What :func:`register` found for one (target, source) pair.

    All positions are in the normalised frame (each tree's root base centroid
    at the origin; scaled into the unit sphere when ``scale=True``).

    Attributes:
        rotation: ``(3, 3)`` applied to the source, ``x -> R x``.
        pairs: ``(P, 2) int64``: matched (target slot, source slot), slots of the input trees.
        shift: ``(P,) int64`` cyclic shift of each pair (source ``j + shift`` faces target ``j``).
        coef: ``(P, C)`` local reparameterisation coefficients (``basis``).
        distance_before: unregistered distance (no rotation, children in given order, no reparameterisation).
        distance: registered elastic (SRNF) distance, between the two trees of ``layout``.
        tangent_distance: the same pair's distance in the tangent representation
            (paper eq. 8): the length of the geodesic between them.
        inverted: the pair was registered in the other order (see :func:`register`) and
            this is the inverse: ``coef`` and ``shift`` then warp the target's
            branches onto the source's (``source o gamma^-1`` faces the target),
            and ``distance`` is the other order's, to which the layout's own
            agrees to resampling accuracy (``tangent_distance`` is the layout's,
            the length of its geodesic).
        layout: ``TreeBatch`` of 2 trees in one common layout: ``[target, source moved onto it]``.
        target_slot: ``(N_layout,)`` input slot of the target branch in each layout slot (``-1``: none).
        source_slot: ``(N_layout,)`` input slot of the source branch in each layout slot (``-1``: none).
    """

    rotation: torch.Tensor
    pairs: np.ndarray
    shift: torch.Tensor
    coef: torch.Tensor
    basis: ReparamBasis
    distance_before: float
    distance: float
    tangent_distance: float
    layout: TreeBatch
    target_slot: np.ndarray
    source_slot: np.ndarray
    strategy: str
    seconds: float = 0.0
    energy_terms: dict = field(default_factory=dict)
    inverted: bool = False
    _grid: tuple = (0, 0)
    _source_slots: int = 0  # N of the source as given (map_points refuses slots beyond it)

    @property
    def target(self) -> TreeBatch:
        return self.layout[0]

    @property
    def aligned_source(self) -> TreeBatch:
        """The source moved onto the target (rotated, matched, reparameterised), in the common layout."""
        return self.layout[1]

    def matching(self) -> dict[int, int | None]:
        """Target slot -> matched source slot (``None`` where the target branch has no counterpart)."""
        out = {int(t): None for t in self.target_slot if t >= 0}
        out.update({int(a): int(b) for a, b in self.pairs})
        return out

    def map_points(self, branch, u, v):
        """Map source points ``(branch, u, v)`` to the target.

        Args:
            branch: ``(M,) int64`` source slots; ``u``: ``(M,)`` in ``[0, 1]``; ``v``: ``(M,)`` radians.

        Returns:
            ``(target_branch (M,) int64, u' (M,), v' (M,), matched (M,) bool)``:
            the target slot and parameters facing each source point; where the
            source branch has no counterpart, ``target_branch`` is ``-1``.
        """
        dev = self.coef.device
        branch = torch.as_tensor(branch, device=dev)
        if branch.dtype.is_floating_point or branch.dtype.is_complex or branch.dtype == torch.bool:
            raise ValueError(f"branch must hold integer source slots, got dtype {branch.dtype}")
        branch = branch.to(torch.int64)
        u = torch.as_tensor(u, dtype=self.coef.dtype, device=dev)
        v = torch.as_tensor(v, dtype=self.coef.dtype, device=dev)
        if branch.dim() != 1 or u.shape != branch.shape or v.shape != branch.shape:
            raise ValueError(
                f"branch, u and v must be 1-D of one length M, got shapes "
                f"{tuple(branch.shape)}, {tuple(u.shape)}, {tuple(v.shape)}"
            )
        n = self._source_slots
        outside = (branch < 0) | (branch >= n) if n else branch < 0
        if bool(outside.any()):
            i = int(torch.nonzero(outside)[0])
            within = f"0 .. {n - 1} (the source's slots)" if n else ">= 0"
            raise IndexError(f"branch must lie in {within}, got branch[{i}] = {int(branch[i])}")
        for name, x, low, high in (("u", u, 0.0, 1.0), ("v", v, -math.inf, math.inf)):
            bad = ~torch.isfinite(x) | (x < low) | (x > high)
            if bool(bad.any()):
                i = int(torch.nonzero(bad)[0])
                where = "finite, in [0, 1]" if name == "u" else "finite (radians)"
                raise ValueError(f"{name} must be {where}, got {name}[{i}] = {float(x[i])}")
        pairs = torch.as_tensor(self.pairs, dtype=torch.int64, device=dev).reshape(-1, 2)
        pair_of = torch.full((int(pairs[:, 1].max()) + 1 if len(pairs) else 1,), -1, dtype=torch.int64, device=dev)
        pair_of[pairs[:, 1]] = torch.arange(len(pairs), device=dev)
        inside = (branch >= 0) & (branch < len(pair_of))
        p = torch.where(inside, pair_of[branch.clamp(0, len(pair_of) - 1)], -1)
        matched = p >= 0
        ps = p.clamp(min=0)
        to_target = apply_gamma if self.inverted else invert_gamma
        uu, vv = to_target(self.coef[ps], self.shift[ps], self.basis, self._grid[1], u, v)
        target = pairs[:, 0][ps]
        return (torch.where(matched, target, -1), torch.where(matched, uu, u), torch.where(matched, vv, v), matched)

    def to_dict(self) -> dict:
        """JSON-ready summary."""
        return {
            "distance_before": self.distance_before,
            "distance": self.distance,
            "tangent_distance": self.tangent_distance,
            "rotation": self.rotation.tolist(),
            "matching": [[int(a), int(b)] for a, b in self.pairs],
            "strategy": self.strategy,
            "seconds": self.seconds,
            "energy_terms": self.energy_terms,
        }


def check_one_tree(trees, name: str) -> None:
    if not isinstance(trees, TreeBatch):
        raise TypeError(f"{name} must be a TreeBatch, got {type(trees).__name__}")
    if trees.batch_size != 1:
        raise ValueError(f"{name} must hold one tree (B = 1), got B = {trees.batch_size}; index it, e.g. {name}[0]")
    real = trees.points[trees.mask]
    if real.numel() and bool((real == real.reshape(-1, 3)[:1]).all()):
        raise ValueError(f"{name} is degenerate: every point of its real branches is the same point "
                         f"{[round(float(x), 6) for x in real.reshape(-1, 3)[0]]} (no surface to register)")


def _depth_weights(depth: np.ndarray, lambda_s: float, device, dtype) -> torch.Tensor:
    return torch.as_tensor(float(lambda_s) ** depth.astype(np.float64), dtype=dtype, device=device)


def _pair_weights(t1: Tree, m: Matching, w: Weights) -> torch.Tensor | None:
    """``lambda_s^depth`` of each matched pair, the weight of its shape term (``None`` when all are 1)."""
    if float(w.lambda_s) == 1.0:
        return None
    return _depth_weights(t1.depth[m.pairs[:, 0]], w.lambda_s, t1.q.device, t1.q.dtype)


def matching_energy(t1: Tree, t2: Tree, pairs: np.ndarray, branch_cost: torch.Tensor, w: Weights, max_depth=None) -> torch.Tensor:
    """Energy of a matching with per-pair branch costs (shift-optimal, no local reparameterisation)."""
    return matching_energies(t1, t2, [Matching(pairs, None, branch_cost)], w, max_depth)[0]


def matching_energies(t1: Tree, t2: Tree, matchings: list, w: Weights, max_depth=None) -> torch.Tensor:
    """:func:`matching_energy` of each of several matchings of one pair of trees, all at once: ``(S,)``."""
    dev, dt = t1.q.device, t1.q.dtype
    pairs = np.concatenate([m.pairs for m in matchings])
    which = torch.as_tensor(np.repeat(np.arange(len(matchings)), [len(m.pairs) for m in matchings]), device=dev)
    a, b = torch.as_tensor(pairs[:, 0], device=dev), torch.as_tensor(pairs[:, 1], device=dev)
    lam1 = _depth_weights(t1.depth, w.lambda_s, dev, dt)
    lam2 = _depth_weights(t2.depth, w.lambda_s, dev, dt)
    nonroot = torch.as_tensor(t1.parent[pairs[:, 0]] >= 0, device=dev)
    cost = torch.cat([m.branch_cost for m in matchings])
    matched = lam1[a] * (w.lambda_m * cost + w.lambda_p * (t1.s[a] - t2.s[b]).square() * nonroot)
    # the unmatched branches (within max_depth) of each matching: all of them, less the matched ones
    deepest = math.inf if max_depth is None else max_depth
    un1 = torch.as_tensor(t1.depth <= deepest, device=dev)[None].repeat(len(matchings), 1)
    un2 = torch.as_tensor(t2.depth <= deepest, device=dev)[None].repeat(len(matchings), 1)
    un1[which, a] = False
    un2[which, b] = False
    total = torch.zeros(len(matchings), dtype=dt, device=dev).index_add_(0, which, matched)
    return total + w.lambda_m * ((un1 * (lam1 * t1.sq)).sum(1) + (un2 * (lam2 * t2.sq)).sum(1))


def layout_energy(layout: TreeBatch, w: Weights) -> tuple[torch.Tensor, dict]:
    """Energy between the two trees of a common layout ``(2, N, H, W, 3)``, and its terms.

    The terms: ``shape`` and ``bifurcation`` (which sum to the energy), and
    ``target_only``, the part of ``shape`` on the target's branches that the
    source has no counterpart for.
    """
    q = srnf(layout.points) * layout.mask[:, :, None, None, None].to(layout.dtype)
    H, W = layout.grid_size
    cell = (1.0 / (H - 1)) * (2.0 * math.pi / W)
    lam = float(w.lambda_s) ** layout.depth()[0].to(layout.dtype)
    shape = w.lambda_m * cell * (q[0] - q[1]).square().sum((1, 2, 3))
    nonroot = (layout.parent[0] >= 0).to(layout.dtype)
    bif = w.lambda_p * (layout.s[0] - layout.s[1]).square() * nonroot
    target_only = (layout.mask[0] & ~layout.mask[1]).to(layout.dtype)
    terms = {"shape": float((lam * shape).sum()), "bifurcation": float((lam * bif).sum()),
             "target_only": float((lam * shape * target_only).sum())}
    return (lam * (shape + bif)).sum(), terms


def _rotate_q(q: torch.Tensor, O: torch.Tensor) -> torch.Tensor:
    """SRNFs (or their spectra) ``(..., 3)`` of the rotated source."""
    return q @ O.T.to(q.dtype)


def _match(t1, t2, O, w, strategy, max_depth=None) -> Matching:
    if strategy == "exhaustive":
        return match_exhaustive(t1, t2, O, w)
    return match_pruned(t1, t2, O, w, max_depth=max_depth)


UPRIGHT_ANGLES = 36  # turns about z whose matchings are compared before any is refined
REFINED_STARTS = 3  # the best local minima among them that are refined


def _search_rotation(t1: Tree, t2: Tree, w: Weights, rotation: str, iterations: int, max_depth):
    """The source's rotation whose pruned matching has the lowest energy.

    ``"upright"``: the matchings of ``UPRIGHT_ANGLES`` turns about ``z`` all
    around (their energies from low-pass costs), and the ``REFINED_STARTS``
    best local minima of those energies on the circle refined, so that a
    turn of the source by any angle finds the same registration. ``"so3"``:
    the identity and the principal-axis alignments refined. A refinement
    alternates matching and (weighted) Procrustes, every start at once.
    """
    upright = rotation == "upright"
    if upright:
        starts = torch.stack(start_rotations(t1.points, t2.points, upright=True, extra=UPRIGHT_ANGLES - 4))
        scan = match_pruned_rotations(t1, t2, starts, w, max_depth, exact=False)
        energy = matching_energies(t1, t2, scan, w, max_depth).tolist()
        n = len(energy)
        minima = [i for i in range(n) if energy[i] <= energy[i - 1] and energy[i] <= energy[(i + 1) % n]]
        starts = starts[sorted(minima, key=lambda i: (energy[i], i))[:REFINED_STARTS]]
    else:
        starts = torch.stack(start_rotations(t1.points, t2.points))
    active = list(range(len(starts)))
    for _ in range(iterations):
        if not active:
            break
        still = []
        for i, m in zip(active, match_pruned_rotations(t1, t2, starts[active], w, max_depth)):
            a = torch.as_tensor(m.pairs[:, 0], device=t1.q.device)
            b = torch.as_tensor(m.pairs[:, 1], device=t1.q.device)
            O = procrustes(t1.q[a], t2.q[b], m.shift, upright=upright, weights=_pair_weights(t1, m, w))
            if not bool((O - starts[i]).abs().max() < 1e-7):
                still.append(i)
            starts[i] = O
        active = still
    final = match_pruned_rotations(t1, t2, starts, w, max_depth)
    energy = matching_energies(t1, t2, final, w, max_depth).tolist()
    return starts[min(range(len(starts)), key=lambda i: (energy[i], i))]


def _resolve_strategy(t1: Tree, t2: Tree, strategy: str, max_exhaustive_pairs: int) -> str:
    if strategy not in STRATEGIES:
        raise ValueError(f"strategy must be one of {STRATEGIES}, got {strategy!r}")
    if strategy != "auto":
        return strategy
    n = sum(len(a) * len(b) for a, b in zip(t1.levels, t2.levels))
    return "exhaustive" if n <= max_exhaustive_pairs else "pruned"


@dataclass
class _Stage:
    t1: Tree
    t2: Tree
    O: torch.Tensor
    matching: Matching
    strategy: str
    before: float
    t0: float
    O_search: torch.Tensor  # the rotation before the refinement through the reparameterisations


def _check_pair(target, source, rotation) -> None:
    check_one_tree(target, "target")
    check_one_tree(source, "source")
    if target.grid_size != source.grid_size:
        raise ValueError(f"target and source must share a grid (H, W), got {target.grid_size} and {source.grid_size}")
    if (target.dtype, target.device) != (source.dtype, source.device):
        raise ValueError(
            f"target and source must share a dtype and device, got {target.dtype} on {target.device} "
            f"and {source.dtype} on {source.device} (convert one with .to(...))"
        )
    if rotation not in ROTATIONS:
        raise ValueError(f"rotation must be one of {ROTATIONS}, got {rotation!r}")


def _prepare(target, source, w, rotation, strategy, scale, rotation_iterations, max_exhaustive_pairs, rotation_depth) -> _Stage:
    t0 = time.perf_counter()
    t1, t2 = Tree(target, scale=scale), Tree(source, scale=scale)
    in_order = match_in_order(t1, t2)
    a, b = torch.as_tensor(in_order[:, 0]), torch.as_tensor(in_order[:, 1])
    plain = srnf_sq_norms(t1.q[a] - t2.q[b])  # no rotation, no shift
    before = float(matching_energy(t1, t2, in_order, plain, w).clamp(min=0).sqrt())
    strategy = _resolve_strategy(t1, t2, strategy, max_exhaustive_pairs)
    O = torch.eye(3, dtype=t1.q.dtype, device=t1.q.device)
    if rotation != "none":
        if rotation_depth is None:  # large trees: the trunk and main limbs decide the rotation
            rotation_depth = None if len(t1) + len(t2) <= 1000 else 2
        O = _search_rotation(t1, t2, w, rotation, rotation_iterations, rotation_depth)
    m = _match(t1, t2, O, w, strategy)
    return _Stage(t1, t2, O, m, strategy, before, t0, O)


def _pair_of_source(t2: Tree, pairs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``(pair (n2,), kids (k,))``: each source branch's matched pair (``-1`` where unmatched), and
    the source branches whose parent is matched (whose ``s`` its ``gamma`` moves)."""
    pair_of_2 = np.full(len(t2.parent), -1, dtype=np.int64)
    pair_of_2[pairs[:, 1]] = np.arange(len(pairs))
    kids = np.nonzero(t2.parent >= 0)[0]
    return pair_of_2, kids[pair_of_2[t2.parent[kids]] >= 0]


def _carried_s(t2: Tree, pairs: np.ndarray, coef: torch.Tensor, basis: ReparamBasis, pair_kids=None) -> torch.Tensor:
    """The source's ``s (n2,)`` with every child of a matched branch carried through its parent's ``gamma``.

    A child sits at ``s`` along its parent; on the reparameterised parent that
    point is at the ``u`` whose ring-averaged image is ``s`` (the u-map inverted).
    ``pair_kids``: :func:`_pair_of_source` of ``t2`` and ``pairs``, when the caller has it.
    """
    dev = t2.s.device
    s2 = t2.s.clone()
    pair_of_2, kids = _pair_of_source(t2, pairs) if pair_kids is None else pair_kids
    if len(kids):
        grid_u, ubar = mean_u_map(coef, basis)
        rows = ubar[torch.as_tensor(pair_of_2[t2.parent[kids]], device=dev)]  # (k, S)
        s_k = t2.s[torch.as_tensor(kids, device=dev)]
        idx = torch.searchsorted(rows, s_k[:, None].contiguous()).squeeze(1).clamp(1, rows.shape[1] - 1)
        lo, hi = rows.gather(1, (idx - 1)[:, None]).squeeze(1), rows.gather(1, idx[:, None]).squeeze(1)
        frac = ((s_k - lo) / (hi - lo).clamp(min=1e-12)).clamp(0, 1)
        s2[torch.as_tensor(kids, device=dev)] = (grid_u[idx - 1] + frac * (grid_u[idx] - grid_u[idx - 1])).clamp(0, 1)
    return s2


def _helpful_gammas(st: _Stage, coef: torch.Tensor, basis: ReparamBasis, w: Weights) -> tuple[torch.Tensor, torch.Tensor]:
    """``coef`` with the ``gamma`` of a pair set to the identity where it raises the energy, and the carried ``s``.

    The reparameterisation lowers each pair's shape term, but it also moves
    the ``s`` of the branch's children, which that optimisation does not see:
    a pair keeps its ``gamma`` only if the shape term it saves is at least the
    bifurcation energy its matched children lose. Pairs are independent (a
    child's ``s`` depends on its parent's ``gamma`` only), so this takes the
    better of the two for each: at the final rotation, the reparameterisation
    never raises the energy of a pair with its children's ``s`` terms.

    Returns:
        ``(coef (P, C), s (n2,))``: the kept coefficients and the source's
        ``s`` carried through them (:func:`_carried_s`).
    """
    t1, t2, O, m = st.t1, st.t2, st.O, st.matching
    pairs = m.pairs
    pair_of_2, kids = _pair_of_source(t2, pairs)
    s_gamma = _carried_s(t2, pairs, coef, basis, (pair_of_2, kids))
    if not len(pairs) or float(w.lambda_p) == 0 or not bool(coef.any()):
        return coef, s_gamma
    parent_of_b = t2.parent[pairs[:, 1]]
    child = np.nonzero((parent_of_b >= 0) & (pair_of_2[parent_of_b.clip(min=0)] >= 0))[0]  # pairs of matched parents
    if not len(child):
        return coef, s_gamma
    dev, dt = t1.q.device, t1.q.dtype
    a, b = torch.as_tensor(pairs[:, 0], device=dev), torch.as_tensor(pairs[:, 1], device=dev)
    q1, q2 = t1.q[a], _rotate_q(t2.q[b], O)
    lam1 = _depth_weights(t1.depth, w.lambda_s, dev, dt)
    warped = warp_srnf(q2, coef, m.shift, basis)
    identity = warp_srnf(q2, torch.zeros_like(coef), m.shift, basis)
    gain = w.lambda_m * lam1[a] * (srnf_sq_norms(q1 - identity) - srnf_sq_norms(q1 - warped))
    ca, cb = a[child], b[child]
    lost = w.lambda_p * lam1[ca] * ((t1.s[ca] - s_gamma[cb]).square() - (t1.s[ca] - t2.s[cb]).square())
    parent_pair = torch.as_tensor(pair_of_2[parent_of_b[child]], device=dev)
    keep = gain >= torch.zeros_like(gain).index_add_(0, parent_pair, lost)
    # the children of a pair that returns to the identity keep their own s
    reset = torch.as_tensor(kids, device=dev)[~keep[torch.as_tensor(pair_of_2[t2.parent[kids]], device=dev)]]
    s_gamma[reset] = t2.s[reset]
    return coef * keep.to(coef.dtype)[:, None], s_gamma


def _finish(st: _Stage, coef: torch.Tensor, basis: ReparamBasis, w: Weights, tangent: bool = True) -> RegistrationResult:
    """The registration result; never further apart than the shift-only registration (``reparam=False``).

    The reparameterisations are chosen on the warped SRNFs ``(q o gamma) sqrt(det)``,
    the distance is measured on the resampled surfaces ``F o gamma``: on coarse
    grids with strongly curved branches the two can disagree, and the
    rotation refined through the warped branches with them. Where the
    shift-only layout at the searched rotation is closer, it is returned.
    Without ``tangent`` (a result about to be inverted), its tangent distance is left at NaN.
    """
    result = _layout_result(st, st.O, *_helpful_gammas(st, coef, basis, w), basis, w, tangent=False)
    if bool(coef.any()) or not torch.equal(st.O_search, st.O):
        zero = torch.zeros_like(coef)
        plain = _layout_result(st, st.O_search, zero, _carried_s(st.t2, st.matching.pairs, zero, basis), basis, w,
                               tangent=False)
        if plain.distance < result.distance:
            result = plain
    if tangent:
        result.tangent_distance = layout_tangent_distance(result.layout, w.lambda_m, w.lambda_p, w.lambda_s)
    result.seconds = time.perf_counter() - st.t0
    return result


def _layout_result(st: _Stage, O: torch.Tensor, coef: torch.Tensor, s2: torch.Tensor, basis: ReparamBasis,
                   w: Weights, moved: torch.Tensor | None = None, tangent: bool = True) -> RegistrationResult:
    """The common layout and result of rotation ``O``, the stage's matching and ``coef``; ``s2`` the carried ``s``.

    ``moved``: the source's branches already rotated and resampled (default:
    rotated by ``O``, matched ones resampled through ``coef``). Without
    ``tangent``, the tangent distance (the layout's tangent fields, a cost of
    its own) is left at NaN.
    """
    t1, t2, m = st.t1, st.t2, st.matching
    n1, n2 = len(t1), len(t2)
    pairs = m.pairs
    matched2 = np.zeros(n2, dtype=bool)
    matched2[pairs[:, 1]] = True
    extra = np.nonzero(~matched2)[0]  # source branches without a counterpart, in source order
    N = n1 + len(extra)
    slot_of_2 = np.full(n2, -1, dtype=np.int64)
    slot_of_2[pairs[:, 1]] = pairs[:, 0]
    slot_of_2[extra] = n1 + np.arange(len(extra))
    parent = np.concatenate([t1.parent, np.where(t2.parent[extra] >= 0, slot_of_2[t2.parent[extra]], -1)])
    src_of_slot = np.full(N, -1, dtype=np.int64)
    src_of_slot[pairs[:, 0]] = pairs[:, 1]
    src_of_slot[n1 + np.arange(len(extra))] = extra
    dev = t1.q.device
    H, W = t1.points.shape[1:3]
    # source geometry: rotated; matched branches shifted and reparameterised
    if moved is None:
        p2 = t2.points @ O.T
        moved = p2.clone()
        b = torch.as_tensor(pairs[:, 1], device=dev)
        if len(pairs):
            moved[b] = sample_surface(p2[b], coef, m.shift, basis)
    has2 = torch.as_tensor(src_of_slot >= 0, device=dev)
    src = torch.as_tensor(src_of_slot.clip(min=0), device=dev)
    has1 = torch.zeros(N, dtype=torch.bool, device=dev)
    has1[:n1] = True
    s_src = torch.where(has2, s2[src], torch.cat([t1.s, t1.s.new_zeros(len(extra))]))
    s_tgt = torch.cat([t1.s, t2.s[torch.as_tensor(extra, device=dev)]]) if len(extra) else t1.s.clone()
    s_tgt = torch.where(has1, s_tgt, s_src)  # null target branches borrow the source's s
    s_src = torch.where(has2, s_src, s_tgt)  # and null source branches the target's
    parent_t = torch.as_tensor(parent, device=dev)
    pts_src = torch.where(has2[:, None, None, None], moved[src], 0.0)
    pts_src = place_branches(pts_src, parent_t, s_src, has2)
    pts_tgt = torch.cat([t1.points, t1.points.new_zeros(len(extra), H, W, 3)])
    layout = TreeBatch(  # built from two valid trees (a distance that overflows is refused by register_pairs)
        torch.stack([pts_tgt, pts_src]),
        parent_t.expand(2, N).contiguous(),
        torch.stack([s_tgt, s_src]),
        torch.stack([has1, has2]),
        validate=False,
    )
    energy, terms = layout_energy(layout, w)
    target_slot = np.concatenate([t1.slots, np.full(len(extra), -1)])
    source_slot = np.where(src_of_slot >= 0, t2.slots[src_of_slot.clip(min=0)], -1)
    pairs_in = np.stack([t1.slots[pairs[:, 0]], t2.slots[pairs[:, 1]]], 1)
    return RegistrationResult(
        rotation=O,
        pairs=pairs_in,
        shift=m.shift,
        coef=coef,
        basis=basis,
        distance_before=st.before,
        distance=float(energy.clamp(min=0).sqrt()),
        tangent_distance=layout_tangent_distance(layout, w.lambda_m, w.lambda_p, w.lambda_s) if tangent else math.nan,
        layout=layout,
        target_slot=target_slot,
        source_slot=source_slot,
        strategy=st.strategy,
        seconds=time.perf_counter() - st.t0,
        energy_terms=terms,
        _grid=(H, W),
        _source_slots=t2.num_input_slots,
    )


def _fingerprint(tree: TreeBatch) -> tuple[float, bytes]:
    """``(surface area, digest of the arrays)``: orders two trees the same way whichever is passed first."""
    import hashlib

    from ..geometry import normals

    mask = tree.mask[0].cpu().numpy()
    real = np.nonzero(mask)[0]
    area = float(torch.linalg.vector_norm(normals(tree.points[0][tree.mask[0]].double()), dim=-1).sum())
    compact = np.full(len(mask), -1, dtype=np.int64)  # null slots (padding) change nothing
    compact[real] = np.arange(len(real))
    parent = tree.parent[0].cpu().numpy()[real]
    digest = hashlib.blake2b(digest_size=16)
    for x in (tree.points[0][tree.mask[0]], tree.s[0][tree.mask[0]], np.where(parent >= 0, compact[parent.clip(min=0)], -1)):
        digest.update(np.ascontiguousarray(x.detach().cpu().numpy() if torch.is_tensor(x) else x).tobytes())
    return area, digest.digest()


def _registers_swapped(target: TreeBatch, source: TreeBatch) -> bool:
    """Whether the pair is registered as ``(source, target)``: the smaller tree (by area) is always the target
    (a Karcher mean, smaller than the trees it averages, then stays the target).

    Areas within ``1e-9`` of each other (a tree and its own moved copy) are
    ordered by their arrays' digest instead, so the order is the same for
    ``(a, b)`` and ``(b, a)`` and never depends on rounding.
    """
    (area_t, key_t), (area_s, key_s) = _fingerprint(target), _fingerprint(source)
    if abs(area_t - area_s) > 1e-9 * max(area_t, area_s):
        return area_s < area_t
    return key_s > key_t


def _inverse(st: _Stage, r: RegistrationResult, basis: ReparamBasis, w: Weights) -> RegistrationResult:
    """``r`` (the stage's source onto its target) turned into the registration of the target onto the source.

    The rotation is transposed, the matching transposed, and every matched
    branch of the new source resampled through its pair's ``gamma^-1``; the
    distances are ``r``'s (the SRNF metric is invariant under the joint
    action, so the inverse maps realise the same distance); the tangent distance is
    the new layout's, so that a geodesic along it is as long as it says.
    """
    X, Y = st.t1, st.t2  # the new source and target
    m = st.matching
    O = r.rotation.T
    pairs = np.ascontiguousarray(m.pairs[:, ::-1])
    dev = X.q.device
    moved = X.points @ O.T
    a = torch.as_tensor(m.pairs[:, 0], device=dev)
    if len(pairs):
        moved[a] = sample_surface_inverse(moved[a], r.coef, m.shift, basis)
    # a child at s on a matched branch sits at the ring-averaged image of s on the resampled one
    s_new = X.s.clone()
    pair_of_x = np.full(len(X.parent), -1, dtype=np.int64)
    pair_of_x[m.pairs[:, 0]] = np.arange(len(m.pairs))
    kids = np.nonzero((X.parent >= 0) & (pair_of_x[X.parent.clip(min=0)] >= 0))[0]
    if len(kids):
        k = torch.as_tensor(kids, device=dev)
        coef = r.coef[torch.as_tensor(pair_of_x[X.parent[kids]], device=dev)]
        s_new[k] = mean_u_at(coef, basis, X.s[k]).clamp(0.0, 1.0)
    stage = _Stage(Y, X, O, Matching(pairs, m.shift, m.branch_cost), st.strategy, st.before, st.t0, O)
    out = _layout_result(stage, O, r.coef, s_new, basis, w, moved=moved)
    out.distance, out.inverted = r.distance, True  # the layout's own tangent distance: its geodesic's length
    out.seconds = time.perf_counter() - st.t0
    return out


def register_pairs(
    targets,
    sources,
    *,
    lambda_m: float = 1.0,
    lambda_p: float = 1.0,
    lambda_s: float = 1.0,
    rotation: str = "so3",
    strategy: str = "auto",
    reparam: bool = True,
    basis: ReparamBasis = ReparamBasis(),
    reparam_iterations: int = 10,
    scale: bool = False,
    rotation_iterations: int = 4,
    rotation_depth: int | None = None,
    max_exhaustive_pairs: int = 200_000,
    refine_rounds: int | None = None,
) -> list[RegistrationResult]:
    """Register ``sources[i]`` onto ``targets[i]`` for every ``i``; see :func:`register`.

    The local reparameterisations of all matched branch pairs of all tree
    pairs are optimised in one batched graph.
    """
    targets, sources = list(targets), list(sources)
    if len(targets) != len(sources):
        raise ValueError(f"targets and sources must have the same length, got {len(targets)} and {len(sources)}")
    w = Weights(lambda_m, lambda_p, lambda_s)
    basis = _check_counts(basis, reparam_iterations, rotation_iterations, refine_rounds)
    _check_options(reparam, scale, rotation_depth, max_exhaustive_pairs)
    with torch_threads(1):  # many small tensors: see treegen.runtime.torch_threads
        for t, s in zip(targets, sources):
            _check_pair(t, s, rotation)
        # each pair in one canonical order, so that (b, a) gives the inverse of (a, b)
        swapped = [_registers_swapped(t, s) for t, s in zip(targets, sources)]
        stages = [
            _prepare(s, t, w, rotation, strategy, scale, rotation_iterations, max_exhaustive_pairs, rotation_depth)
            if swap else
            _prepare(t, s, w, rotation, strategy, scale, rotation_iterations, max_exhaustive_pairs, rotation_depth)
            for t, s, swap in zip(targets, sources, swapped)
        ]
    n_pairs = sum(len(st.matching.pairs) for st in stages)
    with torch_threads(None if n_pairs >= LARGE_BATCH else 1):
        coefs = _reparameterise(stages, basis, reparam, reparam_iterations, refine_rounds, rotation, w)
    with torch_threads(1):
        results = [_finish(st, c, basis, w, tangent=not swap) for st, c, swap in zip(stages, coefs, swapped)]
        results = [_inverse(st, r, basis, w) if swap else r for st, r, swap in zip(stages, results, swapped)]
    for i, r in enumerate(results):
        if not (math.isfinite(r.distance) and math.isfinite(r.distance_before)):
            raise ValueError(
                f"the distance of pair {i} overflowed ({r.distance_before:.3g} before, {r.distance:.3g} after) with "
                f"lambda_m={w.lambda_m:g}, lambda_p={w.lambda_p:g}, lambda_s={w.lambda_s:g}: use weights of a "
                "moderate size (the energy is their sum of products with squared SRNF norms)")
    return results


def settled_options(options: dict) -> dict:
    """Options of :func:`register_pairs` with the defaults filled in and numbers as floats.

    One spelling per computation (``5`` or ``5.0``, a default given or not),
    for records that a resumed run must match.
    """
    import inspect

    bound = inspect.signature(register_pairs).bind([], [], **options)
    bound.apply_defaults()
    if isinstance(bound.arguments["basis"], (tuple, list)):  # the pair spelling of a basis
        bound.arguments["basis"] = ReparamBasis(*bound.arguments["basis"])
    return {k: float(v) if isinstance(v, (int, float)) and not isinstance(v, bool) else v
            for k, v in bound.arguments.items() if k not in ("targets", "sources")}


def check_registration_options(options: dict, caller: str) -> None:
    """Refuse keywords that :func:`register_pairs` does not take, in the words of ``caller``, the function called."""
    import inspect

    known = [p for p in inspect.signature(register_pairs).parameters if p not in ("targets", "sources")]
    unknown = sorted(set(options) - set(known))
    if unknown:
        raise TypeError(f"{caller}() got unexpected keyword argument(s) {', '.join(map(repr, unknown))}; "
                        f"the registration options are {', '.join(known)}")


def _check_options(reparam, scale, rotation_depth, max_exhaustive_pairs) -> None:
    check_bool("reparam", reparam)
    check_bool("scale", scale)
    check_int("rotation_depth", rotation_depth, 0, allow_none=True)
    check_int("max_exhaustive_pairs", max_exhaustive_pairs, 0)


def _check_counts(basis, reparam_iterations, rotation_iterations, refine_rounds) -> ReparamBasis:
    """The basis (a ``ReparamBasis`` or a pair ``(u_modes, v_harmonics)``), after checking the iteration counts."""
    check_int("reparam_iterations", reparam_iterations, 0)
    check_int("rotation_iterations", rotation_iterations, 1)
    check_int("refine_rounds", refine_rounds, 1, allow_none=True)
    if isinstance(basis, (tuple, list)) and len(basis) == 2:
        basis = ReparamBasis(*basis)
    if not isinstance(basis, ReparamBasis):
        raise ValueError(f"basis must be a ReparamBasis or a pair (u_modes, v_harmonics), got {basis!r}")
    check_int("basis.u_modes", basis.u_modes, 0)
    check_int("basis.v_harmonics", basis.v_harmonics, 0)
    return basis


def _reparameterise(stages, basis, reparam, reparam_iterations, refine_rounds, rotation, w: Weights):
    """Local reparameterisations of every matched pair of every stage, and each stage's rotation, jointly.

    One batched Levenberg-Marquardt problem: each tree's pairs share its
    rotation (refined from the search's, within ``rotation``'s group).
    Trees with ``LARGE_TREE`` or more matched pairs keep the search's rotation,
    take at most ``LARGE_TREE_STEPS`` steps, are evaluated on every
    other cell along ``u`` and ``v`` (4 times less work) and batched apart
    from the others, so that a pair's result does not depend on what it is
    registered with. ``refine_rounds`` runs the optimisation that many
    times, each from where the last one stopped (with fresh damping).
    """
    large = [len(st.matching.pairs) >= LARGE_TREE for st in stages]
    if any(large) and not all(large):
        groups = [[i for i, g in enumerate(large) if g == flag] for flag in (False, True)]
        coefs = [None] * len(stages)
        for group in groups:
            for i, c in zip(group, _reparameterise([stages[i] for i in group], basis, reparam, reparam_iterations,
                                                   refine_rounds, rotation, w)):
                coefs[i] = c
        return coefs
    if not stages:
        return []
    large_trees = large[0]
    sizes = [len(st.matching.pairs) for st in stages]
    coef_all = stages[0].t1.q.new_zeros(sum(sizes), basis.num_coefficients)
    if not reparam:
        return list(torch.split(coef_all, sizes))
    dev = stages[0].t1.q.device
    qt_all = torch.cat([st.t1.q[torch.as_tensor(st.matching.pairs[:, 0], device=dev)] for st in stages])
    raw = torch.cat([st.t2.q[torch.as_tensor(st.matching.pairs[:, 1], device=dev)] for st in stages])
    shift = torch.cat([st.matching.shift for st in stages])
    tree_of_pair = torch.repeat_interleave(torch.arange(len(stages), device=dev), torch.as_tensor(sizes, device=dev))
    weights = None if float(w.lambda_s) == 1.0 else torch.cat([_pair_weights(st.t1, st.matching, w) for st in stages])
    rotate = None if rotation == "none" or large_trees else rotation
    if large_trees:  # thousands of pairs: the search's rotation, and a few steps (each costs seconds)
        reparam_iterations = min(reparam_iterations, LARGE_TREE_STEPS)
    for _ in range(refine_rounds or 1):
        O = torch.stack([st.O for st in stages])
        qs_all = small_product(raw, O[tree_of_pair].transpose(1, 2).to(raw.dtype)[:, None])  # q @ O^T, batch-free
        coef_all, _, _, turn = optimize_registration(
            qt_all, qs_all, shift, basis, group=tree_of_pair, rotate=rotate, weights=weights,
            iterations=reparam_iterations, init=coef_all, stride=2 if large_trees else 1)
        for st, t in zip(stages, turn if rotate else ()):
            st.O = t.to(st.O.dtype) @ st.O
    return list(torch.split(coef_all, sizes))


def unregistered_layout(target: TreeBatch, source: TreeBatch, scale: bool = False) -> TreeBatch:
    """The two trees in the common layout of the unregistered correspondence.

    No rotation, no shift or reparameterisation, and the ``i``-th child of a
    branch with the ``i``-th child of its counterpart: what "before
    registration" means in the paper's tables.
    """
    check_one_tree(target, "target")
    check_one_tree(source, "source")
    t1, t2 = Tree(target, scale=scale), Tree(source, scale=scale)
    pairs = match_in_order(t1, t2)
    eye = torch.eye(3, dtype=t1.q.dtype, device=t1.q.device)
    zeros = torch.zeros(len(pairs), dtype=torch.int64, device=t1.q.device)
    stage = _Stage(t1, t2, eye, Matching(pairs, zeros, zeros.to(t1.q.dtype)), "in-order", 0.0, time.perf_counter(), eye)
    basis = ReparamBasis()
    coef = t1.q.new_zeros(len(pairs), basis.num_coefficients)
    return _finish(stage, coef, basis, Weights(), tangent=False).layout


def register(target: TreeBatch, source: TreeBatch, **options) -> RegistrationResult:
    """Register ``source`` onto ``target`` (both ``TreeBatch`` with ``B = 1``).

    Args:
        lambda_m, lambda_p, lambda_s: weights of the branch shape, bifurcation and subtree terms.
        rotation: ``"so3"`` (any rotation), ``"upright"`` (about ``z`` only) or ``"none"``.
        strategy: ``"exhaustive"`` (exact dynamic programming over same-depth pairs),
            ``"pruned"`` (top-down, children of matched pairs only: near-linear
            cost, for large trees) or ``"auto"`` (exhaustive below ``max_exhaustive_pairs``).
        reparam: optimise local reparameterisations of matched branches.
        basis, reparam_iterations: size of the reparameterisation basis (a ``ReparamBasis`` or a
            pair ``(u_modes, v_harmonics)``) and the most Levenberg-Marquardt steps (default 10).
        refine_rounds: runs of the joint optimisation of the reparameterisations and the
            rotation, each from where the last stopped (default 1).
        scale: scale both trees into the unit sphere first.

    Returns:
        a :class:`RegistrationResult`; where the pair was registered in the other
        order (the smaller tree is always the target), its inverse, with
        ``inverted`` set.
    """
    check_registration_options(options, "register")
    return register_pairs([target], [source], **options)[0]
