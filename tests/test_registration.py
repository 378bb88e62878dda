import math
from pathlib import Path

import numpy as np
import pytest
import torch

import treegen
from treegen import TreeBatch
from treegen.registration.reparam import ReparamBasis, jacobian_det, optimize_reparam
from treegen.registration.register import Weights, matching_energy, register, register_pairs
from treegen.registration.tree import Tree, match_exhaustive, match_pruned
from treegen.runtime import torch_threads

from conftest import make_batch, mapped_and_true_points, permute_siblings, smooth_pair


@pytest.fixture(scope="module")
def pair():
    target, source, truth = smooth_pair(amplitude=0.02)
    return target, source, truth, register(target, source)


def _angle(R1, R2):
    return math.degrees(math.acos(max(-1.0, min(1.0, (float(torch.trace(R1 @ R2.T)) - 1) / 2))))


def test_distance_of_a_tree_to_itself_is_zero():
    tree = treegen.example_tree(depth=3, grid=(16, 16), dtype=torch.float64)
    r = register(tree, tree)
    assert r.distance < 1e-10
    assert torch.allclose(r.rotation, torch.eye(3, dtype=torch.float64), atol=1e-10)
    assert sorted(map(tuple, r.pairs)) == [(k, k) for k in range(tree.num_slots)]


def test_a_rotated_permuted_reparameterised_copy_registers_back(pair):
    target, source, truth, r = pair
    assert r.distance <= 0.01 * r.distance_before
    # permutation recovered exactly: every target slot meets the source slot that came from it
    old = truth["old_slot"]
    assert len(r.pairs) == target.num_slots
    assert all(int(old[b]) == int(a) for a, b in r.pairs)
    # rotation within one degree (the source was rotated by R: the registration undoes it)
    assert _angle(r.rotation, truth["rotation"].T) < 1.0


def test_mapped_points_land_on_their_true_counterparts(pair):
    target, source, truth, r = pair
    got, true_pts, right_branch, mapped = mapped_and_true_points(target, source, truth, r)
    assert mapped.all() and right_branch.all()
    lo, hi = target.extent()
    size = float((hi - lo).norm())
    assert float((got - true_pts).norm(dim=1).max()) < 0.01 * size


def test_distance_does_not_depend_on_where_rings_start_or_on_translation():
    a = treegen.example_tree(depth=3, children=3, grid=(16, 16), seed=4, dtype=torch.float64)
    b = treegen.example_tree(depth=3, children=3, grid=(16, 16), seed=9, dtype=torch.float64)
    ref = register(a, b)
    g = torch.Generator().manual_seed(0)
    start = torch.randint(0, 16, (b.num_slots,), generator=g)  # a new first point on every ring
    cols = torch.remainder(torch.arange(16)[None, :] + start[:, None], 16)
    rolled = torch.gather(b.points[0], 2, cols[:, None, :, None].expand(-1, 16, -1, 3))
    moved = b.with_points(rolled[None] + torch.tensor([0.3, -1.2, 2.0], dtype=torch.float64))
    r = register(a, moved)
    assert r.distance == pytest.approx(ref.distance, rel=1e-9)
    assert r.tangent_distance == pytest.approx(ref.tangent_distance, rel=1e-9)
    assert sorted(map(tuple, r.pairs)) == sorted(map(tuple, ref.pairs))
    # the same for the target: its rings turn the local warps' v harmonics into each other
    start = torch.randint(0, 16, (a.num_slots,), generator=g)
    cols = torch.remainder(torch.arange(16)[None, :] + start[:, None], 16)
    a_rolled = a.with_points(torch.gather(a.points[0], 2, cols[:, None, :, None].expand(-1, 16, -1, 3))[None])
    assert register(a_rolled, b).distance == pytest.approx(ref.distance, rel=1e-9)


def test_distance_is_nearly_symmetric():
    a = make_batch(1, seed=11, grid=(16, 16), nulls=False)
    b_pts = a.points * torch.tensor([1.1, 0.95, 1.05], dtype=a.dtype) + 0.05 * torch.sin(3 * a.points)
    b = treegen.normalize(a.with_points(b_pts))
    d_ab, d_ba = treegen.distance(a, b), treegen.distance(b, a)
    assert d_ab > 0 and abs(d_ab - d_ba) <= 0.05 * max(d_ab, d_ba)
    # the reparameterisation helps both ways: it does not stall at the identity (grid points,
    # where a bilinear interpolant has a kink) when registering one way round
    for target, source in ((a, b), (b, a)):
        shift_only = register(target, source, reparam=False).distance
        assert register(target, source).distance < 0.97 * shift_only


