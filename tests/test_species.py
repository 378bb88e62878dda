"""Procedural species: determinism, validity, exact attachment, variation, architecture, surface detail."""

from dataclasses import replace

import numpy as np
import pytest
import torch

from treegen import TreeBatch
from treegen import geometry as G
from treegen.data import (
    SPECIES,
    LeafParams,
    LevelParams,
    SectionParams,
    generate_tree,
    generate_trees,
    list_species,
    tree_seed,
)
from treegen.datasets import SpeciesDataset

NAMES = [n for n in list_species() if n != "benchmark"]
GRID = (10, 12)
SEEDS = range(3)


@pytest.fixture(scope="module")
def samples():
    """A few float64 trees of every species on a small grid."""
    return {name: [generate_tree(name, seed, grid=GRID, dtype=torch.float64) for seed in SEEDS] for name in NAMES}


def tree_size(t: TreeBatch) -> float:
    lo, hi = t.extent()
    return float((hi - lo).norm())


def branch_lengths(t: TreeBatch) -> torch.Tensor:
    ax = t.medial_axis()[0]
    return (ax[:, 1:] - ax[:, :-1]).norm(dim=-1).sum(-1)


def ring_distances(t: TreeBatch) -> torch.Tensor:
    """Distance of every ring point from its ring centroid: ``(N, H, W)``."""
    return (t.points - t.medial_axis()[..., None, :]).norm(dim=-1)[0]


# --------------------------------------------------------------- the presets
def test_presets_are_listed_with_descriptions():
    names = list_species()
    assert names == list(SPECIES)
    for required in ("conifer", "broadleaf", "shrub", "weeping", "herb", "benchmark"):
        assert required in names
    assert names[-1] == "benchmark"
    assert all(SPECIES[n].name == n and SPECIES[n].description for n in names)


@pytest.mark.parametrize("name", NAMES)
def test_a_seed_gives_one_tree_and_other_seeds_give_others(name):
    a = generate_tree(name, 7, grid=(6, 8))
    b = generate_tree(name, 7, grid=(6, 8))
    c = generate_tree(name, 8, grid=(6, 8))
    for x, y in ((a.points, b.points), (a.parent, b.parent), (a.s, b.s)):
        assert torch.equal(x, y)
    assert a.points.shape != c.points.shape or not torch.equal(a.points, c.points)


def test_tree_i_of_a_set_does_not_depend_on_the_set_size():
    three = generate_trees("herb", 3, seed=5, grid=(6, 8))
    two = generate_trees("herb", 2, seed=5, grid=(6, 8))
    alone = generate_tree("herb", tree_seed(5, 1), grid=(6, 8))
    assert len(three) == 3 and len(two) == 2
    for batch in (three, two):
        tree = batch.tree_list()[1]
        assert torch.equal(tree.points, alone.points) and torch.equal(tree.parent, alone.parent)
        assert torch.equal(tree.s, alone.s)
    assert len({tree_seed(5, i) for i in range(100)} | {tree_seed(6, 0)}) == 101


# ------------------------------------------------------- conventions, exactly
@pytest.mark.parametrize("name", NAMES)
def test_samples_are_valid_rooted_at_the_origin_and_children_sit_on_parent_axes(samples, name):
    for t in samples[name]:
        TreeBatch(t.points, t.parent, t.s, t.mask)  # full validation
        assert t.mask.all() and t.num_slots == int(t.num_branches_per_tree()[0])
        ax = t.medial_axis()
        tol = 1e-12 * tree_size(t)
        assert ax[0, 0, 0].abs().max() < tol
        k = torch.nonzero(t.parent[0] >= 0).flatten()
        attach = G.interpolate_axis(ax[0, t.parent[0, k]], t.s[0, k])
        assert (ax[0, k, 0] - attach).abs().max() < tol


def test_float32_trees_are_attached_to_float_rounding():
    t = generate_tree("broadleaf", 3, grid=(16, 16))
    assert t.dtype == torch.float32
    ax = t.medial_axis()
    k = torch.nonzero(t.parent[0] >= 0).flatten()
    attach = G.interpolate_axis(ax[0, t.parent[0, k]], t.s[0, k])
    assert (ax[0, k, 0] - attach).abs().max() < 1e-6 * tree_size(t)


@pytest.mark.parametrize("name", NAMES)
def test_normals_point_out_of_every_branch(samples, name):
    for t in samples[name]:
        P = t.points
        n = G.normals(P)
        nxt = torch.roll(P, -1, -2)
        centre = 0.25 * (P[..., :-1, :, :] + P[..., 1:, :, :] + nxt[..., :-1, :, :] + nxt[..., 1:, :, :])
        ax = G.medial_axis(P)
        radial = centre - 0.5 * (ax[..., :-1, None, :] + ax[..., 1:, None, :])
        assert ((n * radial).sum(-1) > 0)[t.mask].all()


