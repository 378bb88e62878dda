import pytest
import torch

import treegen
from treegen.karcher import karcher_mean, sequential_mean

from conftest import smooth_pair


@pytest.fixture(scope="module")
def copies():
    out = []
    for k in range(4):
        tree, copy, _ = smooth_pair(depth=2, children=3, seed=0, amplitude=0.02, rotation_seed=10 + k, factor=2, copy_seed=k)
        out.append(copy)
    return tree, out


@pytest.fixture(scope="module")
def result(copies):
    return karcher_mean(copies[1], iterations=4, progress=False)


def test_the_mean_of_copies_of_one_tree_is_that_tree(copies, result):
    tree, items = copies
    before = treegen.register(tree, items[0]).distance_before
    assert treegen.distance(tree, result.mean) < 0.02 * before
    assert result.mean.num_branches_per_tree().item() == tree.num_slots


def test_energy_never_rises(result):
    e = result.energies
    assert len(e) >= 2
    assert all(b <= a + 1e-12 for a, b in zip(e, e[1:]))
    assert e[-1] < e[0]


def test_the_mean_does_not_depend_on_the_order(copies, result):
    _, items = copies
    reversed_mean = karcher_mean(items[::-1], iterations=4, progress=False).mean
    assert treegen.distance(result.mean, reversed_mean) < 1e-6
    one_pass = treegen.distance(sequential_mean(items), sequential_mean(items[::-1]))
    assert one_pass > 100 * max(treegen.distance(result.mean, reversed_mean), 1e-9)


def test_the_float32_mean_does_not_depend_on_the_order_either():
    from treegen.data import generate_trees

    trees = generate_trees("shrub", n=5, seed=0, max_branches=5, grid=(8, 8), dtype=torch.float32)
    a = karcher_mean(trees, iterations=3, progress=False, reparam_iterations=5)
    b = karcher_mean(trees[[3, 1, 4, 0, 2]], iterations=3, progress=False, reparam_iterations=5)
    assert a.energies == b.energies
    assert torch.equal(a.mean.points, b.mean.points)
    # trees of different structures: the slots their extra branches get do not follow the input order
    herbs = generate_trees("herb", n=4, seed=0, grid=(8, 8))
    perm = [2, 0, 3, 1]
    a = karcher_mean(herbs, iterations=2, rotation="upright", progress=False)
    b = karcher_mean(herbs[perm], iterations=2, rotation="upright", progress=False)
    assert a.mean.num_slots > herbs.num_slots and a.energies == b.energies
    assert torch.equal(a.mean.points, b.mean.points) and torch.equal(a.mean.parent, b.mean.parent)
    assert torch.equal(a.registered.points[perm], b.registered.points)


@pytest.mark.parametrize(
    "kwargs, error, message",
    [
        (dict(iterations=-1), ValueError, r"iterations must be an integer >= 1, got -1"),
        (dict(iterations=2.5), ValueError, r"iterations must be an integer >= 1, got 2.5"),
        (dict(max_halvings=-1), ValueError, r"max_halvings must be an integer >= 0, got -1"),
        (dict(tol="x"), ValueError, r"tol must be a finite number >= 0, got 'x'"),
        (dict(backend=5), TypeError, r"backend must be None, a backend name or config, or a Backend, got int"),
        (dict(checkpoint=5), TypeError, r"checkpoint must be None, a folder or a Checkpoint, got int"),
    ],
)
def test_bad_arguments_are_named_before_any_work(copies, kwargs, error, message):
    _, items = copies
    with pytest.raises(error, match=message):
        karcher_mean(items, progress=False, **kwargs)


def test_registered_trees_share_the_mean_layout(copies, result):
    _, items = copies
    reg = result.registered
    assert reg.batch_size == len(items)
    assert torch.equal(reg.parent[0], reg.parent[-1])
    assert reg.num_slots >= result.mean.num_slots


