import json
import warnings
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

import treegen
from treegen import TreeBatch
from treegen.cli import main
from treegen.data.tubes import tube_surface
from treegen.geometry import interpolate_axis
from treegen.io.mesh import Z_UP_TO_Y_UP, tree_to_mesh
from treegen.io.mesh_import import MeshImportError, load_parts, mesh_to_tree, parts_to_tree
from treegen.io.raycast import TriangleIndex
from treegen.io.swc import Skeleton, read_swc, skeleton_to_tree, tree_paths, tree_to_skeleton, write_swc
from treegen.metrics import representation_error

DATA = Path(__file__).parent / "data"
NEURON_MESH = DATA / "neuron_1734350788.obj"
NEURON_SWC = DATA / "neuron_1734350788.swc"


def lobed_tube(H=96, W=96):
    """One branch: a tapering, elliptic and lobed section along a circular-arc axis (uniform in arc length)."""
    u = np.linspace(0.0, 1.0, H)
    v = 2 * np.pi * np.arange(W) / W
    th = 1.2 * u
    axis = np.stack([2 * (1 - np.cos(th)), 0.3 * u, 2 * np.sin(th)], 1)
    radius = 0.3 * (1 - 0.4 * u)[:, None] * (1 + 0.3 * np.cos(2 * v)[None] + 0.08 * np.cos(5 * v + 2 * u[:, None]))
    surf = tube_surface(axis, radius)
    return TreeBatch(torch.tensor(surf)[None, None], torch.tensor([[-1]]), torch.zeros(1, 1, dtype=torch.float64))


def y_tree(H=64, W=64):
    """A trunk with two elliptic children leaving near its tip (ground truth of a Y-shaped mesh)."""
    u = np.linspace(0.0, 1.0, H)
    v = 2 * np.pi * np.arange(W) / W
    trunk_axis = np.stack([np.zeros(H), np.zeros(H), 3 * u], 1)
    trunk = tube_surface(trunk_axis, 0.35 * (1 + 0.15 * np.cos(2 * v))[None].repeat(H, 0))
    surfs, parents, ss = [trunk], [-1], [0.0]
    for sign in (1, -1):
        s = 0.85
        base = np.array([0.0, 0.0, 3 * s])
        d = np.array([sign * np.sin(0.7), 0.0, np.cos(0.7)])
        axis = base + 2.0 * u[:, None] * d
        r = 0.22 * (1 - 0.3 * u)[:, None] * (1 + 0.2 * np.cos(2 * v + 1.0))[None]
        surf = tube_surface(axis, r)
        surf = surf - surf[0].mean(0) + base  # base centroid on the trunk axis
        surfs.append(surf)
        parents.append(0)
        ss.append(s)
    return TreeBatch(torch.tensor(np.stack(surfs))[None], torch.tensor([parents]), torch.tensor([ss], dtype=torch.float64))


def welded(tree: TreeBatch) -> trimesh.Trimesh:
    """The mesh of a tree with the parts of each tube that lie inside another tube removed (a union with seams)."""
    mesh = tree_to_mesh(tree)
    pts = tree.points[0].numpy()
    axis = pts.mean(2)
    rad = np.linalg.norm(pts - axis[:, :, None], axis=3).mean(2)
    c = mesh.triangles_center
    branch = mesh.face_attributes["branch"]
    inside = np.zeros(len(c), bool)
    for b in range(len(axis)):
        a0, a1 = axis[b, :-1], axis[b, 1:]
        ab = a1 - a0
        w = (np.einsum("fsc,sc->fs", c[:, None] - a0[None], ab) / (ab * ab).sum(1)).clip(0, 1)
        d = np.linalg.norm(c[:, None] - (a0[None] + w[..., None] * ab[None]), axis=2)
        k = d.argmin(1)
        r = rad[b, k] * 0.97
        inside |= (branch != b) & (d[np.arange(len(c)), k] < r)
    return trimesh.Trimesh(mesh.vertices, mesh.faces[~inside], process=False)