@pytest.mark.parametrize("name", NAMES)
def test_rings_are_uniform_in_arc_length_and_tubes_do_not_fold(samples, name):
    limit = SPECIES[name].curvature_limit
    for t in samples[name]:
        ax = t.medial_axis()[0]
        seg = (ax[:, 1:] - ax[:, :-1]).norm(dim=-1)
        assert (seg.max(-1).values / seg.min(-1).values).max() < 1.05
        a, b = ax[:, 1:-1] - ax[:, :-2], ax[:, 2:] - ax[:, 1:-1]
        cos = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1))
        curvature = torch.arccos(cos.clamp(-1, 1)) / (0.5 * (a.norm(dim=-1) + b.norm(dim=-1)))
        radius = ring_distances(t).amax(-1)[:, 1:-1]
        assert (radius * curvature).max() <= limit * 1.01


# ---------------------------------------------------------------- variation
@pytest.mark.parametrize("name", NAMES)
def test_topology_and_geometry_vary_within_a_species(name):
    trees = [generate_tree(name, seed, grid=(4, 6)) for seed in range(8)]
    counts = [int(t.num_branches_per_tree()[0]) for t in trees]
    assert len(set(counts)) > 1
    histograms = {tuple(np.bincount(t.num_children()[0].numpy()).tolist()) for t in trees}
    assert len(histograms) > 1
    levels = [t.max_depth() + 1 for t in trees]
    assert all(2 <= lv <= 5 for lv in levels) and all(t.max_depth() >= 2 for t in trees)
    if SPECIES[name].levels[0] < SPECIES[name].levels[1]:
        assert len(set(levels)) > 1
    s_values = [t.s[0, 1:].sort().values for t in trees]
    assert not all(torch.equal(s_values[0][:5], s[:5]) for s in s_values[1:])


@pytest.mark.parametrize("name", NAMES)
def test_sections_are_not_circular(samples, name):
    for t in samples[name]:
        d = ring_distances(t)
        spread = (d.amax(-1) - d.amin(-1)) / d.mean(-1)  # (N, H) variation around each ring
        assert (spread.median(-1).values > 0.03).float().mean() > 0.9


def test_herb_leaves_are_flat_blades_on_round_petioles():
    for seed in range(3):
        t = generate_tree("herb", seed, grid=(24, 16), dtype=torch.float64)
        d = ring_distances(t)
        ratio = d.amin(-1) / d.amax(-1)  # (N, H): 1 for a circle, small for a flat ellipse
        leaves = torch.nonzero(t.num_children()[0] == 0).flatten()
        assert len(leaves) >= 4
        assert (ratio[leaves].amin(-1) < 0.12).all()  # flat blade
        assert (ratio[leaves, 0] > 0.7).all()  # round petiole at the base
        widest = d[leaves].amax(-1).argmax(-1).double() / (t.grid_size[0] - 1)
        assert ((widest > 0.3) & (widest < 0.9)).all()  # wide in the middle, tapering to the tip
        assert (d[leaves, -1].amax(-1) < 0.5 * d[leaves].amax((-2, -1))).all()
        assert ratio[0].min() > 0.5  # the stem is round


# ------------------------------------------------------------- architecture
def test_conifer_has_a_dominant_leader_and_broadleaf_competing_limbs(samples):
    for t in samples["conifer"]:
        lengths = branch_lengths(t)
        assert lengths[0] > 2.0 * lengths[1:].max()
        z = t.medial_axis()[0, t.parent[0] == 0, 0, 2]
        assert z.max() > 0.8 * lengths[0]  # whorls all the way up the leader
    for t in samples["broadleaf"]:
        lengths = branch_lengths(t)
        limbs = t.parent[0] == 0
        assert lengths[0] < lengths[limbs].max()
        assert (t.s[0, limbs] > 0.8).all() and int(limbs.sum()) >= 3


def test_weeping_branchlets_hang_and_broadleaf_branches_rise(samples):
    def fraction_hanging(t):
        ax = t.medial_axis()[0]
        deep = t.depth()[0] >= 2
        return float((ax[deep, -1, 2] < ax[deep, 0, 2]).double().mean())

    for weeping, broadleaf in zip(samples["weeping"], samples["broadleaf"]):
        assert fraction_hanging(weeping) > 0.75
        assert fraction_hanging(broadleaf) < 0.5


@pytest.mark.parametrize("name", NAMES)
def test_branches_stay_above_the_ground(samples, name):
    for t in samples[name]:
        assert t.medial_axis()[0, 1:, :, 2].min() > 0  # hanging branches trail above z = 0


def test_shrub_has_several_stems_from_a_short_basal_branch(samples):
    for t in samples["shrub"]:
        height = float(t.extent()[1][0, 2] - t.extent()[0][0, 2])
        stems = t.parent[0] == 0
        assert int(stems.sum()) >= 3
        assert branch_lengths(t)[0] < 0.15 * height
        assert (t.medial_axis()[0, stems, 0, 2] < 0.15 * height).all()


