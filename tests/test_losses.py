"""Elastic tree loss: definition, batching, invariances, feature isometry and gradients."""

from __future__ import annotations

import pytest
import torch

from test_pca import base_tree, perturbed_copies
from treegen import TreeBatch
from treegen.geometry import random_rotation, srnf, srnf_inner
from treegen.losses import ElasticTreeLoss, elastic_distance, elastic_features


@pytest.fixture(scope="module")
def pair() -> tuple[TreeBatch, TreeBatch]:
    t = perturbed_copies(base_tree(grid=(8, 7)), 12, seed=3, null_prob=0.2)
    return t[:6], t[6:]


def per_pair(t1: TreeBatch, t2: TreeBatch, lm: float, lp: float) -> torch.Tensor:
    """The definition, one pair and one branch at a time."""
    out = []
    for b in range(t1.batch_size):
        total = torch.zeros((), dtype=t1.dtype)
        for k in range(t1.num_slots):
            q1 = srnf(t1.points[b, k]) if bool(t1.mask[b, k]) else torch.zeros_like(srnf(t1.points[b, k]))
            q2 = srnf(t2.points[b, k]) if bool(t2.mask[b, k]) else torch.zeros_like(q1)
            total = total + lm * srnf_inner(q1 - q2, q1 - q2) + lp * (t1.s[b, k] - t2.s[b, k]) ** 2
        out.append(total)
    return torch.stack(out)


