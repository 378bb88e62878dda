"""Tree meshes: closed outward tubes per branch, and atomic mesh files."""

from __future__ import annotations

import os

import numpy as np
import pytest
import torch
import trimesh

import treegen
from treegen import TreeBatch
from treegen.io.mesh import (
    Z_UP_TO_Y_UP,
    branch_colors,
    export_mesh,
    grid_faces,
    tree_to_mesh,
)

GRID = (8, 6)  # small and H != W, so a swapped axis would show


def with_null_slot(trees: TreeBatch, at: int) -> TreeBatch:
    """``trees`` (B = 1) with a null slot inserted at ``at`` (mask False, zero points, parent 0)."""
    p, par, s = trees.points[0], trees.parent[0], trees.s[0]
    H, W = trees.grid_size
    # Slots at or after ``at`` move one down, and so do parents pointing there.
    par = torch.where(par >= at, par + 1, par)
    points = torch.cat([p[:at], p.new_zeros(1, H, W, 3), p[at:]])[None]
    parent = torch.cat([par[:at], par.new_zeros(1), par[at:]])[None]
    s = torch.cat([s[:at], s.new_zeros(1), s[at:]])[None]
    mask = torch.ones(points.shape[:2], dtype=torch.bool)
    mask[0, at] = False
    return TreeBatch(points, parent, s, mask)


@pytest.fixture(params=["example", "null_slot"])
def tree(request) -> TreeBatch:
    t = treegen.example_tree(grid=GRID)
    return t if request.param == "example" else with_null_slot(t, 3)


