import os
import re

import numpy as np
import pytest
import torch

import treegen
from treegen.io.trees import TreeFileError

from conftest import make_batch


def _arrays(batch):
    return {
        "points": batch.points.float().numpy(),
        "parent": batch.parent.numpy(),
        "s": batch.s.float().numpy(),
        "mask": batch.mask.numpy(),
        "format": np.array("treegen-tree"),
        "version": np.array(1),
    }


def test_file_round_trip_is_exact(tmp_path):
    batch = make_batch(3, dtype=torch.float32)
    path = treegen.save(tmp_path / "trees.npz", batch)
    back = treegen.load(path)
    for name in ("points", "parent", "s", "mask"):
        assert torch.equal(getattr(back, name), getattr(batch, name)), name
    assert [p.name for p in tmp_path.iterdir()] == ["trees.npz"]


@pytest.mark.parametrize(
    "edit, message",
    [
        (lambda a: a.pop("mask"), r"missing key 'mask'"),
        (lambda a: a.pop("format"), r"missing key 'format'"),
        (lambda a: a.update(format=np.array("something-else")), r"format must be 'treegen-tree'"),
        (lambda a: a.update(version=np.array(99)), r"unknown version 99"),
        (lambda a: a.update(points=a["points"][0]), r"points must have 5 dimensions"),
        (lambda a: a.update(parent=a["parent"].astype(np.float32)), r"parent must have an integer dtype, got float32"),
        (lambda a: a.update(s=a["s"][:, :1]), r"s must have shape \(B, N\)"),
        (lambda a: a.update(s=a["s"] + 5), r"s must lie in \[0, 1\]"),
    ],
)
def test_malformed_files_are_rejected_naming_the_file(tmp_path, edit, message):
    arrays = _arrays(make_batch(2, dtype=torch.float32))
    edit(arrays)
    path = tmp_path / "bad.npz"
    np.savez(path, **arrays)
    with pytest.raises(TreeFileError, match=message) as info:
        treegen.load(path)
    assert str(path) in str(info.value)


def test_a_header_that_declares_more_than_the_file_holds_is_refused_before_allocating(tmp_path, monkeypatch):
    import io
    import zipfile

    path = treegen.save(tmp_path / "t.npz", make_batch(1, dtype=torch.float32))
    lying = tmp_path / "lying.npz"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(lying, "w", zipfile.ZIP_DEFLATED) as dst:
        for info in src.infolist():
            data = src.read(info)
            if info.filename == "points.npy":  # the same bytes under a header claiming 60 GiB
                header = io.BytesIO()
                np.lib.format.write_array_header_1_0(
                    header, {"descr": "<f4", "fortran_order": False, "shape": (1, 40000, 1000, 100, 4)})
                data = header.getvalue() + data[len(header.getvalue()):]
            dst.writestr(info.filename, data)
    with pytest.raises(TreeFileError, match=r"lying.npz: key 'points' declares an array of shape \(1, 40000, 1000, "
                                            r"100, 4\) \(59.6 GiB\), more than the .* it holds can give"):
        treegen.load(lying)
    monkeypatch.setenv("TREEGEN_MAX_ARRAY_BYTES", "1000")
    with pytest.raises(TreeFileError, match=r"t.npz: key '\w+' is an array of shape .* above the limit of 1000 bytes "
                                            r"\(set TREEGEN_MAX_ARRAY_BYTES to allow more\)"):
        treegen.load(path)
    monkeypatch.setenv("TREEGEN_MAX_ARRAY_BYTES", "1e12")
    assert treegen.load(path).batch_size == 1


def test_slot_counts_and_grids_beyond_the_limits_are_refused_from_the_header(tmp_path, monkeypatch):
    import treegen.io.trees

    path = treegen.save(tmp_path / "t.npz", make_batch(2, dtype=torch.float32))
    N, (H, W) = treegen.load(path).num_slots, treegen.load(path).grid_size

    def read_nothing(*args, **kwargs):
        raise AssertionError("the arrays were read before the layout's bounds were checked")

    monkeypatch.setattr(treegen.io.trees, "read_arrays", read_nothing)
    monkeypatch.setenv("TREEGEN_MAX_SLOTS", str(N - 1))
    with pytest.raises(TreeFileError, match=rf"t.npz: a tree of {N} branch slots is above the limit of {N - 1} "
                                            r"branch slots per tree \(set TREEGEN_MAX_SLOTS to allow more\)"):
        treegen.load(path)
    monkeypatch.setenv("TREEGEN_MAX_SLOTS", str(N))
    monkeypatch.setenv("TREEGEN_MAX_GRID_POINTS", str(H * W - 1))
    with pytest.raises(TreeFileError, match=rf"t.npz: grid {H} {W} \({H * W} points per branch\) is above the "
                                            "limit of"):
        treegen.load(path)
    monkeypatch.undo()
    assert treegen.load(path).num_slots == N  # at the bounds themselves: read


