"""Registration metrics: surface evaluation, cycle consistency, geodesic lengths before and after."""

import math

import pytest
import torch
from conftest import smooth_pair

import treegen
from treegen.metrics.registration import (
    cycle_consistency,
    evaluate_points,
    geodesic_lengths,
    layout_tangent_distance,
)
from treegen.registration import register


def test_evaluate_points_is_bilinear_and_periodic():
    tree = treegen.example_tree(depth=2, grid=(9, 8), dtype=torch.float64)
    P = tree.points[0]
    _, H, W, _ = P.shape
    branch = torch.tensor([0, 1, 2, 2])
    u = torch.tensor([0.0, 3 / (H - 1), 1.0, 0.5 / (H - 1)], dtype=torch.float64)
    v = torch.tensor([0.0, 2 * math.pi * 5 / W, 2 * math.pi * 3 / W - 2 * math.pi, 2 * math.pi * 7.5 / W], dtype=torch.float64)
    got = evaluate_points(P, branch, u, v)
    torch.testing.assert_close(got[0], P[0, 0, 0])
    torch.testing.assert_close(got[1], P[1, 3, 5])
    torch.testing.assert_close(got[2], P[2, H - 1, 3])  # v one turn below: the same point
    want = (P[2, 0, 7] + P[2, 0, 0] + P[2, 1, 7] + P[2, 1, 0]) / 4  # a cell centre across the seam
    torch.testing.assert_close(got[3], want)


def test_cycle_consistency_of_a_tree_with_itself_is_zero():
    tree = treegen.example_tree(depth=2, children=3, grid=(12, 12), dtype=torch.float64)
    out = cycle_consistency(tree, tree)
    assert out["mapped"] == 1.0
    assert out["mean"] < 1e-9
    assert all(share == 0.0 for share in out["errors"].values())
    assert out["errors_all"] == out["errors"]


def test_cycle_consistency_counts_unmatched_points_among_all():
    tree = treegen.example_tree(depth=2, children=3, grid=(12, 12), dtype=torch.float64)
    keep = [0, 1, 2]  # the root and two of its three children
    pruned = treegen.TreeBatch(tree.points[:, keep], tree.parent[:, keep], tree.s[:, keep])
    out = cycle_consistency(pruned, tree)  # the third child of tree has no counterpart
    assert out["mapped"] == pytest.approx(3 / 4)
    for e, share in out["errors_all"].items():
        assert share == pytest.approx(out["errors"][e] * 3 / 4 + 1 / 4)


@pytest.fixture(scope="module")
def copy_pair():
    target, source, _ = smooth_pair(depth=2, children=3, amplitude=0.02)
    return target, source


def test_cycle_consistency_of_a_reparameterised_copy_is_small(copy_pair):
    target, source = copy_pair
    out = cycle_consistency(target, source)
    assert out["mapped"] == 1.0
    assert 0.0 < out["mean"] < 0.002  # in units of the tree scaled into the unit sphere
    assert all(share == 0.0 for share in out["errors"].values())  # none off by 0.01 (the paper: 3%)


def test_geodesic_lengths_fall_with_registration(copy_pair):
    target, source = copy_pair
    before, after = geodesic_lengths(target, source)
    assert after < 0.05 * before
    r = register(target, source)
    assert after == pytest.approx(layout_tangent_distance(r.layout), rel=1e-9)
    with pytest.raises(ValueError, match=r"branch, u and v must be 1-D of one length M, got shapes \(3,\), \(2,\)"):
        r.map_points([0, 1, 2], [0.1, 0.2], [0.0, 0.0, 0.0])