def test_an_interrupted_mean_resumes_with_the_same_result(copies, tmp_path):
    from treegen.parallel import Checkpoint

    _, items = copies  # float64: the checkpoint keeps the mean's dtype
    full = karcher_mean(items, iterations=3, tol=0.0, progress=False)
    ck = Checkpoint(tmp_path / "ck")
    first = karcher_mean(items, iterations=1, tol=0.0, progress=False, checkpoint=ck)
    assert ck.load_latest()[0] == 1
    resumed = karcher_mean(items[::-1], iterations=3, tol=0.0, progress=False, checkpoint=ck)  # order is no matter
    assert resumed.mean.dtype == torch.float64
    assert resumed.energies[: len(first.energies)] == pytest.approx(first.energies, rel=1e-12)
    assert resumed.energies == pytest.approx(full.energies, rel=1e-9)
    assert torch.allclose(resumed.mean.points, full.mean.points, atol=1e-9)
    assert [h["iteration"] for h in resumed.history] == [0, 1, 2]
    # other trees or another stopping rule: refused, naming what differs
    with pytest.raises(ValueError, match=r"holds the Karcher mean of another run \(trees differs"):
        karcher_mean(items[:3], iterations=3, tol=0.0, progress=False, checkpoint=ck)
    with pytest.raises(ValueError, match=r"another run \(tol differs"):
        karcher_mean(items, iterations=3, tol=1e-3, progress=False, checkpoint=ck)
    with pytest.raises(ValueError, match=r"another run \(options differs: lambda_p saved 1.0, now 2.0\)"):
        karcher_mean(items, iterations=3, tol=0.0, progress=False, checkpoint=ck, lambda_p=2.0)
    # the same run spelled otherwise (a default given, an int for a float): resumed, nothing run again
    same = karcher_mean(items, iterations=3, tol=0.0, progress=False, checkpoint=ck, lambda_m=1, rotation="so3")
    assert same.energies == resumed.energies


def _no_iteration(monkeypatch):
    """Make any Karcher iteration fail the test (a resumed, finished run must run none)."""
    import importlib

    monkeypatch.setattr(importlib.import_module("treegen.karcher"), "_mean_of",
                        lambda *args, **kwargs: pytest.fail("an iteration ran again"))


def test_a_converged_checkpoint_returns_at_once(copies, tmp_path, monkeypatch):
    _, items = copies
    done = karcher_mean(items, iterations=6, tol=0.05, progress=False, checkpoint=tmp_path / "ck")
    assert done.converged and done.iterations < 6
    _no_iteration(monkeypatch)
    again = karcher_mean(items, iterations=6, tol=0.05, progress=False, checkpoint=tmp_path / "ck")
    assert again.converged and again.iterations == done.iterations  # none run again
    assert again.energies == done.energies and torch.equal(again.mean.points, done.mean.points)


def test_a_run_stopped_by_failed_halvings_is_stalled_not_converged(tmp_path, monkeypatch):
    from treegen.data import generate_trees

    trees = generate_trees("shrub", n=7, seed=3, max_branches=6, grid=(8, 8), dtype=torch.float64)
    run = dict(iterations=8, tol=1e-3, progress=False, reparam_iterations=5, max_halvings=3)
    r = karcher_mean(trees, checkpoint=tmp_path / "ck", **run)
    last = r.history[-1]
    assert r.stalled and not r.converged and last["step"] == 0.0  # every halved step raised the energy
    assert last["full_movement"] > run["tol"]  # the mean has not settled
    _no_iteration(monkeypatch)
    again = karcher_mean(trees, checkpoint=tmp_path / "ck", **run)
    assert again.stalled and again.iterations == r.iterations and again.energies == r.energies  # none run again


def test_trees_of_different_sizes_in_one_padded_batch():
    from treegen.data import generate_trees

    batch = generate_trees("herb", n=5, seed=0, grid=(8, 8))  # 12 to 16 branches, padded with null slots
    assert len(set(batch.num_branches_per_tree().tolist())) > 1
    padded = karcher_mean(batch, iterations=2, progress=False, rotation="upright")
    compact = karcher_mean(batch.tree_list(), iterations=2, progress=False, rotation="upright")
    assert padded.energies == pytest.approx(compact.energies, rel=1e-9)
    assert padded.registered.batch_size == 5 and bool(padded.mean.mask.all())
    assert sequential_mean(batch, rotation="upright").batch_size == 1


@pytest.mark.parametrize("name", ["processes", "dask"])
def test_every_backend_gives_the_same_mean(copies, name):
    from treegen.parallel import get_backend

    if name == "dask":
        pytest.importorskip("distributed", reason="the dask backend needs dask and distributed (the test extra)")
    _, items = copies
    items = items[:3]
    here = karcher_mean(items, iterations=2, progress=False)
    with get_backend(name, workers=2) as backend:
        there = karcher_mean(items, iterations=2, progress=False, backend=backend)
    assert there.energies == pytest.approx(here.energies, rel=1e-6)
    if name == "processes":  # a name works as well as a backend
        named = karcher_mean(items, iterations=2, progress=False, backend={"name": name, "workers": 2})
        assert named.energies == pytest.approx(here.energies, rel=1e-6)
    assert torch.allclose(there.mean.points, here.mean.points, atol=1e-8)
