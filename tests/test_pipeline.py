import json

import pytest
import torch

import treegen
from treegen.cli import main
from treegen.models import PCAGaussian
from treegen.pipeline import load_config, validate_config


def _tiny(tmp_path):
    cfg = tmp_path / "tiny.yaml"
    cfg.write_text(
        "data: {species: herb, n: 5, seed: 3, max_branches: 6}\n"
        "grid: [12, 12]\n"
        "karcher: {iterations: 2}\n"
        "model: {n_components: 3, truncation: 2.0, min_branch_fraction: 0.0}\n"
        "samples: 2\n"
        f"output: {tmp_path / 'run'}\n"
        "render: false\n"
    )
    return cfg


def test_fit_writes_a_run_and_sample_reads_it(tmp_path, capsys):
    cfg = _tiny(tmp_path)
    assert main(["fit", "--config", str(cfg), "--json"]) == 0
    summary = json.loads(capsys.readouterr().out)
    run = tmp_path / "run"
    for name in ("model.npz", "mean.npz", "registered.npz", "summary.json", "config.yaml"):
        assert (run / name).is_file(), name
    assert list((run / "tensorboard").iterdir())
    assert list((run / "checkpoint").iterdir())  # the Karcher iterations, for a resumed fit
    assert not (run / "previews").exists()
    assert main(["fit", "--config", str(cfg)]) == 0
    wrote = capsys.readouterr().out
    assert "summary.json, tensorboard/" in wrote and "previews" not in wrote  # render: false writes none
    e = summary["karcher_energies"]
    assert all(b <= a + 1e-9 for a, b in zip(e, e[1:]))
    # the template, the samples' validity and fidelity, as the fit printed them
    t = summary["template"]
    assert t["min_support"] == 0.1 and t["slots"] == summary["layout_slots"] <= 6 / 0.1
    assert len(t["support"]) == t["slots"] and min(t["support"]) >= 0.1 and len(t["coverage"]) == 5
    assert summary["validity"]["invalid"] == 0 and summary["validity"]["samples"] == 1000
    assert set(summary["fidelity"]["ks"]) == {"branches", "depth", "height", "crown_width", "total_length", "mean_radius"}
    assert "template:" in wrote and "coverage of the trees' area" in wrote and "0 invalid" in wrote
    registered = treegen.load(run / "registered.npz")
    assert main(["info", str(run / "registered.npz"), "--ground", "--json"]) == 0
    info = json.loads(capsys.readouterr().out)
    assert info["validity"]["invalid"] == 0 and min(info["support"]) >= 0.1 and len(info["support"]) == t["slots"]
    model = PCAGaussian.load(run / "model.npz")
    assert registered.batch_size == 5 and model.n_components_ == 3
    assert torch.equal(model.parent_, registered.parent[0])
    assert main(["sample", "--model", str(run), "-n", "3", "--seed", "1", "--out", str(tmp_path / "s"), "--no-render", "--json"]) == 0
    out = json.loads(capsys.readouterr().out)
    assert sum(f.endswith(".obj") for f in out["files"]) == 3 and sum(f.endswith(".glb") for f in out["files"]) == 3
    a = treegen.load(tmp_path / "s" / "samples.npz")
    assert main(["sample", "--model", str(run), "-n", "3", "--seed", "1", "--out", str(tmp_path / "t"), "--no-render", "--no-meshes"]) == 0
    assert torch.equal(a.points, treegen.load(tmp_path / "t" / "samples.npz").points)
    # a smaller re-run into the same folder replaces the whole set; other files stay
    (tmp_path / "s" / "notes.txt").write_text("mine")
    assert main(["sample", "--model", str(run), "-n", "1", "--seed", "2", "--out", str(tmp_path / "s"), "--no-render"]) == 0
    assert sorted(p.name for p in (tmp_path / "s").iterdir()) == [
        "notes.txt", "sample_0000.glb", "sample_0000.npz", "sample_0000.obj", "samples.npz"]


