import re

import numpy as np
import pytest
import torch

import treegen
from treegen import TreeBatch
from treegen.data.tubes import rotation_minimizing_frames, tube_surface
from treegen.geometry import interpolate_axis
from treegen.io.swc import (
    BranchPaths,
    SWCError,
    Skeleton,
    batched_frames,
    collapse_soma,
    decompose,
    read_swc,
    resample_branches,
    ring_directions,
    skeleton_to_tree,
    tree_paths,
    tree_to_skeleton,
    write_swc,
)

GOOD = """# a comment line
#  id type x y z r parent

7\t1\t0 0 0\t2.0\t-1
12 3 0 0 1 1.0 7   # trailing comment
3 3 0 0 2 1.0 12
40 4 1 0 2 0.5 3
9 2 0 1 0 0.75 7
"""


def write(tmp_path, text, name="cell.swc"):
    path = tmp_path / name
    path.write_text(text)
    return path


def test_reads_comments_tabs_unsorted_ids_and_type_codes(tmp_path):
    skel = read_swc(write(tmp_path, GOOD))
    assert skel.num_nodes == 5
    assert skel.ids.tolist() == [7, 12, 3, 40, 9]
    assert skel.types.tolist() == [1, 3, 3, 4, 2]
    assert skel.parent_ids.tolist() == [-1, 7, 12, 3, 7]
    # parent indices point at the right rows whatever the id order
    assert skel.parent.tolist() == [-1, 0, 1, 2, 0]
    np.testing.assert_array_equal(skel.xyz[3], [1, 0, 2])
    assert skel.radius.tolist() == [2.0, 1.0, 1.0, 0.5, 0.75]
    assert skel.lines.tolist() == [4, 5, 6, 7, 8]
    assert skel.root == 0
    assert skel.num_children().tolist() == [2, 1, 1, 0, 0]
    # the same file saved by Windows tools: a byte-order mark and CRLF line ends
    (tmp_path / "windows.swc").write_bytes(b"\xef\xbb\xbf" + GOOD.replace("\n", "\r\n").encode())
    again = read_swc(tmp_path / "windows.swc")
    assert again.ids.tolist() == skel.ids.tolist() and np.array_equal(again.xyz, skel.xyz)


def test_parent_may_come_after_its_child(tmp_path):
    skel = read_swc(write(tmp_path, "5 0 1 0 0 1 2\n2 0 0 0 0 1 -1\n"))
    assert skel.parent.tolist() == [1, -1]
    assert skel.order().tolist() == [1, 0]


def test_write_read_round_trip(tmp_path):
    skel = read_swc(write(tmp_path, GOOD))
    back = read_swc(write_swc(tmp_path / "out.swc", skel, comment="round trip"))
    for name in ("ids", "types", "parent"):
        np.testing.assert_array_equal(getattr(back, name), getattr(skel, name))
    np.testing.assert_allclose(back.xyz, skel.xyz)
    np.testing.assert_allclose(back.radius, skel.radius)


