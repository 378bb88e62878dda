"""Tangent-space features and TangentPCA on trees in a common layout."""

from __future__ import annotations

import math

import pytest
import torch

import treegen
from treegen import TreeBatch
from treegen.geometry import place_branches, tangent_inner
from treegen.stats import (
    TangentPCA,
    check_common_layout,
    feature_dim,
    features_to_tangent,
    pca_svd,
    tree_features,
)


def perturbed_copies(base: TreeBatch, n: int, seed: int = 0, null_prob: float = 0.1, amount: float = 1.0) -> TreeBatch:
    """``n`` smooth random variations of the single tree ``base``, in its layout.

    Every branch is twisted about its direction, changes radius (taper and an
    elliptic section change), length and bend; ``s`` is jittered; each non-root
    slot is made null with probability ``null_prob``, with its descendants.
    ``parent`` is ``base``'s in every tree; children sit on their parents' axes.
    """
    g = torch.Generator().manual_seed(seed)
    P = base.points[0]
    dt = P.dtype
    N, H, W, _ = P.shape
    parent = base.parent[0]

    def rand(*shape):  # uniform in (-1, 1), shape (n, *shape)
        return torch.rand(n, *shape, generator=g, dtype=torch.float64).to(dt) * 2 - 1

    u = torch.linspace(0, 1, H, dtype=dt)[:, None]  # (H, 1)
    v = 2 * math.pi * torch.arange(W, dtype=dt) / W  # (W,)
    axis = P.mean(-2)  # (N, H, 3)
    off = P - axis[:, :, None]  # (N, H, W, 3) ring offsets
    d = axis - axis[:, :1]
    length = d[:, -1].norm(dim=-1)[:, None, None]  # (N, 1, 1)
    k = (d[:, -1] / length[:, 0])[None, :, None, None, :]  # (1, N, 1, 1, 3) branch direction
    ang = (0.4 * amount * rand(N, 1) * u.T)[..., None, None]  # (n, N, H, 1, 1) twist angle
    offs = off.expand(n, N, H, W, 3)
    cross = torch.cross(k.expand_as(offs), offs, dim=-1)
    dot = (offs * k).sum(-1, keepdim=True)
    off_t = offs * ang.cos() + cross * ang.sin() + k * dot * (1 - ang.cos())  # Rodrigues
    r = (
        1
        + 0.15 * amount * rand(N, 1, 1)
        + 0.15 * amount * rand(N, 1, 1) * u[None]
        + 0.08 * amount * rand(N, 1, 1) * torch.cos(2 * v - math.pi * rand(N, 1, 1))
    )
    off_t = off_t * r[..., None]
    scale = 1 + 0.2 * amount * rand(N, 1, 1)
    bend = 0.15 * amount * length[None] * rand(N, 1, 3) * u[None] ** 2
    local = (axis[:, :1] + d * scale + bend)[:, :, :, None] + off_t
    par = parent.expand(n, N).contiguous()
    s = base.s[0].expand(n, N)
    s = torch.where(par >= 0, (s + 0.05 * amount * rand(N)).clamp(0.02, 0.98), s).contiguous()
    mask = ((rand(N) * 0.5 + 0.5 >= null_prob) | (par < 0)) & base.mask[0]
    while True:  # a null slot takes its descendants with it
        new = mask & ((par < 0) | torch.gather(mask, 1, par.clamp(min=0)))
        if bool((new == mask).all()):
            break
        mask = new
    return TreeBatch(place_branches(local, par, s, mask), par, s, mask)


def base_tree(dtype=torch.float64, grid=(9, 8), depth=3, children=3, seed=0) -> TreeBatch:
    return treegen.example_tree(depth=depth, children=children, grid=grid, seed=seed, dtype=dtype)


@pytest.fixture(scope="module")
def trees() -> TreeBatch:
    return perturbed_copies(base_tree(), 24, seed=1)


# ---------------------------------------------------------------- features
def test_perturbed_copies_are_valid_common_layouts(trees):
    TreeBatch(trees.points, trees.parent, trees.s, trees.mask)  # validates
    check_common_layout(trees)
    assert not bool(trees.mask.all())  # some slots are null somewhere
    assert bool(trees.mask.any(0).all())


