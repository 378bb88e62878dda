"""PCAGaussian: fitting, sampling statistics, truncation, likelihood, files, devices and dtypes."""

from __future__ import annotations

import copy
import json
import math

import numpy as np
import pytest
import torch

import treegen
from test_pca import base_tree, perturbed_copies
from treegen import TreeBatch
from treegen.models import ModelFileError, NotFittedError, PCAGaussian, TreeGenerator, generator_class, truncated_normal
from treegen.models import pca_gaussian as pg
from treegen.stats import decoding
from treegen.stats import TangentPCA

N_SAMPLES = 4000


@pytest.fixture(scope="module")
def trees() -> TreeBatch:
    return perturbed_copies(base_tree(), 30, seed=5)


@pytest.fixture(scope="module")
def model(trees) -> PCAGaussian:
    """The paper's model (every slot of the union mask), whose samples are the decoded Gaussian itself."""
    return PCAGaussian(n_components=0.95, presence="continuous").fit(trees)


def gen(seed=0):
    return torch.Generator().manual_seed(seed)


# ---------------------------------------------------------------- fitting
def test_fit_matches_tangent_pca_and_picks_smallest_k(trees, model):
    pca = TangentPCA(0.95).fit(trees)
    cum = TangentPCA().fit(trees).description_length()
    k = model.n_components_
    assert k == pca.n_components_
    assert float(cum[k - 1]) >= 0.95 > float(cum[k - 2])
    torch.testing.assert_close(model.components_, pca.components_)
    torch.testing.assert_close(model.explained_variance_, pca.explained_variance_)
    assert torch.equal(model.parent_, trees.parent[0])
    assert torch.equal(model.mask_, trees.mask.any(0))
    assert model.grid_.tolist() == list(trees.grid_size)
    assert int(model.n_samples_) == trees.batch_size
    assert model.fit(trees) is model


def test_fit_rejects_trees_not_in_a_common_layout():
    mixed = TreeBatch.cat([base_tree(), base_tree(children=2, seed=4)])
    with pytest.raises(ValueError, match=r"not in a common layout.*register them first.*treegen\.karcher_mean"):
        PCAGaussian().fit(mixed)


def test_fit_rejects_components_without_variance(trees):
    with pytest.raises(ValueError, match=r"n_components=8 keeps 1 component\(s\) with no variance.*n_components <= 7"):
        PCAGaussian(n_components=8).fit(trees[:8])
    with pytest.raises(ValueError, match=r"the 3 training trees are identical \(in tangent space\): no direction has variance"):
        PCAGaussian(n_components=1).fit(TreeBatch.cat([trees[:1]] * 3))


def test_fit_accepts_a_dataset(trees, model):
    class Items(torch.utils.data.Dataset):
        def __len__(self):
            return trees.batch_size

        def __getitem__(self, i):
            return trees[i]

    other = PCAGaussian(**model.get_params()).fit(Items())
    for name in PCAGaussian._buffer_names:
        torch.testing.assert_close(getattr(other, name), getattr(model, name))

    class Stream(torch.utils.data.IterableDataset):  # has __len__, and Dataset's __getitem__ that raises
        def __iter__(self):
            return (trees[i] for i in range(trees.batch_size))

        def __len__(self):
            return trees.batch_size

    streamed = PCAGaussian(**model.get_params()).fit(Stream())
    torch.testing.assert_close(streamed.components_, model.components_)


@pytest.mark.parametrize(
    "kwargs, message",
    [
        (dict(n_components=None), r"n_components must be an int >= 1 or a float in \(0, 1\], got None"),
        (dict(n_components="3"), r"n_components must be an int >= 1 or a float in \(0, 1\], got '3'"),
        (dict(n_components=2.0), r"n_components=2.0 as a float is a fraction"),
        (dict(lambda_p=-1), r"lambda_p must be a finite number > 0"),
        (dict(truncation=0), r"truncation must be None or a number of standard deviations > 0, got 0"),
        (dict(min_branch_fraction=-0.1), r"min_branch_fraction must be a number >= 0, got -0.1"),
    ],
)
def test_hyper_parameter_errors(kwargs, message):
    with pytest.raises(ValueError, match=message):
        PCAGaussian(**kwargs)