def test_matches_the_definition_batched_and_reduced(pair):
    t1, t2 = pair
    d = elastic_distance(t1, t2, lambda_m=0.7, lambda_p=2.0, reduction="none")
    torch.testing.assert_close(d, per_pair(t1, t2, 0.7, 2.0), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(elastic_distance(t1, t2, 0.7, 2.0), d.mean())
    torch.testing.assert_close(elastic_distance(t1, t2, 0.7, 2.0, reduction="sum"), d.sum())
    loss = ElasticTreeLoss(0.7, 2.0, reduction="none")
    torch.testing.assert_close(loss(t1, t2), d)
    for b in range(t1.batch_size):  # batched == one pair at a time
        torch.testing.assert_close(loss(t1[b], t2[b]), d[b : b + 1], rtol=1e-12, atol=1e-12)


def test_zero_symmetric_positive_and_weights(pair):
    t1, t2 = pair
    assert bool((elastic_distance(t1, t1, reduction="none") == 0).all())
    d12 = elastic_distance(t1, t2, reduction="none")
    torch.testing.assert_close(d12, elastic_distance(t2, t1, reduction="none"))
    assert bool((d12 > 0).all())
    only_s = elastic_distance(t1, t2, lambda_m=0, lambda_p=1, reduction="none")
    torch.testing.assert_close(only_s, (t1.s - t2.s).square().sum(1))
    only_q = elastic_distance(t1, t2, lambda_m=1, lambda_p=0, reduction="none")
    torch.testing.assert_close(only_q + only_s, d12)


def test_on_a_registered_layout_it_is_the_squared_registered_distance():
    import treegen
    from treegen.data import generate_trees

    trees = generate_trees("herb", n=2, seed=1, grid=(8, 8), max_branches=4, dtype=torch.float64)
    for lambda_p in (1.0, 2.5):
        for a, b in ((0, 1), (1, 0)):
            r = treegen.register(trees[a], trees[b], rotation="none", lambda_p=lambda_p)
            d = elastic_distance(r.layout[0], r.layout[1], lambda_p=lambda_p)
            # an inverted result's layout is resampled through the inverse warps (8x8: coarse)
            assert float(d) == pytest.approx(r.distance**2, rel=0.1 if r.inverted else 1e-9)


def test_one_tree_against_many(pair):
    t1, t2 = pair
    d = elastic_distance(t1[0], t2, reduction="none")
    assert d.shape == (t2.batch_size,)
    ref = elastic_distance(TreeBatch.cat([t1[0]] * t2.batch_size), t2, reduction="none")
    torch.testing.assert_close(d, ref)


def test_invariant_to_translations_and_rotations(pair):
    t1, t2 = pair
    d = elastic_distance(t1, t2, reduction="none")
    shift = torch.tensor([0.3, -1.0, 2.0], dtype=t1.dtype)
    moved = t1.with_points(t1.points + shift)
    torch.testing.assert_close(elastic_distance(moved, t2, reduction="none"), d, rtol=1e-10, atol=1e-12)
    R = random_rotation(generator=torch.Generator().manual_seed(0), dtype=t1.dtype)
    rot = lambda t: t.with_points(t.points @ R.T)  # noqa: E731
    torch.testing.assert_close(elastic_distance(rot(t1), rot(t2), reduction="none"), d, rtol=1e-10, atol=1e-12)


def test_features_are_an_isometry(pair):
    t1, t2 = pair
    loss = ElasticTreeLoss(lambda_m=1.5, lambda_p=0.3, reduction="none")
    f1, f2 = loss.features(t1), loss.features(t2)
    N, (H, W) = t1.num_slots, t1.grid_size
    assert f1.shape == (t1.batch_size, N * ((H - 1) * W * 3 + 1))
    torch.testing.assert_close((f1 - f2).square().sum(1), loss(t1, t2), rtol=1e-12, atol=1e-12)
    torch.testing.assert_close(elastic_features(t1, 1.5, 0.3), f1)


def test_gradients_finite_and_a_descent_step_lowers_the_loss(pair):
    t1, t2 = pair
    points = t2.points.clone().requires_grad_(True)
    moving = TreeBatch(points, t2.parent, t2.s, t2.mask, validate=False)
    loss = ElasticTreeLoss()
    value = loss(t1, moving)
    (grad,) = torch.autograd.grad(value, points)
    assert bool(torch.isfinite(grad).all())
    assert bool((grad[~t2.mask] == 0).all())  # null slots: zero, finite
    assert float(grad.abs().max()) > 0
    step = 1e-2 / float(grad.norm())
    after = loss(t1, t2.with_points(t2.points - step * grad))
    assert float(after) < float(value.detach())
    # gradients through the first argument too
    p1 = t1.points.clone().requires_grad_(True)
    (g1,) = torch.autograd.grad(loss(TreeBatch(p1, t1.parent, t1.s, t1.mask, validate=False), t2), p1)
    assert bool(torch.isfinite(g1).all()) and float(g1.abs().max()) > 0


def test_gradients_after_a_first_call_in_inference_mode():
    # constant tensors cached during the inference-mode call must serve autograd later
    t1 = base_tree(grid=(6, 9), depth=2, children=2)
    t2 = perturbed_copies(t1, 1, seed=4, null_prob=0.0)
    with torch.inference_mode():
        before = elastic_distance(t1, t2)
    p = t2.points.clone().requires_grad_(True)
    value = elastic_distance(t1, TreeBatch(p, t2.parent, t2.s, t2.mask, validate=False))
    (grad,) = torch.autograd.grad(value.sum(), p)
    assert torch.allclose(value.detach(), before)
    assert bool(torch.isfinite(grad).all()) and float(grad.abs().max()) > 0


def test_gradcheck_on_a_small_tree():
    t1 = base_tree(grid=(4, 5), depth=2, children=1)
    t2 = perturbed_copies(t1, 1, seed=9, null_prob=0.0)
    s2 = t2.s.clone().requires_grad_(True)

    def f(p, s):
        return elastic_distance(t1, TreeBatch(p, t2.parent, s, t2.mask, validate=False), 0.8, 1.3)

    p = t2.points.clone().requires_grad_(True)
    assert torch.autograd.gradcheck(f, (p, s2), eps=1e-6, atol=1e-6)


def test_errors(pair):
    t1, t2 = pair
    other = base_tree(grid=(8, 7), children=2, seed=4).pad_to(t1.num_slots)
    with pytest.raises(ValueError, match=r"not in a common layout: pair 0 has parents .* register them first"):
        elastic_distance(t1[0], other)
    with pytest.raises(ValueError, match=r"not in a common layout: N=10 and N=11 slots"):
        elastic_distance(t1, t2.pad_to(11))
    with pytest.raises(ValueError, match=r"t1 and t2 must hold the same number of trees \(or one of them 1\), got 6 and 2"):
        elastic_distance(t1, t2[:2])
    with pytest.raises(ValueError, match=r"must share a grid"):
        elastic_distance(t1, base_tree(grid=(9, 7)))
    with pytest.raises(ValueError, match=r"reduction must be one of \('mean', 'sum', 'none'\), got 'max'"):
        ElasticTreeLoss(reduction="max")
    with pytest.raises(ValueError, match=r"lambda_m must be a finite number >= 0, got -1"):
        elastic_distance(t1, t2, lambda_m=-1)
    with pytest.raises(TypeError, match=r"t2 must be a TreeBatch, got Tensor"):
        elastic_distance(t1, t2.points)
    with pytest.raises(ValueError, match=r"t1 and t2 must share a dtype, got torch.float64 and torch.float32"):
        elastic_distance(t1.to(torch.float64), t2.to(torch.float32))