def test_fit_says_when_the_karcher_mean_did_not_converge(tmp_path, capsys):
    from treegen.commands.fit import karcher_warning

    cfg = {"karcher": {"tol": 1e-3}}
    done = {"karcher_converged": True, "karcher_energies": [3.0, 2.0], "karcher_iterations": 2}
    assert karcher_warning(done, cfg) is None
    short = dict(done, karcher_converged=False, karcher_stalled=False)
    assert karcher_warning(short, cfg) == ("the Karcher mean did not converge in 2 iteration(s) (energy 3 -> 2, "
                                           "tol 0.001): raise karcher.iterations in the config and fit again")
    assert "stalled after 2 iteration(s)" in karcher_warning(dict(short, karcher_stalled=True), cfg)
    tiny = _tiny(tmp_path)
    tiny.write_text(tiny.read_text().replace("karcher: {iterations: 2}", "karcher: {iterations: 1, tol: 1.0e-9}"))
    assert main(["fit", "--config", str(tiny)]) == 0
    err = capsys.readouterr().err
    assert "warning: the Karcher mean did not converge in 1 iteration(s)" in err or "stalled" in err


def test_a_failed_refit_leaves_the_last_complete_run(tmp_path, monkeypatch):
    from treegen.pipeline import run_fit

    cfg = load_config(_tiny(tmp_path))
    run = tmp_path / "run"
    run_fit(cfg, progress=False)
    before = {name: (run / name).read_bytes() for name in ("model.npz", "mean.npz", "config.yaml", "summary.json")}
    other = dict(cfg, data=dict(cfg["data"], seed=4))

    def broken(self, path):
        raise RuntimeError("disk full")

    with monkeypatch.context() as m:
        m.setattr(PCAGaussian, "save", broken)
        with pytest.raises(RuntimeError, match="disk full"):
            run_fit(other, progress=False)
    # nothing half replaced: the earlier run stands, its summary included
    assert {name: (run / name).read_bytes() for name in before} == before
    assert not [p for p in run.iterdir() if p.name.startswith(".")]  # no staging left
    summary = run_fit(other, progress=False)
    assert json.loads((run / "summary.json").read_text()) == json.loads(json.dumps(summary))
    assert (run / "model.npz").read_bytes() != before["model.npz"]
    assert load_config(run / "config.yaml")["data"]["seed"] == 4
    assert not [p for p in run.iterdir() if p.name.startswith(".")]
    (run / "previews").mkdir()
    (run / "previews" / "mean.png").write_bytes(b"an older run's preview")
    run_fit(other, progress=False)  # render: false writes no previews, and keeps none of an older run
    assert not (run / "previews").exists()


def test_a_refit_on_a_changed_folder_starts_afresh(tmp_path):
    from treegen.data.species import generate_tree
    from treegen.pipeline import run_fit

    folder = tmp_path / "trees"
    for i in range(4):
        treegen.save(folder / f"t{i}.npz", generate_tree("herb", i, grid=(12, 12), max_branches=5))
    cfg = validate_config({"data": {"species": None, "folder": str(folder), "n": 4}, "grid": [12, 12],
                           "karcher": {"iterations": 2}, "model": {"n_components": 2}, "samples": 0,
                           "render": False, "output": str(tmp_path / "run")})
    first = run_fit(cfg, progress=False)
    treegen.save(folder / "t2.npz", generate_tree("herb", 40, grid=(12, 12), max_branches=5))
    second = run_fit(cfg, progress=False)  # same config, other trees: the old checkpoint is not resumed
    assert second["karcher_energies"][0] != first["karcher_energies"][0]
    import importlib

    with pytest.MonkeyPatch.context() as mp:  # unchanged: resumed, no iteration runs again
        mp.setattr(importlib.import_module("treegen.karcher"), "_mean_of",
                   lambda *args, **kwargs: pytest.fail("an iteration ran again"))
        again = run_fit(cfg, progress=False)
    assert again["karcher_energies"] == second["karcher_energies"]


def test_folder_data_is_checked_before_the_fit_naming_the_file(tmp_path):
    from treegen.data.species import generate_tree
    from treegen.pipeline import load_trees

    folder = tmp_path / "trees"
    treegen.save(folder / "a.npz", generate_tree("herb", 0, grid=(12, 12), max_branches=5))
    cfg = validate_config({"data": {"species": None, "folder": str(folder)}, "grid": [12, 12]})
    with pytest.raises(ValueError, match=r"data.folder .*trees holds 1 tree\(s\); a fit needs at least 2"):
        load_trees(cfg)
    treegen.save(folder / "b.npz", generate_tree("herb", 1, grid=(10, 12), max_branches=5))
    with pytest.raises(ValueError, match=r"b\.npz: tree 0 has grid \[10, 12\], but the config's grid is \[12, 12\]"):
        load_trees(cfg)


