import numpy as np
import pytest
import torch

import treegen
from treegen import TreeBatch

from conftest import make_batch


def _tree(n=4, H=5, W=6, dtype=torch.float32):
    points = torch.randn(n, H, W, 3, dtype=dtype)
    parent = torch.tensor([-1] + [0] * (n - 1))
    s = torch.linspace(0.2, 0.8, n, dtype=dtype)
    s[0] = 0
    return points, parent, s


def test_from_lists_pads_with_null_branches_and_gives_back_the_list():
    a, b = _tree(2), _tree(5)
    tb = TreeBatch([a[0], b[0]], [a[1], b[1]], [a[2], b[2]])
    assert tb.points.shape == (2, 5, 5, 6, 3)
    assert tb.num_branches_per_tree().tolist() == [2, 5]
    assert not tb.mask[0, 2:].any() and (tb.points[0, 2:] == 0).all()
    for got, want in zip(tb.points_list(), [a[0], b[0]]):
        assert torch.equal(got, want)
    for got, want in zip(tb.parent_list(), [a[1], b[1]]):
        assert torch.equal(got, want)


def test_list_view_reindexes_parents_around_a_null_slot(batch):
    for b, tree in enumerate(batch.tree_list()):
        assert tree.num_slots == int(batch.num_branches_per_tree()[b])
        keep = torch.nonzero(batch.mask[b]).flatten()
        assert torch.equal(tree.points[0], batch.points[b, keep])
        # the parent of each kept branch, mapped back, is its original parent
        assert torch.equal(keep[tree.parent[0].clamp(min=0)][1:], batch.parent[b, keep][1:])


def test_indexing_slicing_and_concatenation(batch):
    one = batch[1]
    assert one.batch_size == 1 and torch.equal(one.points[0], batch.points[1])
    assert torch.equal(batch[-1].points, batch.points[-1:])
    assert batch[0:2].batch_size == 2
    picked = batch[[2, 0]]
    assert torch.equal(picked.parent, batch.parent[[2, 0]])
    assert torch.equal(batch[torch.tensor([True, False, True])].points, batch.points[[0, 2]])
    assert torch.equal(batch[[True, False, True]].points, batch.points[[0, 2]])  # a mask, not the ints 1, 0, 1
    for same in (np.int64(1), torch.tensor(1)):  # numpy and 0-d tensor ints act as ints
        assert torch.equal(batch[same].points, batch.points[1:2])
    assert batch[[]].batch_size == 0 and batch[np.array([])].batch_size == 0
    small = make_batch(1, seed=5, nulls=False)
    joined = TreeBatch.cat([small, batch])
    assert joined.batch_size == 1 + batch.batch_size
    assert joined.num_slots == max(small.num_slots, batch.num_slots)
    N = batch.num_slots  # every tree keeps its structure, padded with null slots at the end
    assert torch.equal(joined.parent[1:, :N], batch.parent) and torch.equal(joined.mask[1:, :N], batch.mask)
    assert torch.equal(joined.points[1:, :N], batch.points) and not joined.mask[1:, N:].any()
    assert torch.equal(joined.depth()[1:, :N], batch.depth())
    with pytest.raises(IndexError, match="out of range"):
        batch[7]
    with pytest.raises(TypeError, match="got bool"):
        batch[True]
    with pytest.raises(IndexError, match=r"a bool index must have shape \(3,\)"):
        batch[[True, False]]
    with pytest.raises(IndexError, match=r"tree indices must lie in \[-3, 2\], got \[0, 5\]"):
        batch[[0, 5]]
    with pytest.raises(IndexError, match="1-D of integers or bools, got torch.float32"):
        batch[torch.tensor([0.0, 1.0])]


def test_fingerprint_tells_equal_batches_from_others(batch):
    assert batch.clone().fingerprint() == batch.fingerprint()
    moved = batch.clone()
    moved.points[0, 0, 0, 0, 0] += 1e-12
    assert moved.fingerprint() != batch.fingerprint()
    assert batch.to(torch.float32).fingerprint() != batch.fingerprint()
    assert batch[[1, 0]].fingerprint() != batch[[0, 1]].fingerprint()