def test_not_fitted():
    unfitted = PCAGaussian()
    with pytest.raises(NotFittedError, match=r"this PCAGaussian is not fitted yet: call fit\(X\) first"):
        unfitted.sample(3)
    for name in ("n_components_", "layout_"):  # fitted properties say so too (nn.Module would say "no attribute")
        with pytest.raises(NotFittedError, match=r"not fitted yet: call fit\(X\) first"):
            getattr(unfitted, name)
        assert not hasattr(unfitted, name)  # scikit-learn's test of fitted attributes
    with pytest.raises(AttributeError, match="'PCAGaussian' object has no attribute 'no_such_thing'"):
        unfitted.no_such_thing


def test_a_seed_is_not_a_generator(model):
    with pytest.raises(TypeError, match=r"generator must be a torch.Generator or None, got int .*manual_seed"):
        model.sample(2, generator=0)


def test_registry_and_params(model):
    assert generator_class("PCAGaussian") is PCAGaussian
    assert model.get_params() == dict(n_components=0.95, lambda_p=1.0, truncation=None, min_branch_fraction=0.0,
                                      presence="continuous")

    class Constant(TreeGenerator):  # another generator plugs in by subclassing
        _buffer_names = ("points_",)

        def __init__(self):
            super().__init__()
            self._declare_buffers()

    assert generator_class("Constant") is Constant
    assert not Constant().is_fitted
    # the scikit-learn clone contract: type(m)(**m.get_params(deep=False)) is an unfitted copy
    copy = type(model)(**model.get_params(deep=False))
    assert copy.get_params() == model.get_params() and not copy.is_fitted
    assert copy.set_params(n_components=3, truncation=2.0) is copy
    assert copy.get_params()["n_components"] == 3 and copy.get_params()["truncation"] == 2.0
    with pytest.raises(ValueError, match=r"unknown hyper-parameter\(s\) \['colour'\] for PCAGaussian"):
        copy.set_params(colour="red")
    with pytest.raises(ValueError, match="truncation must be"):
        copy.set_params(truncation=-1.0)
    assert copy.get_params()["truncation"] == 2.0  # a refused change changes nothing
    with pytest.raises(ValueError, match=r"lambda_p must be a finite number > 0 .* got 'x'"):
        PCAGaussian(lambda_p="x")


# --------------------------------------------------------------- sampling
def test_latent_samples_match_the_model(model):
    z = model.sample_latent(N_SAMPLES, gen(1))
    lam = model.explained_variance_
    k = lam.shape[0]
    assert z.shape == (N_SAMPLES, k)
    std = z / lam.sqrt()
    n = N_SAMPLES
    # mean within 4 standard errors of 0
    assert bool((std.mean(0).abs() < 4 / math.sqrt(n)).all())
    # variances: (n-1) s^2 ~ chi2(n-1), spread sqrt(2 / (n-1)) around 1
    var = std.var(0, unbiased=True)
    assert bool(((var - 1).abs() < 5 * math.sqrt(2 / (n - 1))).all())
    # uncorrelated coordinates: sample correlations of spread 1 / sqrt(n)
    corr = torch.corrcoef(std.T) - torch.eye(k, dtype=std.dtype)
    assert float(corr.abs().max()) < 5 / math.sqrt(n)


def test_sample_features_match_the_model(model):
    z = model.sample_latent(N_SAMPLES, gen(2))
    x = model.decode_features(z)
    lam = model.explained_variance_
    # E ||x_bar - mean||^2 = sum(lambda) / n, with spread sqrt(2 sum(lambda^2)) / n
    dev = (x.mean(0) - model.mean_).square().sum()
    bound = (lam.sum() + 6 * (2 * lam.square().sum()).sqrt()) / N_SAMPLES
    assert float(dev) < float(bound)
    # all of the sample lies in the principal subspace through the mean
    assert float(model.residual(x).max()) < 1e-24 * float(lam.sum())
    # and its coordinates are the drawn ones
    zc = (x - model.mean_) @ model.components_.T
    torch.testing.assert_close(zc, z, rtol=0, atol=1e-10)