def outward(tree: TreeBatch) -> float:
    """Share of grid cells whose F_u x F_v points away from the ring centroid."""
    p = tree.points[0].to(torch.float64)
    ax = p.mean(2)
    n = torch.cross(p[:, 1:, :-1] - p[:, :-1, :-1], p[:, :-1, 1:] - p[:, :-1, :-1], dim=-1)
    return float(((n * (p[:, :-1, :-1] - ax[:, :-1, None])).sum(-1) > 0).double().mean())


def attached_exactly(tree: TreeBatch) -> float:
    axis = tree.medial_axis()[0].to(torch.float64)
    kids = torch.nonzero(tree.parent[0] >= 0).flatten()
    target = interpolate_axis(axis[tree.parent[0, kids]], tree.s[0, kids].to(torch.float64))
    return float((axis[kids, 0] - target).norm(dim=-1).max())


def test_lobed_tube_is_recovered_and_beats_the_skeleton_baseline():
    truth = lobed_tube()
    mesh = tree_to_mesh(truth)
    skel = tree_paths(truth)
    tree, report = mesh_to_tree(mesh, skel, grid=(32, 32), smooth=0, dtype=torch.float64)
    assert report.refused == 0
    # every grid point lies on the mesh, rings normal to the axis, outward
    d = TriangleIndex(mesh.vertices, mesh.faces).closest(tree.points[0, 0].reshape(-1, 3).numpy())[0]
    assert d.max() < 1e-9
    assert outward(tree) == 1.0
    ours = representation_error(mesh, tree, samples=6000)
    base = representation_error(mesh, skeleton_to_tree(skel, grid=(32, 32), smooth=0, dtype=torch.float64), samples=6000)
    assert ours["mean"] < 0.1 * base["mean"]
    assert ours["mean"] < 2e-3 and ours["max"] < 0.05  # the 32x32 grid's own discretisation of the lobes


def test_y_mesh_refuses_the_other_branches_at_the_junction():
    truth = y_tree()
    skel = tree_paths(truth)
    for mesh in (tree_to_mesh(truth), welded(truth)):
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            tree, report = mesh_to_tree(mesh, skel, grid=(24, 24), smooth=0, dtype=torch.float64)
        assert tree.parent[0].tolist() == [-1, 0, 0]
        assert report.foreign[0] > 0 and report.filled_ring[0] > 0  # the trunk's rings where the children leave
        if mesh is not None and len(mesh.faces) < len(tree_to_mesh(truth).faces):  # welded: the bases inside are filled
            assert report.filled_u[1:].min() > 0
        assert attached_exactly(tree) < 1e-12
        assert outward(tree) > 0.95  # a few cells fold where a child leaves the trunk's wall
        ours = representation_error(mesh, tree, samples=5000)
        base = representation_error(mesh, skeleton_to_tree(skel, grid=(24, 24), smooth=0, dtype=torch.float64), samples=5000)
        assert ours["mean"] < 0.5 * base["mean"] and ours["mean"] < 3e-3


def test_example_tree_mesh_round_trip_keeps_the_hierarchy():
    truth = treegen.example_tree(grid=(40, 40), dtype=torch.float64)
    mesh = tree_to_mesh(truth)
    tree, report = mesh_to_tree(mesh, tree_paths(truth), grid=(24, 24), smooth=0, dtype=torch.float64)
    assert tree.parent.tolist() == truth.parent.tolist()
    assert attached_exactly(tree) < 1e-12
    assert outward(tree) > 0.99
    ours = representation_error(mesh, tree, samples=5000)
    base = representation_error(mesh, skeleton_to_tree(tree_paths(truth), grid=(24, 24), smooth=0), samples=5000)
    assert ours["mean"] < 0.5 * base["mean"]


