"""Backends, memory-mapped resumable distance matrices, lazy folders and checkpoints (treegen.parallel)."""

from __future__ import annotations

import functools
import importlib.util
import json
import math
import os
import pickle
import signal
import subprocess
import sys
import textwrap
import time
import weakref

import numpy as np
import pytest
import torch

import treegen
from treegen.data.species import generate_tree, generate_trees
from treegen.datasets import TreeFolderDataset
from treegen.io.trees import save
from treegen.parallel import (
    Checkpoint,
    CheckpointError,
    distance_matrix,
    get_backend,
    matrix_progress,
    single_threaded,
    using_backend,
)
from treegen.parallel import matrix as matrix_module
from treegen.parallel.matrix import sidecar_path

HAS_DASK = importlib.util.find_spec("dask") is not None and importlib.util.find_spec("distributed") is not None
needs_dask = pytest.mark.skipif(not HAS_DASK, reason="dask/distributed not installed (pip install 'treegen[scale]')")


def small_trees(n: int, seed: int = 0):
    """``n`` herbs of at most 4 branches on an 8 x 8 grid (about 30 ms per registered pair)."""
    return generate_trees("herb", n, seed, grid=(8, 8), max_branches=4)


@pytest.fixture(scope="module")
def folder(tmp_path_factory):
    """Six one-tree files, and the items of their dataset as an in-memory list."""
    path = tmp_path_factory.mktemp("trees")
    for i in range(6):
        save(path / f"tree_{i:02d}.npz", generate_tree("herb", 10 + i, grid=(8, 8), max_branches=3 + i % 2))
    ds = TreeFolderDataset(path)
    return path, [ds[i] for i in range(len(ds))]


@pytest.fixture(scope="module")
def reference(folder, tmp_path_factory):
    """The in-process matrix of the folder's trees (block 2): what every backend must give."""
    _, items = folder
    return np.array(distance_matrix(items, tmp_path_factory.mktemp("ref") / "d.npy", block=2, progress=False))


# ------------------------------------------------------------------ backends
def test_matrix_equals_pair_loop(folder, tmp_path):
    """One pair per registration batch: the matrix is the loop over pairs with ``treegen.distance``."""
    _, items = folder
    n = len(items)
    loop = np.zeros((n, n))
    with single_threaded():
        for i in range(n):
            for j in range(i + 1, n):
                loop[i, j] = loop[j, i] = treegen.distance(items[i], items[j])
    old = os.umask(0o022)
    try:
        D = distance_matrix(items, tmp_path / "d.npy", block=4, pairs_per_batch=1, progress=False)
    finally:
        os.umask(old)
    assert (tmp_path / "d.npy").stat().st_mode & 0o777 == 0o644  # as a plain open makes it, not 0600
    assert isinstance(D, np.memmap) and D.shape == (n, n) and D.dtype == np.float64
    np.testing.assert_allclose(np.asarray(D), loop, rtol=0, atol=1e-12)
    assert np.array_equal(D, D.T) and not np.diag(D).any()
    # batches of pairs (register_pairs): a pair's result does not depend on its batch-mates
    batched = distance_matrix(items, tmp_path / "b.npy", block=4, progress=False)
    np.testing.assert_array_equal(np.asarray(batched), loop)


def test_processes_reads_folder_and_matches(folder, reference, tmp_path):
    """Workers load their own trees from (file, index) references: the in-process matrix."""
    path, _ = folder
    with get_backend("processes", workers=2) as backend:
        D = distance_matrix(TreeFolderDataset(path), tmp_path / "d.npy", block=2, backend=backend, progress=False)
        # map: order kept, every task with one torch thread
        assert backend.map(_threads_and_item, range(7), chunksize=3) == [(1, i) for i in range(7)]
        # tensors come back by value: no file descriptor kept per received tensor
        fds = len(os.listdir("/proc/self/fd")) if os.path.isdir("/proc/self/fd") else None
        out = backend.map(_tensors, range(300), chunksize=10)
        assert [float(t[0][0]) for t in out] == list(range(300))
        if fds is not None:
            assert len(os.listdir("/proc/self/fd")) - fds < 100
    np.testing.assert_allclose(np.asarray(D), reference, rtol=0, atol=1e-9)