@pytest.mark.parametrize("lambda_p", [1.0, 2.5])
def test_features_round_trip(trees, lambda_p):
    x = tree_features(trees, lambda_p)
    B, N = trees.mask.shape
    H, W = trees.grid_size
    assert x.shape == (B, feature_dim(N, H, W))
    t_u, t_v, s = features_to_tangent(x, N, H, W, lambda_p)
    r_u, r_v = trees.tangent()
    torch.testing.assert_close(t_u, r_u, rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(t_v, r_v, rtol=1e-14, atol=1e-14)
    torch.testing.assert_close(s, trees.s, rtol=1e-14, atol=1e-14)
    # and back: the inverse is exact both ways
    from treegen.stats import tangent_features

    torch.testing.assert_close(tangent_features(t_u, t_v, s, lambda_p), x, rtol=1e-14, atol=1e-14)
    # null slots have zero fields
    assert bool((t_v[~trees.mask] == 0).all())


def test_features_isometry(trees):
    lp = 0.7
    x = tree_features(trees, lp)
    t_u, t_v = trees.tangent()
    a, b = slice(0, 12), slice(12, 24)
    d_feat = (x[a] - x[b]).square().sum(1)
    du, dv = t_u[a] - t_u[b], t_v[a] - t_v[b]
    d_tan = tangent_inner((du, dv), (du, dv)).sum(1) + lp * (trees.s[a] - trees.s[b]).square().sum(1)
    torch.testing.assert_close(d_feat, d_tan, rtol=1e-12, atol=1e-12)


def test_features_errors(trees):
    x = tree_features(trees)
    with pytest.raises(ValueError, match=r"x must have shape \(\.\.\., D\) with D = feature_dim"):
        features_to_tangent(x[:, :-1], 10, 9, 8)
    with pytest.raises(ValueError, match="lambda_p must be a finite number > 0"):
        tree_features(trees, 0.0)
    with pytest.raises(TypeError, match="trees must be a TreeBatch"):
        tree_features(trees.points)


# --------------------------------------------------------------------- PCA
def test_full_pca_reconstructs_inputs(trees):
    pca = TangentPCA().fit(trees)
    assert pca.n_components_ == min(trees.batch_size, pca.n_features_in_)
    z = pca.transform(trees)
    rec = pca.inverse_transform(z, mask=trees.mask)
    rel = (rec.points - trees.points).norm() / trees.points.norm()
    assert float(rel) < 1e-6
    torch.testing.assert_close(rec.s, trees.s, rtol=0, atol=1e-9)
    assert torch.equal(rec.mask, trees.mask)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
@pytest.mark.parametrize("n_components", [None, 5, 0.9])
def test_components_orthonormal(dtype, n_components):
    t = perturbed_copies(base_tree(dtype), 16, seed=2)
    pca = TangentPCA(n_components).fit(t)
    C = pca.components_
    assert C.dtype == dtype and C.shape == (pca.n_components_, pca.n_features_in_)
    eye = torch.eye(C.shape[0], dtype=dtype)
    tol = 1e-5 if dtype == torch.float32 else 1e-12
    torch.testing.assert_close(C @ C.T, eye, rtol=0, atol=tol)
    ev = pca.explained_variance_
    assert bool((ev[:-1] >= ev[1:]).all())


def test_explained_variance_sums_to_total_variance(trees):
    pca = TangentPCA().fit(trees)
    x = tree_features(trees)
    total = x.var(0, unbiased=True).sum()
    torch.testing.assert_close(pca.explained_variance_.sum(), total, rtol=1e-10, atol=0)
    torch.testing.assert_close(torch.tensor(pca.total_variance_, dtype=x.dtype), total, rtol=1e-12, atol=0)
    torch.testing.assert_close(pca.explained_variance_ratio_.sum(), torch.ones((), dtype=x.dtype), rtol=1e-10, atol=0)
    # eigenvalues of the 1/(n-1) covariance: the variance of the data along each component
    z = pca.transform(trees)
    torch.testing.assert_close(z.var(0, unbiased=True), pca.explained_variance_, rtol=1e-8, atol=1e-12)
    torch.testing.assert_close(
        pca.singular_values_.square() / (trees.batch_size - 1), pca.explained_variance_, rtol=1e-12, atol=0
    )
    dl = pca.description_length()
    assert bool((dl[1:] >= dl[:-1]).all())
    torch.testing.assert_close(dl[-1], torch.ones((), dtype=x.dtype), rtol=1e-10, atol=0)


def test_gram_path_matches_thin_svd():
    g = torch.Generator().manual_seed(0)
    n, D = 12, 400  # D >= 4 n: Gram trick
    Q, _ = torch.linalg.qr(torch.randn(D, 6, generator=g, dtype=torch.float64))
    sig = torch.tensor([5.0, 3.0, 2.0, 1.0, 0.5, 0.1], dtype=torch.float64)
    X = (torch.randn(n, 6, generator=g, dtype=torch.float64) * sig) @ Q.T
    Xc = X - X.mean(0)
    S, V = pca_svd(Xc, 6)
    _, S_ref, Vh_ref = torch.linalg.svd(Xc, full_matrices=False)
    torch.testing.assert_close(S, S_ref, rtol=1e-10, atol=1e-12)
    # same directions up to sign; all inside the generating subspace
    torch.testing.assert_close((V * Vh_ref[:6]).sum(1).abs(), torch.ones(6, dtype=torch.float64), rtol=0, atol=1e-9)
    torch.testing.assert_close(V @ Q @ Q.T, V, rtol=0, atol=1e-10)
    # rank-deficient request: rows beyond the rank are an orthonormal completion
    S, V = pca_svd(Xc, 10)
    torch.testing.assert_close(V @ V.T, torch.eye(10, dtype=torch.float64), rtol=0, atol=1e-12)


def test_duplicated_trees_still_give_orthonormal_components(trees):
    dup = TreeBatch.cat([trees[:6], trees[:6]])
    pca = TangentPCA().fit(dup)
    C = pca.components_
    torch.testing.assert_close(C @ C.T, torch.eye(12, dtype=C.dtype), rtol=0, atol=1e-10)
    rec = pca.inverse_transform(pca.transform(dup), mask=dup.mask)
    assert float((rec.points - dup.points).norm() / dup.points.norm()) < 1e-6


def test_float32_trees_close_to_their_mean_span_n_minus_1_directions():
    # centring float32 features in float32 left rounding of the mean's size in every row: one more direction
    from treegen.models import PCAGaussian

    train = perturbed_copies(base_tree(torch.float32), 20, seed=5, amount=0.1, null_prob=0.0)
    test = perturbed_copies(base_tree(torch.float32), 20, seed=99, amount=0.1, null_prob=0.0)
    assert TangentPCA(1.0).fit(train).n_components_ == 19
    full = PCAGaussian(n_components=1.0).fit(train)
    assert full.n_components_ == 19
    with pytest.raises(ValueError, match="n_components=20 keeps 1 component"):
        PCAGaussian(n_components=20).fit(train)
    wide = perturbed_copies(base_tree(torch.float64), 20, seed=5, amount=0.1, null_prob=0.0)
    ll64 = PCAGaussian(n_components=1.0).fit(wide).log_likelihood(test.to(torch.float64))
    torch.testing.assert_close(full.log_likelihood(test).double(), ll64, rtol=1e-3, atol=1e-2)


def test_transform_batched_equals_per_tree(trees):
    pca = TangentPCA(6).fit(trees)
    z = pca.transform(trees)
    for b in range(0, trees.batch_size, 5):
        torch.testing.assert_close(pca.transform(trees[b]), z[b : b + 1], rtol=1e-12, atol=1e-12)
    x = tree_features(trees)
    torch.testing.assert_close(pca.transform(x), (x - pca.mean_) @ pca.components_.T)
    torch.testing.assert_close(pca.mean_, x.mean(0), rtol=1e-12, atol=1e-14)


def test_mode_zero_is_mean_and_modes_scale_with_sqrt_eigenvalue(trees):
    pca = TangentPCA(4).fit(trees)
    mean = pca.mean_tree()
    for i in range(3):
        m0 = pca.mode(i, [0.0])
        torch.testing.assert_close(m0.points, mean.points, rtol=0, atol=0)
    taus = torch.tensor([-2.0, -0.5, 1.0, 3.0], dtype=torch.float64)
    z = torch.zeros(4, 4, dtype=torch.float64)
    z[:, 2] = taus * pca.explained_variance_[2].sqrt()
    torch.testing.assert_close(pca.mode(2, taus).points, pca.inverse_transform(z).points, rtol=0, atol=0)
    # features of a mode are mu + tau sqrt(lambda_i) e_i
    x = pca.inverse_features(z)
    expected = pca.mean_ + taus[:, None] * pca.explained_variance_[2].sqrt() * pca.components_[2]
    torch.testing.assert_close(x, expected, rtol=1e-12, atol=1e-14)
    assert torch.equal(mean.mask[0], pca.layout_.mask)
    with pytest.raises(ValueError, match=r"i=4 must be a component index in \[0, 4\)"):
        pca.mode(4, [0.0])
    with pytest.raises(ValueError, match="taus must be a sequence of numbers"):
        pca.mode(0, "ab")
    fitted_with = pca.transform(trees[:2])
    pca.lambda_p = 4.0  # a hyper-parameter for the next fit: the fitted transforms keep theirs
    torch.testing.assert_close(pca.transform(trees[:2]), fitted_with, rtol=0, atol=0)
    D = pca.mean_.shape[0]
    for bad in (torch.zeros(2, 5, dtype=torch.float64), torch.zeros(D, dtype=torch.float64)):
        with pytest.raises(ValueError, match=rf"feature tensor must have shape \(B, D\) with D = {D}, got"):
            pca.transform(bad)


def test_fraction_picks_smallest_k(trees):
    full = TangentPCA().fit(trees)
    cum = full.description_length()
    for j in (0, 2, 5):
        inside = float((cum[j - 1] + cum[j]) / 2) if j else float(cum[0] / 2)
        assert TangentPCA(inside).fit(trees).n_components_ == j + 1
        assert TangentPCA(float(cum[j])).fit(trees).n_components_ == j + 1
    part = TangentPCA(0.9).fit(trees)
    k = part.n_components_
    assert float(part.description_length()[-1]) >= 0.9 > float(cum[k - 2])
    torch.testing.assert_close(part.explained_variance_, full.explained_variance_[:k], rtol=1e-9, atol=0)


@pytest.mark.parametrize(
    "value, message",
    [
        (7, r"n_components=7 must be between 1 and min\(n_samples, n_features\)=5"),
        (0, r"n_components=0 must be >= 1"),
        (1.5, r"n_components=1.5 as a float is a fraction of the variance and must be in \(0, 1\]"),
        ("half", r"n_components must be an int >= 1 or a float in \(0, 1\], or None, got .half."),
        (True, r"n_components must be an int >= 1 or a float in \(0, 1\], or None, got True"),
    ],
)
def test_n_components_errors(trees, value, message):
    with pytest.raises(ValueError, match=message):
        TangentPCA(value).fit(trees[:5])


def test_fit_rejects_trees_not_in_a_common_layout():
    a = base_tree(depth=3, children=3)
    b = base_tree(depth=3, children=2, seed=3)
    mixed = TreeBatch.cat([a, b, a])
    with pytest.raises(ValueError, match=r"not in a common layout: tree 1 .*register them first.*treegen\.karcher_mean"):
        TangentPCA().fit(mixed)


def test_fit_rejects_roots_in_different_slots(trees):
    t = trees[:3].pad_to(trees.num_slots + 1)
    # tree 1 keeps its slots but the layout claims another root slot
    mask = t.mask.clone()
    mask[1] = False
    mask[1, -1] = True
    points = t.points.clone()
    points[1] = 0
    points[1, -1] = t.points[0, 0]
    with pytest.raises(ValueError, match=r"tree 1 has its root at slot 10 but tree 0 at slot 0"):
        TangentPCA().fit(TreeBatch(points, t.parent, t.s, mask))


def test_fit_needs_two_trees_and_transform_checks_layout(trees):
    with pytest.raises(ValueError, match=r"PCA needs at least 2 trees, got n_samples=1"):
        TangentPCA().fit(trees[0])
    pca = TangentPCA(3).fit(trees)
    with pytest.raises(ValueError, match=r"not in the model's common layout: they have N=11 slots, the model has N=10"):
        pca.transform(trees.pad_to(11))
    other = base_tree(grid=(7, 8))
    with pytest.raises(ValueError, match=r"on a 7x8 grid but the model was fitted on 9x8"):
        pca.transform(other)
    with pytest.raises(ValueError, match="not fitted yet"):
        TangentPCA().transform(trees)


def test_fit_accepts_a_dataset(trees):
    class Items(torch.utils.data.Dataset):
        def __len__(self):
            return trees.batch_size

        def __getitem__(self, i):
            return trees[i]

    a = TangentPCA(5).fit(trees)
    b = TangentPCA(5).fit(Items())
    torch.testing.assert_close(a.components_, b.components_)
    torch.testing.assert_close(a.explained_variance_, b.explained_variance_)
