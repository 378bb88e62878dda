import math

import numpy as np
import pytest
import torch

import treegen
from treegen import geometry as G
from treegen.data import tube_surface

from conftest import make_batch


def tree_size(batch):
    lo, hi = batch.extent()
    return float((hi - lo).norm(dim=-1).max())


def test_srnf_is_translation_invariant(batch):
    q = G.srnf(batch.points)
    shifted = batch.points + torch.tensor([3.0, -2.0, 7.5], dtype=batch.dtype)
    assert torch.allclose(G.srnf(shifted), q, atol=1e-9)


def test_srnf_is_rotation_equivariant(batch):
    R = treegen.random_rotation(generator=torch.Generator().manual_seed(1), dtype=batch.dtype)
    q = G.srnf(batch.points)
    q_rot = G.srnf(batch.points @ R.T)
    assert torch.allclose(q_rot, q @ R.T, atol=1e-9)
    t_u, t_v = G.tangent(batch.points)
    r_u, r_v = G.tangent(batch.points @ R.T)
    assert torch.allclose(r_u, t_u @ R.T, atol=1e-9) and torch.allclose(r_v, t_v @ R.T, atol=1e-9)


def test_null_branches_have_zero_fields_and_finite_gradients(batch):
    null = ~batch.mask
    assert null.any()
    points = batch.points.clone().requires_grad_(True)
    q = G.srnf(points)
    t_u, t_v = G.tangent(points)
    assert (q[null] == 0).all() and (t_u[null] == 0).all() and (t_v[null] == 0).all()
    (q.square().sum() + t_u.sum() + t_v.sum()).backward()
    assert torch.isfinite(points.grad).all()
    assert (points.grad[null] == 0).all()


@pytest.mark.parametrize("W", [32, 64])
def test_srnf_norm_is_the_area_of_an_analytic_cylinder(W):
    H, r, h = 20, 0.7, 3.0
    axis = np.stack([np.zeros(H), np.zeros(H), np.linspace(0, h, H)], 1)
    surf = torch.as_tensor(tube_surface(axis, np.full((H, W), r)))
    area = float(G.srnf_norm(G.srnf(surf)) ** 2)
    assert abs(area - 2 * math.pi * r * h) / (2 * math.pi * r * h) < 0.01
    assert area == pytest.approx(float(G.surface_area(surf)), rel=1e-12)


def test_normals_point_out_of_generated_branches(batch):
    n = G.normals(batch.points)
    P = batch.points
    nxt = torch.roll(P, -1, -2)
    centre = 0.25 * (P[..., :-1, :, :] + P[..., 1:, :, :] + nxt[..., :-1, :, :] + nxt[..., 1:, :, :])
    ax = G.medial_axis(P)
    radial = centre - 0.5 * (ax[..., :-1, None, :] + ax[..., 1:, None, :])
    outward = (n * radial).sum(-1) > 0
    assert outward[batch.mask].all()


def test_tangent_round_trip_is_exact_on_multilevel_trees():
    batch = make_batch(4, seed=3, grid=(16, 12))
    t_u, t_v = batch.tangent()
    back = treegen.from_tangent(t_u, t_v, batch.parent, batch.s, batch.mask)
    err = float((back.points - batch.points).abs().max())
    assert err < 1e-5 * tree_size(batch)
    assert err < 1e-9  # rounding error, not discretisation error
    # inputs held channels-first (the plane layout the kernels use) are read, never overwritten
    c_u, c_v = (t.movedim(-1, 0).contiguous().movedim(0, -1) for t in (t_u, t_v))
    again = treegen.from_tangent(c_u, c_v, batch.parent, batch.s, batch.mask)
    assert torch.equal(c_u, t_u) and torch.equal(c_v, t_v)
    torch.testing.assert_close(again.points, back.points, rtol=0, atol=1e-12)