def test_removing_a_branch_costs_exactly_that_branch():
    tree = treegen.example_tree(depth=3, grid=(16, 16), dtype=torch.float64)
    leaf = int(torch.nonzero(tree.num_children()[0] == 0)[3])
    keep = [k for k in range(tree.num_slots) if k != leaf]
    old_to_new = {k: i for i, k in enumerate(keep)}
    parent = torch.tensor([[old_to_new.get(int(tree.parent[0, k]), -1) for k in keep]])
    pruned = TreeBatch(tree.points[:, keep], parent, tree.s[:, keep])
    r = register(tree, pruned)
    q = treegen.srnf(tree)[0, leaf]
    want = float(treegen.srnf_norm(q) ** 2)
    assert r.distance**2 == pytest.approx(want, rel=1e-6)
    # the missing branch is a null source slot that borrows the target's s
    slot = int(np.nonzero(r.target_slot == leaf)[0][0])
    assert not r.layout.mask[1, slot] and r.layout.s[1, slot] == r.layout.s[0, slot]


def test_local_reparameterisation_beats_shift_only_and_never_folds(pair):
    target, source, truth, r = pair
    r_shift = register(target, source, reparam=False)
    assert r.distance < 0.7 * r_shift.distance
    H, W = target.grid_size
    assert bool((jacobian_det(r.coef, r.basis, H, W) > 0).all())
    # per pair: never worse than the shift-only start
    tq = Tree(target)
    sq = Tree(source)
    a, b = torch.as_tensor(r.pairs[:, 0]), torch.as_tensor(r.pairs[:, 1])
    coef, e, e0 = optimize_reparam(tq.q[a], sq.q[b] @ r.rotation.T, r.shift, ReparamBasis(), iterations=20)
    assert bool((e <= e0).all()) and bool((e < e0).any())
    assert bool((jacobian_det(coef, ReparamBasis(), H, W) > 0.05).all())


def test_a_reparameterisation_that_costs_the_children_more_than_it_saves_is_not_kept():
    # gamma moves the children's s; with a heavy lambda_p the shape gain of these pairs did not pay for it
    from treegen.data import generate_trees

    trees = generate_trees("shrub", n=6, seed=3, grid=(16, 16), max_branches=10)
    with torch_threads(1):
        for i, j in ((2, 4), (4, 5)):
            r = register(trees[i], trees[j], rotation="none", lambda_p=3.0)
            r0 = register(trees[i], trees[j], rotation="none", lambda_p=3.0, reparam=False)
            assert r.distance <= r0.distance * (1 + 1e-6)
            assert bool((r.coef == 0).all(1).any()) and bool((r.coef != 0).any())  # some pairs keep the identity


def test_the_reparameterisation_never_ends_further_apart_than_shift_only():
    # on a coarse grid with curved branches the warped-SRNF energy the gammas are chosen on misjudges
    # the resampled surfaces the distance is measured on (this pair: 2.408 with, 1.779 without)
    from treegen.data import generate_trees

    trees = generate_trees("weeping", n=4, seed=7, grid=(8, 8), max_branches=10, dtype=torch.float64)
    a, b = trees[1].tree_list()[0], trees[0].tree_list()[0]
    with torch_threads(1):
        shift_only = register(a, b, reparam=False)
        for kw in ({}, {"refine_rounds": 1}):
            assert register(a, b, **kw).distance <= shift_only.distance * (1 + 1e-9)


def test_a_small_pair_registers_the_same_alone_or_batched_with_a_large_one():
    from treegen.data import generate_trees

    big1 = treegen.example_tree(depth=6, children=7, grid=(4, 4), seed=0, dtype=torch.float64)  # 3,620 branches
    big2 = treegen.example_tree(depth=6, children=7, grid=(4, 4), seed=1, dtype=torch.float64)
    small = generate_trees("herb", n=2, seed=0, grid=(4, 4), max_branches=6, dtype=torch.float64)
    a, b = small[0].tree_list()[0], small[1].tree_list()[0]
    with torch_threads(1):
        alone = register(a, b, rotation="none").distance
        assert register_pairs([a, big1], [b, big2], rotation="none")[0].distance == alone