@needs_dask
def test_dask_local_cluster_matches(folder, reference, tmp_path):
    path, items = folder
    with get_backend({"name": "dask", "workers": 2}) as backend:
        assert backend.name == "dask" and backend.workers == 2
        D = distance_matrix(TreeFolderDataset(path), tmp_path / "d.npy", block=2, backend=backend, progress=False)
        # a Karcher-style iteration: every tree registered onto one fixed tree
        got = backend.map(functools.partial(treegen.distance, items[0]), items, progress="register")
        assert backend.map(_threads_and_item, range(5), chunksize=2) == [(1, i) for i in range(5)]
        with pytest.raises(ValueError, match="math domain error"):
            backend.map(math.sqrt, [1.0, -1.0])
    with get_backend("inprocess") as backend:
        want = backend.map(functools.partial(treegen.distance, items[0]), items)
    np.testing.assert_allclose(np.asarray(D), reference, rtol=0, atol=1e-9)
    np.testing.assert_allclose(got, want, rtol=0, atol=1e-9)


def _threads_and_item(item):
    return torch.get_num_threads(), item


def _tensors(item):
    return [torch.full((4,), float(item)) for _ in range(10)]


def test_inprocess_sets_one_thread_and_restores(folder):
    _, items = folder
    before = torch.get_num_threads()
    torch.set_num_threads(3)  # not the machine's default: restored, not reset
    try:
        with get_backend() as backend:
            assert backend.map(_threads_and_item, "abc") == [(1, "a"), (1, "b"), (1, "c")]
            got = backend.map(functools.partial(treegen.distance, items[0]), items[1:3])
        assert torch.get_num_threads() == 3
    finally:
        torch.set_num_threads(before)
    with single_threaded():
        assert got == [treegen.distance(items[0], t) for t in items[1:3]]


def test_map_errors_and_configs():
    with get_backend({"name": "inprocess"}) as backend:
        with pytest.raises(ValueError, match="math domain error") as info:
            backend.map(math.sqrt, [4.0, 1.0, -1.0, 9.0], chunksize=2)
        if sys.version_info >= (3, 11):  # exception notes
            assert info.value.__notes__ == ["treegen: raised by sqrt on item 2 of the map"]
        with pytest.raises(ValueError, match="chunksize must be an integer >= 1, got 0"):
            backend.map(math.sqrt, [1.0], chunksize=0)
        with pytest.raises(TypeError, match="fn must be a callable"):
            backend.map(3, [1.0])
        assert get_backend(backend) is backend
        with using_backend(backend) as same:  # a given backend is left open
            assert same is backend
        assert backend.map(math.sqrt, [9.0]) == [3.0]
    with pytest.raises(RuntimeError, match="closed"):
        backend.map(math.sqrt, [1.0])
    with pytest.raises(ValueError, match=r"backend name must be one of .*'ray'"):
        get_backend("ray")
    with pytest.raises(ValueError, match="must have a 'name'"):
        get_backend({"workers": 2})
    with pytest.raises(ValueError, match="workers must be None or 1 for the inprocess backend, got 4"):
        get_backend({"name": "inprocess", "workers": 4})
    with pytest.raises(ValueError, match="workers must be an integer >= 1 or None, got 0"):
        get_backend("processes", workers=0)
    with pytest.raises(ValueError, match="context must be 'spawn' or 'forkserver'"):
        get_backend("processes", workers=1, context="fork")
    with pytest.raises(TypeError, match="unknown option for the processes backend"):
        get_backend("processes", workers=1, colour="red")


def _square_or_die(item):
    """``i * i`` after ``pause`` s, but first kill this worker ``deaths`` times for item ``i`` (counted in files)."""
    folder, i, deaths, pause = item
    seen = len([p for p in os.listdir(folder) if p.startswith(f"{i}-")])
    if seen < deaths:
        open(os.path.join(folder, f"{i}-{seen}"), "w").close()
        os.kill(os.getpid(), signal.SIGKILL)
    time.sleep(pause)
    return i * i