def test_sample_is_decode_of_latent_and_valid(model, trees):
    out = model.sample(50, gen(3))
    ref = model.decode(model.sample_latent(50, gen(3)))
    assert torch.equal(out.points, ref.points) and torch.equal(out.mask, ref.mask)
    TreeBatch(out.points, out.parent, out.s, out.mask)  # a valid batch
    assert out.points.shape == (50, *trees.points.shape[1:])
    assert bool((out.s >= 0).all() and (out.s <= 1).all())
    assert torch.equal(out.parent, trees.parent[:1].expand(50, -1))
    assert torch.equal(out.mask, model.mask_.expand(50, -1))
    # children sit on their parents' medial axes
    axis = out.medial_axis()
    kids = out.parent[0] >= 0
    attach = treegen.geometry.interpolate_axis(axis[:, out.parent[0].clamp(min=0)], out.s)
    torch.testing.assert_close(axis[:, kids, 0], attach[:, kids], rtol=0, atol=1e-10)


def test_samples_reproducible_and_batched_decode_equals_blocks(model, monkeypatch):
    a = model.sample(20, gen(7))
    b = model.sample(20, gen(7))
    assert torch.equal(a.points, b.points)
    z = model.sample_latent(20, gen(8))
    whole = model.decode(z)
    monkeypatch.setattr(decoding, "TREES_PER_BLOCK", 3)  # blocks of 3 trees
    blocks = model.decode(z)
    torch.testing.assert_close(blocks.points, whole.points, rtol=0, atol=1e-12)
    monkeypatch.setattr(pg, "_DECODE_ELEMENTS", model.mean_.shape[0] * 3)  # the autograd path, in blocks
    zg = z.clone().requires_grad_(True)
    graph = model.decode(zg)
    torch.testing.assert_close(graph.points, whole.points, rtol=0, atol=1e-10)
    graph.points.square().sum().backward()
    assert zg.grad is not None and bool(zg.grad.abs().sum() > 0)
    trained = PCAGaussian(n_components=model.n_components_).fit(model.sample(2 * model.n_components_, gen(3)))
    trained.mean_.requires_grad_(True)  # gradients with respect to the model's mean only
    trained.decode(z[:2]).points.sum().backward()
    assert trained.mean_.grad is not None and bool(trained.mean_.grad.abs().sum() > 0)
    assert model.sample(0, gen(7)).points.shape == (0, *whole.points.shape[1:])
    single = TreeBatch.cat([model.decode(z[i : i + 1]) for i in range(3)])
    torch.testing.assert_close(single.points, whole.points[:3], rtol=0, atol=1e-12)


def test_a_model_pickled_before_templates_were_kept_stays_fitted_and_pickles_carry_no_cache(trees):
    import pickle

    model = PCAGaussian(n_components=3, presence="continuous").fit(trees)
    model.decode(model.sample_latent(2, gen(0)))  # fills the decode cache
    blob = pickle.dumps(model)
    assert b"_packed" not in blob
    old = pickle.loads(blob)
    for name in ("template_points_", "template_s_", "template_mask_"):  # as a pickle of an earlier version
        del old._buffers[name]
    old = pickle.loads(pickle.dumps(old))
    assert old.is_fitted and old.template_points_.shape[0] == 0
    torch.testing.assert_close(old.sample(3, gen(4)).points, model.sample(3, gen(4)).points)


def test_the_kept_decode_columns_follow_the_buffers(trees):
    a = PCAGaussian(n_components=3, presence="continuous").fit(trees[:15])
    b = PCAGaussian(n_components=3, presence="continuous").fit(trees[15:])
    z = 0.5 * a.sample_latent(4, gen(1))
    before = a.decode(z)  # keeps a's packed columns
    a.load_state_dict(b.state_dict())  # same shapes: the buffers change in place
    torch.testing.assert_close(a.decode(z).points, b.decode(z).points, rtol=0, atol=0)
    assert not torch.equal(a.decode(z).points, before.points)
    with torch.no_grad():
        a.mean_.mul_(1.01)  # an edit in place
    c = PCAGaussian(n_components=3, presence="continuous").fit(trees[15:])
    c.load_state_dict(a.state_dict())
    torch.testing.assert_close(a.decode(z).points, c.decode(z).points, rtol=0, atol=0)


