import pytest
import torch

import treegen
from treegen import TreeBatch
from treegen.geodesic import geodesic
from treegen.metrics.registration import layout_tangent_distance

from conftest import make_batch


@pytest.fixture(scope="module")
def path():
    a = make_batch(1, seed=1, grid=(16, 16), nulls=False)
    b = make_batch(1, seed=2, grid=(16, 16), nulls=False)
    return geodesic(a, b, steps=7)


def test_endpoints_are_the_registered_inputs(path):
    layout = path.registration.layout
    assert len(path.trees) == 7
    for end, k in ((0, 0), (-1, 1)):
        got = path.trees[end]
        assert torch.equal(got.mask[0], layout.mask[k])
        assert torch.allclose(got.points[0], layout.points[k], atol=1e-10)


def test_length_equals_the_registered_distance(path):
    assert path.length == pytest.approx(path.registration.tangent_distance, rel=1e-9)
    assert path.registration.tangent_distance == pytest.approx(layout_tangent_distance(path.registration.layout))
    steps = path.step_lengths()
    assert torch.allclose(steps, steps.mean().expand_as(steps), rtol=1e-9)  # constant speed
    # intermediate trees are the least-squares surfaces of the interpolated fields
    t_u, t_v = path.trees[3].tangent()
    f_u, f_v = path.fields[0][3], path.fields[1][3]
    rel = float(((t_u[0] - f_u).norm() + (t_v[0] - f_v).norm()) / (f_u.norm() + f_v.norm()))
    assert rel < 0.2


def test_length_uses_the_registration_weights():
    a = make_batch(1, seed=1, grid=(16, 16), nulls=False)
    b = make_batch(1, seed=2, grid=(16, 16), nulls=False)
    weights = {"lambda_m": 0.7, "lambda_p": 3.0, "lambda_s": 0.5}
    g = geodesic(a, b, steps=4, **weights)
    assert g.length == pytest.approx(g.registration.tangent_distance, rel=1e-9)
    assert g.length == pytest.approx(layout_tangent_distance(g.registration.layout, **weights), rel=1e-9)


def test_a_missing_branch_grows_from_its_bifurcation_point():
    tree = treegen.example_tree(depth=3, grid=(16, 16), dtype=torch.float64)
    leaf = int(torch.nonzero(tree.num_children()[0] == 0)[2])
    keep = [k for k in range(tree.num_slots) if k != leaf]
    new = {k: i for i, k in enumerate(keep)}
    pruned = TreeBatch(tree.points[:, keep], torch.tensor([[new.get(int(tree.parent[0, k]), -1) for k in keep]]), tree.s[:, keep])
    g = geodesic(pruned, tree, steps=5)
    slot = int((~g.registration.layout.mask[0]).nonzero()[0])
    assert not g.trees.mask[0, slot] and g.trees.mask[1:, slot].all()
    area = treegen.surface_area(g.trees.points[:, slot])
    assert area[0] == 0 and bool((area[1:] - area[:-1] > 0).all())
    axis = g.trees.medial_axis()
    par = int(g.trees.parent[0, slot])
    base = axis[1:, slot, 0]
    attach = treegen.geometry.interpolate_axis(axis[1:, par], g.trees.s[1:, slot])
    assert torch.allclose(base, attach, atol=1e-9)


def test_geodesic_of_a_layout_and_bad_steps(path):
    again = geodesic(path.registration.layout, steps=3)
    assert torch.allclose(again.trees.points[1], path.trees.points[3], atol=1e-10)
    import numpy as np

    assert torch.equal(geodesic(path.registration.layout, steps=np.int64(3)).trees.points, again.trees.points)
    for bad in (1, 2.5, "3"):
        with pytest.raises(ValueError, match=rf"steps must be an integer >= 2, got {bad!r}"):
            geodesic(path.registration.layout, steps=bad)
    with pytest.raises(ValueError, match="TreeBatch of 2 trees in one common layout"):
        geodesic(path.trees[0])