@pytest.mark.parametrize(
    "text, line, message",
    [
        ("1 0 0 0 0 1 -1\n2 0 0 0 1 1 5\n", 2, r"node 2 has parent id 5, which is not a node of the file"),
        ("1 0 0 0 0 1 -1\n2 0 0 0 1 1 3\n3 0 0 0 2 1 2\n", 2, r"parent links form a cycle"),
        ("1 0 0 0 0 1 -1\n2 0 0 0 1 1 2\n", 2, r"node 2 is its own parent"),
        ("1 0 0 0 0 1 -1\n2 0 0 0 1 -0.5 1\n", 2, r"radius must be finite and >= 0, got -0.5"),
        ("1 0 0 0 0 1 -1\n2 0 0 0 1 nan 1\n", 2, r"radius must be finite and >= 0, got nan"),
        ("1 0 0 0 0 1 -1\n2 0 0 0 1 1\n", 2, r"expected 7 columns \(id type x y z radius parent\), got 6"),
        ("1 0 0 0 0 1 -1 9\n", 1, r"expected 7 columns .* got 8"),
        ("1 0 0 zero 0 1 -1\n", 1, r"column 4 \(y\) is not a number: 'zero'"),
        ("1 0 0 0 0 1 -1\n2.5 0 0 0 1 1 1\n", 2, r"column 1 \(id\) must be an integer below 2\^53, got '2.5'"),
        ("1 0 0 0 0 1 -1\n1e30 0 0 0 1 1 1\n", 2, r"column 1 \(id\) must be an integer below 2\^53, got '1e30'"),
        ("1 0 0 0 0 1 -1\n1 0 0 0 1 1 -1\n", 2, r"node id 1 is already defined at line 2"),
        ("1 -2 0 0 0 1 -1\n", 1, r"type code must be >= 0"),
    ],
)
def test_bad_files_name_the_file_and_line(tmp_path, text, line, message):
    path = write(tmp_path, "# header\n" + text, name="bad.swc")
    with pytest.raises(SWCError, match=re.escape(f"bad.swc:{line + 1}: ") + message):
        read_swc(path)


def test_several_roots_are_refused_only_when_asked(tmp_path):
    path = write(tmp_path, "# header\n1 0 0 0 0 1 -1\n2 0 0 0 1 1 -1\n", name="two.swc")
    with pytest.raises(SWCError, match=r"two.swc:3: 2 root nodes \(parent -1\) at lines 2, 3.*forest='largest'.*forest='join'"):
        read_swc(path, forest="error")


def test_empty_file_and_missing_file(tmp_path):
    path = write(tmp_path, "# only comments\n\n   \n", name="empty.swc")
    with pytest.raises(SWCError, match=r"empty.swc: no nodes \(the file has 3 lines, all blank or comments\)"):
        read_swc(path)
    with pytest.raises(FileNotFoundError, match="nope.swc: no such SWC file"):
        read_swc(tmp_path / "nope.swc")
    with pytest.raises(ValueError, match="forest must be one of"):
        read_swc(path, forest="merge")


FOREST = """1 0 0 0 0 1 -1
2 0 0 0 1 1 1
3 0 0 0 2 1 2
10 0 5 0 0 1 -1
11 0 5 0 1 1 10
20 0 0.5 0 1.5 1 -1
"""


def test_forest_largest_keeps_the_biggest_tree_by_default_and_says_what_it_left_out(tmp_path):
    path = write(tmp_path, FOREST)
    for kwargs in ({}, {"forest": "largest"}):
        with pytest.warns(UserWarning, match=r"3 pieces \(root nodes\); kept the largest \(3 of 6 nodes\), left out "
                                             r"2 piece\(s\) with 3 node\(s\); forest='join'"):
            skel = read_swc(path, **kwargs)
        assert sorted(skel.ids.tolist()) == [1, 2, 3]
        assert (skel.parent < 0).sum() == 1
    # every reader of SWC paths has the same default
    from treegen.io.swc import as_paths

    with pytest.warns(UserWarning, match="kept the largest"):
        paths = as_paths(str(path))
    with pytest.warns(UserWarning, match="kept the largest"):
        assert len(as_paths(str(path), forest="largest").parent) == len(paths.parent)


def test_forest_join_attaches_each_tree_at_its_nearest_node(tmp_path):
    skel = read_swc(write(tmp_path, FOREST), forest="join")
    assert skel.num_nodes == 6 and (skel.parent < 0).sum() == 1
    pid = dict(zip(skel.ids.tolist(), skel.parent_ids.tolist()))
    assert pid[1] == -1
    assert pid[20] in (2, 3)  # (0.5, 0, 1.5) is equally near nodes 2 and 3
    assert pid[10] == 1 or pid[11] in (2, 3) or pid[10] in (2, 3)
    # the joined skeleton is a tree: every node reaches the root
    assert len(skel.order()) == 6