@pytest.mark.parametrize("bound", [0.5, 1.0, 2.0])
def test_truncation_is_respected_with_the_truncated_normal_variance(model, bound):
    z = model.sample_latent(N_SAMPLES, gen(4), truncation=bound)
    std = z / model.explained_variance_.sqrt()
    assert float(std.abs().max()) <= bound * (1 + 1e-12)
    # symmetric truncation to [-c, c]: m2 = 1 - 2 c phi(c) / Z, m4 = 3 m2 - 2 c^3 phi(c) / Z
    phi = math.exp(-0.5 * bound**2) / math.sqrt(2 * math.pi)
    Z = math.erf(bound / math.sqrt(2))
    m2 = 1 - 2 * bound * phi / Z
    m4 = 3 * m2 - 2 * bound**3 * phi / Z
    se = math.sqrt((m4 - m2**2) / N_SAMPLES)
    var = std.square().mean(0)
    assert bool(((var - m2).abs() < 5 * se).all())
    assert bool((std.mean(0).abs() < 5 * math.sqrt(m2 / N_SAMPLES)).all())


def test_truncation_default_from_init_and_extreme_bounds(trees):
    m = PCAGaussian(n_components=3, truncation=1.5).fit(trees)
    assert torch.equal(m.sample_latent(100, gen(0)), m.sample_latent(100, gen(0), truncation=1.5))
    std = m.sample_latent(2000, gen(0)) / m.explained_variance_.sqrt()
    assert float(std.abs().max()) <= 1.5 * (1 + 1e-12)
    for bound in (1e-3, 8.0, 40.0):  # tiny and far tails stay finite and inside the bound
        x = truncated_normal((20000,), bound, gen(1), dtype=torch.float64)
        assert bool(torch.isfinite(x).all()) and float(x.abs().max()) <= bound
    x = truncated_normal((20000,), 40.0, gen(1), dtype=torch.float64)
    assert abs(float(x.var()) - 1) < 5 * math.sqrt(2 / 20000)
    # math.inf lifts the model's bound for one call: plain normal draws
    free = m.sample_latent(2000, gen(0), truncation=math.inf) / m.explained_variance_.sqrt()
    assert float(free.abs().max()) > 2.5
    torch.testing.assert_close(free, torch.randn(2000, 3, generator=gen(0), dtype=free.dtype))


def test_min_branch_fraction_drops_weak_branches_with_descendants(trees):
    m = PCAGaussian(n_components=0.95, min_branch_fraction=0.5, presence="continuous").fit(trees)
    out = m.sample(300, gen(5))
    TreeBatch(out.points, out.parent, out.s, out.mask)  # no real branch under a null one
    assert not bool(out.mask.all())
    assert bool(out.mask[:, 0].all())  # the root stays
    assert bool((out.mask <= m.mask_).all())
    # the rule itself: a slot survives iff its energy and every ancestor's pass the threshold
    x = m.decode_features(m.sample_latent(300, gen(5)))
    H, W = trees.grid_size
    from treegen.stats import slot_energy

    ok = (slot_energy(x, trees.num_slots, H, W) >= 0.5 * m.slot_energy_) | (m.parent_ < 0)
    parent = m.parent_.tolist()
    for b in range(0, 300, 37):
        for k in range(trees.num_slots):
            alive, j = True, k
            while j >= 0:
                alive &= bool(ok[b, j]) and bool(m.mask_[j])
                j = parent[j]
            assert bool(out.mask[b, k]) == alive
    everything = PCAGaussian(n_components=0.95, min_branch_fraction=1e9, presence="continuous").fit(trees).sample(5, gen(0))
    assert everything.mask.sum(1).tolist() == [1] * 5


# ------------------------------------------------------------- likelihood
def test_log_likelihood_is_the_gaussian_of_the_coordinates(model, trees):
    z = model.encode(trees)
    ref = torch.distributions.Normal(0.0, model.explained_variance_.sqrt()).log_prob(z).sum(1)
    torch.testing.assert_close(model.log_likelihood(trees), ref, rtol=1e-12, atol=1e-10)
    # batched == per tree
    for b in (0, 7):
        torch.testing.assert_close(model.encode(trees[b]), z[b : b + 1], rtol=1e-12, atol=1e-12)
    # the residual outside the subspace is ignored, and reported by residual()
    x = model.features(trees)
    r = torch.randn(x.shape[1], generator=gen(0), dtype=x.dtype)
    r = r - model.components_.T @ (model.components_ @ r)
    torch.testing.assert_close(model.log_likelihood(x + r), model.log_likelihood(x), rtol=1e-10, atol=1e-8)
    expected = model.residual(x) + float(r @ r) + 2 * (x - model.mean_) @ r
    torch.testing.assert_close(model.residual(x + r), expected, rtol=1e-9, atol=1e-9)