def test_to_clone_detach(batch):
    assert batch.to(torch.float32).points.dtype == torch.float32  # a dtype first, as with tensors
    f32 = batch.to(dtype=torch.float32)
    assert f32.points.dtype == torch.float32 and f32.s.dtype == torch.float32 and f32.parent.dtype == torch.int64
    c = batch.clone()
    c.points.add_(1)
    assert not torch.equal(c.points, batch.points)
    p = batch.points.clone().requires_grad_(True)
    t = TreeBatch(p, batch.parent, batch.s, batch.mask)
    assert not t.detach().points.requires_grad
    with pytest.raises(ValueError, match="dtype must be a floating-point torch dtype"):
        batch.to(dtype=torch.int32)
    moved = batch.to("cpu", torch.float64, non_blocking=True)  # the DataLoader / training-loop spelling
    assert moved.points.dtype == torch.float64 and torch.equal(moved.mask, batch.mask)


def test_depth_and_children_follow_the_parent_chain(batch):
    depth = batch.depth()
    for b in range(batch.batch_size):
        for k in range(batch.num_slots):
            # reference: walk the chain
            d, j = 0, k
            while int(batch.parent[b, j]) >= 0:
                j = int(batch.parent[b, j])
                d += 1
            assert int(depth[b, k]) == d
    kids = batch.children(0, 0)
    assert kids.tolist() == [k for k in range(batch.num_slots) if batch.parent[0, k] == 0 and batch.mask[0, k]]
    assert torch.equal(batch.num_children()[0, 0], torch.tensor(len(kids)))


def _valid():
    p, par, s = _tree(3)
    return p[None], par[None], s[None], torch.ones(1, 3, dtype=torch.bool)


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda p, par, s, m: (p[..., :2], par, s, m), r"points must have shape \(B, N, H, W, 3\)"),
        (lambda p, par, s, m: (p[0], par, s, m), r"points must have shape"),
        (lambda p, par, s, m: (p.long(), par, s, m), r"points must be a floating-point tensor"),
        (lambda p, par, s, m: (p, par.int(), s, m), r"parent must have dtype torch.int64, got torch.int32"),
        (lambda p, par, s, m: (p, par, s.double(), m), r"s must have dtype torch.float32"),
        (lambda p, par, s, m: (p, par, s, m.int()), r"mask must have dtype torch.bool"),
        (lambda p, par, s, m: (p, par[:, :2], s, m), r"parent must have shape \(B, N\) = \(1, 3\)"),
        (lambda p, par, s, m: (p.index_put((torch.tensor([0]), torch.tensor([1])), torch.tensor(float("nan"))), par, s, m),
         r"points has non-finite values \(first in tree 0, branch slot 1\)"),
        (lambda p, par, s, m: (p, par, s.index_put((torch.tensor([0]), torch.tensor([2])), torch.tensor(float("inf"))), m),
         r"s has non-finite values"),
        (lambda p, par, s, m: (p, torch.tensor([[-1, 0, 5]]), s, m), r"parent\[0, 2\] = 5 is invalid.*\[-1, 1\]"),
        (lambda p, par, s, m: (p, torch.tensor([[-1, 2, 0]]), s, m), r"parent\[0, 1\] = 2 is invalid"),
        (lambda p, par, s, m: (p, torch.tensor([[-1, -3, 0]]), s, m), r"parent\[0, 1\] = -3 is invalid"),
        (lambda p, par, s, m: (p, torch.tensor([[-1, 0, 1]]), s, torch.tensor([[True, False, True]])),
         r"real branch 2 of tree 0 hangs from null branch 1"),
        (lambda p, par, s, m: (p, par, torch.tensor([[0.0, 1.5, 0.2]]), m), r"s must lie in \[0, 1\], got s\[0, 1\] = 1.5"),
        (lambda p, par, s, m: (p, par, torch.tensor([[0.0, -0.1, 0.2]]), m), r"s must lie in \[0, 1\]"),
        (lambda p, par, s, m: (p[:, :, :2], par, s, m), r"grid must be at least 3x3 .* got 2x6"),
        (lambda p, par, s, m: (p[:, :, :, :2], par, s, m), r"grid must be at least 3x3 .* got 5x2"),
        (lambda p, par, s, m: (p, torch.tensor([[-1, -1, 0]]), s, m), r"tree 0 must have exactly one real root branch .* got 2"),
        (lambda p, par, s, m: (p, par, torch.tensor([[0.5, 0.3, 0.2]]), m), r"s of the root branch must be 0 .* got s\[0, 0\] = 0.5"),
        (lambda p, par, s, m: (p, par, s, torch.tensor([[True, True, False]])),
         r"null branches are stored as zeros, got non-zero points in null slot 2 of tree 0"),
    ],
)
def test_bad_input_is_rejected_with_a_clear_message(edit, message):
    args = edit(*_valid())
    with pytest.raises(ValueError, match=message):
        TreeBatch(*args)