def test_a_folder_alone_replaces_the_default_species_and_gives_all_its_trees(tmp_path):
    from treegen.data.species import generate_tree
    from treegen.pipeline import load_trees

    folder = tmp_path / "trees"
    for i in range(20):
        treegen.save(folder / f"t{i:02d}.npz", generate_tree("herb", i, grid=(8, 8), max_branches=3))
    cfg = validate_config({"data": {"folder": str(folder)}, "grid": [8, 8]})
    assert cfg["data"]["species"] is None and load_trees(cfg).batch_size == 20  # not the default n of 16
    assert load_trees(validate_config({"data": {"folder": str(folder), "n": 5}, "grid": [8, 8]})).batch_size == 5
    assert validate_config({"data": {"folder": str(folder), "n": None}})["data"]["n"] is None
    with pytest.raises(ValueError, match=r"data.n must be an integer >= 2, got None"):
        validate_config({"data": {"species": "herb", "n": None}})


def test_backend_options_in_a_config_are_those_of_the_backend():
    cfg = validate_config({"backend": {"name": "processes", "workers": 2, "context": "forkserver", "retries": 1}})
    assert cfg["backend"] == {"name": "processes", "workers": 2, "context": "forkserver", "retries": 1}
    dask = validate_config({"backend": {"name": "dask", "address": "tcp://scheduler:8786"}})["backend"]
    assert dask == {"name": "dask", "workers": None, "address": "tcp://scheduler:8786"}


@pytest.mark.parametrize(
    "text, message",
    [
        ("data: {species: oak}\n", r"data.species must be one of .* got 'oak'"),
        ("data: {species: herb, folder: x}\n", r"exactly one of 'species' or 'folder'"),
        ("grid: [2, 32]\n", r"grid must be \[H, W\] with integers >= 3"),
        ("karcher: {iterations: 0}\n", r"karcher.iterations must be an integer >= 1"),
        ("colour: red\n", r"unknown key 'colour'"),
        ("karcher: {step: 1}\n", r"unknown key karcher.'step'"),
        ("data: [1, 2]\n", r"data must be a mapping"),
        ("grid: [32, 32\n", r"line \d+: not valid YAML"),
        ("karcher: {tol: x}\n", r"karcher.tol must be a finite number >= 0, got 'x'"),
        ("data: {max_branches: 0}\n", r"data.max_branches must be an integer >= 1 or null"),
        ("weights: {lambda_m: .nan}\n", r"weights.lambda_m must be a finite number >= 0"),
        ("model: {n_components: 0}\n", r"model.n_components=0 must be >= 1"),
        ("backend: {name: inprocess, workers: 4}\n", r"backend.workers must be null or 1 for the inprocess backend, got 4"),
        ("backend: {name: threads}\n", r"backend.name must be one of \('inprocess', 'processes', 'dask'\), got 'threads'"),
        ("backend: {name: processes, workers: 0}\n", r"backend.workers must be an integer >= 1 or null, got 0"),
        ("backend: {name: processes, address: x}\n",
         r"unknown key backend.'address' for the processes backend; expected name, workers, context, retries"),
        ("backend: [processes]\n", r"backend must be a mapping, got list"),
        ("backend: {name: processes, retries: -1}\n", r"backend.retries must be an integer >= 0, got -1"),
        ("backend: {name: processes, context: fork}\n", r"backend.context must be 'spawn' or 'forkserver'"),
        ("model: {truncation: -1}\n", r"model.truncation must be"),
        ("model: {presence: maybe}\n", r"model.presence must be one of \('sampled', 'continuous'\), got 'maybe'"),
        ("karcher: {min_support: 2}\n", r"karcher.min_support must be a number in \[0, 1\]"),
        ("render: maybe\n", r"render must be true or false, got 'maybe'"),
        ("output: 5\n", r"output must be a folder path \(a string\) or null .*got 5"),
        ("output: [a, b]\n", r"output must be a folder path \(a string\) or null \(given by --out\), got \['a', 'b'\]"),
        ("seed: 1\nseed: 2\n", r"bad.yaml line 2: not valid YAML \(key 'seed' is given twice in one mapping"),
        ("data:\n  species: herb\n  species: shrub\n", r"line 3: .*key 'species' is given twice"),
        ("grid: [1000, 1000]\n", r"bad.yaml: grid 1000 1000 \(1000000 points per branch\) is above the limit of "
                                 r"65536 points per branch \(set TREEGEN_MAX_GRID_POINTS to allow more\)"),
        ("data: {n: 1000000}\n", r"bad.yaml: data.n 1000000 is above the limit of 100000 trees per command"),
        ("backend: {name: dask, address: 8786}\n", r"backend.address must be a scheduler address string"),
        ("backend: {name: dask, connect_timeout: 0}\n", r"backend.connect_timeout must be a finite number of "
                                                        r"seconds > 0, got 0"),
        ("", r"bad.yaml: the config is empty"),
        ("# only a comment\n", r"bad.yaml: the config is empty"),
    ],
)
def test_bad_configs_name_the_key(tmp_path, text, message):
    path = tmp_path / "bad.yaml"
    path.write_text(text)
    with pytest.raises(ValueError, match=message) as info:
        load_config(path)
    assert "bad.yaml" in str(info.value)