def test_log_likelihood_highest_at_the_mean_and_decreasing_along_modes(model, trees):
    at_mean = model.log_likelihood(model.mean_[None])
    assert bool((model.log_likelihood(trees) < at_mean).all())
    assert bool((model.log_likelihood(model.mean_tree()) < at_mean).all())
    assert float(model.log_likelihood(model.mean_tree())) > float(model.log_likelihood(trees).max())
    taus = torch.tensor([0.0, 0.5, 1.0, 2.0, 3.0], dtype=torch.float64)
    for i in range(min(3, model.n_components_)):
        e = model.components_[i]
        x = model.mean_ + taus[:, None] * model.explained_variance_[i].sqrt() * e
        ll = model.log_likelihood(x)
        torch.testing.assert_close(ll[0] - ll, 0.5 * taus.square(), rtol=1e-10, atol=1e-10)
        for sign in (1.0, -1.0):
            ll_trees = model.log_likelihood(model.mode(i, sign * taus))
            assert bool((ll_trees[1:] < ll_trees[:-1]).all())


def test_modes_are_mean_plus_tau_sqrt_eigenvalue_times_component(model):
    torch.testing.assert_close(model.mode(1, [0.0]).points, model.mean_tree().points, rtol=0, atol=0)
    taus = torch.tensor([-1.5, 0.5, 2.0], dtype=torch.float64)
    for i in range(min(3, model.n_components_)):
        z = torch.zeros(3, model.n_components_, dtype=torch.float64)
        z[:, i] = taus * model.explained_variance_[i].sqrt()  # (Python's ** 0.5 can differ in the last bit)
        torch.testing.assert_close(model.mode(i, taus).points, model.decode(z).points, rtol=0, atol=0)
    with pytest.raises(ValueError, match="taus must be a sequence of numbers"):
        model.mode(0, "abc")
    z = torch.zeros(2, model.n_components_, dtype=torch.float64)
    z[1, 0] = float("nan")
    for decode in (model.decode, model.decode_features, model.decode_fields):
        with pytest.raises(ValueError, match=r"z must be finite, got z\[1, 0\] = nan"):
            decode(z)


def test_encode_checks_the_layout(model, trees):
    with pytest.raises(ValueError, match=r"not in the model's common layout: tree 0 has parent"):
        model.encode(base_tree(children=2, seed=4).pad_to(trees.num_slots))
    with pytest.raises(ValueError, match=r"feature tensor must have shape \(B, D\)"):
        model.encode(torch.zeros(2, 5, dtype=torch.float64))


# ------------------------------------------------------- dtypes, devices
def test_to_float64_and_back(trees):
    m32 = PCAGaussian(n_components=4).fit(trees.to(dtype=torch.float32))
    assert m32.mean_.dtype == torch.float32
    z = m32.sample_latent(10, gen(0))
    t32 = m32.decode(z)
    m64 = m32.to(torch.float64)
    assert m64 is m32 and m64.components_.dtype == torch.float64
    assert m64.parent_.dtype == torch.int64 and m64.mask_.dtype == torch.bool and m64.grid_.dtype == torch.int64
    t64 = m64.decode(z.double())
    assert t64.points.dtype == torch.float64 and m64.sample(3, gen(0)).points.dtype == torch.float64
    torch.testing.assert_close(t64.points, t32.points.double(), rtol=1e-4, atol=1e-4)
    m64.to("cpu")


# ------------------------------------------------------------------ files
def test_save_load_round_trip(model, tmp_path):
    path = model.save(tmp_path / "model.npz")
    loaded = PCAGaussian.load(path)
    also = TreeGenerator.load(path)
    assert type(also) is PCAGaussian
    assert loaded.get_params() == model.get_params()
    for name in PCAGaussian._buffer_names:
        a, b = getattr(model, name), getattr(loaded, name)
        assert a.dtype == b.dtype and torch.equal(a, b), name
    a, b = model.sample(25, gen(11)), loaded.sample(25, gen(11))
    assert torch.equal(a.points, b.points) and torch.equal(a.mask, b.mask) and torch.equal(a.s, b.s)
    assert [p.name for p in tmp_path.iterdir()] == ["model.npz"]  # no temporary left behind