def test_a_float32_pair_registers_alike_alone_in_any_batch_and_on_any_thread_count(monkeypatch):
    """No pair's result depends on its batch-mates or the thread count (float32, where rounding is coarse)."""
    import sys

    from treegen.data import generate_trees

    register_module = sys.modules["treegen.registration.register"]
    trees = generate_trees("herb", n=6, seed=3, grid=(8, 8), max_branches=5)
    trees = [trees[i] for i in range(6)]
    pairs = [(0, 1), (2, 4), (3, 5), (1, 4), (0, 5)]
    with torch_threads(1):
        alone = [register(trees[i], trees[j]).distance for i, j in pairs]
    runs = {"forward": pairs, "reversed": pairs[::-1], "with copies": pairs + pairs[:2]}
    for name, batch in runs.items():
        got = register_pairs([trees[i] for i, _ in batch], [trees[j] for _, j in batch])
        for (i, j), r in zip(batch, got):
            assert r.distance == alone[pairs.index((i, j))], (name, i, j)
    monkeypatch.setattr(register_module, "LARGE_BATCH", 0)  # every pair batch on every thread
    with torch_threads(2):
        got = register_pairs([trees[i] for i, _ in pairs], [trees[j] for _, j in pairs])
    assert [r.distance for r in got] == alone


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("grid, stride, turn", [((16, 16), 1, 3), ((32, 24), 1, 1), ((33, 24), 2, 0)])
def test_normal_equations_from_the_separable_basis_are_the_jacobian_s_and_each_pair_s_own(dtype, grid, stride, turn):
    """J^T J and J^T r from 1-D tables equal those of the explicit Jacobian, bit for bit wherever a pair sits."""
    from treegen.registration.reparam import _jacobian_tables, _normal_equations, _separable_tables

    basis, (H, W) = ReparamBasis(), grid
    cpu = torch.device("cpu")
    u, _, tables = _jacobian_tables(basis, H, W, stride, torch.float64, cpu)
    n, Q, C = 9, u.shape[0], basis.num_coefficients
    g = torch.Generator().manual_seed(1)
    terms = torch.randn(n, 6, Q, generator=g, dtype=torch.float64)
    vectors = torch.randn(n, 3, 3, Q, generator=g, dtype=torch.float64)
    free = torch.randn(n, turn + 1, 3, Q, generator=g, dtype=torch.float64)
    which = (0, 2, 2, 1, 2, 2)
    J = torch.zeros(n, 3, Q, C + turn, dtype=torch.float64)
    n_u = basis.u_modes * basis.n_v
    for f, name in enumerate(("du", "du_u", "du_v", "dv", "dv_v", "dv_u")):
        part = slice(0, n_u) if f < 3 else slice(n_u, C)
        J[..., part] += (terms[:, None, f] * vectors[:, which[f]])[..., None] * tables[name].T
    J[..., C:] = free[:, :turn].permute(0, 2, 3, 1)
    J = J.reshape(n, 3 * Q, C + turn)
    normal_ref = J.transpose(1, 2) @ J
    rhs_ref = (J * free[:, turn].reshape(n, 3 * Q, 1)).sum(1)

    separable = _separable_tables(basis, H, W, stride, dtype, cpu)

    def equations(rows):
        return _normal_equations(terms[rows].to(dtype), list(vectors[rows].to(dtype).unbind(1)), which,
                                 list(free[rows].to(dtype).unbind(1)), separable)

    normal, rhs = equations(slice(None))
    tol = 1e-12 if dtype == torch.float64 else 1e-5
    assert float((normal - normal_ref).abs().max()) <= tol * float(normal_ref.abs().max())
    assert float((rhs - rhs_ref).abs().max()) <= tol * float(rhs_ref.abs().max())
    for rows in (slice(3, 4), slice(1, 6), slice(5, 9)):  # other batch sizes and positions in memory
        part, side = equations(rows)
        assert torch.equal(part, normal[rows]) and torch.equal(side, rhs[rows])


def test_batched_registration_equals_per_pair_loop():
    trees = [make_batch(1, seed=s, grid=(12, 12), nulls=False) for s in (21, 22, 23)]
    targets, sources = [trees[0], trees[1], trees[2]], [trees[1], trees[2], trees[0]]
    batched = register_pairs(targets, sources)
    for t, s, rb in zip(targets, sources, batched):
        single = register(t, s)
        assert rb.distance == pytest.approx(single.distance, rel=1e-6, abs=1e-9)
        assert np.array_equal(rb.pairs, single.pairs)
    D = treegen.pairwise_distances(trees, progress=False)
    assert D.shape == (3, 3) and torch.equal(D, D.T) and (D.diagonal() == 0).all()
    assert D[0, 1] == pytest.approx(treegen.distance(trees[0], trees[1]), rel=1e-6)