def test_merge_keys_still_load_and_a_null_output_needs_out(tmp_path):
    from treegen.pipeline import run_fit

    path = tmp_path / "merge.yaml"
    path.write_text("data:\n  <<: {species: herb, n: 4}\n  n: 3\noutput: null\n")  # a merge key, then an override
    cfg = load_config(path)
    assert cfg["data"]["species"] == "herb" and cfg["data"]["n"] == 3 and cfg["output"] is None
    with pytest.raises(ValueError, match=r"no output folder: the config's output is null, so give one \(--out"):
        run_fit(cfg, progress=False)


def test_a_fit_that_fails_on_its_data_leaves_no_folder_behind(tmp_path):
    from treegen.pipeline import run_fit

    out = tmp_path / "runs" / "nothing"
    with pytest.raises(FileNotFoundError, match=r"data.folder: folder '.*nosuch' does not exist"):
        run_fit({"data": {"folder": str(tmp_path / "nosuch")}, "render": False}, out=out, progress=False)
    assert not (tmp_path / "runs").exists()  # neither the run folder nor the parent it made
    (tmp_path / "plain").write_text("a file")
    with pytest.raises(NotADirectoryError, match=r"plain exists and is not a folder \(wanted the folder .*plain/run\)"):
        run_fit({"data": {"species": "herb", "n": 2}, "render": False}, out=tmp_path / "plain" / "run", progress=False)
    with pytest.raises(IsADirectoryError, match=r": a folder, not a config file"):
        load_config(tmp_path)


def test_a_config_that_is_not_utf8_is_named(tmp_path):
    path = tmp_path / "latin1.yaml"
    path.write_bytes("data: {species: herb}  # r\xe9sum\xe9\n".encode("latin-1"))
    with pytest.raises(ValueError, match=r"latin1\.yaml: not a UTF-8 text file"):
        load_config(path)


def test_an_alias_bomb_is_refused_before_it_grows_and_errors_quote_values_briefly(tmp_path):
    import time

    levels = ["a0: &a0 [x, x, x, x, x, x, x, x, x, x]"]
    for i in range(1, 9):  # 10^9 values once expanded
        levels.append(f"a{i}: &a{i} [" + ", ".join([f"*a{i - 1}"] * 10) + "]")
    bomb = tmp_path / "bomb.yaml"
    bomb.write_text("\n".join(levels) + "\ngrid: *a8\n")
    t0 = time.perf_counter()
    with pytest.raises(ValueError, match=r"bomb.yaml line 1: not valid YAML .*expands to more than 10000 values"):
        load_config(bomb)
    assert time.perf_counter() - t0 < 5
    long = tmp_path / "long.yaml"
    long.write_text("grid: [" + ", ".join(["7"] * 5000) + "]\n")
    with pytest.raises(ValueError) as caught:
        load_config(long)
    assert "grid must be [H, W]" in str(caught.value) and len(str(caught.value)) < 300
    fine = tmp_path / "fine.yaml"  # anchors and merge keys of an ordinary size still work
    fine.write_text("common: &w {lambda_m: 1.0, lambda_p: 2.0, lambda_s: 1.0}\n")
    with pytest.raises(ValueError, match="unknown key 'common'"):
        load_config(fine)
    fine.write_text("weights: &w {lambda_m: 1.0, lambda_p: 2.0, lambda_s: 1.0}\n")
    assert load_config(fine)["weights"]["lambda_p"] == 2.0


