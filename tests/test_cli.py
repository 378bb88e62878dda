import json
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
import torch
import trimesh

import treegen
from treegen.cli import main


def test_demo_writes_a_tree_meshes_and_reports_an_exact_round_trip(tmp_path, capsys):
    assert main(["demo", "--out", str(tmp_path), "--no-render", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert out["round_trip_max_error"] < 1e-9
    tree = treegen.load(tmp_path / "example.npz")
    assert int(tree.num_branches_per_tree()[0]) == out["branches"] > 1
    mesh = trimesh.load(tmp_path / "example.obj", force="mesh", process=False)
    H, W = tree.grid_size
    assert len(mesh.vertices) == out["branches"] * (H * W + 2)


def test_info_export_and_errors(tmp_path, capsys):
    path = treegen.save(tmp_path / "t.npz", treegen.TreeBatch.cat([treegen.example_tree(depth=2, grid=(8, 8), seed=i) for i in range(2)]))
    assert main(["info", str(path), "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["trees"] == 2 and info["grid"] == [8, 8]
    assert info["validity"]["invalid"] == 0 and info["faults"] == ["valid", "valid"]
    # a tree with a branch inside out (its rings reversed): info names it
    t = treegen.load(path)
    points = t.points.clone()
    points[1, 1] = points[1, 1].flip(-2)
    bad = treegen.save(tmp_path / "inverted.npz", treegen.TreeBatch(points, t.parent, t.s, t.mask))
    assert main(["info", str(bad), "--ground"]) == 0
    wrote = capsys.readouterr().out
    assert "1 valid, 1 invalid (ground checked)" in wrote and "tree 1: " in wrote and "1 inverted" in wrote
    assert main(["export", str(path), "--out", str(tmp_path / "t.ply"), "--index", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["tree"] == 1
    assert (tmp_path / "t.ply").is_file()
    from treegen.io.mesh import branch_colors

    colours = np.asarray(trimesh.load(tmp_path / "t.ply", process=False).visual.vertex_colors)
    assert {tuple(c) for c in colours[:, :3]} <= {tuple(c) for c in branch_colors(t, 1)[:, :3]}  # by depth by default
    assert len({tuple(c) for c in colours[:, :3]}) > 1
    assert main(["export", str(path), "--out", str(tmp_path / "plain.ply"), "--color-by", "none"]) == 0
    capsys.readouterr()
    plain = np.asarray(trimesh.load(tmp_path / "plain.ply", process=False).visual.vertex_colors)
    assert len({tuple(c) for c in plain[:, :3]}) == 1  # no colours written: trimesh's one default
    assert main(["export", str(path), "--out", str(tmp_path / "u.ply"), "--index", "5"]) == 2
    assert "treegen export: error: --index must be in [-2, 1] for a file of 2 trees, got 5" in capsys.readouterr().err
    (tmp_path / "dir.obj").mkdir()
    assert main(["export", str(path), "--out", str(tmp_path / "dir.obj")]) == 2  # an OSError: one line, no traceback
    assert capsys.readouterr().err.startswith(f"treegen export: error: cannot write {tmp_path / 'dir.obj'}: ")
    (tmp_path / "bad.npz").write_text("nope")
    assert main(["info", str(tmp_path / "bad.npz")]) == 2
    assert "bad.npz: not a treegen .npz tree file" in capsys.readouterr().err
    assert not (tmp_path / "u.ply").exists()


def test_register_and_geodesic_commands(tmp_path, capsys):
    trees = treegen.TreeBatch.cat([treegen.example_tree(depth=2, children=2, grid=(8, 8), seed=i) for i in range(2)])
    path = treegen.save(tmp_path / "t.npz", trees)
    args = [str(path), str(path), "--source-index", "-1", "--rotation", "upright", "--json"]
    assert main(["register", *args, "--out", str(tmp_path / "aligned.npz")]) == 0
    out = json.loads(capsys.readouterr().out)
    assert 0 <= out["distance"] <= out["distance_before"]
    assert treegen.load(tmp_path / "aligned.npz").batch_size == 2
    assert main(["geodesic", str(path), str(path), "--b-index", "1", "--steps", "3", "--rotation", "upright",
                 "--out", str(tmp_path / "geo"), "--no-render", "--json"]) == 0
    geo = json.loads(capsys.readouterr().out)
    assert geo["length"] == pytest.approx(geo["tangent_distance"], rel=1e-6)
    assert treegen.load(tmp_path / "geo" / "geodesic.npz").batch_size == 3
    assert geo["files"] == [str(tmp_path / "geo" / n) for n in ("geodesic.npz", "step_00.npz", "step_01.npz", "step_02.npz")]
    assert main(["geodesic", str(path), str(path), "--b-index", "1", "--steps", "2", "--rotation", "upright",
                 "--out", str(tmp_path / "geo"), "--no-render"]) == 0
    assert sorted(p.name for p in (tmp_path / "geo").iterdir()) == ["geodesic.npz", "step_00.npz", "step_01.npz"]
    other = treegen.save(tmp_path / "o.npz", treegen.example_tree(depth=2, children=2, grid=(9, 8)))
    assert main(["geodesic", str(path), str(other), "--out", str(tmp_path / "geo2"), "--no-render"]) == 2
    assert "A (" in (err := capsys.readouterr().err) and "must share a grid (H, W), got (8, 8) and (9, 8)" in err


def test_register_geodesic_and_distances_search_upright_turns_for_plants_by_default(tmp_path, capsys):
    from treegen.data.species import generate_tree
    from treegen.io.swc import skeleton_to_tree

    shrubs = treegen.save(tmp_path / "shrubs.npz", treegen.TreeBatch.cat(
        [generate_tree("shrub", i, grid=(6, 6), max_branches=4) for i in range(2)]))
    neuron = treegen.save(tmp_path / "neuron.npz",
                          skeleton_to_tree(Path(__file__).parent / "data" / "neuron_1734350788.swc", grid=(6, 6)))
    for target, source, mode in [(shrubs, shrubs, "upright"), (shrubs, neuron, "so3")]:
        assert main(["register", str(target), str(source), "--source-index", "-1", "--no-reparam", "--json"]) == 0
        assert json.loads(capsys.readouterr().out)["rotation_mode"] == mode
    assert main(["register", str(shrubs), str(shrubs), "--source-index", "1", "--no-reparam", "--rotation", "so3",
                 "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["rotation_mode"] == "so3"  # what is asked for
    assert main(["geodesic", str(shrubs), str(shrubs), "--b-index", "1", "--steps", "2", "--out",
                 str(tmp_path / "geo"), "--no-render", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["rotation_mode"] == "upright"
    folder = tmp_path / "folder"
    folder.mkdir()
    (tmp_path / "shrubs.npz").rename(folder / "shrubs.npz")
    assert main(["distances", str(folder), "--out", str(tmp_path / "D.npy"), "--no-reparam", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["rotation_mode"] == "upright"


@pytest.mark.parametrize(
    "argv, message",
    [
        (["register", "A", "B", "--lambda-m", "-1"], "argument --lambda-m: expected a finite number >= 0, got '-1'"),
        (["register", "A", "B", "--lambda-p", "nan"], "argument --lambda-p: expected a finite number >= 0, got 'nan'"),
        (["register", "A", "B", "--out", "x.txt"], "argument --out: expected a tree file name ending in .npz, got 'x.txt'"),
        (["convert", "A.swc", "--out", "x.npz", "--smooth", "-1"], "argument --smooth: expected a finite number >= 0"),
        (["sample", "--model", "R", "--out", "S", "--seed", "-1"], "argument --seed: expected an integer seed in [0, 2**63 - 1], got '-1'"),
        (["sample", "--model", "R", "--out", "S", "--seed", "99999999999999999999"], "argument --seed: expected an integer seed"),
        (["sample", "--model", "R", "--out", "S", "-n", "0"], "argument -n: expected an integer >= 1, got '0'"),
        (["generate", "--species", "herb", "--seed", "x"], "argument --seed: expected an integer seed in [0, 2**63 - 1], got 'x'"),
        (["demo", "--seed", "-5"], "argument --seed: expected an integer seed"),
        (["geodesic", "A", "B", "--out", "G", "--steps", "1"], "argument --steps: expected an integer >= 2, got '1'"),
        (["render", "T", "--out", "r.jpg"], "argument --out: expected an image file name ending in .png, got 'r.jpg'"),
        (["render", "T", "--out", "r.png", "--size", "0", "32"], "argument --size: expected an integer in [1, 8192], got '0'"),
        (["render", "T", "--out", "r.png", "--columns", "0"], "argument --columns: expected an integer >= 1, got '0'"),
        (["sample", "--model", "R", "--out", "S", "--truncation", "0"], "argument --truncation: expected a number > 0 (or inf), got '0'"),
        (["export", "T", "--out", "t.xyz"], "argument --out: expected a mesh file name ending in .obj or .ply or .glb or .stl or .off"),
        (["convert", "A.swc", "--out", "x.npz", "--grid", "2", "2"], "argument --grid: expected an integer >= 3, got '2'"),
        (["convert", "A.swc", "--out", "x.npz", "--min-branch-nodes", "0"], "argument --min-branch-nodes: expected an integer >= 1"),
        (["demo", "--depth", "41"], "argument --depth: expected an integer in [1, 40], got '41'"),
        (["demo", "--depth", "0"], "argument --depth: expected an integer in [1, 40], got '0'"),
    ],
)
def test_bad_flags_are_refused_by_name(argv, message, capsys):
    with pytest.raises(SystemExit):
        main(argv)
    assert message in capsys.readouterr().err


def test_convert_names_what_its_input_is_and_which_options_go_with_it(tmp_path, capsys):
    swc = tmp_path / "n.swc"
    swc.write_text("1 1 0 0 0 1 -1\n2 3 0 0 5 0.5 1\n")
    out = str(tmp_path / "x.npz")
    notes = tmp_path / "notes.txt"
    notes.write_text("hello")
    tree = treegen.save(tmp_path / "t.npz", treegen.example_tree(depth=1, grid=(5, 6)))
    binary = tmp_path / "zip.swc"
    binary.write_bytes(tree.read_bytes())
    cases = [
        ([str(notes), "--out", out], "must be an .swc skeleton or a mesh that trimesh reads (bz2, dxf, glb, gltf, "),
        ([str(notes), "--out", out], "got a .txt file"),
        ([str(tree), "--out", out], "got a .npz file (a treegen tree file needs no conversion)"),
        ([str(tmp_path), "--out", out], ": a folder, not an input file"),
        ([str(swc), "--root", "lowest", "--out", out], "--root chooses the root part of a part mesh: it goes with --parts"),
        ([str(binary), "--out", out], "zip.swc: not an SWC text file (it holds binary data)"),
    ]
    for argv, message in cases:
        assert main(["convert", *argv]) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "x.npz").exists()
    assert main(["convert", str(swc), "--out", out, "--grid", "5", "6"]) == 0  # the same SWC, without --root, converts
    # any mesh trimesh reads is taken: glTF (a .gltf beside its buffers) too
    from treegen.io.mesh import export_mesh

    capsys.readouterr()
    trimesh.load(export_mesh(treegen.example_tree(depth=2, children=2, grid=(8, 8)), tmp_path / "e.glb")).export(tmp_path / "e.gltf")
    assert main(["convert", str(tmp_path / "e.gltf"), "--parts", "--grid", "8", "8", "--out", str(tmp_path / "e.npz"), "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["branches"] == 3


def test_a_tracing_of_several_pieces_converts_without_a_flag(tmp_path, capsys):
    from pathlib import Path

    swc = Path(__file__).parent / "data" / "neuron_1734350788_pieces.swc"  # 4 pieces: see tests/data/README.md
    largest, joined = tmp_path / "largest.npz", tmp_path / "joined.npz"
    assert main(["convert", str(swc), "--out", str(largest), "--grid", "6", "6", "--json"]) == 0
    said = json.loads(capsys.readouterr().out)["warnings"]
    assert any("4 pieces (root nodes); kept the largest (665 of 903 nodes), left out 3 piece(s) with 238 node(s)" in w
               for w in said)
    assert main(["convert", str(swc), "--forest", "--out", str(joined), "--grid", "6", "6", "--json"]) == 0
    assert not any("pieces" in w for w in json.loads(capsys.readouterr().out)["warnings"])
    a, b = treegen.load(largest), treegen.load(joined)
    assert int(b.mask.sum()) > int(a.mask.sum())  # the joined pieces bring their branches
    assert main(["convert", str(swc), "--forest", "error", "--out", str(tmp_path / "e.npz")]) == 2
    assert "neuron_1734350788_pieces.swc:" in capsys.readouterr().err and not (tmp_path / "e.npz").exists()


def test_distances_writes_the_resumable_matrix_of_a_folder(tmp_path, capsys):
    from treegen.data.species import generate_trees

    folder = tmp_path / "trees"
    folder.mkdir()
    a = generate_trees("shrub", 2, seed=0, grid=(6, 6), max_branches=5)
    b = generate_trees("shrub", 1, seed=7, grid=(6, 6), max_branches=5)
    treegen.save(folder / "a.npz", a)
    treegen.save(folder / "b.npz", b)
    out = tmp_path / "D.npy"
    argv = ["distances", str(folder), "--out", str(out), "--rotation", "upright", "--no-reparam", "--json"]
    assert main(argv) == 0
    payload = json.loads(capsys.readouterr().out)
    D = np.load(out)
    assert payload["trees"] == 3 and D.shape == (3, 3) and np.allclose(D, D.T) and (np.diag(D) == 0).all()
    want = treegen.pairwise_distances([a[0], a[1], b[0]], rotation="upright", reparam=False, progress=False)
    np.testing.assert_allclose(D, want.numpy(), rtol=1e-5, atol=1e-7)
    import functools

    import treegen.parallel.matrix as matrix_module

    @functools.wraps(matrix_module.register_pairs)  # (its signature checks the options)
    def refuse(*args, **kwargs):
        raise AssertionError("a resumed, finished matrix registered a pair again")

    with pytest.MonkeyPatch.context() as mp:  # resumed: nothing left to do, so nothing is registered
        mp.setattr(matrix_module, "register_pairs", refuse)
        assert main(argv) == 0
    capsys.readouterr()
    assert np.array_equal(np.load(out), D)
    workers = ["distances", str(folder), "--out", str(tmp_path / "E.npy"), "--workers", "3", "--json"]
    assert main(workers) == 2 and not (tmp_path / "E.npy").exists()
    assert "--workers goes with --backend processes or dask, got --workers 3" in capsys.readouterr().err
    assert main(argv[:-2] + ["--json"]) == 2  # other options (reparam on): refused, the way out named
    assert "pass --restart to start again" in capsys.readouterr().err
    assert main(argv[:-2] + ["--restart", "--json"]) == 0


def _info_whose_load_raises(error, tmp_path, monkeypatch) -> list[str]:
    """``treegen info`` of a real tree file, with the tree loader patched to raise ``error``: the argv."""
    import treegen.io.trees

    path = treegen.save(tmp_path / "t.npz", treegen.example_tree(depth=1, grid=(5, 6)))

    def failing(*args, **kwargs):
        raise error

    monkeypatch.setattr(treegen.io.trees, "load", failing)
    return ["info", str(path)]


def test_running_out_of_memory_is_one_line_not_a_traceback(tmp_path, capsys, monkeypatch):
    huge = MemoryError("Unable to allocate 60.0 GiB for an array with shape (100000, 161061, 1) and data type float32")
    assert main(_info_whose_load_raises(huge, tmp_path, monkeypatch)) == 2
    err = capsys.readouterr().err
    assert err.startswith("treegen info: error: out of memory: Unable to allocate 60.0 GiB") and err.count("\n") == 1


def test_torch_out_of_memory_names_the_size_and_the_arguments_that_set_it(tmp_path, capsys, monkeypatch):
    import treegen.data.species

    def huge(*args, **kwargs):
        raise RuntimeError("[enforce fail at alloc_cpu.cpp:127] err == 0. DefaultCPUAllocator: can't allocate "
                           "memory: you tried to allocate 40000000000000 bytes. Error code 12")

    monkeypatch.setattr(treegen.data.species, "generate_tree", huge)
    assert main(["generate", "--species", "herb", "-n", "3", "--grid", "40", "50", "--out", str(tmp_path / "g"),
                 "--json"]) == 2  # (no progress bar)
    err = capsys.readouterr().err
    assert err == ("treegen generate: error: out of memory: DefaultCPUAllocator: can't allocate memory: you tried to "
                   "allocate 40000000000000 bytes. Error code 12; the sizes come from -n 3, --grid 40 50 (smaller ones "
                   "need less)\n")
    assert not (tmp_path / "g").exists()


def test_a_bug_is_one_line_with_exit_1_and_its_traceback_only_with_debug(tmp_path, capsys, monkeypatch):
    argv = _info_whose_load_raises(KeyError("slot"), tmp_path, monkeypatch)
    path = argv[1]
    assert main(argv) == 1
    err = capsys.readouterr().err
    assert err == ("treegen info: internal error: KeyError: 'slot' (a bug in treegen: please report it with the "
                   "traceback that --debug prints)\n")
    for debug in (["--debug", "info", path], ["info", path, "--debug"]):
        assert main(debug) == 1
        err = capsys.readouterr().err
        assert err.startswith("Traceback (most recent call last):") and "in failing\n    raise error" in err
        assert err.endswith("treegen info: internal error: KeyError: 'slot' (a bug in treegen: please report it "
                            "with the traceback that --debug prints)\n")
    monkeypatch.undo()
    monkeypatch.setenv("TREEGEN_DEBUG", "1")
    assert main(["info", str(tmp_path / "missing.npz")]) == 2  # a user's error keeps its exit status
    assert "Traceback" in capsys.readouterr().err
    monkeypatch.setenv("TREEGEN_DEBUG", "0")
    assert main(["info", str(tmp_path / "missing.npz")]) == 2
    assert capsys.readouterr().err == f"treegen info: error: {tmp_path / 'missing.npz'}: no such tree file\n"


def test_export_and_render_refuse_a_tree_with_no_surface(tmp_path, capsys):
    tree = treegen.example_tree(depth=2, grid=(6, 6))
    for name, points in [("point", torch.zeros_like(tree.points)),
                         ("line", torch.zeros_like(tree.points).index_fill(-1, torch.tensor([2]), 1.0)
                          * torch.linspace(0, 1, 6)[:, None, None].expand(6, 6, 1))]:
        path = treegen.save(tmp_path / f"{name}.npz", tree.with_points(points))
        out = tmp_path / f"{name}.obj"
        assert main(["export", str(path), "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.startswith("treegen export: error: tree 0 is degenerate: its surface area is 0") and not out.exists()
        assert main(["render", str(path), "--out", str(tmp_path / f"{name}.png")]) == 2
        assert "treegen render: error: tree 0 is degenerate" in capsys.readouterr().err
        assert not (tmp_path / f"{name}.png").exists()
    fine = treegen.save(tmp_path / "fine.npz", tree)
    assert main(["export", str(fine), "--out", str(tmp_path / "fine.obj")]) == 0


def test_sizes_beyond_the_documented_limits_are_refused_naming_the_argument(tmp_path, capsys, monkeypatch):
    t = str(treegen.save(tmp_path / "t.npz", treegen.example_tree(depth=1, grid=(5, 6))))
    cases = [
        (["generate", "--species", "herb", "--grid", "3", "3000000", "--out", str(tmp_path / "g")],
         "--grid 3 3000000 (9000000 points per branch) is above the limit of 65536 points per branch (set TREEGEN_MAX_GRID_POINTS"),
        (["geodesic", t, t, "--steps", "100000", "--out", str(tmp_path / "geo"), "--no-render"],
         "--steps 100000 is above the limit of 1000 trees along a path (set TREEGEN_MAX_STEPS"),
        (["generate", "--species", "herb", "-n", "99999999999", "--out", str(tmp_path / "g")],
         "-n 99999999999 is above the limit of 100000 trees per command (set TREEGEN_MAX_TREES"),
    ]
    for argv, message in cases:
        assert main(argv) == 2
        assert message in capsys.readouterr().err
    assert not (tmp_path / "g").exists() and not (tmp_path / "geo").exists()
    monkeypatch.setenv("TREEGEN_MAX_STEPS", "2")
    assert main(["geodesic", t, t, "--steps", "3", "--out", str(tmp_path / "geo"), "--no-render"]) == 2
    assert "above the limit of 2 trees" in capsys.readouterr().err


def test_an_out_folder_that_is_a_file_is_named(tmp_path, capsys):
    path = treegen.save(tmp_path / "t.npz", treegen.example_tree(depth=2, children=2, grid=(8, 8)))
    (tmp_path / "afile").write_text("mine")
    assert main(["geodesic", str(path), str(path), "--steps", "2", "--out", str(tmp_path / "afile"), "--no-render"]) == 2
    assert f"error: {tmp_path / 'afile'} exists and is not a folder" in capsys.readouterr().err
    assert main(["generate", "--species", "herb", "--out", str(tmp_path / "afile"), "--max-branches", "3"]) == 2
    assert f"{tmp_path / 'afile'} exists and is not a folder" in capsys.readouterr().err
    assert (tmp_path / "afile").read_text() == "mine"


def test_the_mesh_suffixes_of_the_command_line_are_the_exporter_s():
    from treegen.cli import mesh_path
    from treegen.io.mesh import MESH_FORMATS

    for suffix in MESH_FORMATS:
        assert mesh_path(f"tree{suffix}").suffix == suffix
    with pytest.raises(Exception, match=" or ".join(MESH_FORMATS)):
        mesh_path("tree.xyz")


def test_the_tile_limit_of_the_command_line_is_the_renderer_s():
    from treegen.cli import tile_size
    from treegen.render import MAX_TILE

    assert tile_size(str(MAX_TILE)) == MAX_TILE
    with pytest.raises(Exception, match=rf"expected an integer in \[1, {MAX_TILE}\]"):
        tile_size(str(MAX_TILE + 1))


def test_module_entry_point_prints_help():
    res = subprocess.run([sys.executable, "-m", "treegen", "--help"], capture_output=True, text=True, check=True)
    for command in ("demo", "info", "export", "render"):
        assert command in res.stdout


@pytest.mark.skipif(not hasattr(signal, "SIGTERM") or sys.platform == "win32", reason="POSIX signals")
@pytest.mark.parametrize("sig, code", [(signal.SIGTERM, 143), (signal.SIGINT, 130)])
def test_a_terminated_command_exits_cleanly_and_leaves_no_temporary_files(tmp_path, sig, code):
    out = tmp_path / "trees"
    def default_signals():  # a job started in the background inherits SIGINT ignored; a user's shell does not
        signal.signal(signal.SIGINT, signal.SIG_DFL)
        signal.signal(signal.SIGTERM, signal.SIG_DFL)

    proc = subprocess.Popen([sys.executable, "-m", "treegen", "generate", "--species", "conifer", "-n", "500",
                             "--grid", "8", "8", "--out", str(out)], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            preexec_fn=default_signals)
    _wait_for_staged_trees(proc, out)  # stop it in the middle of its work
    proc.send_signal(sig)
    _, err = proc.communicate(timeout=60)
    assert proc.returncode == code, err
    assert "interrupted (files are written atomically" in err and "Traceback" not in err
    assert not out.exists()  # all the trees or none: the staged ones went with the stage, the folder it made too


def _wait_for_staged_trees(proc, out):
    deadline = time.monotonic() + 120
    while not (out.exists() and any(p.suffix == ".npz" for stage in out.glob(".stage-*") for p in stage.iterdir())):
        assert proc.poll() is None and time.monotonic() < deadline, proc.communicate()
        time.sleep(0.05)


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_a_killed_generate_leaves_no_trees_that_look_complete_and_the_next_run_cleans_up(tmp_path):
    out = tmp_path / "trees"
    argv = [sys.executable, "-m", "treegen", "generate", "--species", "conifer", "--grid", "8", "8", "--out", str(out)]
    proc = subprocess.Popen(argv + ["-n", "500"], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _wait_for_staged_trees(proc, out)
    proc.kill()  # SIGKILL: no clean-up at all
    proc.communicate(timeout=60)
    assert [p.name for p in out.iterdir() if not p.name.startswith(".")] == []
    assert len(list(out.glob(".stage-*"))) == 1
    with pytest.raises(ValueError, match="no tree files match"):
        treegen.TreeFolderDataset(out, pattern="**/*.npz")  # the staged trees are never data
    subprocess.run(argv + ["-n", "3"], check=True, capture_output=True)
    assert sorted(p.name for p in out.iterdir()) == ["conifer_0000.npz", "conifer_0001.npz", "conifer_0002.npz"]
    assert len(treegen.TreeFolderDataset(out)) == 3