def test_exhaustive_matching_is_never_worse_than_pruned():
    w = Weights()
    for seed in range(3):
        a = Tree(make_batch(1, seed=30 + seed, grid=(12, 12), nulls=False))
        b = Tree(make_batch(1, seed=40 + seed, grid=(12, 12), nulls=False))
        eye = torch.eye(3, dtype=a.q.dtype)
        ex = match_exhaustive(a, b, eye, w)
        pr = match_pruned(a, b, eye, w)
        e_ex = float(matching_energy(a, b, ex.pairs, ex.branch_cost, w))
        e_pr = float(matching_energy(a, b, pr.pairs, pr.branch_cost, w))
        assert e_ex <= e_pr + 1e-9


@pytest.mark.parametrize("upright", [False, True])
def test_weighted_procrustes_minimises_the_weighted_energy(upright):
    from treegen.registration.rotation import procrustes

    g = torch.Generator().manual_seed(7)
    q1 = torch.randn(6, 4, 5, 3, generator=g, dtype=torch.float64)
    q2 = torch.randn(6, 4, 5, 3, generator=g, dtype=torch.float64)
    w = torch.tensor([1.0, 1.0, 0.1, 0.1, 0.01, 0.01], dtype=torch.float64)  # lambda_s^depth, lambda_s = 0.1
    shift = torch.zeros(6, dtype=torch.int64)

    def energy(O):
        return float((w[:, None, None, None] * (q1 - q2 @ O.T).square()).sum())

    O = procrustes(q1, q2, shift, upright=upright, weights=w)
    plain = procrustes(q1, q2, shift, upright=upright)
    assert energy(O) < energy(plain) - 1e-6  # the weights matter here
    torch.testing.assert_close(procrustes(q1, q2, shift, upright=upright, weights=torch.ones(6, dtype=torch.float64)), plain)
    for _ in range(200):  # no nearby rotation (about z when upright) does better
        if upright:
            t = float(torch.randn((), generator=g)) * 0.05
            R = torch.tensor([[math.cos(t), -math.sin(t), 0], [math.sin(t), math.cos(t), 0], [0, 0, 1]], dtype=torch.float64)
        else:
            R = _small_rotation(g)
        assert energy(R @ O) >= energy(O) - 1e-9


def test_every_rotation_fit_weights_its_pairs_by_lambda_s_to_their_depth(monkeypatch):
    # the energy weights each matched pair by lambda_s^depth: so must every Procrustes step
    import importlib

    R = importlib.import_module("treegen.registration.register")  # (the package exports a function of this name)

    calls = []
    real = R.procrustes

    def recording(q1, q2, shift, upright=False, weights=None):
        calls.append((q1.shape[0], weights))
        return real(q1, q2, shift, upright=upright, weights=weights)

    monkeypatch.setattr(R, "procrustes", recording)
    A = treegen.example_tree(depth=3, children=3, grid=(9, 7), seed=10, dtype=torch.float64)
    B = treegen.example_tree(depth=3, children=2, grid=(9, 7), seed=20, dtype=torch.float64)
    register(A, B, lambda_s=0.1, refine_rounds=2)
    assert len(calls) > 1
    allowed = torch.tensor([0.1**d for d in range(4)], dtype=torch.float64)
    for pairs, w in calls:
        assert w is not None and w.shape == (pairs,)
        assert bool(torch.isclose(w[:, None], allowed[None]).any(1).all())
        assert len(torch.unique(w)) >= 2  # pairs of several depths, weighted apart
    calls.clear()
    register(A, B, lambda_s=1.0)
    assert calls and all(w is None for _, w in calls)  # all weights 1: the plain fit


def _small_rotation(g):
    a = 0.05 * torch.randn(3, generator=g, dtype=torch.float64)
    K = torch.tensor([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]], dtype=torch.float64)
    return torch.linalg.matrix_exp(K)


def test_upright_registration_rotates_about_z_only():
    tree = treegen.example_tree(depth=2, grid=(16, 16), dtype=torch.float64)
    c, s = math.cos(1.1), math.sin(1.1)
    Rz = torch.tensor([[c, -s, 0], [s, c, 0], [0, 0, 1.0]], dtype=torch.float64)
    turned, _ = permute_siblings(tree.with_points(tree.points @ Rz.T), seed=4)
    r = register(tree, turned, rotation="upright")
    assert r.rotation[2, 2] == pytest.approx(1.0) and r.rotation[:2, 2].abs().max() < 1e-12
    assert r.distance < 1e-6 * r.distance_before
    assert _angle(r.rotation, Rz.T) < 1e-6