def test_fit_removes_no_folder_of_the_users_that_stands_where_it_writes_a_file(tmp_path, capsys):
    cfg = _tiny(tmp_path)
    run = tmp_path / "run"
    (run / "model.npz").mkdir(parents=True)
    (run / "model.npz" / "mine.txt").write_text("keep me")
    assert main(["fit", "--config", str(cfg)]) == 2
    err = capsys.readouterr().err
    assert f"{run / 'model.npz'} is a folder where this command writes its model.npz file; move it away" in err
    assert (run / "model.npz" / "mine.txt").read_text() == "keep me"
    assert sorted(p.name for p in run.iterdir()) == ["model.npz"]  # nothing staged, nothing fitted
    (run / "model.npz" / "mine.txt").unlink()
    (run / "model.npz").rmdir()
    (run / "previews").write_text("a file of mine")
    assert main(["fit", "--config", str(cfg)]) == 2
    assert "is a file where this command writes its previews folder" in capsys.readouterr().err
    assert (run / "previews").read_text() == "a file of mine"


def test_staging_folders_of_killed_runs_are_removed_by_the_next_run_and_never_count_as_data(tmp_path):
    import os

    from treegen._atomic import staged_outputs
    from treegen.datasets import TreeFolderDataset

    out = tmp_path / "out"
    out.mkdir()
    tree = treegen.example_tree(depth=1, grid=(5, 6))
    dead = out / ".stage-999999999-0123456789abcdef"  # no such process
    older = out / ".stage-fedcba9876543210"  # named by an earlier version
    live = out / f".stage-{os.getpid()}-00112233445566ff"  # a run still going (this process)
    for folder in (dead, older, live):
        folder.mkdir()
        treegen.save(folder / "t.npz", tree)
    treegen.save(out / "mine.npz", tree)
    assert [p.name for p in TreeFolderDataset(out, pattern="**/*.npz").files] == ["mine.npz"]
    with staged_outputs(out, lambda name: False) as stage:
        treegen.save(stage / "new.npz", tree)
    assert not dead.exists() and not older.exists() and live.exists()
    assert sorted(p.name for p in out.iterdir() if not p.name.startswith(".")) == ["mine.npz", "new.npz"]


def test_a_damaged_checkpoint_is_kept_aside_and_the_fit_starts_afresh(tmp_path, capsys):
    cfg = _tiny(tmp_path)
    assert main(["fit", "--config", str(cfg)]) == 0
    (folder,) = (tmp_path / "run" / "checkpoint").iterdir()
    for step in folder.glob("step-*"):  # every kept step damaged: nothing to resume from
        (step / "state.json").write_text("{garbage")
    with pytest.warns(RuntimeWarning, match=r"the Karcher checkpoint could not be read .*kept as .*damaged-.* computed afresh"):
        assert main(["fit", "--config", str(cfg)]) == 0
    names = sorted(p.name for p in (tmp_path / "run" / "checkpoint").iterdir())
    assert len(names) == 2 and names[0] == folder.name and names[1].startswith(folder.name + ".damaged-")
    assert json.loads((tmp_path / "run" / "summary.json").read_text())["trees"] == 5


def test_every_shipped_config_is_valid():
    from pathlib import Path

    from treegen.data.species import list_species

    configs = sorted(Path(__file__).resolve().parents[1].joinpath("configs").glob("*.yaml"))
    names = {p.stem for p in configs}
    assert set(list_species()) <= names
    for p in configs:
        cfg = load_config(p)
        if p.stem == "own_trees":  # the example for one's own data: a folder, no species
            assert cfg["data"]["folder"] == "my_trees" and cfg["data"]["species"] is None
        else:
            assert cfg["data"]["species"] == p.stem
    assert validate_config({})["data"]["species"] == "shrub"


