"""The template of a collection (treegen.template): shared slots, support, coverage, a bound on its size."""

from __future__ import annotations

import math

import pytest
import torch

import treegen
from treegen import TreeBatch
from treegen.data import generate_trees
from treegen.geometry import surface_area
from treegen.karcher import karcher_mean
from treegen.template import common_layout, project

FAST = dict(iterations=2, rotation="upright", reparam=False, progress=False)


def _without(tree: TreeBatch, slot: int) -> TreeBatch:
    """``tree`` (B = 1) with the leaf in ``slot`` removed (a null slot)."""
    mask = tree.mask.clone()
    mask[0, slot] = False
    return TreeBatch(tree.points * mask[:, :, None, None, None].to(tree.dtype), tree.parent, tree.s, mask)


def _leaves(tree: TreeBatch) -> list[int]:
    has_child = tree.num_children()[0] > 0
    return torch.nonzero(tree.mask[0] & ~has_child & (tree.parent[0] >= 0)).flatten().tolist()


@pytest.fixture(scope="module")
def herb():
    return generate_trees("herb", n=1, seed=4, grid=(8, 8), dtype=torch.float64)[0].tree_list()[0]


def test_a_slot_few_trees_have_is_dropped_and_their_coverage_says_how_much(herb):
    """Ground truth: copies of one tree, some without a leaf; the mean is the tree itself."""
    leaf = _leaves(herb)[0]
    copies = [herb] * 3 + [_without(herb, leaf)] * 5  # the leaf in 3 of 8 trees
    results = treegen.registration.register_pairs([herb] * len(copies), copies, rotation="none", reparam=False)
    area = surface_area(herb.points)[0]
    kept = common_layout(herb, results, min_support=0.25)
    dropped = common_layout(herb, results, min_support=0.5)
    assert kept.num_slots == herb.num_slots and dropped.num_slots == herb.num_slots - 1
    assert kept.support.tolist() == [1.0 if k != leaf else 3 / 8 for k in range(herb.num_slots)]
    torch.testing.assert_close(kept.coverage, torch.ones(8, dtype=torch.float64))
    lost = float(area[leaf] / area.sum())
    torch.testing.assert_close(dropped.coverage, torch.tensor([1 - lost] * 3 + [1.0] * 5, dtype=torch.float64),
                               rtol=1e-6, atol=1e-9)
    assert dropped.branches.tolist() == [herb.num_slots] * 3 + [herb.num_slots - 1] * 5
    assert (dropped.trees.mask.sum(1) == herb.num_slots - 1).all()


def test_a_branch_the_mean_lacks_gets_one_shared_slot_not_one_per_tree(herb):
    leaf = _leaves(herb)[-1]
    mean = _without(herb, leaf).tree_list()[0]
    copies = [herb] * 4 + [mean] * 2  # 4 of 6 trees have a branch the mean lacks
    results = treegen.registration.register_pairs([mean] * len(copies), copies, rotation="none", reparam=False)
    union = common_layout(mean, results, min_support=0.0)
    bounded = common_layout(mean, results, min_support=0.5)
    assert union.num_slots == mean.num_slots + 4  # the paper's: a slot per tree
    assert bounded.num_slots == mean.num_slots + 1
    assert bounded.support[-1].item() == pytest.approx(4 / 6)
    assert bounded.mean_slot[-1].item() == -1
    torch.testing.assert_close(bounded.coverage, torch.ones(6, dtype=torch.float64))
    # the four copies' branch sits in the new slot, where the tree had it
    new = bounded.trees.points[:4, -1]
    torch.testing.assert_close(new, herb.points[0, leaf].expand_as(new), rtol=0, atol=1e-9)
    assert not bounded.trees.mask[4:, -1].any()
    # none of it when fewer than min_support of the trees have it
    assert common_layout(mean, results, min_support=0.7).num_slots == mean.num_slots


@pytest.fixture(scope="module")
def herbs():
    return generate_trees("herb", n=12, seed=0, grid=(8, 8), dtype=torch.float64)


@pytest.fixture(scope="module")
def bounded(herbs):
    return karcher_mean(herbs, min_support=0.3, **FAST)