def test_bad_input_is_rejected():
    tree = treegen.example_tree(depth=2, grid=(8, 8))
    two = TreeBatch.cat([tree, tree])
    with pytest.raises(ValueError, match=r"source must hold one tree \(B = 1\), got B = 2"):
        register(tree, two)
    with pytest.raises(ValueError, match=r"must share a grid .*\(8, 8\) and \(9, 8\)"):
        register(tree, treegen.example_tree(depth=2, grid=(9, 8)))
    with pytest.raises(ValueError, match=r"strategy must be one of .* got 'fast'"):
        register(tree, tree, strategy="fast")
    with pytest.raises(ValueError, match=r"rotation must be one of .* got 'z'"):
        register(tree, tree, rotation="z")
    with pytest.raises(TypeError, match="target must be a TreeBatch"):
        register(tree.points, tree)
    with pytest.raises(ValueError, match=r"must share a dtype and device, got torch.float64 on cpu and torch.float32"):
        register(tree.to(dtype=torch.float64), tree)
    for name, value in (("lambda_m", -1.0), ("lambda_p", float("nan")), ("lambda_s", "1")):
        with pytest.raises(ValueError, match=rf"{name} must be a finite number >= 0, got {value!r}"):
            register(tree, tree, **{name: value})
    for name, value, low in (("reparam_iterations", -3, 0), ("reparam_iterations", 2.5, 0), ("rotation_iterations", 0, 1),
                             ("refine_rounds", 0, 1)):
        with pytest.raises(ValueError, match=rf"{name} must be an integer >= {low}.*, got {value!r}"):
            register(tree, tree, **{name: value})
    with pytest.raises(ValueError, match=r"basis must be a ReparamBasis or a pair \(u_modes, v_harmonics\), got 'big'"):
        register(tree, tree, basis="big")
    for name, value, message in (("scale", "no", "True or False"), ("reparam", "no", "True or False"),
                                 ("rotation_depth", -1, "an integer >= 0 or None"),
                                 ("max_exhaustive_pairs", -1, "an integer >= 0")):
        with pytest.raises(ValueError, match=rf"{name} must be {message}, got {value!r}"):
            register(tree, tree, **{name: value})
    as_pair = register(tree, tree.with_points(tree.points * 1.1), basis=(3, 2), reparam_iterations=3)
    as_basis = register(tree, tree.with_points(tree.points * 1.1), basis=ReparamBasis(3, 2), reparam_iterations=3)
    assert as_pair.distance == as_basis.distance


def test_callers_of_registration_name_their_own_arguments_and_options(pair):
    tree = treegen.example_tree(depth=2, grid=(8, 8))
    other = treegen.example_tree(depth=2, grid=(8, 8), seed=3)
    for fn, name in ((treegen.geodesic, "geodesic"), (treegen.distance, "distance")):
        with pytest.raises(TypeError, match="t1 must be a TreeBatch, got Tensor"):
            fn(tree.points, tree)
        with pytest.raises(ValueError, match=r"t2 must hold one tree \(B = 1\), got B = 2; index it, e.g. t2\[0\]"):
            fn(tree, TreeBatch.cat([tree, tree]))
        with pytest.raises(TypeError, match=rf"{name}\(\) got unexpected keyword argument\(s\) 'foo'; the registration options are lambda_m, "):
            fn(tree, tree, foo=1)
    with pytest.raises(TypeError, match=r"register\(\) got unexpected keyword argument\(s\) 'rotations'"):
        register(tree, tree, rotations="so3")
    with pytest.raises(TypeError, match=r"karcher_mean\(\) got unexpected keyword argument\(s\) 'foo'"):
        treegen.karcher_mean([tree, other], foo=1, progress=False)
    with pytest.raises(TypeError, match=r"geodesic\(\) of a layout takes only the weights .*got 'rotation'"):
        treegen.geodesic(register(tree, other).layout, rotation="none")
    with pytest.raises(ValueError, match=r"trees must share a grid \(H, W\), dtype and device: tree 0 is \(8, 8\) torch.float32 on cpu, "
                                         r"tree 2 is \(9, 8\) torch.float32 on cpu"):
        treegen.karcher_mean([tree, other, treegen.example_tree(depth=2, grid=(9, 8))], progress=False)
    # a bad batch size gave an all-zero matrix; a string flag was taken as true
    for value in (-1, 0, 1.5):
        with pytest.raises(ValueError, match=rf"pairs_per_batch must be an integer >= 1, got {value!r}"):
            treegen.pairwise_distances([tree, other], pairs_per_batch=value, progress=False)
    with pytest.raises(ValueError, match=r"symmetric must be True or False, got 'no'"):
        treegen.pairwise_distances([tree, other], symmetric="no", progress=False)
    # map_points: source slots, u in [0, 1] and finite v, or an error naming the first bad one
    r = pair[3]
    n = pair[1].num_slots
    with pytest.raises(ValueError, match=r"branch must hold integer source slots, got dtype torch.float32"):
        r.map_points(torch.tensor([0.7]), [0.5], [0.0])
    with pytest.raises(IndexError, match=rf"branch must lie in 0 \.\. {n - 1} \(the source's slots\), got branch\[1\] = {n}"):
        r.map_points([0, n], [0.5, 0.5], [0.0, 0.0])
    for u, v, message in ((2.0, 0.0, r"u must be finite, in \[0, 1\], got u\[0\] = 2.0"),
                          (math.nan, 0.0, r"u must be finite, in \[0, 1\], got u\[0\] = nan"),
                          (0.5, math.inf, r"v must be finite \(radians\), got v\[0\] = inf")):
        with pytest.raises(ValueError, match=message):
            r.map_points([0], [u], [v])
    assert bool(r.map_points([n - 1], [1.0], [-7.0])[3].all())  # the last slot, the end ring and any angle are fine