def test_children_are_placed_on_the_parents_medial_axis(batch):
    t_u, t_v = batch.tangent()
    # perturb the fields so the result is a least-squares surface, not a copy
    g = torch.Generator().manual_seed(0)
    t_u = t_u + 0.05 * torch.randn(t_u.shape, generator=g, dtype=t_u.dtype) * batch.mask[..., None, None, None]
    out = treegen.from_tangent(t_u, t_v, batch.parent, batch.s, batch.mask)
    ax = out.medial_axis()
    child = batch.mask & (batch.parent >= 0)
    b, k = torch.nonzero(child, as_tuple=True)
    attach = G.interpolate_axis(ax[b, batch.parent[b, k]], batch.s[b, k])
    assert torch.allclose(ax[b, k, 0], attach, atol=1e-10)
    root = batch.mask & (batch.parent < 0)
    assert torch.allclose(ax[root][:, 0], torch.zeros(3, dtype=ax.dtype), atol=1e-10)
    assert (out.points[~batch.mask] == 0).all()


def _dense_operators(H, W):
    du, dv = 1 / (H - 1), 2 * math.pi / W
    Du = np.zeros(((H - 1) * W, H * W))
    Dv = np.zeros((H * W, H * W))
    idx = lambda i, j: i * W + (j % W)
    for i in range(H - 1):
        for j in range(W):
            Du[i * W + j, idx(i + 1, j)] += 1 / du
            Du[i * W + j, idx(i, j)] -= 1 / du
    for i in range(H):
        for j in range(W):
            Dv[i * W + j, idx(i, j + 1)] += 1 / dv
            Dv[i * W + j, idx(i, j)] -= 1 / dv
    c = np.ones(H)
    c[0] = c[-1] = 0.5
    return Du, Dv, np.repeat(c, W)


def test_least_squares_inverse_matches_a_direct_solve():
    H, W = 5, 6
    g = torch.Generator().manual_seed(2)
    f_u = torch.randn(H - 1, W, 3, generator=g, dtype=torch.float64)
    f_v = torch.randn(H, W, 3, generator=g, dtype=torch.float64)
    got = G.surface_from_derivatives(f_u, f_v).numpy()
    Du, Dv, c = _dense_operators(H, W)
    # weighted least squares with the constraint mean(ring 0) = 0, via KKT
    A = Du.T @ Du + Dv.T @ (c[:, None] * Dv)
    C = np.zeros((1, H * W))
    C[0, :W] = 1.0 / W
    kkt = np.block([[A, C.T], [C, np.zeros((1, 1))]])
    want = np.empty((H, W, 3))
    for d in range(3):
        rhs = Du.T @ f_u[..., d].numpy().ravel() + Dv.T @ (c * f_v[..., d].numpy().ravel())
        sol = np.linalg.solve(kkt, np.concatenate([rhs, [0.0]]))
        want[..., d] = sol[: H * W].reshape(H, W)
    assert np.allclose(got, want, atol=1e-10)
    # and the residual is orthogonal to every change of surface (normal equations)
    F = torch.as_tensor(got).requires_grad_(True)
    cw = torch.as_tensor(c.reshape(H, W, 1))
    energy = (G.d_u(F) - f_u).square().sum() + (cw * (G.d_v(F) - f_v).square()).sum()
    energy.backward()
    assert F.grad.abs().max() < 1e-9


def _ring_major(f_u, f_v, power):
    """``(n, H-1, W, 3)``, ``(n, H, W, 3)`` -> the ``(2H-1, 3, n, W+1)`` rows of ``ring_spectrum``, scaled by ``ring_row_scale ** power``."""
    from treegen.geometry.tangent import ring_row_scale

    H, W = f_v.shape[-3], f_v.shape[-2]
    rows = torch.cat([f_u.permute(1, 3, 0, 2), f_v.permute(1, 3, 0, 2)], 0)
    rows = torch.cat([rows[..., -1:], rows], -1)  # the last point repeated in front
    return (rows * ring_row_scale(H, W)[:, None, None, None] ** power).contiguous()