def test_members_compressed_without_a_bound_are_refused(tmp_path):
    import zipfile

    path = treegen.save(tmp_path / "t.npz", make_batch(1, dtype=torch.float32))
    bz = tmp_path / "bz.npz"
    with zipfile.ZipFile(path) as src, zipfile.ZipFile(bz, "w", zipfile.ZIP_BZIP2) as dst:
        for info in src.infolist():
            dst.writestr(info.filename, src.read(info))
    with pytest.raises(TreeFileError, match=r"bz.npz: key '\w+' is compressed with zip method 12; tree and model files "
                                            r"use deflate"):
        treegen.load(bz)


def test_coordinates_too_large_to_square_are_refused_naming_the_file(tmp_path):
    batch = make_batch(1, dtype=torch.float32)
    path = treegen.save(tmp_path / "huge.npz", batch.with_points(batch.points * 1e37))
    with pytest.raises(TreeFileError, match=r"huge.npz: points of tree 0, branch slot \d+ reach .*e\+3\d; coordinates beyond 1e\+15 overflow"):
        treegen.load(path)


def test_float64_trees_keep_their_dtype_and_values_in_a_file(tmp_path):
    batch = make_batch(2, dtype=torch.float64)
    back = treegen.load(treegen.save(tmp_path / "t64.npz", batch), dtype=None)
    assert back.dtype == torch.float64 and torch.equal(back.points, batch.points) and torch.equal(back.s, batch.s)
    half = batch.to(dtype=torch.float16)
    assert treegen.load(treegen.save(tmp_path / "t16.npz", half), dtype=None).dtype == torch.float32


def test_a_folder_or_a_bad_dtype_is_refused_by_name(tmp_path):
    path = treegen.save(tmp_path / "t.npz", treegen.example_tree(depth=1, grid=(5, 6)))
    with pytest.raises(IsADirectoryError, match=r": a folder, not a tree file \(treegen.TreeFolderDataset reads"):
        treegen.load(tmp_path)
    with pytest.raises(ValueError, match=r"dtype must be a floating-point torch dtype \(e.g. torch.float64\), got 'float64'"):
        treegen.load(path, dtype="float64")
    assert treegen.load(path, dtype=torch.float64).dtype == torch.float64
    assert treegen.load(path, dtype=None).dtype == torch.float32  # as stored


def test_pickled_content_is_refused(tmp_path):
    arrays = _arrays(make_batch(1, dtype=torch.float32))
    arrays["points"] = np.array([{"evil": 1}], dtype=object)
    path = tmp_path / "pickled.npz"
    np.savez(path, **arrays)
    with pytest.raises(TreeFileError, match=r"pickled\.npz: key 'points' holds pickled objects"):
        treegen.load(path)


@pytest.mark.parametrize("offset", [100, 1000, -400])
def test_damaged_files_are_refused_naming_the_file_and_key(tmp_path, offset):
    from treegen.models import ModelFileError, PCAGaussian

    batch = make_batch(3, dtype=torch.float32)
    good = treegen.save(tmp_path / "good.npz", batch)
    copies = treegen.TreeBatch.cat([batch[:1]] * 3)
    noise = torch.rand(copies.points.shape, generator=torch.Generator().manual_seed(0), dtype=copies.dtype)
    model = PCAGaussian(n_components=1).fit(copies.with_points(copies.points + 0.01 * noise))
    good_model = model.save(tmp_path / "model.npz")
    for src, error, load in ((good, TreeFileError, treegen.load), (good_model, ModelFileError, PCAGaussian.load)):
        raw = bytearray(src.read_bytes())
        raw[offset] ^= 0xFF  # a flipped byte inside one member: its CRC check fails when it is read
        bad = tmp_path / f"flipped_{src.name}"
        bad.write_bytes(bytes(raw))
        with pytest.raises(error, match=rf"flipped_{src.stem}\.npz: (key '[^']+' is damaged|not a treegen \.npz)"):
            load(bad)