# ----------------------------------------------------------------- controls
def test_max_branches_caps_the_count():
    t = generate_tree("conifer", 0, grid=(4, 4), max_branches=50)
    assert int(t.num_branches_per_tree()[0]) == 50
    TreeBatch(t.points, t.parent, t.s, t.mask)
    assert generate_tree("weeping", 0, grid=(4, 4), max_branches=1).num_slots == 1
    batch = generate_trees("shrub", 3, seed=1, grid=(4, 4), max_branches=20)
    assert (batch.num_branches_per_tree() <= 20).all()


def test_benchmark_preset_reaches_about_15000_branches():
    t = generate_tree("benchmark", 0, grid=(3, 3))
    assert 14000 <= int(t.num_branches_per_tree()[0]) <= 15000


def test_parameters_can_be_copied_and_changed():
    two_levels = replace(SPECIES["conifer"], levels=(2, 2))
    t = generate_tree(two_levels, 0, grid=(4, 4))
    assert t.max_depth() == 1
    bare = replace(SPECIES["herb"], leaves=None)
    assert generate_tree(bare, 0, grid=(4, 4)).num_slots < generate_tree("herb", 0, grid=(4, 4)).num_slots
    assert SPECIES["conifer"].levels == (3, 4)  # presets are untouched


def test_bad_arguments_are_named():
    with pytest.raises(ValueError, match=r"unknown species 'oak'; valid names: conifer, broadleaf, shrub"):
        generate_tree("oak", 0)
    with pytest.raises(TypeError, match="species must be a preset name or a SpeciesParams"):
        generate_tree(3, 0)
    with pytest.raises(ValueError, match="seed must be an integer >= 0, got -1"):
        generate_tree("herb", -1)
    with pytest.raises(ValueError, match=r"grid must be \(H, W\) with integers >= 3, got \(2, 8\)"):
        generate_tree("herb", 0, grid=(2, 8))
    with pytest.raises(ValueError, match="max_branches must be None or an integer >= 1, got 0"):
        generate_tree("herb", 0, max_branches=0)
    with pytest.raises(ValueError, match="dtype must be a floating-point torch dtype"):
        generate_tree("herb", 0, dtype=torch.int64)
    with pytest.raises(ValueError, match="n must be an integer >= 1, got 0"):
        generate_trees("herb", 0, seed=0)
    with pytest.raises(ValueError, match=r"SpeciesParams.levels must be a \(low, high\) pair of integers"):
        replace(SPECIES["herb"], levels=(3, 2))
    with pytest.raises(ValueError, match="LevelParams.length_profile must be one of"):
        LevelParams(children=(1, 2), length=(0.5, 0.6), angle=(30, 40), length_profile="round")
    with pytest.raises(ValueError, match=r"LevelParams.angle must be a \(low, high\) pair .* got \(30, 200\)"):
        LevelParams(children=(1, 2), length=(0.5, 0.6), angle=(30, 200))
    with pytest.raises(ValueError, match=r"LevelParams.radius must be a \(low, high\) pair .* within \[0.001, 1.0\], got \(0, 0\)"):
        LevelParams(children=(1, 2), length=(0.5, 0.6), angle=(30, 40), radius=(0, 0))  # a zero-radius tube
    with pytest.raises(ValueError, match=r"LeafParams.flatness must be"):
        LeafParams(count=(2, 3), length=(0.1, 0.2), flatness=(0.0, 0.0))
    with pytest.raises(ValueError, match=r"SectionParams: the largest ellipticity, lobe, ridge and buttress amplitudes add up to 1.4"):
        SectionParams(ellipticity=(0.4, 0.4), lobe_amplitude=(0.4, 0.4), ridge_amplitude=(0.2, 0.2), buttress_amplitude=(0.4, 0.4))
    with pytest.raises(ValueError, match=r"grid must be \(H, W\) with integers >= 3, got 32"):
        SpeciesDataset("herb", 4, seed=0, grid=32)  # at construction, not in a worker
    with pytest.raises(ValueError, match="max_branches must be None or an integer >= 1, got 0"):
        SpeciesDataset("herb", 4, seed=0, max_branches=0)
    with pytest.raises(TypeError, match="index must be an integer, got Tensor"):
        SpeciesDataset("herb", 4, seed=0)[torch.tensor(1.7)]


def test_sharp_bends_are_clipped_to_the_curvature_limit():
    weeping = SPECIES["weeping"]
    bent = replace(weeping, branches=tuple(replace(b, gravity=(30.0, 30.0)) for b in weeping.branches), max_branches=120)
    t = generate_tree(bent, 0, grid=(32, 16), dtype=torch.float64)
    ax = t.medial_axis()[0]
    a, b = ax[:, 1:-1] - ax[:, :-2], ax[:, 2:] - ax[:, 1:-1]
    cos = (a * b).sum(-1) / (a.norm(dim=-1) * b.norm(dim=-1))
    curvature = torch.arccos(cos.clamp(-1, 1)) / (0.5 * (a.norm(dim=-1) + b.norm(dim=-1)))
    radius = ring_distances(t).amax(-1)[:, 1:-1]
    assert (radius * curvature).max() <= bent.curvature_limit * 1.01
