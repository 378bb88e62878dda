"""Validity of trees, per-tree shape statistics and the two-sample measures of generation (treegen.metrics)."""

from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from treegen import TreeBatch
from treegen.data import generate_trees, list_species
from treegen.data.tubes import tube_surface
from treegen.io.mesh import tree_to_mesh
from treegen.metrics import TREE_STATISTICS, branch_volumes, ks_distance, set_distances, tree_statistics, tree_validity

from conftest import permute_siblings


@pytest.fixture(scope="module")
def shrubs():
    return generate_trees("shrub", n=4, seed=2, grid=(12, 10), max_branches=10, dtype=torch.float64)


# ------------------------------------------------------------------ validity
@pytest.mark.parametrize("species", [s for s in list_species() if s != "benchmark"])
def test_generated_trees_of_every_species_are_valid(species):
    trees = generate_trees(species, n=6, seed=1, grid=(16, 12), max_branches=40)
    report = tree_validity(trees, ground=0.02)
    assert report.valid.all(), [report.describe(i) for i in range(6)]


def test_volumes_are_those_of_the_exported_meshes(shrubs):
    """An independent computation: trimesh's volume of each branch's closed tube."""
    vol = branch_volumes(shrubs.points)
    for b in range(2):
        mesh = tree_to_mesh(shrubs, b)
        parts = mesh.split(only_watertight=False)
        got = sorted(float(p.volume) for p in parts)
        want = sorted(vol[b][shrubs.mask[b]].tolist())
        np.testing.assert_allclose(got, want, rtol=1e-9)
    assert bool((vol[shrubs.mask] > 0).all())


def _damaged(trees: TreeBatch, kind: str, b: int, k: int) -> TreeBatch:
    pts, s = trees.points.clone(), trees.s.clone()
    if kind == "inverted":
        pts[b, k] = pts[b, k].flip(-2)  # rings the other way round: normals inward
    elif kind == "stubs":
        base = pts[b, k, :1]
        pts[b, k] = base + 1e-3 * (pts[b, k] - base)
    elif kind == "detached":
        pts[b, k] = pts[b, k] + torch.tensor([0.0, 0.0, 0.05], dtype=pts.dtype)
    elif kind == "below_ground":  # turned down about its base (mirrored in z, rings reversed): attached, outward
        z_base = pts[b, k, 0, :, 2].mean()
        pts[b, k, ..., 2] = 2 * z_base - pts[b, k, ..., 2]
        pts[b, k] = pts[b, k].flip(-2)
    elif kind == "non_finite":
        pts[b, k, 1, 1, 0] = math.nan
    return TreeBatch(pts, trees.parent, s, trees.mask, validate=False)


@pytest.mark.parametrize("kind", ["inverted", "stubs", "detached", "below_ground", "non_finite"])
def test_each_fault_is_found_in_its_branch_and_nowhere_else(shrubs, kind):
    leaves = torch.nonzero((shrubs.num_children()[1] == 0) & shrubs.mask[1] & (shrubs.parent[1] >= 0)).flatten()
    # the leaf that reaches lowest when turned down about its base
    pts = shrubs.points[1, leaves]
    reach = (2 * pts[:, 0, :, 2].mean(-1)[:, None, None] - pts[..., 2]).flatten(1).amin(1)
    k = int(leaves[reach.argmin()])
    bad = _damaged(shrubs, kind, 1, k)
    report = tree_validity(bad, ground=0.02)
    assert report.valid.tolist() == [True, False, True, True]
    assert getattr(report, kind).tolist() == [0, 1, 0, 0]
    assert torch.nonzero(report.branch_faults).tolist() == [[1, k]]
    others = [o for o in report.KINDS if o != kind]
    assert all(int(getattr(report, o).sum()) == 0 for o in others), report.describe(1)
    assert report.counts()["invalid"] == 1 and kind.replace("_", " ") in report.describe(1)
    if kind == "below_ground":  # only plants have a ground
        assert bool(tree_validity(bad).valid.all())


def test_validity_of_a_batch_is_that_of_each_tree(shrubs):
    bad = _damaged(_damaged(shrubs, "inverted", 0, 3), "stubs", 2, 5)
    whole = tree_validity(bad, ground=0.02)
    for b in range(4):
        one = tree_validity(bad[b], ground=0.02)
        assert torch.equal(one.branch_faults[0], whole.branch_faults[b])