def test_state_dict_loads_into_a_fresh_or_differently_fitted_model(model, trees):
    state = model.state_dict()
    fresh = PCAGaussian(**model.get_params())
    assert fresh.__sklearn_is_fitted__() is False
    assert not fresh.load_state_dict(state).missing_keys
    assert fresh.__sklearn_is_fitted__() is True
    for name in PCAGaussian._buffer_names:
        assert torch.equal(getattr(fresh, name), getattr(model, name)), name
    assert torch.equal(fresh.sample(5, gen(3)).points, model.sample(5, gen(3)).points)
    other = PCAGaussian(n_components=2, presence="continuous").fit(trees)  # another k: buffers take the incoming shapes
    other.load_state_dict(state)
    assert other.n_components_ == model.n_components_
    torch.testing.assert_close(other.encode(trees[:3]), model.encode(trees[:3]))
    # as a submodule of a user's network, through the usual checkpoint round trip
    net, copy = torch.nn.ModuleDict({"gen": model}), torch.nn.ModuleDict({"gen": PCAGaussian(presence="continuous")})
    copy.load_state_dict(net.state_dict())
    assert torch.equal(copy["gen"].mean_, model.mean_)


def test_state_dict_with_a_bad_state_is_refused_and_changes_nothing(model, trees):
    state = dict(model.state_dict())
    state["components_"] = 2 * state["components_"]
    target = PCAGaussian(n_components=0.95, presence="continuous")
    with pytest.raises(RuntimeError, match=r"PCAGaussian state: .*orthonormal"):
        target.load_state_dict(state)
    assert not target.is_fitted
    # part of another model's state: refused, and the fitted model keeps its own
    fitted = PCAGaussian(n_components=2, presence="continuous").fit(trees)
    before = {k: v.clone() for k, v in fitted.state_dict().items()}
    part = dict(model.state_dict())
    del part["n_samples_"]
    with pytest.raises(RuntimeError, match=r"only part of a learned state, missing \['n_samples_'\]"):
        fitted.load_state_dict(part)
    assert all(torch.equal(fitted.state_dict()[k], v) for k, v in before.items())
    # the paper's model's state into a model of sampled presence: another space, named
    with pytest.raises(RuntimeError, match=r"a presence='continuous' model's state; this model's presence is 'sampled'"):
        PCAGaussian().load_state_dict(model.state_dict())


def test_lambda_p_of_the_fit_is_learned_state(trees, tmp_path):
    fitted = PCAGaussian(n_components=0.95, lambda_p=2.0).fit(trees)
    z, mean_s = fitted.encode(trees[:3]), fitted.mean_tree().s
    fitted.set_params(lambda_p=4.0)  # a hyper-parameter for the next fit, as in scikit-learn
    torch.testing.assert_close(fitted.encode(trees[:3]), z, rtol=0, atol=0)
    assert torch.equal(fitted.mean_tree().s, mean_s)
    saved = fitted.save(tmp_path / "m.npz")
    loaded = PCAGaussian.load(saved)
    assert loaded.lambda_p == 4.0 and float(loaded.lambda_p_) == 2.0
    torch.testing.assert_close(loaded.encode(trees[:3]), z)
    other = PCAGaussian(lambda_p=1.0)
    other.load_state_dict(fitted.state_dict())
    torch.testing.assert_close(other.encode(trees[:3]), z)
    assert float(PCAGaussian(lambda_p=2.0).fit(trees).lambda_p_) == 2.0
    # files and state dicts of older versions have no lambda_p_: fitted with the lambda_p they name
    old = _rewrite(saved, tmp_path / "old.npz", lambda_p_=None, version=np.array(1),
                   params=np.array(json.dumps({**fitted.get_params(), "lambda_p": 2.0})))
    torch.testing.assert_close(PCAGaussian.load(old).encode(trees[:3]), z)
    with pytest.raises(ValueError, match=r"missing key\(s\) \['lambda_p_'\]"):  # a version 2 file must have it
        PCAGaussian.load(_rewrite(saved, tmp_path / "bad.npz", lambda_p_=None))
    import pickle

    module = copy.deepcopy(fitted)
    del module._buffers["lambda_p_"]  # a whole module pickled by an older version
    back = pickle.loads(pickle.dumps(module))
    assert back.is_fitted and float(back.lambda_p_) == 4.0  # its lambda_p, as that version used
    state = {k: v for k, v in fitted.state_dict().items() if k != "lambda_p_"}
    older = PCAGaussian(lambda_p=2.0)
    assert not older.load_state_dict(state).missing_keys
    torch.testing.assert_close(older.encode(trees[:3]), z)