def test_one_computation_has_one_record_however_its_options_are_spelled():
    from treegen.registration.register import settled_options

    assert settled_options({"basis": (4, 2), "lambda_m": 1, "rotation": "so3"}) == settled_options({})
    assert settled_options({"basis": (3, 2)}) != settled_options({})


def test_degenerate_trees_and_overflowing_weights_are_refused_by_name():
    from treegen.data.species import generate_tree

    a = generate_tree("shrub", 0, grid=(6, 6), max_branches=5)
    b = generate_tree("shrub", 1, grid=(6, 6), max_branches=5)
    with pytest.raises(ValueError, match=r"the distance of pair 0 overflowed .* with lambda_m=1e\+308"):
        treegen.register(a, b, lambda_m=1e308)
    flat = a.with_points(torch.full_like(a.points, 2.5) * a.mask[..., None, None, None])
    with pytest.raises(ValueError, match=r"source is degenerate: every point of its real branches is the same point "
                                         r"\[2.5, 2.5, 2.5\]"):
        treegen.register(b, flat)
    with pytest.raises(ValueError, match=r"t1 is degenerate"):  # (geodesic names its first tree t1)
        treegen.geodesic(flat, b, steps=3)


def test_plants_stand_upright_and_neurons_turned_or_sunk_trees_do_not():
    from treegen.data.species import generate_tree, list_species
    from treegen.io.swc import skeleton_to_tree
    from treegen.registration.rotation import stands_upright, suited_rotation

    plants = [generate_tree(sp, seed, grid=(8, 8), max_branches=30) for sp in list_species() for seed in range(3)]
    assert all(bool(stands_upright(t).all()) for t in plants)
    shrub = plants[6]
    turn = torch.tensor([[1.0, 0.0, 0.0], [0.0, math.cos(0.8), -math.sin(0.8)], [0.0, math.sin(0.8), math.cos(0.8)]])
    sunk = shrub.points.clone()
    sunk[0, 1] -= torch.tensor([0.0, 0.0, 1.0]) * float(shrub.extent()[1][0, 2] - shrub.extent()[0][0, 2])
    both = treegen.TreeBatch.cat([shrub.with_points(shrub.points @ turn.T), shrub.with_points(sunk), shrub])
    assert stands_upright(both).tolist() == [False, False, True]  # leaning 46 degrees; a branch below the ground
    neuron = skeleton_to_tree(Path(__file__).parent / "data" / "neuron_1734350788.swc", grid=(8, 8))
    assert not bool(stands_upright(neuron)[0])
    assert suited_rotation(plants[0], plants[1]) == "upright" and suited_rotation(plants[0], neuron) == "so3"
    with pytest.raises(TypeError, match=r"trees\[1\] must be a TreeBatch, got tuple"):
        suited_rotation(plants[0], (plants[1], 0))  # a dataset item with a label is not a tree