def designed_skeleton():
    """A fork where the thick child is short and the thin child is long.

    Root (0,0,0) -> (0,0,1) = fork F (radius 1). From F: a thick path up to
    (0,0,3) (radius 1, length 2) and a thin path along +x to (6,0,1)
    (radius 0.2, length 6). Near the root a short spur of one node.
    """
    xyz = [
        [0, 0, 0],  # 0 root
        [0, 0, 1],  # 1 fork
        [0, 0, 2],  # 2 thick
        [0, 0, 3],  # 3 thick tip
        [2, 0, 1],  # 4 thin
        [4, 0, 1],  # 5 thin
        [6, 0, 1],  # 6 thin tip
        [0, 0.5, 0.5],  # 7 spur from node 0? (hangs from 0)
    ]
    radius = [1, 1, 1, 1, 0.2, 0.2, 0.2, 0.1]
    parent = [-1, 0, 1, 2, 1, 4, 5, 0]
    return Skeleton.from_arrays(np.array(xyz, float), np.array(radius, float), np.array(parent))


def test_longest_and_thickest_pick_different_main_branches():
    skel = designed_skeleton()
    longest = decompose(skel, "longest", min_branch_nodes=1)
    thickest = decompose(skel, "thickest", min_branch_nodes=1)
    assert longest.nodes[0].tolist() == [0, 1, 4, 5, 6]
    assert thickest.nodes[0].tolist() == [0, 1, 2, 3]
    # side branches start at their fork node, parents come first
    sides = {tuple(n.tolist()) for n in longest.nodes[1:]}
    assert sides == {(1, 2, 3), (0, 7)}
    for paths, main_len in ((longest, 7.0), (thickest, 3.0)):
        assert paths.parent[0] == -1 and (paths.parent[1:] == 0).all()
        np.testing.assert_allclose(paths.length()[0], main_len)
        for k in range(1, len(paths)):
            fork = paths.nodes[k][0]
            expected = 1.0 if fork == 1 else 0.0  # arc length of the fork on the main branch
            np.testing.assert_allclose(paths.junction[k], expected)


def test_min_branch_nodes_drops_short_side_branches():
    paths = decompose(designed_skeleton(), "longest", min_branch_nodes=2)
    assert len(paths) == 2 and paths.dropped == 1
    assert [n.tolist() for n in paths.nodes] == [[0, 1, 4, 5, 6], [1, 2, 3]]
    with pytest.raises(ValueError, match="min_branch_nodes must be >= 1, got 0"):
        decompose(designed_skeleton(), min_branch_nodes=0)
    with pytest.raises(ValueError, match="hierarchy must be one of"):
        decompose(designed_skeleton(), hierarchy="widest")


def test_soma_collapses_into_the_root():
    # a three-point soma (type 1) in the middle of the file's tree, and two dendrites
    xyz = np.array([[0, -1, 0], [0, 0, 0], [0, 1, 0], [0, 0, 1], [0, 0, 2], [1, 0, 0], [2, 0, 0]], float)
    parent = np.array([1, -1, 1, 1, 3, 0, 5])  # dendrite 5-6 hangs from soma node 0
    types = np.array([1, 1, 1, 3, 3, 3, 3])
    skel = Skeleton.from_arrays(xyz, np.full(7, 0.5), parent, types)
    soma = collapse_soma(skel)
    assert soma.num_nodes == 5
    np.testing.assert_allclose(soma.xyz[soma.root], [0, 0, 0])
    paths = decompose(skel, min_branch_nodes=1)
    assert len(paths) == 2
    assert all(n[0] == paths.skeleton.root for n in paths.nodes)
    assert paths.junction[1] == 0.0  # both dendrites leave the soma: s = 0


def straight_tree_skeleton():
    """A trunk (length 4) with two straight side branches, each shorter than the trunk beyond its fork."""
    xyz = [[0, 0, 0], [0, 0, 1], [0, 0, 2], [0, 0, 3], [0, 0, 4], [1, 0, 2], [1.8, 0, 2], [0, 0.5, 3], [0, 0.8, 3]]
    radius = [0.3, 0.3, 0.28, 0.25, 0.2, 0.12, 0.1, 0.1, 0.08]
    parent = [-1, 0, 1, 2, 3, 2, 5, 3, 7]
    return Skeleton.from_arrays(np.array(xyz, float), np.array(radius), np.array(parent))