def test_empty_batches_encode_to_empty_coordinates(model):
    empty = model.sample(0)
    assert empty.batch_size == 0
    assert model.encode(empty).shape == (0, model.n_components_)
    assert model.log_likelihood(empty).shape == (0,)
    assert model.features(empty).shape == (0, model.mean_.shape[0])
    loss = treegen.ElasticTreeLoss()
    assert loss.features(empty).shape[0] == 0


def _rewrite(src, dst, **changes):
    with np.load(src, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    for k, v in changes.items():
        if v is None:
            arrays.pop(k)
        else:
            arrays[k] = v
    with open(dst, "wb") as out:
        np.savez(out, **arrays)
    return dst


def test_load_rejects_bad_files(model, trees, tmp_path):
    good = model.save(tmp_path / "good.npz")
    k = model.n_components_
    cases = {
        "shape.npz": (dict(components_=np.zeros((k, 7))), r"shape\.npz: components_ has shape \(\d+, 7\), expected"),
        "mean.npz": (dict(mean_=np.zeros(3)), r"mean\.npz: mean_ has shape \(3,\), expected"),
        "missing.npz": (dict(explained_variance_=None), r"missing\.npz: missing key\(s\) \['explained_variance_'\]"),
        "extra.npz": (dict(bonus=np.zeros(2)), r"extra\.npz: unexpected key\(s\) \['bonus'\]"),
        "class.npz": (dict(**{"class": np.array("NoSuchGenerator")}), r"class\.npz: unknown generator class 'NoSuchGenerator'"),
        "version.npz": (dict(version=np.array(9)), r"version\.npz: unknown version 9"),
        "format.npz": (dict(format=np.array("something-else")), r"format\.npz: format must be 'treegen-model'"),
        "params.npz": (dict(params=np.array("{not json")), r"params\.npz: params must be a JSON object"),
        "hyper.npz": (dict(params=np.array(json.dumps({"n_components": 3.5}))), r"hyper\.npz: bad hyper-parameters"),
        "dtype.npz": (dict(mask_=np.zeros(10, dtype=np.int64)), r"dtype\.npz: mask_ must have a bool dtype"),
        "variance.npz": (dict(explained_variance_=-np.ones(k)), r"variance\.npz: explained_variance_ must be > 0"),
        "order.npz": ({"explained_variance_": np.arange(1.0, k + 1)}, r"order\.npz: .* and non-increasing"),
        "ratio.npz": ({"explained_variance_ratio_": np.full(k, 7.0)}, r"ratio\.npz: explained_variance_ratio_ must be"),
        "mixed.npz": ({"components_": None}, r"mixed\.npz: the float buffers must all be float32 or all float64"),
        "int32.npz": ({"parent_": None}, r"int32\.npz: parent_ must be int64, got int32"),
        "samples.npz": ({"n_samples_": np.array(-5)}, r"samples\.npz: n_samples_ must be at least 2"),
        "basis.npz": ({"components_": None}, r"basis\.npz: components_ rows must be orthonormal"),
    }
    with np.load(good, allow_pickle=False) as f:
        stored = {key: f[key] for key in ("components_", "parent_")}
    cases["mixed.npz"][0]["components_"] = stored["components_"].astype(np.float32)
    cases["int32.npz"][0]["parent_"] = stored["parent_"].astype(np.int32)
    cases["basis.npz"][0]["components_"] = 2 * stored["components_"]
    for name, (changes, message) in cases.items():
        path = _rewrite(good, tmp_path / name, **changes)
        with pytest.raises(ModelFileError, match=message):
            PCAGaussian.load(path)
    # a pickled (object) array
    with np.load(good, allow_pickle=False) as f:
        arrays = {k: f[k] for k in f.files}
    arrays["mean_"] = np.array([{"evil": 1}], dtype=object)
    with open(tmp_path / "pickled.npz", "wb") as out:
        np.savez(out, **arrays)
    with pytest.raises(ModelFileError, match=r"pickled\.npz: key 'mean_' holds pickled objects, which are refused"):
        PCAGaussian.load(tmp_path / "pickled.npz")
    # a foreign .npz: a tree file, and an arbitrary archive
    treegen.save(tmp_path / "trees.npz", trees)
    with pytest.raises(ModelFileError, match=r"trees\.npz: a treegen tree file \(trees, not a model: .*\), not a model file"):
        PCAGaussian.load(tmp_path / "trees.npz")
    with pytest.raises(treegen.io.trees.TreeFileError, match=r"model\.npz: a treegen model file \(read it with .*\), not a tree file"):
        treegen.load(model.save(tmp_path / "model.npz"))
    np.savez(tmp_path / "foreign.npz", a=np.zeros(3))
    with pytest.raises(ModelFileError, match=r"foreign\.npz: not a treegen model file \(no 'format' key"):
        PCAGaussian.load(tmp_path / "foreign.npz")
    (tmp_path / "text.npz").write_text("hello")
    with pytest.raises(ModelFileError, match=r"text\.npz: not a treegen \.npz model file"):
        PCAGaussian.load(tmp_path / "text.npz")
    with pytest.raises(FileNotFoundError, match=r"nothing\.npz: no such model file"):
        PCAGaussian.load(tmp_path / "nothing.npz")


def test_load_rejects_another_generator_class(model, tmp_path):
    class Other(TreeGenerator):
        _buffer_names = ("mean_",)

        def __init__(self):
            super().__init__()
            self._declare_buffers()

    o = Other()
    o.mean_ = torch.zeros(3)
    path = o.save(tmp_path / "other.npz")
    with pytest.raises(ModelFileError, match=r"other\.npz: holds a Other model, not a PCAGaussian"):
        PCAGaussian.load(path)
    assert type(TreeGenerator.load(path)) is Other


@pytest.mark.parametrize("fraction", [0.0, 0.4])
def test_fast_decode_equals_the_feature_path(trees, fraction):
    m = PCAGaussian(n_components=0.95, lambda_p=2.0, min_branch_fraction=fraction, presence="continuous").fit(trees)
    z = m.sample_latent(40, gen(12))
    fast = m.decode(z)
    slow = m.features_to_trees(m.decode_features(z))
    assert torch.equal(fast.mask, slow.mask)
    torch.testing.assert_close(fast.points, slow.points, rtol=1e-10, atol=1e-12)
    torch.testing.assert_close(fast.s, slow.s, rtol=1e-12, atol=1e-14)


def _depth_first(tree: TreeBatch) -> TreeBatch:
    """The same tree with its slots in depth-first order (deep slots before shallow siblings)."""
    parent = tree.parent[0].tolist()
    kids = {k: [c for c in range(len(parent)) if parent[c] == k] for k in range(len(parent))}
    order, stack = [], [0]
    while stack:
        k = stack.pop()
        order.append(k)
        stack.extend(reversed(kids[k]))
    new = {old: i for i, old in enumerate(order)}
    idx = torch.tensor(order)
    par = torch.tensor([new[parent[o]] if parent[o] >= 0 else -1 for o in order])[None]
    return TreeBatch(tree.points[:, idx], par, tree.s[:, idx], tree.mask[:, idx])


def test_fused_decode_equals_the_feature_path_on_a_depth_first_layout():
    base = _depth_first(base_tree(depth=4, children=2))
    depth = treegen.structures.branch_depth(base.parent[0])
    assert bool((depth[1:].diff() < 0).any())  # a deep slot before a shallower one
    trees = perturbed_copies(base, 12, seed=2)
    m = PCAGaussian(n_components=0.95, min_branch_fraction=0.9, presence="continuous").fit(trees)
    z = m.sample_latent(9, gen(1))
    fast = m.decode(z)
    slow = m.features_to_trees(m.decode_features(z))
    assert torch.equal(fast.mask, slow.mask) and not bool(fast.mask.all())  # some slots pruned
    torch.testing.assert_close(fast.points, slow.points, rtol=1e-10, atol=1e-12)