def nearest_distance(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """For each row of ``a (n,3)``, distance to the nearest row of ``b (m,3)``."""
    return np.sqrt(((a[:, None, :] - b[None, :, :]) ** 2).sum(-1).min(1))


def test_null_slot_fixture_is_valid():
    t = with_null_slot(treegen.example_tree(grid=GRID), 3)
    assert not bool(t.mask[0, 3]) and bool(t.mask.sum() == treegen.example_tree(grid=GRID).num_slots)
    assert float(t.points[0, 3].abs().sum()) == 0.0


def test_counts_and_layout(tree):
    H, W = tree.grid_size
    mesh = tree_to_mesh(tree)
    R = int(tree.mask.sum())
    assert len(mesh.vertices) == R * (H * W + 2)
    assert len(mesh.faces) == R * (2 * (H - 1) * W + 2 * W)
    assert len(grid_faces(H, W)) == 2 * (H - 1) * W + 2 * W
    slots = torch.nonzero(tree.mask[0]).flatten().tolist()
    assert mesh.metadata["branch_slots"] == slots
    # Grid vertices of the r-th real branch are its points, in (ring, point) order.
    per = H * W + 2
    for r, k in enumerate(slots):
        got = mesh.vertices[r * per : r * per + H * W]
        np.testing.assert_allclose(got, tree.points[0, k].reshape(-1, 3).double().numpy(), atol=1e-6)
    # Every face is tagged with its branch slot.
    branch = mesh.face_attributes["branch"]
    assert branch.shape == (len(mesh.faces),)
    assert sorted(set(branch.tolist())) == slots


def test_one_watertight_outward_component_per_branch(tree):
    mesh = tree_to_mesh(tree)
    R = int(tree.mask.sum())
    assert mesh.is_watertight and mesh.is_winding_consistent
    assert len(mesh.split(only_watertight=False)) == R
    branch = mesh.face_attributes["branch"]
    for k in torch.nonzero(tree.mask[0]).flatten().tolist():
        part = mesh.submesh([np.nonzero(branch == k)[0]], append=True)
        assert part.is_watertight, f"branch {k} is not closed"
        assert part.is_winding_consistent, f"branch {k} has inconsistent winding"
        assert part.volume > 0, f"branch {k} has normals pointing in (volume {part.volume})"


def test_full_resolution_example_is_watertight():
    mesh = tree_to_mesh(treegen.example_tree())
    assert mesh.is_watertight and mesh.volume > 0


def test_index_picks_tree():
    batch = TreeBatch.cat([treegen.example_tree(grid=GRID), treegen.example_tree(grid=GRID, depth=2, seed=3)])
    assert len(tree_to_mesh(batch, 1).vertices) == int(batch.mask[1].sum()) * (GRID[0] * GRID[1] + 2)
    np.testing.assert_allclose(tree_to_mesh(batch, -1).vertices, tree_to_mesh(batch, 1).vertices)
    with pytest.raises(IndexError, match="index must be in"):
        tree_to_mesh(batch, 2)
    with pytest.raises(TypeError, match="trees must be a TreeBatch"):
        tree_to_mesh(batch.points)


def test_colors(tree):
    H, W = tree.grid_size
    N, per = tree.num_slots, H * W + 2
    real = tree.mask[0].numpy()
    for mode in ("depth", "branch"):
        pal = branch_colors(tree, 0, by=mode)
        assert pal.shape == (N, 4) and pal.dtype == np.uint8
        vc = tree_to_mesh(tree, colors=mode).visual.vertex_colors
        np.testing.assert_array_equal(vc, np.repeat(pal[real], per, axis=0))
    depth = branch_colors(tree, 0, by="depth")
    assert len({tuple(c) for c in depth[real]}) == tree.max_depth() + 1

    floats = np.linspace(0, 1, N * 3).reshape(N, 3)
    vc = tree_to_mesh(tree, colors=floats).visual.vertex_colors
    np.testing.assert_array_equal(vc[:, :3], np.repeat(np.round(floats * 255).astype(np.uint8)[real], per, 0))
    assert (vc[:, 3] == 255).all()
    ints = np.full((N, 4), 200, dtype=np.int64)
    assert (tree_to_mesh(tree, colors=ints).visual.vertex_colors == 200).all()

    with pytest.raises(ValueError, match=r"colors must have shape \(N, 3\) or \(N, 4\)"):
        tree_to_mesh(tree, colors=np.zeros((N + 1, 3)))
    with pytest.raises(ValueError, match=r"colors must lie in"):
        tree_to_mesh(tree, colors=np.full((N, 3), 300))
    with pytest.raises(ValueError, match="colors must be one of"):
        tree_to_mesh(tree, colors="rainbow")
    with pytest.raises(ValueError, match="by must be one of"):
        branch_colors(tree, 0, by="size")


@pytest.mark.parametrize("suffix", [".obj", ".ply", ".glb", ".stl", ".off"])
def test_export_round_trip(tree, tmp_path, suffix):
    mesh = tree_to_mesh(tree)
    path = export_mesh(tree, tmp_path / f"tree{suffix}", colors="depth")
    assert path == tmp_path / f"tree{suffix}" and path.is_file()
    loaded = trimesh.load(path, force="mesh")
    if suffix == ".glb":  # glTF is +Y up: the tree's +z is the file's +y
        assert np.allclose(loaded.vertices[:, 1].max(), mesh.vertices[:, 2].max(), atol=1e-5)
        loaded.apply_transform(np.linalg.inv(Z_UP_TO_Y_UP))
    # Formats may reorder or merge vertices: compare the point sets both ways.
    scale = float(np.abs(mesh.vertices).max())
    assert nearest_distance(mesh.vertices, loaded.vertices).max() <= 1e-5 * scale
    assert nearest_distance(loaded.vertices, mesh.vertices).max() <= 1e-5 * scale
    assert len(loaded.faces) == len(mesh.faces)
    assert [p.name for p in tmp_path.iterdir()] == [path.name]  # no temp file left


@pytest.mark.parametrize("suffix", [".obj", ".off"])
def test_text_formats_keep_a_tiny_tree(tmp_path, suffix):
    tiny = treegen.example_tree(depth=2, grid=(8, 8), dtype=torch.float64)
    tiny = tiny.with_points(tiny.points * 1e-6)
    want = tree_to_mesh(tiny).vertices
    back = trimesh.load(export_mesh(tiny, tmp_path / f"t{suffix}"), force="mesh", process=False).vertices
    size = np.ptp(want, axis=0).max()
    assert np.abs(np.sort(back, 0) - np.sort(want, 0)).max() < 1e-6 * size  # 8 fixed decimals erred by 0.5% of it


def test_float32_formats_warn_of_a_tree_far_from_the_origin(tmp_path):
    far = treegen.example_tree(depth=2, grid=(8, 8), dtype=torch.float64)
    far = far.with_points(far.points + 1e6)
    with pytest.warns(UserWarning, match=r"PLY stores float32 coordinates, which round this tree .* move it near the origin"):
        export_mesh(far, tmp_path / "far.ply")
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        export_mesh(far, tmp_path / "far.obj")  # text keeps the digits


def test_export_file_type_overrides_suffix(tree, tmp_path):
    path = export_mesh(tree, tmp_path / "tree.bin", file_type="ply")
    assert path.read_bytes().startswith(b"ply")


def test_unknown_suffix(tree, tmp_path):
    with pytest.raises(ValueError, match=r"path must end in one of .*'\.glb'.*got '.*tree\.fbx'"):
        export_mesh(tree, tmp_path / "tree.fbx")
    with pytest.raises(ValueError, match=r"file_type must be one of .*got 'fbx'"):
        export_mesh(tree, tmp_path / "tree.obj", file_type="fbx")
    assert list(tmp_path.iterdir()) == []


def _raise(*args, **kwargs):
    raise OSError("simulated failure")


@pytest.mark.parametrize("target", ["exporter", "rename"])
def test_failed_write_leaves_nothing(tree, tmp_path, monkeypatch, target):
    if target == "exporter":
        monkeypatch.setattr(trimesh.Trimesh, "export", _raise)
    else:
        monkeypatch.setattr(os, "replace", _raise)  # fails after the temp file is fully written
    with pytest.raises(OSError, match="simulated failure"):
        export_mesh(tree, tmp_path / "tree.ply")
    assert list(tmp_path.iterdir()) == []


def test_lazy_attributes():
    assert treegen.tree_to_mesh is tree_to_mesh
    assert treegen.export_mesh is export_mesh


def test_tube_arrays_are_the_mesh_s_and_their_normals_point_out_like_the_smooth_shading_s():
    from treegen.io.mesh import tube_arrays

    tree = treegen.data.generate_trees("shrub", n=1, seed=3, grid=(16, 12), max_branches=10, dtype=torch.float64)
    mesh = tree_to_mesh(tree, 0, colors="depth")
    tubes = tube_arrays(tree, 0, colors="depth", normals=True)
    np.testing.assert_array_equal(tubes["vertices"], mesh.vertices)
    np.testing.assert_array_equal(tubes["faces"], mesh.faces)
    np.testing.assert_array_equal(tubes["colors"], mesh.visual.vertex_colors)
    n = tubes["normals"]
    np.testing.assert_allclose(np.linalg.norm(n, axis=1), 1.0, atol=1e-12)
    H, W = tree.grid_size
    side = (np.arange(len(n)) % (H * W + 2)) < H * W  # the cap centres face along the axis instead
    inner = side & ~np.isin(np.arange(len(n)) % (H * W + 2) // W, [0, H - 1])  # not on an end ring
    cosine = np.einsum("ij,ij->i", n, mesh.vertex_normals)
    assert float(np.median(cosine[inner])) > 0.999 and float(cosine[inner].min()) > 0.9
