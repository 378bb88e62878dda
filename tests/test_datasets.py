"""Datasets, collation, DataLoader workers, and the ``treegen generate`` command."""

import json

import numpy as np
import pytest
import torch
from torch.utils.data import DataLoader

import treegen
from treegen import TreeBatch
from treegen.cli import main
from treegen.data import SPECIES, generate_tree, generate_trees, tree_seed
from treegen.datasets import SpeciesDataset, TreeFolderDataset, collate_trees
from treegen.io.trees import TreeFileError


def same_trees(a: TreeBatch, b: TreeBatch) -> bool:
    return all(torch.equal(x, y) for x, y in ((a.points, b.points), (a.parent, b.parent), (a.s, b.s), (a.mask, b.mask)))


def loop_batches(ds, batch_size):
    starts = range(0, len(ds), batch_size)
    return [collate_trees([ds[i] for i in range(k, min(len(ds), k + batch_size))]) for k in starts]


# ------------------------------------------------------------ species data
def test_species_dataset_item_i_is_the_tree_of_seed_i():
    ds = SpeciesDataset("herb", n=5, seed=3, grid=(6, 8))
    assert len(ds) == 5
    for i in (0, 4):
        assert same_trees(ds[i], generate_tree("herb", tree_seed(3, i), grid=(6, 8)))
    assert same_trees(ds[-1], ds[4])
    assert same_trees(ds[2], generate_trees("herb", 4, seed=3, grid=(6, 8)).tree_list()[2])
    with pytest.raises(IndexError, match="index 5 is out of range for a dataset of 5 trees"):
        ds[5]
    with pytest.raises(ValueError, match="n must be an integer >= 1, got 0"):
        SpeciesDataset("herb", n=0, seed=0)
    with pytest.raises(ValueError, match="unknown species 'fern'; valid names"):
        SpeciesDataset("fern", n=2, seed=0)
    with pytest.raises(ValueError, match="seed must be an integer >= 0"):
        SpeciesDataset("herb", n=2, seed=-3)


def test_dataloader_workers_give_the_single_process_batches():
    ds = SpeciesDataset("shrub", n=7, seed=11, grid=(6, 6), max_branches=40)
    loader = DataLoader(ds, batch_size=4, num_workers=2, collate_fn=collate_trees)
    got = list(loader)
    want = loop_batches(ds, 4)
    assert [len(b) for b in got] == [4, 3]
    assert all(same_trees(g, w) for g, w in zip(got, want))
    assert all(same_trees(g, w) for g, w in zip(list(loader), want))  # the next epoch is the same


def test_collate_pads_to_the_largest_tree_and_checks_its_items():
    items = [generate_tree("herb", s, grid=(5, 6)) for s in range(3)]
    batch = collate_trees(items)
    assert batch.num_slots == max(t.num_slots for t in items)
    assert batch.num_branches_per_tree().tolist() == [t.num_slots for t in items]
    assert same_trees(batch.tree_list()[2], items[2])
    with pytest.raises(ValueError, match="items must hold at least one TreeBatch"):
        collate_trees([])
    with pytest.raises(TypeError, match="items\\[1\\] must be a TreeBatch, got int"):
        collate_trees([items[0], 3])


def test_dataloader_without_collate_fn_pads_trees_and_collates_labels_beside_them():
    labelled = SpeciesDataset("herb", n=6, seed=2, grid=(5, 6), transform=lambda t: (t, t.num_slots))
    want = loop_batches(SpeciesDataset("herb", n=6, seed=2, grid=(5, 6)), 4)
    for workers in (0, 2):
        got = list(DataLoader(labelled, batch_size=4, num_workers=workers))  # torch's default collate
        assert [len(trees) for trees, _ in got] == [4, 2]
        for (trees, labels), w in zip(got, want):
            assert same_trees(trees, w)
            assert torch.equal(labels, w.num_branches_per_tree())
    ds = SpeciesDataset("herb", n=3, seed=2, grid=(5, 6))
    (plain,) = list(DataLoader(ds, batch_size=3))
    assert isinstance(plain, TreeBatch) and same_trees(plain, collate_trees([ds[i] for i in range(3)]))


