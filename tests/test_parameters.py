"""Fitting a tree by gradient descent keeps it a tree; the invariances ElasticTreeLoss has, and those it lacks."""

import pytest
import torch

import treegen
from treegen import ElasticTreeLoss, TreeBatch, TreeParameters
from treegen.data.species import generate_tree
from treegen.geometry import random_rotation, rotate, srnf_inner
from treegen.metrics.validity import branch_measures


def _pair():
    """Two shrubs in one common layout (registered), float64."""
    a = generate_tree("shrub", 0, grid=(10, 8), dtype=torch.float64, max_branches=10)
    b = generate_tree("shrub", 1, grid=(10, 8), dtype=torch.float64, max_branches=10)
    layout = treegen.register(a, b, rotation="upright", reparam=False).layout
    return layout[0:1], layout[1:2]


def _largest_gap(trees: TreeBatch) -> float:
    m = branch_measures(trees, torch.float64)
    return float((m["gap"] * trees.mask).max())


def test_the_parameters_give_back_the_tree_they_start_from():
    a, _ = _pair()
    params = TreeParameters(a)
    torch.testing.assert_close(params().points, a.points, rtol=0, atol=1e-10)
    assert torch.equal(params().mask, a.mask) and torch.equal(params().parent, a.parent)
    assert {n for n, _ in params.named_parameters()} == {"t_u", "t_v", "s", "origin"}
    fixed = TreeParameters(a, learn_s=False, learn_origin=False)
    assert {n for n, _ in fixed.named_parameters()} == {"t_u", "t_v"}
    with pytest.raises(ValueError, match="learn_s must be a bool, got 1"):
        TreeParameters(a, learn_s=1)


def test_adam_on_the_parameters_lowers_the_loss_and_keeps_every_branch_on_its_parent():
    start, target = _pair()
    params = TreeParameters(start)
    optimiser = torch.optim.Adam(params.parameters(), lr=5e-3)
    loss_fn = ElasticTreeLoss()
    first = float(loss_fn(params(), target).detach())
    for _ in range(100):
        optimiser.zero_grad()
        loss = loss_fn(params(), target)
        loss.backward()
        assert all(bool(torch.isfinite(p.grad).all()) for p in params.parameters())
        optimiser.step()
    fitted = params().detach()
    # a target branch in a slot the start has null cannot be grown: that part of the loss stays
    q = target.srnf()
    floor = float((srnf_inner(q, q) * (~start.mask & target.mask)).sum())
    assert float(loss_fn(fitted, target)) - floor < 0.3 * (first - floor)
    assert _largest_gap(fitted) < 1e-9  # attached by construction
    assert bool((fitted.points[~fitted.mask] == 0).all())
    assert bool(((fitted.s >= 0) & (fitted.s <= 1)).all())
    # the same steps on the points themselves: branches drift off their parents
    points = start.points.clone().requires_grad_(True)
    optimiser = torch.optim.Adam([points], lr=5e-3)
    for _ in range(100):
        optimiser.zero_grad()
        loss_fn(TreeBatch(points, start.parent, start.s, start.mask, validate=False), target).backward()
        optimiser.step()
    assert _largest_gap(TreeBatch(points.detach(), start.parent, start.s, start.mask)) > 1e-4


def test_elastic_tree_loss_has_the_invariances_its_docstring_lists():
    a, b = _pair()
    loss = ElasticTreeLoss(reduction="sum")
    base = float(loss(a, b))
    # one branch of one tree moved: the loss cannot see where a branch is
    moved = a.points.clone()
    moved[0, 3] += torch.tensor([2.0, 0.0, -1.0], dtype=moved.dtype)
    assert float(loss(a.with_points(moved), b)) == pytest.approx(base, rel=1e-12)
    # the same rotation of both trees
    R = random_rotation(generator=torch.Generator().manual_seed(2), dtype=torch.float64)
    ra, rb = (t.with_points(rotate(t.points, R) * t.mask[..., None, None, None]) for t in (a, b))
    assert float(loss(ra, rb)) == pytest.approx(base, rel=1e-10)
    # the same cyclic shift around every ring of both trees
    sa, sb = (t.with_points(torch.roll(t.points, 3, dims=-2)) for t in (a, b))
    assert float(loss(sa, sb)) == pytest.approx(base, rel=1e-10)
    # the same order of slots in both (a permutation of the layout)
    order = torch.arange(a.num_slots)
    order[1], order[2] = 2, 1
    pa, pb = (TreeBatch(t.points[:, order], t.parent, t.s[:, order], t.mask[:, order], validate=False) for t in (a, b))
    assert float(loss(pa, pb)) == pytest.approx(base, rel=1e-12)
    # scaling both trees by c scales the shape term by c^2 and leaves the s term
    shape_only = ElasticTreeLoss(lambda_p=0.0, reduction="sum")
    s_only = base - float(shape_only(a, b))
    c = 2.0
    ca, cb = (t.with_points(t.points * c) for t in (a, b))
    assert float(loss(ca, cb)) == pytest.approx(c * c * float(shape_only(a, b)) + s_only, rel=1e-10)
    # not invariant: a rotation of one tree only (register the trees first)
    assert abs(float(loss(ra, b)) - base) > 1e-3 * base