def test_skeleton_to_tree_is_valid_outward_and_attached_exactly():
    tree = skeleton_to_tree(straight_tree_skeleton(), grid=(12, 10), smooth=0, dtype=torch.float64)
    assert isinstance(tree, TreeBatch) and tree.grid_size == (12, 10)
    assert tree.parent[0].tolist() == [-1, 0, 0]
    # s = arc-length position of the fork on the trunk (length 4)
    np.testing.assert_allclose(tree.s[0].numpy(), [0.0, 0.5, 0.75], atol=1e-12)
    axis = tree.medial_axis()[0]
    kids = torch.arange(1, 3)
    target = interpolate_axis(axis[tree.parent[0, kids]], tree.s[0, kids])
    torch.testing.assert_close(axis[kids, 0], target, atol=1e-12, rtol=0)
    # circular sections with the interpolated node radius
    r = (tree.points[0] - axis[:, :, None]).norm(dim=-1)
    torch.testing.assert_close(r[0, 0], torch.full((10,), 0.3, dtype=torch.float64))
    torch.testing.assert_close(r[0, -1], torch.full((10,), 0.2, dtype=torch.float64))
    # outward normals: F_u x F_v points away from the axis
    p = tree.points[0]
    n = torch.cross(p[:, 1:, :-1] - p[:, :-1, :-1], p[:, :-1, 1:] - p[:, :-1, :-1], dim=-1)
    out = p[:, :-1, :-1] - axis[:, :-1, None]
    assert bool(((n * out).sum(-1) > 0).all())


def test_a_branch_of_zero_radius_is_converted_with_a_warning_naming_its_line(tmp_path):
    # the side branch is a cone from its junction (radius 1) to a radius-0 tip: it has area, no warning
    text = "1 1 0 0 0 1.0 -1\n2 3 0 0 1 1.0 1\n3 3 0 0 2 1.0 2\n4 3 1 0 1 0 2\n5 3 2 0 1 0 4\n"
    import warnings

    with warnings.catch_warnings():
        warnings.simplefilter("error")
        skeleton_to_tree(write(tmp_path, text), grid=(6, 6), soma=False)
    # an SWC written without radii (all 0): every tube is flat
    flat = write(tmp_path, re.sub(r" 1\.0 ", " 0 ", text), name="flat.swc")
    with pytest.warns(UserWarning, match=r"(\d+) of \1 branches have radius 0 at every node \(the first from .*flat\.swc:2\)"):
        tree = skeleton_to_tree(flat, grid=(6, 6), soma=False)
    assert float(tree.srnf().abs().max()) == 0.0


def test_batched_frames_and_tubes_match_the_per_branch_functions():
    tree = treegen.example_tree(grid=(14, 9), dtype=torch.float64)
    axis = tree.medial_axis()[0].numpy()
    T, N1, N2 = batched_frames(axis)
    radius = np.random.default_rng(0).uniform(0.1, 0.3, (axis.shape[0], 14, 9))
    batched = axis[:, :, None] + radius[..., None] * ring_directions(N1, N2, 9)
    for b in range(axis.shape[0]):
        t, n1, n2 = rotation_minimizing_frames(axis[b])
        np.testing.assert_allclose(T[b], t, atol=1e-12)
        np.testing.assert_allclose(N1[b], n1, atol=1e-12)
        np.testing.assert_allclose(N2[b], n2, atol=1e-12)
        np.testing.assert_allclose(batched[b], tube_surface(axis[b], radius[b]), atol=1e-12)