def _pid(item):
    return os.getpid()


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_a_dead_worker_is_replaced_and_only_the_task_that_killed_it_is_charged(tmp_path):
    def items(deaths, pause=0.0, n=6):
        folder = tmp_path / f"run{len(list(tmp_path.iterdir()))}"
        folder.mkdir()
        return [(str(folder), i, deaths.get(i, 0), pause if i == 0 else 0.0) for i in range(n)]

    with get_backend("processes", workers=2, retries=1) as be:
        assert be.describe()["retries"] == 1
        # items 1-3 each kill a worker once while item 0 runs on: item 0 is not charged their deaths
        assert be.map(_square_or_die, items({1: 1, 2: 1, 3: 1}, pause=1.0)) == [i * i for i in range(6)]
        with pytest.raises(RuntimeError, match=r"died \(killed, or out of memory\) 2 times while running items 4 of"):
            be.map(_square_or_die, items({4: 99}))
        for pid in set(be.map(_pid, range(4))):  # workers killed while the pool is idle
            os.kill(pid, signal.SIGKILL)
        time.sleep(0.5)
        assert be.map(_square_or_die, items({}, n=3)) == [0, 1, 4]
    with pytest.raises(ValueError, match="retries must be an integer >= 0, got -1"):
        get_backend("processes", workers=1, retries=-1)


_ORPHANS = textwrap.dedent(
    """
    import os, sys, time
    from treegen.parallel import get_backend

    def pid_then_wait(i):
        os.write(1, f"{os.getpid()}\\n".encode())  # one write: two workers' lines never interleave
        time.sleep(60 if i < 2 else 0)
        return i

    if __name__ == "__main__":
        with get_backend("processes", workers=2) as be:
            be.map(pid_then_wait, range(2), progress=None)
    """
)


def _die_once_or_always(item):
    folder, i, always = item
    marker = os.path.join(folder, str(i))
    if always or not os.path.exists(marker):
        open(marker, "w").close()
        os.kill(os.getpid(), signal.SIGKILL)
    return i * 10


@needs_dask
@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_dask_tries_a_task_again_when_its_only_worker_dies(tmp_path):
    with get_backend("dask", workers=1, retries=1) as be:  # fn lives on no other worker
        assert be.map(_die_once_or_always, [(str(tmp_path), 1, False)]) == [10]
        with pytest.raises(RuntimeError, match=r"worker processes died .* while running items 0 of the map"):
            be.map(_die_once_or_always, [(str(tmp_path), 2, True)])


@needs_dask
def test_an_unreachable_or_empty_dask_scheduler_is_named(capsys):
    import socket

    from dask.distributed import LocalCluster

    with socket.socket() as sock:  # a port nobody listens on
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    with pytest.raises(OSError, match=rf"address 'tcp://127.0.0.1:{port}': no dask scheduler answered within 1 s "
                                      r"\(.*\); start one \('dask scheduler'"):
        get_backend("dask", address=f"tcp://127.0.0.1:{port}", connect_timeout=1)
    with pytest.raises(ValueError, match=r"address 'garbage' is not a scheduler address like 'tcp://host:8786' "
                                         r"\(missing port number"):
        get_backend("dask", address="garbage")
    with LocalCluster(n_workers=0, processes=False, dashboard_address=None) as cluster:
        with pytest.raises(OSError, match=r"the scheduler has no worker after 1 s .*'dask worker ADDRESS'"):
            get_backend("dask", address=cluster.scheduler_address, connect_timeout=1)


@needs_dask
@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_a_dask_scheduler_lost_mid_map_is_an_os_error_naming_it():
    import socket
    import subprocess
    import threading

    with socket.socket() as sock:
        sock.bind(("127.0.0.1", 0))
        port = sock.getsockname()[1]
    address = f"tcp://127.0.0.1:{port}"
    quiet = {"stdout": subprocess.DEVNULL, "stderr": subprocess.DEVNULL}
    scheduler = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_scheduler", "--port", str(port),
                                  "--no-dashboard"], **quiet)
    worker = subprocess.Popen([sys.executable, "-m", "distributed.cli.dask_worker", address, "--nthreads", "1",
                               "--no-dashboard"], **quiet)
    try:
        with get_backend("dask", address=address, connect_timeout=60) as backend:
            threading.Timer(1.0, scheduler.kill).start()
            with pytest.raises(OSError, match=rf"lost the dask scheduler at '{address}' \(.*\); run again when it is "
                                              "back"):
                backend.map(time.sleep, [0.5] * 20)
    finally:
        for proc in (scheduler, worker):
            proc.kill()
            proc.wait()


def _lines(proc):
    """A queue of ``proc``'s stdout lines, read by a thread: ``get(timeout=...)`` fails where readline would hang."""
    import queue
    import threading

    lines = queue.Queue()
    threading.Thread(target=lambda: [lines.put(line) for line in proc.stdout], daemon=True).start()
    return lines