def test_a_skeleton_that_leaves_the_mesh_is_an_error_or_a_warning_with_the_count():
    truth = lobed_tube(H=48, W=48)
    mesh = tree_to_mesh(truth)
    skel = tree_to_skeleton(truth)
    away = Skeleton.from_arrays(skel.xyz + [5.0, 0, 0], skel.radius, skel.parent)
    with pytest.raises(MeshImportError, match=r"the mesh and the skeleton do not fit: the surface lies a median [\d.]+ skeleton radii"):
        mesh_to_tree(mesh, away, grid=(16, 16), recenter=False)
    branching = treegen.example_tree(grid=(24, 24), dtype=torch.float64)
    scaled = tree_to_mesh(branching)
    scaled.apply_scale(8.0)  # a mesh in other units than its skeleton, the root at the origin
    with pytest.raises(MeshImportError, match=r"do not fit: the surface lies a median [\d.]+ skeleton radii"):
        mesh_to_tree(scaled, tree_to_skeleton(branching), grid=(16, 16))
    # the last third of the skeleton sticks out of the tube's end
    xyz = skel.xyz.copy()
    tail = np.arange(len(xyz)) > 0.6 * len(xyz)
    xyz[tail] += (np.arange(tail.sum()) + 1)[:, None] * (xyz[-1] - xyz[-2]) * 1.5
    longer = Skeleton.from_arrays(xyz, skel.radius, skel.parent)
    with pytest.warns(UserWarning, match=r"\d+ of 256 rays \(\d+\.\d%\) found no surface around the axis \(\d+ rings mostly outside"):
        tree, report = mesh_to_tree(mesh, longer, grid=(16, 16), recenter=False)
    assert 0 < report.missed.sum() < 128 and report.outside_rings.sum() > 0
    assert outward(tree) > 0.95


def test_recentering_moves_a_grazing_skeleton_inside():
    truth = lobed_tube(H=48, W=48)
    mesh = tree_to_mesh(truth)
    skel = tree_to_skeleton(truth)
    k = np.arange(skel.num_nodes)
    bump = np.sin(np.pi * ((k - 0.3 * len(k)) / (0.4 * len(k))).clip(0, 1)) * 1.4  # the middle 40% bulges out
    off = Skeleton.from_arrays(skel.xyz + (bump * skel.radius)[:, None] * np.array([0.0, 1.0, 0.0]), skel.radius, skel.parent)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        _, plain = mesh_to_tree(mesh, off, grid=(16, 16), recenter=False)
        tree, moved = mesh_to_tree(mesh, off, grid=(16, 16), recenter=True)
    assert moved.missed.sum() < 0.25 * plain.missed.sum()
    assert moved.extra["recentered_rings"] > 0
    assert outward(tree) > 0.95
    with pytest.warns(UserWarning, match=r"\d+ of 16 rings \([\d.]+%\) lay outside the mesh and were moved into it"):
        mesh_to_tree(mesh, off, grid=(16, 16), recenter=True)
    # most of a skeleton outside its mesh does not fit it, even where every ring could be moved back in
    beside = Skeleton.from_arrays(skel.xyz + (1.2 * skel.radius)[:, None] * np.array([0.0, 1.0, 0.0]), skel.radius, skel.parent)
    with pytest.raises(MeshImportError, match=r"the skeleton leaves the mesh: \d+ of 16 rings .* had to be moved into it"):
        mesh_to_tree(mesh, beside, grid=(16, 16), recenter=True)


def split_tree_mesh(truth):
    """Per-branch components (tree_to_mesh does not weld branches)."""
    return tree_to_mesh(truth)


def match_branches(result: TreeBatch, truth: TreeBatch) -> np.ndarray:
    """For each result branch, the truth branch whose medial axis its ring centroids follow."""
    a = result.medial_axis()[0].double().numpy()
    b = truth.medial_axis()[0].double().numpy()
    d = np.linalg.norm(a[:, None, :, None] - b[None, :, None, :], axis=-1).min(-1).mean(-1)  # (R, R')
    return d.argmin(1)