def test_tree_skeleton_round_trip_recovers_hierarchy_and_surfaces(tmp_path):
    tree = skeleton_to_tree(straight_tree_skeleton(), grid=(12, 10), smooth=0, dtype=torch.float64)
    paths = tree_paths(tree)
    assert isinstance(paths, BranchPaths) and len(paths) == 3
    back = skeleton_to_tree(paths, grid=(12, 10), smooth=0, dtype=torch.float64)
    assert back.parent.tolist() == tree.parent.tolist()
    torch.testing.assert_close(back.s, tree.s, atol=1e-9, rtol=0)
    torch.testing.assert_close(back.points, tree.points, atol=1e-9, rtol=0)
    # through a file: the SWC keeps the forks; "longest" finds the same hierarchy here
    swc = write_swc(tmp_path / "tree.swc", tree_to_skeleton(tree))
    again = skeleton_to_tree(swc, grid=(12, 10), smooth=0, dtype=torch.float64, min_branch_nodes=1)
    assert again.parent.tolist() == tree.parent.tolist()
    torch.testing.assert_close(again.points, tree.points, atol=1e-6, rtol=0)


def test_smoothing_keeps_ends_and_straight_axes():
    skel = straight_tree_skeleton()
    paths = decompose(skel, min_branch_nodes=1)
    raw, _, s0 = resample_branches(paths, 16, smooth=0)
    smooth, _, s1 = resample_branches(paths, 16, smooth=3.0)
    np.testing.assert_allclose(smooth, raw, atol=1e-12)  # straight polylines stay straight
    np.testing.assert_allclose(s1, s0, atol=1e-12)
    # a zig-zag gets straighter but keeps its end points
    zz = Skeleton.from_arrays(np.array([[0, 0, 0], [0.3, 0, 1], [-0.3, 0, 2], [0.3, 0, 3], [0, 0, 4]]), np.full(5, 0.5), np.array([-1, 0, 1, 2, 3]))
    a0, _, _ = resample_branches(decompose(zz), 33, smooth=0)
    a1, _, _ = resample_branches(decompose(zz), 33, smooth=2.0)
    np.testing.assert_allclose(a1[0, [0, -1]], a0[0, [0, -1]], atol=1e-12)
    assert np.abs(a1[0, :, 0]).max() < 0.5 * np.abs(a0[0, :, 0]).max()


def test_skeleton_errors():
    with pytest.raises(SWCError, match=r"a tree needs at least 2 nodes"):
        skeleton_to_tree(Skeleton.from_arrays(np.zeros((1, 3)), [1.0], [-1]))
    with pytest.raises(ValueError, match=r"grid must be at least \(3, 3\)"):
        skeleton_to_tree(straight_tree_skeleton(), grid=(2, 8))
    with pytest.raises(SWCError, match=r"node 1 \(id 2\): radius must be finite and >= 0, got -1.0"):
        Skeleton.from_arrays(np.zeros((2, 3)), [1.0, -1.0], [-1, 0])
    with pytest.raises(TypeError, match="skeleton must be a Skeleton, BranchPaths or SWC path"):
        skeleton_to_tree(42)


def test_a_skeleton_of_more_branches_than_the_slot_limit_is_refused_by_file(tmp_path, monkeypatch):
    # a comb: a trunk of 6 nodes with a 2-node side branch at each of 4 inner nodes
    lines = ["1 3 0 0 0 1 -1"] + [f"{k} 3 0 0 {k - 1} 1 {k - 1}" for k in range(2, 7)]
    lines += [f"{6 + 2 * j + 1} 3 1 0 {j + 1} 0.5 {j + 2}\n{6 + 2 * j + 2} 3 2 0 {j + 1} 0.5 {6 + 2 * j + 1}"
              for j in range(4)]
    path = tmp_path / "comb.swc"
    path.write_text("\n".join(lines) + "\n")
    N = skeleton_to_tree(path, grid=(6, 6)).num_slots
    assert N >= 4
    monkeypatch.setenv("TREEGEN_MAX_SLOTS", str(N - 1))
    with pytest.raises(ValueError, match=rf"comb.swc: a tree of {N} branches is above the limit of {N - 1} branch "
                                         r"slots per tree \(set TREEGEN_MAX_SLOTS to allow more\)"):
        skeleton_to_tree(path, grid=(6, 6))