def _alive(pid: int) -> bool:
    """Whether process ``pid`` runs: an exited orphan waits as a zombie until its new parent reaps it."""
    try:
        os.kill(pid, 0)
    except ProcessLookupError:
        return False
    try:
        with open(f"/proc/{pid}/stat") as f:
            return f.read().rsplit(")", 1)[1].split()[0] != "Z"
    except OSError:
        return True


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_workers_exit_when_their_parent_is_killed(tmp_path):
    script = tmp_path / "orphans.py"  # a file: spawned workers re-import the main module
    script.write_text(_ORPHANS)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, text=True)
    lines = _lines(proc)
    pids = [int(lines.get(timeout=120)) for _ in range(2)]  # both workers are busy
    os.kill(proc.pid, signal.SIGKILL)
    proc.wait()

    deadline = time.monotonic() + 30
    while any(_alive(p) for p in pids) and time.monotonic() < deadline:
        time.sleep(0.1)
    left = [p for p in pids if _alive(p)]
    for p in left:
        os.kill(p, signal.SIGKILL)
    assert not left, f"workers {left} outlived their killed parent"


_INTERRUPTED = textwrap.dedent(
    """
    import os, signal, sys, time
    from treegen.parallel import get_backend

    def stop(signum, frame):
        raise KeyboardInterrupt  # as the treegen command line does with SIGTERM

    def pid_then_wait(i):
        os.write(1, f"{os.getpid()}\\n".encode())  # one write: two workers' lines never interleave
        time.sleep(60)
        return i

    if __name__ == "__main__":
        signal.signal(signal.SIGTERM, stop)
        with get_backend("processes", workers=1) as be:
            be.map(pid_then_wait, range(3), progress=None)
    """
)


@pytest.mark.skipif(sys.platform == "win32", reason="POSIX signals")
def test_an_interrupted_map_stops_its_workers_at_once(tmp_path):
    script = tmp_path / "interrupted.py"
    script.write_text(_INTERRUPTED)
    proc = subprocess.Popen([sys.executable, str(script)], stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)
    worker = int(_lines(proc).get(timeout=120))  # the first task runs
    t0 = time.monotonic()
    proc.send_signal(signal.SIGTERM)  # the parent only, as kill and timeout send it
    proc.wait(timeout=60)
    assert time.monotonic() - t0 < 20  # not after the running and the queued tasks
    deadline = time.monotonic() + 10
    while _alive(worker) and time.monotonic() < deadline:
        time.sleep(0.1)
    assert not _alive(worker)


# ------------------------------------------------------- resumable matrices
_KILLED_RUN = textwrap.dedent(
    """
    import sys, time
    import treegen.parallel.matrix as M
    from treegen.data.species import generate_trees

    original = M.register_pairs

    def slow(*args, **kwargs):  # leaves time to kill the run between blocks
        out = original(*args, **kwargs)
        time.sleep(0.25)
        return out

    M.register_pairs = slow
    trees = generate_trees("herb", 8, 3, grid=(8, 8), max_branches=4)
    M.distance_matrix(trees, sys.argv[1], block=2, progress=False)
    """
)


def test_killed_run_resumes_to_the_uninterrupted_result(tmp_path):
    out = tmp_path / "killed.npy"
    proc = subprocess.Popen([sys.executable, "-c", _KILLED_RUN, str(out)])
    try:
        deadline = time.monotonic() + 120
        state = None
        while time.monotonic() < deadline and proc.poll() is None:
            if sidecar_path(out).is_file():
                state = matrix_progress(out)
                if state["completed"] >= 1:
                    break
            time.sleep(0.01)
        assert proc.poll() is None, "the run ended before it could be killed"
        os.kill(proc.pid, signal.SIGKILL)
    finally:
        proc.wait()
    # what the killed run left is valid: a .npy of the full shape and a readable sidecar
    state = matrix_progress(out)
    assert 1 <= state["completed"] < state["blocks"] == 10
    left = np.lib.format.open_memmap(out, mode="r")
    assert left.shape == (8, 8) and np.isnan(left).any()
    del left

    trees = small_trees(8, seed=3)
    calls = []
    original = matrix_module._block_task
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(matrix_module, "_block_task", lambda task: calls.append(1) or original(task))
        resumed = np.array(distance_matrix(trees, out, block=2, progress=False))
    assert len(calls) == state["blocks"] - state["completed"]  # only the missing blocks
    fresh = np.array(distance_matrix(trees, tmp_path / "fresh.npy", block=2, progress=False))
    np.testing.assert_allclose(resumed, fresh, rtol=0, atol=1e-9)
    assert matrix_progress(out)["complete"]
    assert not list(tmp_path.glob(".*.tmp"))  # what the kill left half-written was cleaned up