@pytest.mark.parametrize("grid", [(5, 6), (9, 8), (12, 7)])
def test_ring_major_inverse_equals_the_least_squares_inverse(grid):
    from treegen.geometry.tangent import ring_spectrum, spectrum_to_surface, square_rows_, translate_spectrum

    H, W = grid
    g = torch.Generator().manual_seed(3)
    f_u = torch.randn(4, H - 1, W, 3, generator=g, dtype=torch.float64)
    f_v = torch.randn(4, H, W, 3, generator=g, dtype=torch.float64)
    # non-integrable differences: the least-squares surface, base ring centred
    spec, axis = ring_spectrum(_ring_major(f_u, f_v, 2))
    want = G.surface_from_derivatives(f_u, f_v)
    torch.testing.assert_close(spectrum_to_surface(spec), want, rtol=0, atol=1e-12)
    torch.testing.assert_close(axis.permute(1, 2, 0), G.medial_axis(want), rtol=0, atol=1e-12)
    # tangent fields are squared back first; a translation moves every point
    rows = _ring_major(f_u, f_v, 1)
    norm = square_rows_(rows)
    torch.testing.assert_close(norm[H - 1 :, :, 1:], f_v.norm(dim=-1).transpose(0, 1) * _scale(H, W)[H - 1 :])
    spec, _ = ring_spectrum(rows)
    shift = torch.randn(4, 3, generator=g, dtype=torch.float64)
    translate_spectrum(spec, shift)
    out = torch.zeros(2, 4, H, W, 3, dtype=torch.float64)
    spectrum_to_surface(spec, out=out[1])  # into a strided view
    want = G.surface_from_tangent(f_u, f_v) + shift[:, None, None]
    torch.testing.assert_close(out[1], want, rtol=0, atol=1e-12)
    assert not bool(out[0].any())


def _scale(H, W):
    from treegen.geometry.tangent import ring_row_scale

    return ring_row_scale(H, W)[:, None, None]


def test_ring_major_inverse_rejects_a_bad_layout():
    from treegen.geometry.tangent import ring_spectrum

    with pytest.raises(ValueError, match=r"rows must be a contiguous \(2H-1, 3, n, W\+1\) tensor.*got \(8, 2, 3, 5\)"):
        ring_spectrum(torch.zeros(8, 2, 3, 5))


def test_inverse_and_placement_reject_bad_structure(batch):
    t_u, t_v = batch.tangent()
    parent, s, mask = batch.parent, batch.s, batch.mask
    cycle = parent.clone()
    cycle[0, 2] = 2  # its own parent: the placement would never reach a root
    cases = [
        ({"parent": parent.int()}, r"parent must have dtype torch.int64, got torch.int32"),
        ({"parent": cycle}, r"parent\[0, 2\] = 2 is invalid"),
        ({"mask": mask[:, :1]}, r"mask must have the branches' leading shape \(\.\.\., N\) = \(\d+, \d+\), got \(\d+, 1\)"),
        ({"s": s[0]}, r"s must have the branches' leading shape"),
        ({"s": s.masked_fill(parent >= 0, 1.5)}, r"s must lie in \[0, 1\] \(the bifurcation point along the parent\), got s\[0, 1\] = 1.5"),
        ({"s": s.masked_fill(parent >= 0, float("nan"))}, r"s must lie in \[0, 1\].*got s\[0, 1\] = nan"),
        ({"s": (s > 0.5).long()}, r"s must be a floating-point tensor, got dtype torch.int64"),
    ]
    for change, message in cases:
        args = {"parent": parent, "s": s, "mask": mask} | change
        with pytest.raises(ValueError, match=message):
            treegen.from_tangent(t_u, t_v, args["parent"], args["s"], args["mask"])
        with pytest.raises(ValueError, match=message):
            G.place_branches(batch.points, args["parent"], args["s"], args["mask"])
    with pytest.raises(ValueError, match=r"s must lie in \[0, 1\]"):
        treegen.TreeBatch.from_tangent(t_u, t_v, parent, s + 5, mask)
    with pytest.raises(TypeError, match=r"parent must be a torch.Tensor of shape \(\.\.\., N\) = \(\d+, \d+\), got list"):
        G.place_branches(batch.points, parent.tolist(), s, mask)
    with pytest.raises(ValueError, match=r"must have a branch dimension.*got parent of shape \(\)"):
        treegen.from_tangent(t_u[0, 0], t_v[0, 0], parent[0, 0], s[0, 0])
    with pytest.raises(ValueError, match=r"t_u and t_v must share a dtype and device, got torch.float32 on cpu and torch.float64 on cpu"):
        treegen.from_tangent(t_u.float(), t_v.double(), parent, s, mask)
    with pytest.raises(ValueError, match=r"t_v must have shape \(\.\.\., H, W, 3\) with H >= 2 and W >= 3, got \(\d+, \d+, \d+, 2, 3\)"):
        treegen.from_tangent(t_u[..., :2, :], t_v[..., :2, :], parent, s, mask)


