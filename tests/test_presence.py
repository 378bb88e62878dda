"""Branch presence in the generator: sampled slots, valid samples, counts like the data's (PCAGaussian)."""

from __future__ import annotations

import numpy as np
import pytest
import torch

from treegen import TreeBatch
from treegen.data import generate_trees, list_species
from treegen.karcher import karcher_mean
from treegen.metrics import ks_distance, tree_validity
from treegen.models import PCAGaussian, TreeGenerator

CAPS = {"conifer": 30, "broadleaf": 30, "shrub": 12, "weeping": 20, "herb": None}


def _fitted(species: str, n: int = 12, **model):
    trees = generate_trees(species, n=n, seed=0, grid=(8, 8), max_branches=CAPS.get(species))
    km = karcher_mean(trees, iterations=2, rotation="upright", reparam=False, min_support=0.2, progress=False)
    return trees, km, PCAGaussian(**model).fit(km.registered, branch_counts=km.template.branches)


@pytest.fixture(scope="module")
def herb():
    return _fitted("herb", n=16)


@pytest.mark.parametrize("species", [s for s in list_species() if s != "benchmark"])
def test_thousands_of_samples_of_every_species_are_valid_trees(species):
    trees, km, model = _fitted(species)  # the constructor's defaults
    samples = model.sample(2000, generator=torch.Generator().manual_seed(0))
    report = tree_validity(samples, ground=0.02)
    bad = torch.nonzero(~report.valid).flatten().tolist()
    assert not bad, [report.describe(i) for i in bad[:5]]
    modes = torch.cat([model.mode(i, [-3.0, -1.5, 0.0, 1.5, 3.0]).mask for i in range(min(3, model.n_components_))])
    assert modes.any(1).all()
    assert bool(tree_validity(model.mean_tree(), ground=0.02).valid.all())


def test_an_absent_slot_is_exactly_null_and_so_is_its_subtree(herb):
    _, _, model = herb
    out = model.sample(500, generator=torch.Generator().manual_seed(1))
    parent = model.parent_
    has_parent = parent >= 0
    assert not bool((out.mask[:, has_parent] & ~out.mask[:, parent[has_parent]]).any())
    assert bool((out.points[~out.mask] == 0).all())
    assert bool(out.mask[:, parent < 0].all())
    TreeBatch(out.points, out.parent, out.s, out.mask)  # a valid batch: no real branch under a null one
    assert bool((out.mask.sum(1) < model.mask_.sum()).any())  # slots do go missing


def test_branch_counts_follow_the_data(herb):
    trees, km, model = herb
    out = model.sample(2000, generator=torch.Generator().manual_seed(2))
    counts = out.num_branches_per_tree()
    data = trees.num_branches_per_tree()
    inside = (counts >= data.min()) & (counts <= data.max())
    assert float(inside.double().mean()) > 0.99  # below only where too few slots had a valid branch
    # 16 data trees: their CDF moves in steps of 1/16, and their 95% two-sample KS bound against 2,000 samples is
    # about 0.34. The fit itself moves this by more than a step between CPUs' vector widths (0.18-0.22 seen:
    # the herb Karcher mean stalls on near-ties, see the generator issue), so the bound is four steps.
    assert ks_distance(counts.numpy(), data.numpy()) <= 0.25
    # a species whose trees all have the cap's count: samples have it too
    shrubs, _, fixed = _fitted("shrub")
    n = int(shrubs.num_branches_per_tree()[0])
    assert bool((shrubs.num_branches_per_tree() == n).all())
    got = fixed.sample(1000, generator=torch.Generator().manual_seed(3)).num_branches_per_tree()
    assert float((got == n).double().mean()) > 0.98


def test_presence_is_drawn_with_the_shape_and_reproducibly(herb):
    _, _, model = herb
    a = model.sample(64, generator=torch.Generator().manual_seed(5))
    b = model.sample(64, generator=torch.Generator().manual_seed(5))
    assert torch.equal(a.points, b.points) and torch.equal(a.mask, b.mask)
    z = model.sample_latent(64, generator=torch.Generator().manual_seed(5))
    assert torch.equal(model.decode(z).mask, model.decode(z).mask)  # no draw without a generator
    # the score regression sees the shape: slots that follow z are not independent of it
    assert float(model.presence_coef_.abs().max()) > 0


def test_a_sampled_model_saves_and_loads_with_its_presence(herb, tmp_path):
    _, _, model = herb
    path = model.save(tmp_path / "m.npz")
    back = TreeGenerator.load(path)
    assert back.presence == "sampled"
    g1, g2 = torch.Generator().manual_seed(9), torch.Generator().manual_seed(9)
    assert torch.equal(back.sample(16, generator=g1).points, model.sample(16, generator=g2).points)


def test_a_file_of_the_paper_model_before_presence_loads_as_that_model(herb, tmp_path):
    """Version 2 files had no presence buffers: every slot of the union mask in every sample."""
    _, km, _ = herb
    paper = PCAGaussian(presence="continuous").fit(km.registered)
    path = paper.save(tmp_path / "v3.npz")
    with np.load(path, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    for k in ("presence_mean_", "presence_coef_", "presence_residual_", "count_coef_", "count_residual_",
              "count_range_", "ground_"):
        del arrays[k]
    arrays["version"] = np.array(2, dtype=np.int64)
    params = {k: v for k, v in paper.get_params().items() if k != "presence"}
    import json

    arrays["params"] = np.array(json.dumps(params))
    old = tmp_path / "v2.npz"
    np.savez(old, **arrays)
    back = TreeGenerator.load(old)
    assert back.presence == "continuous"
    g1, g2 = torch.Generator().manual_seed(4), torch.Generator().manual_seed(4)
    assert torch.equal(back.sample(8, generator=g1).points, paper.sample(8, generator=g2).points)


def test_branch_counts_are_checked(herb):
    trees, km, _ = herb
    with pytest.raises(ValueError, match=r"branch_counts must be \(16,\) integers"):
        PCAGaussian().fit(km.registered, branch_counts=[1.5] * 16)
    with pytest.raises(ValueError, match=r"branch_counts\[0\] = 1 is below"):
        PCAGaussian().fit(km.registered, branch_counts=[1] * 16)


def test_empty_and_single_samples(herb):
    _, _, model = herb
    assert model.sample(0).batch_size == 0
    assert model.sample(1, generator=torch.Generator().manual_seed(0)).batch_size == 1


def test_present_branches_have_the_lengths_and_radii_of_the_data(herb):
    """Per depth, sampled branches are as long and as thick as the training trees' (no stubs, no giants).

    The herbs' leaves have a thin tail: about 2% of the sampled ones are narrower than half the narrowest
    training leaf (area over length), so 97% is asked for.
    """
    from treegen.metrics import branch_lengths, branch_radii

    trees, _, model = herb
    out = model.sample(1000, generator=torch.Generator().manual_seed(6))
    for depth in range(int(trees.depth()[trees.mask].max()) + 1):
        data = trees.mask & (trees.depth() == depth)
        got = out.mask & (out.depth() == depth)
        for measure in (branch_lengths, branch_radii):
            d, g = measure(trees)[data], measure(out)[got]
            inside = (g >= 0.5 * d.min()) & (g <= 2.0 * d.max())
            assert float(inside.double().mean()) > 0.97, (measure.__name__, depth)
            assert 0.7 < float(g.median() / d.median()) < 1.4, (measure.__name__, depth)