def _blocks_of(n, block):
    return matrix_module._blocks(n, block)


def test_damaged_and_unrecorded_blocks_are_recomputed(tmp_path):
    trees = small_trees(5, seed=1)
    out = tmp_path / "d.npy"
    full = np.array(distance_matrix(trees, out, block=2, progress=False))
    blocks = _blocks_of(5, 2)
    assert matrix_progress(out)["blocks"] == len(blocks) == 6

    # (1) a block recorded as done whose values were lost (NaN in its mirror half)
    mm = np.lib.format.open_memmap(out, mode="r+")
    mm[2:4, 0:2] = np.nan  # mirror of block (0, 1)
    # (2) a block written but not recorded, as when killed between flush and sidecar: stale values
    mm[4:5, 2:4] = 123.0  # block (1, 2)
    mm.flush()
    del mm
    record = matrix_module._read_sidecar(sidecar_path(out))
    done = record.pop("done")
    done[blocks.index((1, 2))] = False
    matrix_module._write_sidecar(sidecar_path(out), {k: v for k, v in record.items() if k != "completed"}, done)

    calls = []
    original = matrix_module._block_task
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(matrix_module, "_block_task", lambda task: calls.append(1) or original(task))
        again = np.array(distance_matrix(trees, out, block=2, progress=False))
        assert len(calls) == 2
        # a complete matrix is returned as it is
        distance_matrix(trees, out, block=2, progress=False)
        assert len(calls) == 2
    np.testing.assert_allclose(again, full, rtol=0, atol=1e-12)