def test_the_karcher_template_is_bounded_shared_and_without_slivers(herbs, bounded):
    t = bounded.template
    most = int(herbs.num_branches_per_tree().max())
    assert t.num_slots <= most / 0.3
    assert bool((t.support >= 0.3 - 1e-12).all())
    torch.testing.assert_close(t.support, bounded.registered.mask.double().mean(0))
    assert bool(((t.coverage > 0) & (t.coverage <= 1 + 1e-9)).all()) and float(t.coverage.mean()) > 0.8
    assert t.branches.tolist() == herbs.num_branches_per_tree().tolist()
    # the mean is the template: its slots, each a branch about as large as the trees' own there (no sliver)
    mean = bounded.mean
    assert mean.num_slots == t.num_slots and bool(mean.mask.all())
    assert torch.equal(mean.parent[0], bounded.registered.parent[0])
    assert float(_area_ratio(bounded).min()) > 0.05
    # the union of the same trees grows with them, holds everything, and shrinks rare slots into slivers
    union = karcher_mean(herbs, min_support=0.0, **FAST)
    assert union.registered.num_slots > t.num_slots
    torch.testing.assert_close(union.template.coverage, torch.ones(12, dtype=torch.float64))
    assert float((_area_ratio(union) < 0.01).double().mean()) > 0.5


def _area_ratio(result) -> torch.Tensor:
    """Area of each slot of the mean over the mean area of the trees' branches in that slot: ``(N,)``."""
    reg, n = result.registered, result.mean.num_slots  # the mean's slots come first
    area = surface_area(reg.points) * reg.mask
    typical = area.sum(0)[:n] / reg.mask.sum(0)[:n].clamp(min=1)
    held = reg.mask.any(0)[:n]
    return surface_area(result.mean.points)[0][held] / typical[held]


def test_the_template_does_not_grow_with_the_collection(herbs):
    small = karcher_mean(herbs[:6], min_support=0.3, **FAST)
    large = karcher_mean(TreeBatch.cat([herbs, generate_trees("herb", n=12, seed=1, grid=(8, 8),
                                                               dtype=torch.float64)]), min_support=0.3, **FAST)
    union_small = karcher_mean(herbs[:6], min_support=0.0, **FAST)
    most = int(herbs.num_branches_per_tree().max()) + 4
    assert large.template.num_slots <= most / 0.3
    assert large.template.num_slots <= small.template.num_slots + 3  # flat, where the union grows with every tree
    assert union_small.registered.num_slots > small.template.num_slots


def test_the_template_does_not_depend_on_the_order_of_the_trees(herbs, bounded):
    perm = torch.randperm(12, generator=torch.Generator().manual_seed(3))
    other = karcher_mean(herbs[perm], min_support=0.3, **FAST)
    assert torch.equal(other.mean.points, bounded.mean.points) and torch.equal(other.mean.parent, bounded.mean.parent)
    assert torch.equal(other.registered.points, bounded.registered.points[perm])
    assert torch.equal(other.template.coverage, bounded.template.coverage[perm])


def test_project_puts_new_trees_into_a_fixed_layout(herbs, bounded):
    results = treegen.registration.register_pairs([bounded.mean] * 3, [herbs[i] for i in range(3)],
                                                  rotation="upright", reparam=False)
    out = project(bounded.mean, results)
    assert out.trees.num_slots == bounded.mean.num_slots
    assert torch.equal(out.trees.parent[0], bounded.mean.parent[0])
    assert bool((out.coverage <= 1 + 1e-9).all()) and bool((out.coverage > 0.5).all())
    # a longer layout (a model's with more slots): the extra slots are null and borrow the given s
    longer = torch.cat([bounded.mean.parent[0], torch.tensor([0])])
    s = torch.full((longer.shape[0],), 0.25, dtype=torch.float64)
    wide = project(bounded.mean, results, longer, s)
    assert wide.trees.num_slots == longer.shape[0] and not wide.trees.mask[:, -1].any()
    assert bool((wide.trees.s[:, -1] == 0.25).all())
    with pytest.raises(ValueError, match=r"parent must start with the mean's"):
        project(bounded.mean, results, longer[1:])


def test_min_support_is_checked_by_name(herbs):
    for bad in (-0.1, 1.5, "x", True, math.nan):
        with pytest.raises(ValueError, match=r"min_support must be a number in \[0, 1\]"):
            karcher_mean(herbs[:2], min_support=bad, **FAST)
