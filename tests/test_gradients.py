"""Finite gradients through every differentiable op, zero on null slots, with no masking by the user."""

import pytest
import torch

import treegen
from test_pca import base_tree, perturbed_copies
from treegen import TreeBatch
from treegen.geometry import from_tangent, srnf, tangent


def _tree_with_null_slots(dtype, grid=(6, 8)) -> TreeBatch:
    """An example tree (one tree) with its last two leaves null: zeros in their points."""
    tree = treegen.example_tree(depth=3, children=2, grid=grid, dtype=dtype)
    mask = tree.mask.clone()
    mask[0, -2:] = False
    return TreeBatch(tree.points * mask[..., None, None, None], tree.parent, tree.s, mask)


@pytest.mark.parametrize("dtype", [torch.float32, torch.float64])
def test_adam_on_tangent_fields_through_from_tangent_stays_finite_with_zero_gradients_on_null_slots(dtype):
    tree = _tree_with_null_slots(dtype)
    target = _tree_with_null_slots(dtype).points * 1.1  # a larger copy: the fields must grow
    t_u0, t_v0 = tangent(tree.points)
    t_u, t_v = t_u0.clone().requires_grad_(True), t_v0.clone().requires_grad_(True)
    optimiser = torch.optim.Adam([t_u, t_v], lr=1e-2)
    null = ~tree.mask[0]
    losses = []
    for step in range(100):
        optimiser.zero_grad()
        points = from_tangent(t_u, t_v, tree.parent, tree.s, tree.mask)
        loss = (points - target).square().mean()
        loss.backward()
        for name, grad in (("t_u", t_u.grad), ("t_v", t_v.grad)):
            assert bool(torch.isfinite(grad).all()), f"{name}.grad not finite at step {step}"
            assert bool((grad[0, null] == 0).all()), f"{name}.grad non-zero on a null slot at step {step}"
        optimiser.step()
        losses.append(float(loss.detach()))
    assert bool(torch.isfinite(t_u).all() and torch.isfinite(t_v).all())
    assert losses[-1] < 0.5 * losses[0]
    assert bool((t_u[0, null] == 0).all() and (t_v[0, null] == 0).all())  # Adam never moved them


def test_gradcheck_of_from_tangent_srnf_and_tangent_on_a_tree_with_null_slots():
    tree = _tree_with_null_slots(torch.float64, grid=(4, 5))
    t_u, t_v = (t.detach().requires_grad_(True) for t in tangent(tree.points))
    assert torch.autograd.gradcheck(lambda a, b: from_tangent(a, b, tree.parent, tree.s, tree.mask), (t_u, t_v))
    # q = n / sqrt|n| has no derivative where n = 0: the convention is a zero gradient on null slots,
    # so the real slots' points are checked against finite differences and the null slots for zeros
    real = tree.mask[0]

    def with_real(p_real):
        return torch.zeros_like(tree.points).index_put((torch.tensor([0]), torch.nonzero(real).flatten()), p_real[0])

    p_real = tree.points[:, real].clone().requires_grad_(True)
    assert torch.autograd.gradcheck(lambda p: srnf(with_real(p)), (p_real,))
    assert torch.autograd.gradcheck(lambda p: tangent(with_real(p)), (p_real,))
    points = tree.points.clone().requires_grad_(True)
    for name, out in (("srnf", (srnf(points),)), ("tangent", tangent(points))):
        (grad,) = torch.autograd.grad(sum(o.square().sum() for o in out), points)
        assert bool(torch.isfinite(grad).all()) and bool((grad[0, ~real] == 0).all()), name


@pytest.mark.parametrize("presence", ["continuous", "sampled"])
def test_gradients_of_decode_reach_the_coordinates_and_the_model_finite(presence):
    trees = perturbed_copies(base_tree(), 16, seed=2)
    model = treegen.PCAGaussian(n_components=4, presence=presence).fit(trees)
    model.mean_.requires_grad_(True)
    z = (0.5 * model.sample_latent(3, torch.Generator().manual_seed(0))).requires_grad_(True)
    out = model.decode(z)
    if presence == "sampled":  # sampled presence nulls some slots, and their gradients must stay finite too
        assert bool((~out.mask).any())
    g_z, g_mean = torch.autograd.grad(out.points.square().sum(), (z, model.mean_))
    for name, g in (("z", g_z), ("mean_", g_mean)):
        assert bool(torch.isfinite(g).all()) and float(g.abs().max()) > 0, name
