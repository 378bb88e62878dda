"""The template of a collection: the slots its trees share, and how much of each tree they hold.

Registering every tree of a collection onto a mean puts each tree's
branches into the mean's slots, and leaves the branches that the mean has
no counterpart for (unmatched). Two ways to make one common layout of all
the trees from that:

- the **union** (``min_support = 0``, the paper's): every unmatched branch
  of every tree becomes a slot of its own. The layout grows with every
  tree, most slots are null in most trees, and nothing is lost.
- the **bounded template** (``min_support > 0``): the unmatched branches
  hanging from one slot are matched across the trees (at most one branch of
  a tree per slot, by the registration's own cost: shift-optimal SRNF
  distance plus ``lambda_p`` times the squared difference in ``s``), and a
  slot is kept only when at least ``min_support`` of the trees have a
  branch in it, with its parent kept. A slot holds at most one branch of
  each tree and at least ``min_support * n`` branches, so a template has at
  most ``max_i (branches of tree i) / min_support`` slots however many trees
  there are. What falls outside is not hidden: each tree's **coverage** is
  the share of its surface area that lies in kept slots.

:func:`common_layout` builds either from registration results; the Karcher
mean (:func:`treegen.karcher_mean`), the generator
(:class:`treegen.PCAGaussian`), ``treegen info`` and the command line use it.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch

from .structures import TreeBatch

__all__ = ["DEFAULT_MIN_SUPPORT", "TemplateLayout", "common_layout", "project", "slot_support", "check_min_support"]

#: Default share of the trees a slot must be present in (works for every built-in species; see docs/template.md).
DEFAULT_MIN_SUPPORT = 0.1


@dataclass
class TemplateLayout:
    """Registered trees in one common layout, with what the layout keeps of each.

    Attributes:
        trees: ``TreeBatch (n, N, H, W, 3)``, row ``i`` the ``i``-th registration's source.
        support: ``(N,) float64``, the share of the trees with a branch in each slot.
        coverage: ``(n,) float64``, the share of each tree's surface area in the layout's slots.
        branches: ``(n,) int64``, each tree's real branches before the layout (kept or not).
        mean_slot: ``(N,) int64``, the slot of the mean each slot comes from (``-1``: a new slot).
        min_support: the threshold the layout was made with (0: the union).
    """

    trees: TreeBatch
    support: torch.Tensor
    coverage: torch.Tensor
    branches: torch.Tensor
    mean_slot: torch.Tensor
    min_support: float

    @property
    def presence(self) -> torch.Tensor:
        """``(n, N) bool``: which slots hold a branch of which tree."""
        return self.trees.mask

    @property
    def num_slots(self) -> int:
        return self.trees.num_slots

    def summary(self) -> dict:
        """Layout size and the coverage distribution, JSON-ready."""
        c = self.coverage.cpu().numpy()
        return {
            "slots": self.num_slots,
            "min_support": self.min_support,
            "coverage_mean": float(c.mean()),
            "coverage_min": float(c.min()),
            "coverage_quartiles": np.quantile(c, [0.25, 0.5, 0.75]).tolist(),
            "branches_kept": int(self.trees.mask.sum()),
            "branches_given": int(self.branches.sum()),
        }


def check_min_support(min_support) -> float:
    """``min_support`` as a float in ``[0, 1]``, or a ValueError naming it."""
    if isinstance(min_support, bool) or not isinstance(min_support, (int, float)) or not 0 <= float(min_support) <= 1:
        raise ValueError(f"min_support must be a number in [0, 1] (a share of the trees; 0: the union of "
                         f"every structure), got {min_support!r}")
    return float(min_support)


def slot_support(trees: TreeBatch) -> torch.Tensor:
    """Share of the trees with a real branch in each slot of a common layout: ``(N,) float64``."""
    return trees.mask.to(torch.float64).mean(0)


def _branch_areas(points: torch.Tensor) -> torch.Tensor:
    from .registration.costs import srnf_sq_norms
    from .geometry import srnf

    return srnf_sq_norms(srnf(points.to(torch.float64)))


def common_layout(mean: TreeBatch, results, min_support: float = 0.0, lambda_p: float = 1.0,
                  grow: bool = True) -> TemplateLayout:
    """All registered trees in one layout: the mean's slots, then slots for what the mean lacks.

    Args:
        mean: ``B = 1``, ``N`` slots (all of ``results`` registered onto it).
        results: a ``RegistrationResult`` per tree; each ``layout`` has the mean's
            ``N`` slots first and that tree's unmatched branches after.
        min_support: 0 for the union of every structure; else the bounded
            template (see the module docstring): a slot is kept when at least
            this share of the trees has a branch in it.
        lambda_p: the weight of ``s`` in the cost of matching unmatched branches across trees.
        grow: whether the template adds slots for what the mean lacks; ``False``
            keeps the mean's slots (those with enough support) only.

    Returns:
        a :class:`TemplateLayout`. Its slots and every row do not depend on
        the order of ``results`` (the unmatched branches are taken in an order
        given by the trees' content); row ``i`` is ``results[i]``'s tree.
    """
    min_support = check_min_support(min_support)
    if not results:
        raise ValueError("results must hold at least one registration")
    N = mean.num_slots
    sources = [r.layout[1] for r in results]
    order = sorted(range(len(results)), key=lambda i: sources[i].fingerprint())
    areas = [_branch_areas(src.points[0]) * src.mask[0] for src in sources]
    branches = torch.tensor([int(src.mask.sum()) for src in sources], dtype=torch.int64)
    if min_support == 0.0:
        slot_of = _union_slots(N, sources, order)
    else:
        slot_of = _template_slots(N, sources, order, areas, min_support, float(lambda_p), grow)
    return _gather(mean, sources, slot_of, areas, branches, min_support)


def project(mean: TreeBatch, results, parent: torch.Tensor | None = None, s: torch.Tensor | None = None) -> TemplateLayout:
    """Trees registered onto ``mean`` in a fixed layout whose first slots are the mean's: what falls outside is dropped.

    Args:
        mean: ``B = 1`` with ``N`` slots; results: a ``RegistrationResult`` per tree onto it.
        parent: ``(M,) int64`` the layout's parents, ``M >= N``, the mean's first
            (default: the mean's own, ``M = N``); a model's ``parent_``.
        s: ``(M,)`` the ``s`` a tree without a branch in a slot borrows (default: the mean's).

    Returns:
        a :class:`TemplateLayout` (``min_support`` 0) whose ``coverage`` says how
        much of each tree the mean's slots hold.
    """
    if not results:
        raise ValueError("results must hold at least one registration")
    N = mean.num_slots
    parent = mean.parent[0] if parent is None else torch.as_tensor(parent, device=mean.device)
    M = int(parent.shape[0])
    if M < N or not torch.equal(parent[:N].cpu(), mean.parent[0].cpu()):
        raise ValueError(f"parent must start with the mean's {N} slots' parents, got {M} slots that do not")
    sources = [r.layout[1] for r in results]
    areas = [_branch_areas(src.points[0]) * src.mask[0] for src in sources]
    branches = torch.tensor([int(src.mask.sum()) for src in sources], dtype=torch.int64)
    slot_of = []
    for src in sources:
        slots = np.full(src.num_slots, -1, dtype=np.int64)
        slots[:N] = np.arange(N)
        slot_of.append(slots)
    mean_slot = np.concatenate([np.arange(N), np.full(M - N, -1)]).astype(np.int64)
    out = _gather(mean, sources, (slot_of, parent.cpu().numpy(), mean_slot), areas, branches, 0.0)
    if s is not None and M > N:
        trees = out.trees
        fill = torch.as_tensor(s, dtype=trees.dtype, device=trees.device)[None].expand_as(trees.s)
        out.trees = TreeBatch(trees.points, trees.parent, torch.where(trees.mask, trees.s, fill), trees.mask)
    return out


def _union_slots(N: int, sources, order) -> tuple[list[np.ndarray], np.ndarray, np.ndarray]:
    """The paper's union: each tree's unmatched branches as slots of their own, trees in ``order``.

    Returns ``(slot_of, parent, mean_slot)``: per tree the layout slot of each
    of its local slots (``-1``: not in the layout), and the layout's parents
    and slots of origin.
    """
    parent = [int(p) for p in sources[0].parent[0, :N].tolist()] if N else []
    mean_slot = list(range(N))
    slot_of = [None] * len(sources)
    for i in order:
        src = sources[i]
        local_parent = src.parent[0].tolist()
        slots = np.full(src.num_slots, -1, dtype=np.int64)
        slots[:N] = np.arange(N)
        for j in range(N, src.num_slots):
            slots[j] = len(parent)
            p = local_parent[j]
            parent.append(int(slots[p]) if p >= 0 else -1)
            mean_slot.append(-1)
        slot_of[i] = slots
    return slot_of, np.asarray(parent, dtype=np.int64), np.asarray(mean_slot, dtype=np.int64)


def _template_slots(N: int, sources, order, areas, min_support: float, lambda_p: float, grow: bool):
    """The bounded template's slots (see :func:`_union_slots` for what is returned)."""
    n = len(sources)
    need = max(1, math.ceil(min_support * n - 1e-9))  # trees a slot must hold
    masks = [src.mask[0].cpu().numpy() for src in sources]
    local_parents = [src.parent[0].cpu().numpy() for src in sources]
    # the mean's own slots: kept where enough trees matched them and their parent is kept
    held = np.sum([m[:N] for m in masks], axis=0) if N else np.zeros(0, dtype=np.int64)
    mean_parent = local_parents[0][:N]
    keep = np.zeros(N, dtype=bool)
    parent, mean_slot = [], []
    new_index = np.full(N, -1, dtype=np.int64)
    for j in range(N):  # parents precede their children
        p = mean_parent[j]
        if held[j] >= need and (p < 0 or keep[p]):
            keep[j] = True
            new_index[j] = len(parent)
            parent.append(int(new_index[p]) if p >= 0 else -1)
            mean_slot.append(j)
    slot_of = []
    for i in range(n):
        slots = np.full(sources[i].num_slots, -1, dtype=np.int64)
        slots[:N] = np.where(masks[i][:N], new_index, -1)
        slot_of.append(slots)
    assigned = [np.zeros(sources[i].num_slots, dtype=bool) for i in range(n)]
    for i in range(n):
        assigned[i][:N] = True
    spectra = [None] * n
    g = 0
    while grow and g < len(parent):  # every slot, the new ones included, gathers its unmatched children
        orphans = []
        for i in order:
            lp = local_parents[i]
            extra = np.nonzero(~assigned[i] & masks[i] & (lp >= 0))[0]
            if not len(extra):
                continue
            mine = extra[slot_of[i][lp[extra]] == g]
            orphans.extend((i, int(e)) for e in mine)
            assigned[i][mine] = True
        g_new = _cluster(orphans, sources, spectra, areas, lambda_p)
        for members in g_new:
            if len(members) >= need:
                slot = len(parent)
                parent.append(g)
                mean_slot.append(-1)
                for i, e in members:
                    slot_of[i][e] = slot
        g += 1
    return slot_of, np.asarray(parent, dtype=np.int64), np.asarray(mean_slot, dtype=np.int64)


def _cluster(orphans, sources, spectra, areas, lambda_p: float) -> list[list[tuple[int, int]]]:
    """Groups of unmatched branches of one parent slot, at most one branch of a tree per group.

    Trees are taken in the order of ``orphans``; each tree's branches join the
    groups by an optimal assignment on the registration's criterion: a branch
    joins a group when it is closer to the group's first branch
    (shift-optimal SRNF distance plus ``lambda_p`` times the ``s`` difference
    squared) than their two areas, else it starts a group of its own.
    """
    from scipy.optimize import linear_sum_assignment

    from .geometry import srnf
    from .registration.costs import shift_costs, spectra as srnf_spectra

    if not orphans:
        return []
    for i in {i for i, _ in orphans}:
        if spectra[i] is None:
            spectra[i] = srnf_spectra(srnf(sources[i].points[0].to(torch.float64)))
    W = sources[0].grid_size[1]
    spec = torch.stack([spectra[i][e] for i, e in orphans])
    area = torch.stack([areas[i][e].to(torch.float64) for i, e in orphans])
    s = torch.stack([sources[i].s[0, e].to(torch.float64) for i, e in orphans])
    area_np = area.numpy()
    groups: list[list[int]] = []
    start = 0
    while start < len(orphans):
        stop = start
        while stop < len(orphans) and orphans[stop][0] == orphans[start][0]:
            stop += 1
        mine = np.arange(start, stop)
        if groups:
            seeds = np.array([grp[0] for grp in groups])
            a = torch.as_tensor(mine).repeat_interleave(len(seeds))
            b = torch.as_tensor(seeds).repeat(len(mine))
            cost, _ = shift_costs(spec, spec, a, b, area, area, W)
            cost = (cost + lambda_p * (s[a] - s[b]).square()).view(len(mine), len(seeds)).numpy()
            join = cost - area_np[seeds][None, :]  # what joining adds, against area[o] alone
            square = np.full((len(mine), len(seeds) + len(mine)), np.nan)
            square[:, : len(seeds)] = np.where(join < area_np[mine][:, None], join, np.nan)
            square[np.arange(len(mine)), len(seeds) + np.arange(len(mine))] = area_np[mine]
            big = 1e6 * (np.nanmax(np.abs(square)) + 1.0)
            rows, cols = linear_sum_assignment(np.nan_to_num(square, nan=big))
            for r, c in zip(rows, cols):
                if c < len(seeds):
                    groups[c].append(int(mine[r]))
                else:
                    groups.append([int(mine[r])])
        else:
            groups.extend([int(o)] for o in mine)
        start = stop
    return [[orphans[o] for o in grp] for grp in groups]


def _gather(mean: TreeBatch, sources, slot_plan, areas, branches, min_support: float) -> TemplateLayout:
    """The layout of ``slot_plan`` (:func:`_union_slots`): one block copy per tree."""
    slot_of, parent_np, mean_slot_np = slot_plan
    n = len(sources)
    total = len(parent_np)
    H, W = mean.grid_size
    ref = sources[0]
    dev, dt = ref.device, ref.dtype
    points = ref.points.new_zeros(n, total, H, W, 3)
    s = ref.s.new_zeros(n, total)
    mask = torch.zeros(n, total, dtype=torch.bool, device=dev)
    coverage = torch.ones(n, dtype=torch.float64)
    for i, src in enumerate(sources):
        slots = torch.as_tensor(slot_of[i], device=dev)
        here = (slots >= 0) & src.mask[0]
        idx = slots[here]
        points[i, idx] = src.points[0, here]
        s[i, idx] = src.s[0, here]
        mask[i, idx] = True
        total_area = float(areas[i].sum())
        if total_area > 0:
            coverage[i] = float(areas[i][here.cpu()].sum()) / total_area
    mean_slot = torch.as_tensor(mean_slot_np, device=dev)
    parent = torch.as_tensor(parent_np, device=dev)
    # a tree without a branch in a slot borrows the slot's s: the mean's, else the mean of the trees that have one
    counts = mask.sum(0)
    s_slot = torch.where(counts > 0, (s * mask).sum(0) / counts.clamp(min=1), torch.zeros_like(s[0]))
    from_mean = mean_slot >= 0
    s_slot[from_mean] = mean.s[0, mean_slot[from_mean]].to(dt)
    s = torch.where(mask, s, s_slot[None])
    trees = TreeBatch(points, parent.expand(n, total).contiguous(), s, mask)
    support = mask.to(torch.float64).mean(0).cpu()
    return TemplateLayout(trees, support, coverage, branches, mean_slot.cpu(), min_support)