def arc_fraction(axis: np.ndarray, s: float) -> float:
    seg = np.linalg.norm(np.diff(axis, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    return float(np.interp(s * (len(axis) - 1), np.arange(len(axis)), arc) / arc[-1])


def test_parts_recover_the_branch_count_and_hierarchy(tmp_path):
    truth = treegen.example_tree(grid=(40, 40), dtype=torch.float64)
    mesh = split_tree_mesh(truth)
    for source in (mesh, _scene_file(truth, tmp_path)):
        tree, report = parts_to_tree(source, grid=(20, 20), dtype=torch.float64)
        R = int(truth.mask.sum())
        assert tree.num_slots == R and report.extra["parts"] == R
        match = match_branches(tree, truth)
        assert sorted(match.tolist()) == list(range(R))  # one-to-one
        par, tpar = tree.parent[0].numpy(), truth.parent[0].numpy()
        for k in range(R):
            assert (par[k] < 0 and tpar[match[k]] < 0) or match[par[k]] == tpar[match[k]]
        # s as an arc-length fraction of the parent, like the importer's
        taxis = truth.medial_axis()[0].numpy()
        for k in np.nonzero(par >= 0)[0]:
            t = match[k]
            assert abs(float(tree.s[0, k]) - arc_fraction(taxis[tpar[t]], float(truth.s[0, t]))) < 0.03
        assert attached_exactly(tree) < 1e-12
        assert outward(tree) > 0.99
        assert representation_error(mesh, tree, samples=4000)["mean"] < 2e-3


def _scene_file(truth, tmp_path):
    """The same tree as a GLB scene with one geometry per branch."""
    scene = trimesh.Scene()
    mesh = tree_to_mesh(truth)
    for b in np.unique(mesh.face_attributes["branch"]):
        sub = mesh.submesh([np.nonzero(mesh.face_attributes["branch"] == b)[0]], append=True)
        scene.add_geometry(sub, node_name=f"branch{b}")
    path = tmp_path / "parts.glb"
    scene.apply_transform(Z_UP_TO_Y_UP)  # glTF is +Y up, as treegen writes it
    scene.export(path)
    return path


@pytest.mark.filterwarnings("ignore::UserWarning")
@pytest.mark.parametrize("species, seed", [("conifer", 0), ("conifer", 1), ("shrub", 0)])
@pytest.mark.parametrize("root", ["thickest", "lowest"])
def test_parts_put_the_trunk_base_at_its_foot(species, seed, root):
    # a conifer's bare leader is farther from the other parts than its foot: the taper decides
    from treegen.data import generate_trees

    tree = generate_trees(species, n=1, seed=seed, max_branches=16, grid=(8, 8))
    back, _ = parts_to_tree(tree_to_mesh(tree), grid=(8, 8), root=root)
    true_z = tree.points[0, 0, [0, -1], :, 2].mean(1)
    got_z = back.points[0, 0, [0, -1], :, 2].mean(1)
    assert float(got_z[1] - got_z[0]) > 0
    if species == "conifer":  # (a shrub's root is a short stub whose fitted axis is coarse)
        assert float(got_z[0]) == pytest.approx(float(true_z[0]), abs=0.1 * float(true_z[1] - true_z[0]))


def test_a_glb_written_y_up_is_read_back_z_up(tmp_path):
    from treegen.io.mesh import export_mesh
    from treegen.io.mesh_import import load_mesh

    tree = treegen.example_tree(depth=2, grid=(8, 8), dtype=torch.float64)
    mesh = tree_to_mesh(tree)
    back = load_mesh(export_mesh(tree, tmp_path / "t.glb"))
    assert np.allclose(np.sort(back.vertices, axis=0), np.sort(mesh.vertices, axis=0), atol=1e-5)


@pytest.mark.filterwarnings("ignore::UserWarning")
def test_siblings_leaving_at_one_point_import_alike_from_every_format(tmp_path):
    # OBJ loaders merge coincident vertices: the sibling caps' shared centre must not join their parts
    from treegen.data import generate_trees
    from treegen.io.mesh import export_mesh

    tree = generate_trees("conifer", n=1, seed=0, max_branches=6, grid=(12, 12), dtype=torch.float64)
    mesh = tree_to_mesh(tree)
    index = TriangleIndex(mesh.vertices, mesh.faces)
    off = {}
    for suffix in (".obj", ".glb"):
        back, report = mesh_to_tree(export_mesh(tree, tmp_path / f"t{suffix}"), tree_paths(tree), grid=(12, 12),
                                    dtype=torch.float64)
        off[suffix] = float(index.closest(back.points[0].reshape(-1, 3).numpy())[0].max())
    assert off[".obj"] < 0.005 and off[".obj"] == pytest.approx(off[".glb"], rel=1e-3), off


def test_load_parts_errors(tmp_path):
    with pytest.raises(FileNotFoundError, match="missing.glb: no such mesh file"):
        load_parts(tmp_path / "missing.glb")
    with pytest.raises(MeshImportError, match="no part with at least 50 triangles"):
        load_parts(trimesh.creation.box(), min_faces=50)
    (tmp_path / "empty.off").write_text("OFF\n0 0 0\n")
    with pytest.raises(MeshImportError, match=r"empty\.off: the mesh has no triangles"):
        load_parts(tmp_path / "empty.off")


def test_real_neuron_converts_and_beats_the_baseline():
    mesh = trimesh.load(NEURON_MESH)
    skel = read_swc(NEURON_SWC)
    assert skel.num_nodes > 4000 and len(mesh.vertices) > 6000
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")  # the decimated mesh misses part of the thin skeleton
        tree, report = mesh_to_tree(mesh, skel, grid=(16, 16))
    assert isinstance(tree, TreeBatch) and tree.num_slots > 300
    assert report.missed.sum() < 0.25 * report.rays  # 17% here (the import refuses at 50%)
    assert attached_exactly(tree) < 1e-6 * float(np.linalg.norm(mesh.extents))
    ours = representation_error(mesh, tree, samples=4000)
    base = representation_error(mesh, skeleton_to_tree(skel, grid=(16, 16)), samples=4000)
    assert ours["mean"] < base["mean"]


def test_a_mesh_whose_parts_are_not_tubes_is_refused_by_name():
    with pytest.raises(MeshImportError, match=r"neuron_1734350788\.obj: the axes fitted to the parts leave them: \d+ of"):
        parts_to_tree(NEURON_MESH, grid=(16, 16))


def test_the_order_of_the_faces_does_not_matter():
    # rays through shared edges and vertices meet several faces at one point: counted once, ties sorted by kind
    mesh = trimesh.load(NEURON_MESH, process=False)
    shuffled = trimesh.Trimesh(mesh.vertices, mesh.faces[np.random.default_rng(0).permutation(len(mesh.faces))], process=False)
    skel = read_swc(NEURON_SWC)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        a, _ = mesh_to_tree(mesh, skel, grid=(16, 16))
        b, _ = mesh_to_tree(shuffled, skel, grid=(16, 16))
    assert torch.equal(a.points, b.points)


def test_cli_convert_round_trips_and_writes_nothing_on_failure(tmp_path, capsys):
    truth = y_tree(H=32, W=32)
    mesh_path = tmp_path / "y.ply"
    tree_to_mesh(truth).export(mesh_path)
    swc = write_swc(tmp_path / "y.swc", tree_to_skeleton(truth))
    out = tmp_path / "tube.npz"
    assert main(["convert", str(swc), "--out", str(out), "--grid", "12", "10", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["representation"] == "skeleton" and payload["grid"] == [12, 10]
    loaded = treegen.load(out, dtype=torch.float64)
    expected = skeleton_to_tree(swc, grid=(12, 10))
    assert loaded.parent.tolist() == expected.parent.tolist()
    torch.testing.assert_close(loaded.points, expected.points.double(), atol=1e-5, rtol=0)

    out2 = tmp_path / "surface.npz"
    assert main(["convert", str(mesh_path), "--skeleton", str(swc), "--out", str(out2), "--grid", "16", "16", "--error", "--json"]) == 0
    payload = json.loads(capsys.readouterr().out)
    assert payload["branches"] == treegen.load(out2).num_slots == 3  # the Y's stem and two arms
    assert payload["rays"]["rays"] == payload["branches"] * 256
    assert 0 <= payload["error"]["mean"] < 0.01

    out3 = tmp_path / "parts.npz"
    assert main(["convert", str(mesh_path), "--parts", "--out", str(out3), "--grid", "8", "8"]) == 0
    assert "3 branches" in capsys.readouterr().out

    # failures: a skeleton far from the mesh, and bad option combinations; no file appears
    far = Skeleton.from_arrays(read_swc(swc).xyz + 50.0, read_swc(swc).radius, read_swc(swc).parent)
    far_swc = write_swc(tmp_path / "far.swc", far)
    bad = tmp_path / "bad.npz"
    assert main(["convert", str(mesh_path), "--skeleton", str(far_swc), "--out", str(bad)]) == 2
    assert "far.swc do not fit: the surface lies a median" in capsys.readouterr().err
    assert main(["convert", str(mesh_path), "--out", str(bad)]) == 2
    assert "give its skeleton with --skeleton SWC, or --parts" in capsys.readouterr().err
    assert main(["convert", str(swc), "--representation", "surface", "--out", str(bad)]) == 2
    assert "--representation surface needs a mesh INPUT" in capsys.readouterr().err
    assert main(["convert", str(tmp_path / "none.swc"), "--out", str(bad)]) == 2
    assert "none.swc: no such input file" in capsys.readouterr().err
    assert not bad.exists() and not list(tmp_path.glob(".bad.npz.*"))


def test_end_rings_pass_a_tilted_flat_cap():
    """Flat end caps 3 degrees off the axis normal: the end rings keep the section, not a piece of the cap."""
    H = W = 48
    u = np.linspace(0.0, 1.0, H)
    v = 2 * np.pi * np.arange(W) / W
    axis = np.stack([np.zeros(H), np.zeros(H), 2 * u], 1)
    surf = tube_surface(axis, 0.3 * (1 - 0.3 * u)[:, None] * (1 + 0.25 * np.cos(2 * v))[None])
    for end in (0, -1):
        surf[end, :, 2] += np.tan(np.radians(3.0)) * surf[end, :, 0]
    truth = TreeBatch(torch.tensor(surf)[None, None], torch.tensor([[-1]]), torch.zeros(1, 1, dtype=torch.float64))
    mesh = tree_to_mesh(truth)
    tree, report = mesh_to_tree(mesh, tree_paths(truth), grid=(16, 16), smooth=0, dtype=torch.float64)
    p = tree.points[0, 0].numpy()
    for i in (0, -1):
        r = np.hypot(p[i, :, 0], p[i, :, 1])
        # the true section near the end: semi-axes 1.25 and 0.75 times the ring radius
        r_end = 0.3 * (1.0 if i == 0 else 0.7)
        assert r.min() > 0.95 * 0.75 * r_end and r.max() > 0.97 * 1.25 * r_end
        assert abs(p[i, :, 2].mean() - (0.0 if i == 0 else 2.0)) < 0.05  # moved past the cap, not far
    assert representation_error(mesh, tree, samples=5000)["max"] < 0.03


def test_overlapping_parts_keep_the_childrens_own_walls_inside_the_parent():
    """Closed tubes that overlap (as exported by most tree modellers): a child's base inside its parent is its own wall."""
    truth = y_tree()
    mesh = tree_to_mesh(truth)
    tree, report = mesh_to_tree(mesh, tree_paths(truth), grid=(24, 24), smooth=0, dtype=torch.float64)
    assert report.filled_u.sum() == 0
    branch = mesh.face_attributes["branch"]
    for b in (1, 2):  # every ring of the elliptic child, inside the trunk or not, on the child's own tube
        own = TriangleIndex(mesh.vertices, mesh.faces[branch == b])
        d = own.closest(tree.points[0, b].reshape(-1, 3).numpy())[0]
        assert d.max() < 1e-4  # (the base moves by a hair to sit exactly on the trunk's axis)
    assert attached_exactly(tree) < 1e-12
    assert representation_error(mesh, tree, samples=5000)["max"] < 4e-3


def test_flat_section_edges_are_not_cut_off():
    """A leaf-like blade (15:1 section) whose edges fall between the 16 rays: the rays turn onto the edges."""
    H, W = 48, 192
    u = np.linspace(0.0, 1.0, H)
    v = 2 * np.pi * np.arange(W) / W
    axis = np.stack([np.zeros(H), 0.2 * u, 2 * u], 1)
    a, b, th = 0.3, 0.02, 0.2  # semi-axes, and the major axis 0.2 rad off ray 0 (ray spacing 0.39 rad)
    r = a * b / np.sqrt((b * np.cos(v - th)) ** 2 + (a * np.sin(v - th)) ** 2)
    truth = TreeBatch(torch.tensor(tube_surface(axis, r[None].repeat(H, 0)))[None, None], torch.tensor([[-1]]), torch.zeros(1, 1, dtype=torch.float64))
    mesh = tree_to_mesh(truth)
    # far: the skeleton's radius (the mean of the polar radii) is a sixth of the half-width
    tree, report = mesh_to_tree(mesh, tree_paths(truth), grid=(16, 16), smooth=0, far=8.0, dtype=torch.float64)
    assert report.refused == 0
    d = TriangleIndex(mesh.vertices, mesh.faces).closest(tree.points[0, 0].reshape(-1, 3).numpy())[0]
    assert d.max() < 1e-9  # still points of the mesh
    p = tree.points[0, 0].numpy()
    width = np.linalg.norm(p - p.mean(1, keepdims=True), axis=2).max(1)
    assert width[1:-1].min() > 0.95 * a  # the edges are kept (fixed rays reach about a third of it)
    assert representation_error(mesh, tree, samples=5000)["max"] < 0.02


def test_a_mesh_file_with_non_finite_vertices_is_refused_naming_the_vertex(tmp_path):
    import trimesh

    from treegen.io.mesh_import import MeshImportError, load_mesh, load_parts

    m = trimesh.creation.cylinder(radius=0.1, height=1.0)
    v = m.vertices.copy()
    v[3] = [np.nan, 0.0, np.inf]
    path = tmp_path / "nan.obj"
    path.write_text("".join(f"v {x} {y} {z}\n" for x, y, z in v) + "".join(f"f {a} {b} {c}\n" for a, b, c in m.faces + 1))
    for load in (load_mesh, load_parts):  # trimesh would drop the vertex on load: it is checked before
        with pytest.raises(MeshImportError, match=r"nan.obj: the mesh has non-finite vertex coordinates \(NaN or inf\) "
                                                  r"at 1 of 66 vertices \(the first: vertex 3"):
            load(path)
    # in a file of two objects, the index counts the first object's vertices too
    a, b = trimesh.creation.box(), trimesh.creation.box()
    vb = b.vertices.copy()
    vb[2] = [np.nan, 0.0, 0.0]
    text = "o first\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in a.vertices)
    text += "".join(f"f {p} {q} {r}\n" for p, q, r in a.faces + 1)
    text += "o second\n" + "".join(f"v {x} {y} {z}\n" for x, y, z in vb)
    text += "".join(f"f {p} {q} {r}\n" for p, q, r in b.faces + 1 + len(a.vertices))
    (tmp_path / "two.obj").write_text(text)
    with pytest.raises(MeshImportError, match=r"two.obj: .* \(the first: vertex 10, counted from 0 in file order\)"):
        load_mesh(tmp_path / "two.obj")
    m.export(tmp_path / "ok.obj")
    assert len(load_mesh(tmp_path / "ok.obj").faces) == len(m.faces)