def test_not_a_tree_file(tmp_path):
    path = tmp_path / "text.npz"
    path.write_text("hello")
    with pytest.raises(TreeFileError, match=r"text\.npz: not a treegen \.npz tree file \(not a NumPy \.npz archive\)$"):
        treegen.load(path)
    with open(tmp_path / "array.npz", "wb") as f:
        np.save(f, np.zeros(3))
    with pytest.raises(TreeFileError, match=r"array\.npz: not a treegen \.npz tree file \(a single \.npy array\)"):
        treegen.load(tmp_path / "array.npz")
    with pytest.raises(FileNotFoundError, match="no such tree file"):
        treegen.load(tmp_path / "missing.npz")


def test_files_get_the_mode_of_a_plain_open(tmp_path):
    batch = make_batch(1, dtype=torch.float32)
    old = os.umask(0o027)
    try:
        path = treegen.save(tmp_path / "new.npz", batch)
        assert path.stat().st_mode & 0o777 == 0o640  # 0666 less the umask, not mkstemp's 0600
        path.chmod(0o604)
        treegen.save(path, batch)
        assert path.stat().st_mode & 0o777 == 0o604  # a replaced file keeps its mode
    finally:
        os.umask(old)


def test_a_failed_save_leaves_nothing_behind(tmp_path, monkeypatch):
    batch = make_batch(1, dtype=torch.float32)
    treegen.save(tmp_path / "keep.npz", batch)
    before = (tmp_path / "keep.npz").read_bytes()

    def broken(f, **arrays):
        f.write(b"partial")
        raise RuntimeError("disk full")

    monkeypatch.setattr(np, "savez", broken)
    with pytest.raises(RuntimeError, match="disk full"):
        treegen.save(tmp_path / "new.npz", batch)
    with pytest.raises(RuntimeError, match="disk full"):
        treegen.save(tmp_path / "keep.npz", batch)
    assert sorted(os.listdir(tmp_path)) == ["keep.npz"]
    assert (tmp_path / "keep.npz").read_bytes() == before


@pytest.mark.parametrize("made_by", ["open", "mkdir"])
def test_an_interrupt_right_after_a_temporary_is_made_leaves_nothing(tmp_path, monkeypatch, made_by):
    # Ctrl-C lands just after the temporary file (or staging folder) exists, before the writer holds its name
    from treegen._atomic import atomic_write, staged_outputs

    real = getattr(os, made_by)

    def make_then_interrupt(*args, **kwargs):
        made = real(*args, **kwargs)
        if made_by == "open":
            os.close(made)
        raise KeyboardInterrupt

    (tmp_path / "keep").write_text("x")
    monkeypatch.setattr(os, made_by, make_then_interrupt)
    with pytest.raises(KeyboardInterrupt):
        if made_by == "open":
            with atomic_write(tmp_path / "new.npz") as f:
                f.write(b"data")
        else:
            with staged_outputs(tmp_path, lambda name: False) as stage:
                (stage / "a.txt").write_text("a")
    monkeypatch.undo()
    assert sorted(os.listdir(tmp_path)) == ["keep"]


def test_long_names_and_unwritable_targets(tmp_path):
    batch = make_batch(1, dtype=torch.float32)
    from treegen._atomic import temp_prefix

    long = tmp_path / ("t" * 251 + ".npz")  # 255 bytes, the usual limit of a name
    treegen.save(long, batch)
    # two long names with one start get temporary names that no cleanup of the other matches
    a, b = temp_prefix("m" * 100 + "1.npy"), temp_prefix("m" * 100 + "2.npy")
    assert not a.startswith(b) and not b.startswith(a) and len(a) < 100
    assert torch.equal(treegen.load(long).points, batch.points)
    (tmp_path / "folder.npz").mkdir()
    with pytest.raises(OSError, match=rf"cannot write {re.escape(str(tmp_path / 'folder.npz'))}: "):
        treegen.save(tmp_path / "folder.npz", batch)
    (tmp_path / "file").write_text("x")
    file = re.escape(str(tmp_path / "file"))
    with pytest.raises(OSError, match=rf"cannot write {file}/trees.npz: {file} exists and is not a folder$"):
        treegen.save(tmp_path / "file" / "trees.npz", batch)
    with pytest.raises(OSError, match=rf"cannot write {file}/a/t.npz: {file} exists and is not a folder \(wanted the folder {file}/a\)"):
        treegen.save(tmp_path / "file" / "a" / "t.npz", batch)
    (tmp_path / "gone").symlink_to(tmp_path / "nowhere")
    with pytest.raises(OSError, match=rf"cannot write {re.escape(str(tmp_path / 'gone'))}/t.npz: .*gone is a link to nothing$"):
        treegen.save(tmp_path / "gone" / "t.npz", batch)
    (tmp_path / "gone").unlink()
    assert sorted(p.name for p in tmp_path.iterdir()) == sorted([long.name, "folder.npz", "file"])
