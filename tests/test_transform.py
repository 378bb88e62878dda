"""New trees into a fitted model: the template kept by fit, transform, fit_transform, files without a template."""

import numpy as np
import pytest
import torch

import treegen
from conftest import permute_siblings
from treegen.data.species import generate_tree
from treegen.models import NotFittedError, PCAGaussian

GRID = (10, 8)
OPTIONS = dict(reparam=False, rotation="upright")


@pytest.fixture(scope="module")
def fitted():
    """Shrubs registered onto a fixed template (a Karcher mean), and a model fitted on them with it."""
    trees = [generate_tree("shrub", i, grid=GRID, dtype=torch.float64, max_branches=12) for i in range(10)]
    km = treegen.karcher_mean(trees, iterations=2, progress=False, **OPTIONS)
    model = PCAGaussian(n_components=4).fit(km)  # parents of the registered layout start with the template's
    return trees, km, model


def test_transform_registers_the_training_trees_onto_the_kept_template_as_the_fit_did(fitted):
    trees, km, model = fitted
    kept = model.template()
    assert torch.equal(kept.points, km.mean.points.to(kept.points)) and torch.equal(kept.mask, km.mean.mask)
    codes, coverage = model.transform(trees, return_coverage=True, **OPTIONS)
    assert codes.shape == (len(trees), model.n_components_)
    # the training trees come back to their training codes and coverage
    torch.testing.assert_close(codes, model.encode(km.registered), rtol=0, atol=1e-9)
    torch.testing.assert_close(coverage, km.template.coverage)
    assert bool((coverage > 0.5).all() and (coverage <= 1 + 1e-9).all())
    # batched as one or as many calls: the same codes
    torch.testing.assert_close(model.transform(trees, batch_size=3, **OPTIONS), codes, rtol=0, atol=1e-9)


def test_transform_in_worker_processes_gives_the_same_codes(fitted):
    from treegen.parallel import ProcessBackend

    trees, _, model = fitted
    with ProcessBackend(2) as backend:
        codes = model.transform(trees[:4], backend=backend, **OPTIONS)
    torch.testing.assert_close(codes, model.transform(trees[:4], **OPTIONS), rtol=0, atol=1e-9)


def test_transform_does_not_see_sibling_order_where_the_tree_stands_or_how_it_is_turned(fitted):
    import math

    trees, _, model = fitted
    tree = trees[3]
    shuffled, _ = permute_siblings(tree, seed=4)
    moved = shuffled.with_points((shuffled.points + torch.tensor([3.0, -2.0, 0.5], dtype=tree.dtype))
                                 * shuffled.mask[..., None, None, None])
    turned = []
    for degrees in (50.0, 130.0, -80.0):  # not quarter turns
        t = math.radians(degrees)
        turn = torch.tensor([[math.cos(t), -math.sin(t), 0.0], [math.sin(t), math.cos(t), 0.0], [0.0, 0.0, 1.0]],
                            dtype=tree.dtype)
        turned.append(shuffled.with_points(shuffled.points @ turn.T))
    base = model.transform([tree], **OPTIONS)
    for other in (shuffled, moved, *turned):
        torch.testing.assert_close(model.transform([other], **OPTIONS), base, rtol=0, atol=1e-6)


def test_fit_transform_is_fit_then_encode_and_the_template_defaults_to_the_conditional_mean(fitted):
    _, km, _ = fitted
    a = PCAGaussian(n_components=3)
    codes = a.fit_transform(km.registered)
    b = PCAGaussian(n_components=3).fit(km.registered)
    torch.testing.assert_close(codes, b.encode(km.registered))
    t = a.template()
    assert t.num_slots == km.registered.num_slots and torch.equal(t.mask[0], km.registered.mask.any(0))
    with pytest.raises(ValueError, match=r"template must be the tree \(a TreeBatch of B = 1\) .* got a TreeBatch of 2"):
        PCAGaussian(n_components=3).fit(km.registered, template=km.registered[:2])


def test_a_model_file_keeps_the_template_and_an_older_file_asks_for_a_new_fit(fitted, tmp_path):
    trees, _, model = fitted
    back = PCAGaussian.load(model.save(tmp_path / "m.npz"))
    torch.testing.assert_close(back.transform(trees[:2], **OPTIONS), model.transform(trees[:2], **OPTIONS))
    with np.load(tmp_path / "m.npz") as f:
        old = {k: f[k] for k in f.files if not k.startswith("template_")}
    old["version"] = np.array(3, dtype=np.int64)
    np.savez(tmp_path / "v3.npz", **old)
    v3 = PCAGaussian.load(tmp_path / "v3.npz")
    torch.testing.assert_close(v3.encode(model.mean_tree()), model.encode(model.mean_tree()))
    with pytest.raises(NotFittedError, match=r"saved before models kept their template .* fit it again"):
        v3.transform(trees[:1], **OPTIONS)
    bad = dict(np.load(tmp_path / "m.npz"))
    bad["template_s_"] = bad["template_s_"] + 2.0
    np.savez(tmp_path / "bad.npz", **bad)
    with pytest.raises(ValueError, match=r"bad.npz: template_s_ must lie in \[0, 1\]"):
        PCAGaussian.load(tmp_path / "bad.npz")