def test_resume_refuses_another_computation_and_damaged_files(tmp_path):
    trees = small_trees(3, seed=2)
    out = tmp_path / "d.npy"
    full = np.array(distance_matrix(trees, out, block=2, progress=False))
    with pytest.raises(ValueError, match=r"records another computation \(options"):
        distance_matrix(trees, out, block=2, progress=False, rotation="none")
    # the same computation spelled otherwise (a default given, an int for a float): returned, not refused
    same = np.array(distance_matrix(trees, out, block=2, progress=False, rotation="so3", lambda_m=1))
    np.testing.assert_array_equal(same, full)
    # a sidecar of an older treegen, options recorded as given: resumed too
    side = sidecar_path(out)
    record = json.loads(side.read_text())
    record["options"] = {}
    side.write_text(json.dumps(record))
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(matrix_module, "_block_task", lambda task: pytest.fail("recomputed a block"))
        np.testing.assert_array_equal(np.array(distance_matrix(trees, out, block=2, progress=False)), full)
    with pytest.raises(ValueError, match=r"records another computation \(block"):
        distance_matrix(trees, out, block=1, progress=False)
    with pytest.raises(TypeError, match=r"unknown registration options \['lambda_q'\]"):
        distance_matrix(trees, out, lambda_q=1.0)
    with pytest.raises(ValueError, match="block must be an integer >= 1, got 0"):
        distance_matrix(trees, out, block=0)
    # a matrix file that is not an (n, n) float64 .npy any more: started again, with a warning
    out.write_bytes(b"not a npy file")
    with pytest.warns(UserWarning, match="starting the matrix again"):
        again = np.array(distance_matrix(trees, out, block=2, progress=False))
    np.testing.assert_allclose(again, full, rtol=0, atol=1e-12)
    # a damaged sidecar is named with its line; resume=False starts again
    text = sidecar_path(out).read_text()
    sidecar_path(out).write_text(text[: len(text) // 2])
    with pytest.raises(ValueError, match=r"d\.npy\.done\.json:\d+: .* not valid JSON"):
        distance_matrix(trees, out, block=2, progress=False)
    again = np.array(distance_matrix(trees, out, block=2, resume=False, progress=False, rotation="none"))
    assert matrix_progress(out)["complete"] and again.shape == (3, 3)


@pytest.mark.parametrize("denied", [PermissionError(13, "Permission denied"), OSError(30, "Read-only file system")])
def test_a_complete_read_only_matrix_is_returned_not_recomputed(tmp_path, monkeypatch, denied):
    trees = small_trees(3, seed=2)
    out = tmp_path / "d.npy"
    full = np.array(distance_matrix(trees, out, block=2, progress=False))
    before = out.read_bytes()
    real_open = np.lib.format.open_memmap

    def read_only(path, mode="r+", **kw):  # what chmod 444 (for a user who is not root) or a read-only mount does
        if mode != "r":
            raise denied
        return real_open(path, mode=mode, **kw)

    def no_lock(lock, what):
        raise denied  # a read-only folder

    monkeypatch.setattr(np.lib.format, "open_memmap", read_only)
    monkeypatch.setattr(matrix_module, "_block_task", lambda task: pytest.fail("recomputed a block"))
    np.testing.assert_array_equal(np.array(distance_matrix(trees, out, block=2, progress=False)), full)
    monkeypatch.setattr(matrix_module, "exclusive", no_lock)
    np.testing.assert_array_equal(np.array(distance_matrix(trees, out, block=2, progress=False)), full)
    assert out.read_bytes() == before
    with pytest.raises(OSError):  # nothing to read back from another computation's folder
        distance_matrix(trees, tmp_path / "other.npy", block=2, progress=False)


def test_resume_refuses_other_trees_of_the_same_count(tmp_path):
    from treegen.datasets import SpeciesDataset

    def herbs(seed):
        return SpeciesDataset("herb", 3, seed=seed, grid=(8, 8), max_branches=3)

    distance_matrix(herbs(0), tmp_path / "s.npy", block=2, progress=False, rotation="none", reparam=False)
    with pytest.raises(ValueError, match=r"records another computation \(source"):
        distance_matrix(herbs(1), tmp_path / "s.npy", block=2, progress=False, rotation="none", reparam=False)
    files = tmp_path / "trees"
    for i in range(3):
        save(files / f"t{i}.npz", generate_tree("herb", i, grid=(8, 8), max_branches=3))
    distance_matrix(TreeFolderDataset(files), tmp_path / "f.npy", block=2, progress=False, rotation="none", reparam=False)
    save(files / "t1.npz", generate_tree("herb", 100, grid=(8, 8), max_branches=3))  # same name, other tree
    with pytest.raises(ValueError, match=r"records another computation \(source"):
        distance_matrix(TreeFolderDataset(files), tmp_path / "f.npy", block=2, progress=False, rotation="none", reparam=False)
    with pytest.raises(ValueError, match=r"trees must share one dtype and grid: trees\[0\] is torch.float32 with grid \(8, 8\)"):
        distance_matrix([small_trees(1)[0], small_trees(1)[0].to(dtype=torch.float64)], tmp_path / "m.npy")


def test_a_second_writer_is_refused_while_the_first_works(tmp_path):
    from treegen._atomic import exclusive

    trees = small_trees(2)
    with exclusive(tmp_path / "d.npy.lock", "held here"):  # as another process holding the matrix would
        code = ("import sys, treegen; from treegen.parallel import distance_matrix; "
                "from treegen.data.species import generate_trees; "
                "distance_matrix(generate_trees('herb', 2, 0, grid=(8, 8), max_branches=4), sys.argv[1], progress=False)")
        res = subprocess.run([sys.executable, "-c", code, str(tmp_path / "d.npy")], capture_output=True, text=True,
                             check=False)
        assert res.returncode != 0 and "d.npy.lock: this distance matrix is being written by another process" in res.stderr
    assert not (tmp_path / "d.npy").exists()
    distance_matrix(trees, tmp_path / "d.npy", progress=False)  # released: works


# -------------------------------------------------------------- lazy folders
def _rss_bytes() -> int:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * os.sysconf("SC_PAGE_SIZE")


@pytest.mark.skipif(not os.path.exists("/proc/self/statm"), reason="needs /proc/self/statm (Linux) to read RSS")
def test_folder_of_1000_trees_is_read_lazily_with_flat_memory(tmp_path):
    shapes = [generate_tree("herb", k, grid=(4, 4), max_branches=2 + k % 2) for k in range(10)]
    for i in range(1000):
        t = shapes[i % 10]
        save(tmp_path / f"t_{i:04d}.npz", t.with_points(t.points + 1e-3 * i))
    loads = []
    original = treegen.datasets.load
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(treegen.datasets, "load", lambda *a, **k: loads.append(1) or original(*a, **k))
        ds = TreeFolderDataset(tmp_path)
        assert len(ds) == 1000 and not loads  # construction reads headers only
        alive = weakref.WeakSet()
        areas = []
        for i in range(100):  # warm up allocator and caches
            areas.append(float(ds[i].srnf().square().sum()))
        rss0 = _rss_bytes()
        for i in range(100, 1000):
            item = ds[i]
            alive.add(item)
            areas.append(float(item.srnf().square().sum()))
            del item
        growth = _rss_bytes() - rss0
    assert len(loads) == 1000  # each file loaded once, when its item was asked for
    assert len(alive) <= 2  # items are not kept by the dataset (at most its one-file cache)
    assert growth < 50 * 2**20, f"RSS grew by {growth / 2**20:.1f} MiB while iterating"
    assert all(np.isfinite(areas))


# --------------------------------------------------------------- checkpoints
def _state(k: int):
    trees = small_trees(2, seed=k)
    return {
        "mean": trees,
        "energies": torch.linspace(0, 1, 5, dtype=torch.float64) * k,
        "grad": torch.arange(6, dtype=torch.bfloat16).reshape(2, 3),
        "index": np.arange(4, dtype=np.int32) + k,
        "iteration": k,
        "step_size": 0.5 / (k + 1),
        "converged": False,
        "history": [1.0, 0.5, None],
        "config": {"backend": {"name": "processes", "workers": 2}},
        "scalar": np.float64(2.5),
    }


def _assert_state_equal(got, want):
    assert set(got) == set(want)
    for key, w in want.items():
        g = got[key]
        if isinstance(w, treegen.TreeBatch):
            for a, b in zip((g.points, g.parent, g.s, g.mask), (w.points, w.parent, w.s, w.mask)):
                assert torch.equal(a, b)
        elif isinstance(w, torch.Tensor):
            assert g.dtype == w.dtype and torch.equal(g, w)
        elif isinstance(w, np.ndarray):
            assert g.dtype == w.dtype and np.array_equal(g, w)
        else:
            assert g == w


def test_checkpoint_round_trip_keeps_last_two(tmp_path):
    ck = Checkpoint(tmp_path / "ck")
    assert ck.load_latest() is None
    for k in range(4):
        ck.save(k, _state(k))
    step, state = ck.load_latest()
    assert step == 3 and ck.steps() == [2, 3]
    _assert_state_equal(state, _state(3))
    ck.save(3, _state(1))  # the same step saved again replaces it
    step, state = ck.load_latest()
    assert step == 3
    _assert_state_equal(state, _state(1))
    ck.clear()
    assert ck.load_latest() is None and ck.steps() == []


def test_checkpoint_falls_back_to_the_step_before_and_survives_a_killed_resave(tmp_path):
    ck = Checkpoint(tmp_path / "ck")
    ck.save(1, _state(1))
    ck.save(2, _state(2))
    (ck.folder / "step-000000000002" / "arrays.npz").write_bytes(b"damaged")
    with pytest.warns(UserWarning, match=r"arrays\.npz: not a readable \.npz.*resuming from the step before"):
        step, state = ck.load_latest()
    assert step == 1
    _assert_state_equal(state, _state(1))
    # a re-save of step 2 killed between moving the old copy aside and putting the new one in place
    ck.save(2, _state(2))
    aside = ck.folder / ".old-step-000000000002-x"
    aside.mkdir()
    os.replace(ck.folder / "step-000000000002", aside / "step-000000000002")
    step, state = ck.load_latest()
    assert step == 2 and not aside.exists()
    _assert_state_equal(state, _state(2))
    pointer = json.loads((ck.folder / "latest").read_text())
    (ck.folder / "latest").write_text(json.dumps({**pointer, "history": []}))
    with pytest.raises(CheckpointError, match=r"latest:1: history must be a list of step folders"):
        ck.load_latest()



def test_checkpoint_keeps_a_model_and_an_optimiser_state_dict_nested(tmp_path):
    model = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    optimiser = torch.optim.Adam(model.parameters(), lr=1e-3)
    model(torch.randn(5, 3)).square().sum().backward()
    optimiser.step()  # Adam's state: per-parameter tensors under integer keys
    state = {"model": model.state_dict(), "optimiser": optimiser.state_dict(), "epoch": 3}
    ck = Checkpoint(tmp_path / "ck")
    ck.save(7, state)
    step, back = ck.load_latest()
    assert step == 7 and back["epoch"] == 3
    fresh = torch.nn.Sequential(torch.nn.Linear(3, 4), torch.nn.Linear(4, 2))
    fresh.load_state_dict(back["model"])
    assert all(torch.equal(a, b) for a, b in zip(model.state_dict().values(), fresh.state_dict().values()))
    again = torch.optim.Adam(fresh.parameters(), lr=1e-3)
    again.load_state_dict(back["optimiser"])
    assert sorted(back["optimiser"]["state"]) == [0, 1, 2, 3]
    for k, v in optimiser.state_dict()["state"].items():
        for name, x in v.items():
            assert torch.equal(torch.as_tensor(again.state_dict()["state"][k][name]), torch.as_tensor(x))
    # JSON values: tuples (Adam's betas) come back as lists
    assert back["optimiser"]["param_groups"] == json.loads(json.dumps(optimiser.state_dict()["param_groups"]))
    with pytest.raises(TypeError, match=r"state\['m'\]\[1\]\['x'\] must be a tensor, .* got object"):
        ck.save(8, {"m": {1: {"x": object()}}})
    with pytest.raises(TypeError, match=r"state keys must be strings, got 3"):
        ck.save(8, {3: torch.zeros(1)})


def test_a_checkpoint_step_whose_arrays_are_garbled_falls_back_to_the_step_before(tmp_path):
    ck = Checkpoint(tmp_path / "ck")
    ck.save(1, {"x": torch.arange(5000.0)})
    ck.save(2, {"x": torch.arange(5000.0) + 1})
    arrays = ck.folder / "step-000000000002" / "arrays.npz"
    data = bytearray(arrays.read_bytes())
    data[300:600] = bytes(300)  # inside the member: a CRC error on reading, not on opening
    arrays.write_bytes(bytes(data))
    with pytest.warns(UserWarning, match=r"arrays.npz: array of key 'x' missing or unreadable .*resuming from the step before"):
        step, state = ck.load_latest()
    assert step == 1 and torch.equal(state["x"], torch.arange(5000.0))


def test_checkpoint_failed_save_leaves_latest(tmp_path):
    ck = Checkpoint(tmp_path / "ck")
    ck.save(1, _state(1))
    with pytest.raises(TypeError, match=r"state\['bad'\] must be a tensor, a numpy array, a TreeBatch"):
        ck.save(2, {**_state(2), "bad": object()})
    with pytest.raises(TypeError, match=r"state\['obj'\]: numpy arrays of dtype object"):
        ck.save(2, {"obj": np.array([{}, 1], dtype=object)})

    def broken(*args, **kwargs):  # fails half-way, after the arrays were written
        raise OSError("disk full")

    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(json, "dump", broken)
        with pytest.raises(OSError, match="disk full"):
            ck.save(2, _state(2))
    step, state = ck.load_latest()
    assert step == 1 and ck.steps() == [1]
    _assert_state_equal(state, _state(1))
    assert sorted(p.name for p in ck.folder.iterdir()) == ["latest", "step-000000000001"]
    (ck.folder / "step-000000000001" / "state.json").write_text('{"format": ')
    with pytest.raises(CheckpointError, match=r"state\.json:1: not valid JSON"):
        ck.load_latest()


def test_checkpoint_uses_no_pickle(tmp_path):
    def refuse(*args, **kwargs):
        raise AssertionError("pickle was used")

    ck = Checkpoint(tmp_path / "ck")
    with pytest.MonkeyPatch.context() as mp:
        for name in ("dump", "dumps", "load", "loads"):
            mp.setattr(pickle, name, refuse)
        mp.setattr(pickle, "Pickler", refuse)
        mp.setattr(pickle, "Unpickler", refuse)
        ck.save(0, _state(0))
        _assert_state_equal(ck.load_latest()[1], _state(0))
    for npz in ck.folder.rglob("*.npz"):
        with np.load(npz, allow_pickle=False) as archive:
            for key in archive.files:
                assert archive[key].dtype != object


def test_pairwise_distances_on_a_backend_equal_the_serial_ones():
    from treegen.data.species import generate_tree

    trees = [generate_tree("herb", s, grid=(8, 8), max_branches=4) for s in range(4)]
    serial = treegen.pairwise_distances(trees, progress=False, pairs_per_batch=3, rotation="none")
    with get_backend("processes", workers=2) as backend:
        spread = treegen.pairwise_distances(trees, progress=False, pairs_per_batch=3, rotation="none", backend=backend)
    assert torch.allclose(spread, serial, rtol=1e-6, atol=1e-9)