def test_a_fixed_slot_count_from_the_collate_or_the_dataset():
    items = [generate_tree("herb", s, grid=(5, 6)) for s in range(4)]
    largest = max(t.num_slots for t in items)
    batch = collate_trees(items, pad_to=largest + 5)
    assert batch.num_slots == largest + 5 and same_trees(batch, collate_trees(items).pad_to(largest + 5))
    trees, labels = collate_trees([(t, i) for i, t in enumerate(items)], pad_to=40)
    assert trees.num_slots == 40 and labels.tolist() == [0, 1, 2, 3]
    from collections import namedtuple

    Pair = namedtuple("Pair", "source target")
    pair = collate_trees([Pair(t, t) for t in items], pad_to=40)  # every tree field padded; the namedtuple kept
    assert isinstance(pair, Pair) and pair.source.num_slots == pair.target.num_slots == 40
    with pytest.raises(ValueError, match=f"pad_to=2 is smaller than the slot count of items\\[\\d\\]: {largest}"):
        collate_trees(items, pad_to=2)
    with pytest.raises(ValueError, match="pad_to must be an integer >= 1 .* got 0"):
        collate_trees(items, pad_to=0)
    with pytest.raises(TypeError, match="items\\[1\\] must be a tuple of 2 fields like items\\[0\\]"):
        collate_trees([(items[0], 0), items[1]])
    ds = SpeciesDataset("herb", n=4, seed=0, grid=(5, 6), num_slots=48)
    assert {ds[i].num_slots for i in range(4)} == {48}
    assert same_trees(ds[1], SpeciesDataset("herb", n=4, seed=0, grid=(5, 6))[1].pad_to(48))
    assert {b.num_slots for b in DataLoader(ds, batch_size=3)} == {48}
    with pytest.raises(ValueError, match="item 0 has \\d+ slots, more than the dataset's num_slots=1"):
        SpeciesDataset("herb", n=2, seed=0, grid=(5, 6), num_slots=1)[0]
    with pytest.raises(ValueError, match="num_slots must be an integer >= 1 or None, got 2.5"):
        SpeciesDataset("herb", n=2, seed=0, num_slots=2.5)
    with pytest.raises(TypeError, match="transform must be callable .* got int"):
        SpeciesDataset("herb", n=2, seed=0, transform=3)


def test_a_tree_batch_in_a_checkpoint_loads_with_weights_only_and_is_checked(tmp_path):
    trees = collate_trees([generate_tree("herb", s, grid=(5, 6)) for s in range(2)])
    path = tmp_path / "ckpt.pt"
    torch.save({"trees": trees, "step": 3}, path)
    back = torch.load(path, weights_only=True)  # no safe_globals needed
    assert back["step"] == 3 and same_trees(back["trees"], trees)
    bad = TreeBatch(trees.points, trees.parent, trees.s, trees.mask, validate=False)
    bad.parent = trees.parent.to(torch.float32)  # the structure is checked on loading
    torch.save({"trees": bad}, path)
    with pytest.raises(Exception, match=r"a pickled TreeBatch: parent must have dtype torch.int64, got torch.float32"):
        torch.load(path, weights_only=True)
    import copy

    empty = TreeBatch(trees.points[:, :0], trees.parent[:, :0], trees.s[:, :0], trees.mask[:, :0], validate=False)
    assert copy.deepcopy(empty).num_slots == 0  # a copy of any batch works, unusual ones included


# ------------------------------------------------------------- folder data
@pytest.fixture
def folder(tmp_path):
    three = generate_trees("herb", 3, seed=0, grid=(5, 6))  # padded: null slots in the shorter trees
    one = generate_tree("shrub", 1, grid=(5, 6), max_branches=30)
    treegen.save(tmp_path / "a.npz", three)
    treegen.save(tmp_path / "b.npz", one)
    return tmp_path, three, one


def test_folder_dataset_gives_one_item_per_tree(folder):
    path, three, one = folder
    ds = TreeFolderDataset(path)
    assert len(ds) == 4 and ds.counts == [3, 1]
    for j in range(3):
        assert same_trees(ds[j], three[j])
        assert ds.locate(j) == (path / "a.npz", j)
    assert same_trees(ds[3], one) and same_trees(ds[-1], one)
    compact = TreeFolderDataset(path, compact=True)
    for j in range(3):
        assert same_trees(compact[j], three.tree_list()[j])
        assert compact[j].mask.all()
    assert TreeFolderDataset(path, dtype=torch.float64)[0].dtype == torch.float64
    with pytest.raises(IndexError, match="index 4 is out of range for a dataset of 4 trees"):
        ds[4]