# ------------------------------------------------------------- statistics
def test_statistics_of_a_cylinder_are_its_dimensions():
    H, W, r, L = 9, 64, 0.1, 2.0
    axis = torch.stack([torch.zeros(H), torch.zeros(H), torch.linspace(0, L, H)], -1).double()
    pts = tube_surface(axis.numpy(), np.full((H, W), r))
    trees = TreeBatch(torch.as_tensor(pts)[None, None], torch.tensor([[-1]]), torch.zeros(1, 1, dtype=torch.float64),
                      torch.ones(1, 1, dtype=torch.bool))
    st = tree_statistics(trees)
    polygon = W / math.pi * math.sin(math.pi / W)  # a W-gon's perimeter against the circle's
    assert st["branches"].item() == 1 and st["depth"].item() == 0
    assert st["height"].item() == pytest.approx(L, rel=1e-9)
    assert st["crown_width"].item() == pytest.approx(2 * r, rel=1e-6)
    assert st["total_length"].item() == pytest.approx(L, rel=1e-9)
    assert st["mean_radius"].item() == pytest.approx(r * polygon, rel=1e-6)


def test_statistics_do_not_change_under_moves_that_keep_the_shape(shrubs):
    ref = tree_statistics(shrubs)
    c, s = math.cos(0.7), math.sin(0.7)
    turn = torch.tensor([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]], dtype=torch.float64)
    moved = {
        "turned about z": shrubs.with_points(shrubs.points @ turn.T),
        "translated": shrubs.with_points(shrubs.points + torch.tensor([1.0, -2.0, 3.0], dtype=torch.float64)),
        "rings started elsewhere": shrubs.with_points(torch.roll(shrubs.points, 3, dims=3)),
    }
    for name, other in moved.items():
        got = tree_statistics(other)
        for k in TREE_STATISTICS:
            torch.testing.assert_close(got[k], ref[k], rtol=1e-9, atol=1e-12, msg=f"{name}: {k}")
    for b in range(2):
        one = shrubs[b].tree_list()[0]
        permuted, _ = permute_siblings(one, seed=b)
        got, want = tree_statistics(permuted), tree_statistics(one)
        for k in TREE_STATISTICS:
            torch.testing.assert_close(got[k], want[k], rtol=1e-9, atol=1e-12, msg=f"sibling order: {k}")


# -------------------------------------------------------------- generation
def test_ks_distance_is_scipys():
    from scipy.stats import ks_2samp

    rng = np.random.default_rng(0)
    for a, b in ((rng.normal(size=50), rng.normal(0.3, size=70)), (rng.integers(0, 4, 40), rng.integers(0, 5, 33))):
        assert ks_distance(a, b) == pytest.approx(ks_2samp(a, b).statistic, abs=1e-12)
    assert ks_distance([1, 1, 1], [1, 1]) == 0.0 and ks_distance([0, 0], [1, 1]) == 1.0
    with pytest.raises(ValueError, match=r"non-empty"):
        ks_distance([], [1])


def test_set_distances_tell_apart_what_differs_and_not_what_does_not():
    g = torch.Generator().manual_seed(0)
    ref = torch.randn(300, 5, generator=g, dtype=torch.float64)
    same = torch.randn(300, 5, generator=g, dtype=torch.float64)
    far = same + 10.0
    collapsed = torch.zeros(300, 5, dtype=torch.float64) + 0.01 * torch.randn(300, 5, generator=g, dtype=torch.float64)

    def measures(gen):
        return set_distances(torch.cdist(gen, ref), torch.cdist(gen, gen), torch.cdist(ref, ref))

    m_same, m_far, m_collapsed = measures(same), measures(far), measures(collapsed)
    assert abs(m_same["1nna"] - 0.5) < 0.08 and m_far["1nna"] == 1.0
    assert m_same["cov"] > 0.5 > m_collapsed["cov"]  # a collapsed generator covers little of the data
    assert m_far["mmd"] > 5 * m_same["mmd"]
    # by hand: MMD is the mean distance from each reference to its nearest generated tree
    d = torch.tensor([[1.0, 4.0], [2.0, 3.0]])
    out = set_distances(d, torch.tensor([[0.0, 5.0], [5.0, 0.0]]), torch.tensor([[0.0, 9.0], [9.0, 0.0]]))
    assert out["mmd"] == pytest.approx(2.0) and out["cov"] == 0.5 and out["1nna"] == 0.0