def test_trees_with_different_grids_in_one_list_are_rejected():
    a, b = _tree(2, H=5, W=6), _tree(2, H=7, W=6)
    with pytest.raises(ValueError, match=r"share a grid .*tree 0: 5x6, tree 1: 7x6"):
        TreeBatch([a[0], b[0]], [a[1], b[1]], [a[2], b[2]])
    with pytest.raises(ValueError, match=r"parent\[1\] must have shape \(2,\)"):
        TreeBatch([a[0], a[0]], [a[1], a[1][:1]], [a[2], a[2]])
    with pytest.raises(ValueError, match=r"share a dtype and device; got tree 0: torch.float32 on cpu, tree 1: torch.float64"):
        TreeBatch([a[0], a[0].double()], [a[1], a[1]], [a[2], a[2]])
    with pytest.raises(ValueError, match=r"mask must be None or a list of 2 tensors to match points, got a list of 1"):
        TreeBatch([a[0], a[0]], [a[1], a[1]], [a[2], a[2]], [torch.ones(2, dtype=torch.bool)])


def test_lists_with_float_parents_or_mask_are_refused_not_truncated():
    p, par, s = _tree(4)
    with pytest.raises(ValueError, match=r"parent\[0\] must hold integers, got dtype torch.float32"):
        TreeBatch([p], [par.float() * 0.9], [s])
    with pytest.raises(ValueError, match=r"mask\[0\] must hold bools \(or 0 and 1\), got torch.float32 values \[0.5, "):
        TreeBatch([p], [par], [s], [torch.full((4,), 0.5)])
    with pytest.raises(ValueError, match=r"mask\[0\] must hold bools \(or 0 and 1\), got torch.int64 values \[1, 2, 1, 1\]"):
        TreeBatch([p], [par], [s], [[1, 2, 1, 1]])
    plain = TreeBatch([p], [par.tolist()], [s.tolist()], [[1] * 4])  # python lists, and 0/1 masks, stay welcome
    assert torch.equal(plain.parent[0], par) and plain.mask.all() and plain.mask.dtype == torch.bool


def test_indices_that_select_no_trees_are_refused_by_name():
    batch = TreeBatch([_tree(2)[0]] * 3, [_tree(2)[1]] * 3, [_tree(2)[2]] * 3)
    with pytest.raises(IndexError, match=r"slice must have a positive step, got slice\(None, None, -1\)"):
        batch[::-1]
    with pytest.raises(IndexError, match=r"selects trees only \(one axis\), got the tuple \(slice\(None, None, None\), 0\)"):
        batch[:, 0]
    assert batch[(0, 2)].batch_size == 2 and batch[::2].batch_size == 2 and batch[(slice(1, 3),)].batch_size == 2


def test_cat_rejects_mixed_grids():
    a = treegen.example_tree(depth=1, grid=(8, 8))
    b = treegen.example_tree(depth=1, grid=(9, 8))
    with pytest.raises(ValueError, match="share one grid"):
        TreeBatch.cat([a, b])
    with pytest.raises(ValueError, match=r"share a dtype and device; got batch 0: torch.float32 on cpu, batch 1: torch.float64 on cpu"):
        TreeBatch.cat([a.to(torch.float32), a.to(torch.float64)])