def test_folder_dataset_in_dataloader_workers(folder):
    path, _, _ = folder
    ds = TreeFolderDataset(path)
    got = list(DataLoader(ds, batch_size=3, num_workers=2, collate_fn=collate_trees))
    want = loop_batches(ds, 3)
    assert [len(b) for b in got] == [3, 1]
    assert all(same_trees(g, w) for g, w in zip(got, want))


def test_folder_dataset_errors_name_the_folder_or_the_file(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing' does not exist"):
        TreeFolderDataset(tmp_path / "missing")
    (tmp_path / "plain").write_text("a file")
    with pytest.raises(FileNotFoundError, match="plain' is not a folder"):
        TreeFolderDataset(tmp_path / "plain")
    (tmp_path / "plain").unlink()
    with pytest.raises(ValueError, match=r"no tree files match '\*.npz' in folder .*" + tmp_path.name):
        TreeFolderDataset(tmp_path)
    (tmp_path / "bad.npz").write_text("not a zip archive")
    with pytest.raises(TreeFileError, match=r"bad.npz: not a treegen .npz tree file"):
        TreeFolderDataset(tmp_path)
    (tmp_path / "bad.npz").unlink()
    np.savez(tmp_path / "other.npz", points=np.zeros(3))
    with pytest.raises(TreeFileError, match=r"other.npz: missing key 'mask'"):
        TreeFolderDataset(tmp_path)
    (tmp_path / "other.npz").unlink()
    np.savez(tmp_path / "fake.npz", mask=np.ones((1, 2), bool), points=np.zeros(3))
    ds = TreeFolderDataset(tmp_path)  # the header looks right; the full check comes on load
    with pytest.raises(TreeFileError, match=r"fake.npz: missing key"):
        ds[0]


# ----------------------------------------------------------------- the CLI
def test_generate_writes_files_that_load_back(tmp_path, capsys):
    out = tmp_path / "trees"
    args = ["generate", "--species", "shrub", "-n", "3", "--seed", "5", "--out", str(out), "--grid", "6", "8", "--json"]
    assert main(args) == 0
    payload = json.loads(capsys.readouterr().out)
    files = sorted(out.glob("*.npz"))
    assert [f.name for f in files] == ["shrub_0000.npz", "shrub_0001.npz", "shrub_0002.npz"]
    assert payload["files"] == [str(f) for f in files] and payload["grid"] == [6, 8]
    for i, f in enumerate(files):
        tree = treegen.load(f)
        assert same_trees(tree, generate_tree("shrub", tree_seed(5, i), grid=(6, 8)))
        assert payload["branches"][i] == tree.num_slots
    assert len(TreeFolderDataset(out)) == 3
    assert main(["generate", "--species", "conifer", "-n", "2", "--out", str(tmp_path / "c"), "--grid", "4", "4",
                 "--max-branches", "7", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["branches"] == [7, 7]


def test_generate_list_and_errors(tmp_path, capsys):
    assert main(["generate", "--list"]) == 0
    text = capsys.readouterr().out
    for name, params in SPECIES.items():
        assert f"{name}  " in text and params.description in text
    assert main(["generate", "--list", "--json"]) == 0
    assert set(json.loads(capsys.readouterr().out)["species"]) == set(SPECIES)
    assert main(["generate", "--species", "oak", "--out", str(tmp_path)]) == 2
    err = capsys.readouterr().err
    assert "unknown species 'oak'; valid names: conifer, broadleaf, shrub, weeping, herb, benchmark" in err
    assert main(["generate", "--species", "herb"]) == 2
    assert "--out is required" in capsys.readouterr().err
    with pytest.raises(SystemExit, match="2"):
        main(["generate", "--species", "herb", "-n", "0", "--out", str(tmp_path)])
    assert "argument -n: expected an integer >= 1, got '0'" in capsys.readouterr().err
    assert not list(tmp_path.iterdir())