def test_inner_products_axes_origins_and_rotations_refuse_what_they_cannot_use(batch):
    t_u, t_v = batch.tangent()
    q = batch.srnf()
    with pytest.raises(ValueError, match=r"t1 must be a pair of tangent fields \(t_u, t_v\), got Tensor"):
        G.tangent_inner(t_u, t_v)
    with pytest.raises(ValueError, match=r"t1 must be a pair of tangent fields"):
        G.tangent_norm(t_u)
    with pytest.raises(ValueError, match=r"t_u1 and t_u2 must share a grid \(\.\.\., H-1, W, 3\)"):
        G.tangent_inner((t_u, t_v), (t_u[..., :2, :], t_v[..., :2, :]))
    with pytest.raises(ValueError, match=r"q1 and q2 must share a grid \(\.\.\., H-1, W, 3\).*got \(\d+, \d+, 11, 10, 3\) and \(\d+, \d+, 12, 10, 3\)"):
        G.srnf_inner(t_u, t_v)
    # broadcasting over leading dimensions stays: one tree's fields against a batch
    assert G.tangent_inner((t_u, t_v), (t_u[:1], t_v[:1])).shape == t_u.shape[:2]
    with pytest.raises(ValueError, match=r"points must have shape \(\.\.\., H, W, 3\).*got \(4, 4\)"):
        G.medial_axis(torch.zeros(4, 4))
    with pytest.raises(TypeError, match="points must be a torch.Tensor of grids .*got TreeBatch"):
        G.medial_axis(batch)
    B = batch.batch_size
    with pytest.raises(ValueError, match=rf"origin must be a tensor of shape \(\.\.\., 3\) = \({B}, 3\) .*got \(5,\)"):
        G.from_tangent(t_u, t_v, batch.parent, batch.s, batch.mask, origin=torch.zeros(5))
    moved = G.from_tangent(t_u, t_v, batch.parent, batch.s, batch.mask, origin=torch.ones(3))  # one origin for all
    torch.testing.assert_close(moved[:, 0, 0].mean(-2), torch.ones(B, 3, dtype=moved.dtype), atol=1e-5, rtol=0)  # root base centroids
    for n in (-1, 2.0, True):
        with pytest.raises(ValueError, match=rf"n must be an integer >= 0 or None, got {n!r}"):
            G.random_rotation(n)


@pytest.mark.parametrize("fn", [G.srnf, G.tangent])
def test_fields_refuse_what_is_not_a_grid(fn):
    with pytest.raises(ValueError, match=r"points must have shape \(\.\.\., H, W, 3\) with H >= 2 and W >= 3, got \(8, 3\)"):
        fn(torch.zeros(8, 3))
    with pytest.raises(ValueError, match=r"got \(2, 8, 8, 2\)"):
        fn(torch.zeros(2, 8, 8, 2))
    with pytest.raises(ValueError, match="points must be a floating-point tensor, got dtype torch.int64"):
        fn(torch.zeros(2, 8, 8, 3, dtype=torch.int64))
    with pytest.raises(TypeError, match="trees must be a TreeBatch, got Tensor"):
        G.normalize(torch.zeros(1, 2, 8, 8, 3))


