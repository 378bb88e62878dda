"""Registration to the limit of the grid, on continuous surfaces sampled at warped, sub-cell shifted points,
and inverse consistency: ``register(b, a)`` is the inverse of ``register(a, b)``."""

import math

import numpy as np
import pytest
import torch
from continuous import continuous_pair, mapped_point_errors, rotation_error_degrees

import treegen
from treegen.registration import pairwise_distances, register


@pytest.mark.parametrize("grid, rotation, seed", [((32, 24), "none", 0), ((32, 24), "upright", 1), ((32, 24), "so3", 2),
                                                  ((32, 32), "none", 3), ((32, 32), "upright", 4), ((32, 32), "so3", 5)])
def test_a_warped_sub_cell_shifted_turned_copy_registers_to_the_grid_limit(grid, rotation, seed):
    target, source, truth = continuous_pair(grid, seed=seed, rotation=rotation)
    r = register(target, source, rotation=rotation)
    assert r.distance <= 0.01 * r.distance_before
    assert rotation_error_degrees(r, truth) <= 0.5
    errors = mapped_point_errors(target, source, truth, r)
    assert float(errors.max()) <= 0.01  # every grid point, on the right branch, within 1% of the tree's size


def test_a_shift_by_a_fraction_of_a_column_is_undone_exactly():
    """Nothing but a sub-cell shift of every ring: the rings' interpolant is exact, so nothing is left."""
    target, source, truth = continuous_pair((32, 24), seed=6, rotation="none", amplitude=0.0, permute=False)
    r = register(target, source, rotation="none")
    assert r.distance <= 0.002 * r.distance_before
    assert float(mapped_point_errors(target, source, truth, r).max()) <= 0.001


def test_upright_registration_does_not_depend_on_how_the_source_is_turned():
    """Turns about z by any angle (not quarter turns), with the siblings shuffled: the same distance, and the
    rotation found undoes the turn (the upright search compares turns all around before it refines any)."""
    from conftest import permute_siblings

    from treegen.data import generate_trees

    trees = generate_trees("shrub", n=4, seed=4, grid=(16, 16), max_branches=24).tree_list()
    for a, b in ((trees[0], trees[1]), (trees[2], trees[3])):
        first = register(a, b, rotation="upright")
        for degrees in (17, 50, 130, -80):
            t = math.radians(degrees)
            turn = torch.tensor([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]])
            turned, _ = permute_siblings(treegen.TreeBatch(b.points @ turn.T, b.parent, b.s, b.mask), seed=degrees % 7)
            r = register(a, turned, rotation="upright")
            assert r.distance == pytest.approx(first.distance, rel=1e-5), degrees
            undone = r.rotation @ turn.to(r.rotation.dtype)
            assert float((undone - first.rotation).abs().max()) < 1e-4, degrees


@pytest.fixture(scope="module")
def shrubs():
    from treegen.data import generate_trees

    return generate_trees("shrub", n=3, seed=1, grid=(16, 16), max_branches=12, dtype=torch.float64).tree_list()


@pytest.mark.parametrize("rotation", ["upright", "so3"])
def test_registering_in_the_other_order_gives_the_inverse(shrubs, rotation):
    a, b = shrubs[0], shrubs[1]
    f, r = register(a, b, rotation=rotation), register(b, a, rotation=rotation)
    assert f.inverted != r.inverted  # one of them was computed in the other order
    assert f.distance == r.distance  # the tangent distances are each layout's own: equal up to resampling
    assert f.tangent_distance == pytest.approx(r.tangent_distance, rel=0.02)
    assert f.distance_before == pytest.approx(r.distance_before, rel=1e-12)
    assert torch.allclose(f.rotation @ r.rotation, torch.eye(3, dtype=torch.float64), atol=1e-9)
    assert sorted(map(tuple, f.pairs)) == sorted(map(tuple, r.pairs[:, ::-1]))
    # source -> target -> source comes back to the start
    u = torch.linspace(0.05, 0.95, 7, dtype=torch.float64).repeat_interleave(5)
    v = torch.linspace(0.1, 6.0, 5, dtype=torch.float64).repeat(7)
    for slot in f.pairs[:, 1]:
        branch = torch.full_like(u, int(slot), dtype=torch.int64)
        tb, tu, tv, ok = f.map_points(branch, u, v)
        back, bu, bv, ok2 = r.map_points(tb, tu, tv)
        assert bool(ok.all() and ok2.all()) and bool((back == branch).all())
        assert float((bu - u).abs().max()) < 1e-6
        assert float(torch.remainder(bv - v + math.pi, 2 * math.pi).sub(math.pi).abs().max()) < 1e-6
    # the layout of the inverted one realises the same distance up to resampling
    from treegen.registration.register import layout_energy
    from treegen.registration.tree import Weights

    inverted = f if f.inverted else r
    assert float(layout_energy(inverted.layout, Weights())[0].sqrt()) == pytest.approx(inverted.distance, rel=0.02)


def test_a_distance_matrix_is_exactly_symmetric(shrubs):
    D = pairwise_distances(shrubs, symmetric=False, progress=False)
    assert np.array_equal(D, D.T) and bool((np.diag(D) == 0).all())


def test_the_order_does_not_depend_on_padding_or_on_a_tree_s_own_copy(shrubs):
    """The canonical order sees the real branches only, and a tree and its moved copy are ordered by content."""
    from treegen.registration.register import _registers_swapped

    a, b = shrubs[0], shrubs[2]
    padded = treegen.collate_trees([a, b, shrubs[1]], pad_to=a.num_slots + 5)
    assert _registers_swapped(a, b) == _registers_swapped(padded[0], padded[1])
    assert _registers_swapped(a, b) != _registers_swapped(b, a)
    moved = a.with_points(a.points + torch.tensor([0.5, -0.25, 1.0], dtype=torch.float64))
    assert _registers_swapped(a, moved) != _registers_swapped(moved, a)
