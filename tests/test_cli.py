import json
import subprocess
import sys

import pytest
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
    assert main(["export", str(path), "--out", str(tmp_path / "t.ply"), "--index", "1", "--json"]) == 0
    assert json.loads(capsys.readouterr().out)["tree"] == 1
    assert (tmp_path / "t.ply").is_file()
    assert main(["export", str(path), "--out", str(tmp_path / "t.xyz")]) == 2
    assert "path must end in one of" in capsys.readouterr().err
    with pytest.raises(SystemExit, match=r"--index must be in \[0, 1\] for a file of 2 trees, got 5"):
        main(["export", str(path), "--out", str(tmp_path / "u.ply"), "--index", "5"])
    (tmp_path / "bad.npz").write_text("nope")
    assert main(["info", str(tmp_path / "bad.npz")]) == 2
    assert "bad.npz: not a treegen .npz tree file" in capsys.readouterr().err
    assert not (tmp_path / "u.ply").exists()


def test_module_entry_point_prints_help():
    res = subprocess.run([sys.executable, "-m", "treegen", "--help"], capture_output=True, text=True, check=True)
    for command in ("demo", "info", "export", "render"):
        assert command in res.stdout