def _kill_when(proc, ready, what: str) -> None:
    """SIGKILL ``proc`` as soon as ``ready()`` holds (the command is in the middle of its work)."""
    import time

    deadline = time.monotonic() + 180
    while not ready():
        assert proc.poll() is None, f"the command ended before {what}: {proc.communicate()}"
        assert time.monotonic() < deadline, f"no {what} within 180 s"
        time.sleep(0.02)
    proc.kill()
    proc.communicate(timeout=60)


@pytest.mark.skipif(__import__("sys").platform == "win32", reason="POSIX signals")
def test_fit_and_sample_killed_outright_then_run_again_finish_and_leave_nothing_behind(tmp_path):
    import subprocess
    import sys

    cfg = _tiny(tmp_path)
    cfg.write_text(cfg.read_text().replace("karcher: {iterations: 2}", "karcher: {iterations: 3}"))
    run = tmp_path / "run"
    fit = [sys.executable, "-m", "treegen", "fit", "--config", str(cfg)]
    proc = subprocess.Popen(fit, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # killed once the first Karcher iteration is checkpointed: the next fit resumes from it
    _kill_when(proc, lambda: any(run.glob("checkpoint/*/step-*")), "a checkpoint")
    assert not (run / "summary.json").exists()
    done = subprocess.run(fit, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert (run / "summary.json").is_file() and not list(run.glob(".stage-*"))
    samples = tmp_path / "samples"
    sample = [sys.executable, "-m", "treegen", "sample", "--model", str(run), "-n", "400", "--seed", "1",
              "--out", str(samples), "--no-render"]
    proc = subprocess.Popen(sample, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    _kill_when(proc, lambda: any(f.suffix == ".obj" for s in samples.glob(".stage-*") for f in s.iterdir()), "staged meshes")
    assert [p.name for p in samples.iterdir() if not p.name.startswith(".")] == []  # nothing that looks complete
    again = sample[:7] + ["3"] + sample[8:]
    done = subprocess.run(again, capture_output=True, text=True)
    assert done.returncode == 0, done.stderr
    assert not list(samples.glob(".stage-*"))  # the killed run's stage removed
    assert treegen.load(samples / "samples.npz").batch_size == 3


def test_the_fit_s_sample_check_in_memory_bounded_blocks_equals_the_whole(monkeypatch):
    """A 2,000-branch model's 1,000 check samples would be 30 GB: they are drawn and counted in blocks."""
    import treegen.pipeline as pipeline
    from treegen.data import generate_trees

    pool = generate_trees("herb", n=12, seed=5, grid=(8, 8), max_branches=8)
    pool = pool.with_points(torch.where(torch.arange(12)[:, None, None, None, None] == 3, -pool.points, pool.points))

    class Drawn:  # hands out the pool in order, whatever the block size
        parent_ = pool.parent[0]

        def __init__(self):
            self.sizes, self.at = [], 0

        def sample(self, n, generator=None):
            self.sizes.append(n)
            self.at += n
            return pool[self.at - n : self.at]

    whole = pipeline.check_samples(Drawn(), pool, n=12)
    model = Drawn()
    monkeypatch.setattr(pipeline, "CHECK_BYTES", 5 * 4 * pool.num_slots * 8 * 8 * 3)
    blocks = pipeline.check_samples(model, pool, n=12)
    assert model.sizes == [5, 5, 2] and blocks == whole
    assert whole["validity"]["samples"] == 12 and whole["validity"]["inverted"] == 1  # the tree turned inside out
    # and no more than CHECK_TOTAL_BYTES of points in all (at least CHECK_LEAST trees), saying how many
    monkeypatch.setattr(pipeline, "CHECK_TOTAL_BYTES", 8 * 4 * pool.num_slots * 8 * 8 * 3)
    monkeypatch.setattr(pipeline, "CHECK_LEAST", 3)
    model = Drawn()
    fewer = pipeline.check_samples(model, pool, n=12)
    assert model.sizes == [5, 3] and fewer["validity"]["samples"] == fewer["fidelity"]["samples"] == 8