@pytest.mark.parametrize("n_trees", [3, 12])  # 12 trees: more branches than one cache block (the chunked path)
def test_batched_results_equal_per_tree_loops(n_trees):
    from treegen.geometry._chunks import BLOCK

    batch = make_batch(n_trees, seed=5)
    assert (batch.batch_size * batch.num_slots > BLOCK) == (n_trees == 12)
    q = treegen.srnf(batch)
    t_u, t_v = batch.tangent()
    back = treegen.from_tangent(1.1 * t_u, t_v, batch.parent, batch.s, batch.mask)
    for b in range(batch.batch_size):
        one = batch[b]
        assert torch.allclose(treegen.srnf(one), q[b : b + 1], atol=1e-12)
        ou, ov = one.tangent()
        assert torch.allclose(ou, t_u[b : b + 1]) and torch.allclose(ov, t_v[b : b + 1])
        single = treegen.from_tangent(1.1 * ou, ov, one.parent, one.s, one.mask)
        assert torch.allclose(single.points, back.points[b : b + 1], atol=1e-10)


def test_gradcheck_srnf_and_inverse():
    g = torch.Generator().manual_seed(0)
    surf = make_batch(1, seed=1, grid=(4, 5), nulls=False)
    pts = surf.points[0, :2].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(G.srnf, (pts,), eps=1e-6, atol=1e-5)
    tree = treegen.example_tree(depth=2, children=2, grid=(4, 5), dtype=torch.float64)  # three branches
    t_u, t_v = tree.tangent()
    t_u = (t_u + 0.01 * torch.randn(t_u.shape, generator=g, dtype=t_u.dtype)).requires_grad_(True)
    t_v = t_v.clone().requires_grad_(True)
    s = tree.s.clone().requires_grad_(True)

    def inverse(a, b, s_):
        return G.from_tangent(a, b, tree.parent, s_, tree.mask)

    assert torch.autograd.gradcheck(inverse, (t_u, t_v, s), eps=1e-6, atol=1e-5)


def test_normalize_translates_and_scales_into_the_unit_sphere(batch):
    moved = batch.with_points(batch.points + torch.tensor([1.0, 2.0, 3.0], dtype=batch.dtype))
    n = treegen.normalize(moved)
    assert torch.allclose(n.points, batch.points, atol=1e-10)
    u = treegen.normalize(moved, scale=True)
    r = u.points.norm(dim=-1)[u.mask]
    assert float(r.max()) == pytest.approx(1.0, abs=1e-12)
    assert (u.points[~u.mask] == 0).all()


def test_inner_products_use_the_grid_quadrature(batch):
    q1 = treegen.srnf(batch)
    q2 = treegen.srnf(batch.with_points(batch.points * 1.3 + 0.1 * batch.points.roll(1, -2)))
    H, W = batch.grid_size
    du, dv = G.grid_steps(H, W)
    assert torch.allclose(G.srnf_inner(q1, q2), (q1 * q2).sum((-3, -2, -1)) * du * dv)  # uniform cells
    t = batch.tangent()
    # ||t_u||^2 + ||t_v||^2 integrates |F_u| + |F_v| with the grid quadrature
    du, dv = G.grid_steps(*batch.grid_size)
    want = (G.d_u(batch.points).norm(dim=-1).sum((-2, -1)) * du * dv
            + (G.v_edge_weights(*batch.grid_size, dtype=batch.dtype) * G.d_v(batch.points).norm(dim=-1)).sum((-2, -1)))
    assert torch.allclose(G.tangent_inner(t, t), want)
