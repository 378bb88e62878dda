"""Distance matrices larger than memory: a memory-mapped ``.npy`` filled block by block, resumable.

:func:`distance_matrix` writes the ``(n, n)`` float64 matrix of registered
distances into a ``.npy`` file opened with :func:`numpy.lib.format.open_memmap`.
The upper triangle is cut into blocks of ``block x block`` pairs (``i < j``
inside the diagonal blocks); each block is one backend task, its values are
written (and mirrored) into the file, flushed, and only then recorded as done
in the sidecar ``out + ".done.json"``, which is replaced atomically. A
process killed at any moment therefore leaves a valid ``.npy`` file and a
valid sidecar; the blocks the sidecar does not list hold ``NaN`` or stale
values and are recomputed by the next call (``resume=True``), which ends with
the matrix an uninterrupted run gives.

Only the trees of the blocks in flight are in memory. From a
:class:`~treegen.datasets.TreeFolderDataset` the tasks carry
``(file, index in file)`` references and each worker loads its own trees, so
the parent process never holds trees and the messages stay a few hundred
bytes whatever the tree size; other inputs (a ``TreeBatch``, a list of them,
any dataset of ``B = 1`` trees) send the trees of the block with the task.
"""

from __future__ import annotations

import base64
import contextlib
import errno
import glob
import hashlib
import inspect
import json
import math
import warnings
from pathlib import Path

import numpy as np
import torch

from .._atomic import atomic_path, atomic_write, exclusive, temp_prefix
from .._checks import check_int
from ..registration.register import register_pairs, settled_options
from ..structures import TreeBatch
from .backends import split_trees, using_backend

__all__ = ["distance_matrix", "matrix_progress", "sidecar_path"]

FORMAT = "treegen-distance-matrix-progress"
VERSION = 1
_STRIPE_BYTES = 64 << 20  # rows handled at once when filling or checking the file


def sidecar_path(out) -> Path:
    """The progress file of the matrix ``out``: ``out + ".done.json"``."""
    out = Path(out)
    return out.with_name(out.name + ".done.json")


def _blocks(n: int, block: int) -> list[tuple[int, int]]:
    """Block coordinates ``(a, b)``, ``a <= b``, row by row."""
    nb = math.ceil(n / block)
    return [(a, b) for a in range(nb) for b in range(a, nb)]


# ----------------------------------------------------------------- the inputs
class _Source:
    """What the tasks receive for a range of items, and a fingerprint of the collection."""

    def __init__(self, trees):
        from ..datasets import TreeFolderDataset

        self.dataset = None
        self.items = None
        if isinstance(trees, TreeFolderDataset):
            self.kind = "files"
            self.dataset = trees
            self.n = len(trees)
            h = hashlib.sha256()
            for path, count in zip(trees.files, trees.counts):  # the contents: a rewritten file is other trees
                digest = _file_sha256(path)
                h.update(f"{path.relative_to(trees.folder)}\0{count}\0{digest}\0".encode())
            h.update(f"{trees.dtype}\0{trees.compact}".encode())
            self.fingerprint = f"files:{h.hexdigest()}"
        elif isinstance(trees, TreeBatch) or (isinstance(trees, (list, tuple)) and trees
                                              and all(isinstance(t, TreeBatch) for t in trees)):
            self.kind = "trees"
            self.items = split_trees(trees)  # views would carry the whole batch into every task
            self.n = len(self.items)
            self.fingerprint = f"trees:{_hash_trees(self.items)}"
        elif hasattr(trees, "__getitem__") and hasattr(trees, "__len__"):
            self.kind = "dataset"
            self.dataset = trees
            self.n = len(trees)
            # the items themselves (read once here): a class name and a length say nothing of the trees
            name = f"{type(trees).__module__}.{type(trees).__qualname__}"
            self.fingerprint = f"dataset:{name}:{_hash_trees(self._checked_item(i) for i in range(self.n))}"
        else:
            raise TypeError(
                "trees must be a TreeBatch, a list of TreeBatch, a TreeFolderDataset or a dataset of B = 1 trees, "
                f"got {type(trees).__name__}"
            )
        if self.n < 1:
            raise ValueError("trees must hold at least one tree, got an empty collection")

    def payload(self, start: int, stop: int):
        """Items ``start:stop`` for a task: file references, or the trees themselves."""
        if self.kind == "files":
            refs = [self.dataset.locate(i) for i in range(start, stop)]
            return ("files", [(str(p), j) for p, j in refs], str(self.dataset.dtype).removeprefix("torch."),
                    self.dataset.compact)
        if self.kind == "trees":
            return ("trees", self.items[start:stop])
        return ("trees", split_trees([self._checked_item(i) for i in range(start, stop)]))

    def _checked_item(self, i: int) -> TreeBatch:
        t = self.dataset[i]
        if not isinstance(t, TreeBatch) or t.batch_size != 1:
            raise TypeError(f"trees[{i}] must be a TreeBatch of one tree (B = 1), got {t!r:.80}")
        return t


def _file_sha256(path) -> str:
    h = hashlib.sha256()
    with open(path, "rb") as f:
        for chunk in iter(lambda: f.read(1 << 20), b""):
            h.update(chunk)
    return h.hexdigest()


def _hash_trees(trees) -> str:
    """SHA-256 of the trees' tensors and dtypes, in order; refuses a collection of mixed dtypes or grids."""
    h = hashlib.sha256()
    first = None
    for i, t in enumerate(trees):
        kind = (t.dtype, t.grid_size)
        if first is None:
            first = kind
        elif kind != first:
            raise ValueError(
                f"trees must share one dtype and grid: trees[0] is {first[0]} with grid {first[1]}, "
                f"trees[{i}] is {kind[0]} with grid {kind[1]}"
            )
        h.update(t.fingerprint().encode())
    return h.hexdigest()


def _materialise(payload) -> list[TreeBatch]:
    """The trees of a payload (in a worker: loads the files of ``"files"`` payloads, each file once)."""
    if payload[0] == "trees":
        return list(payload[1])
    from ..io.trees import load

    _, refs, dtype, compact = payload
    dtype = getattr(torch, dtype)
    loaded: dict[str, TreeBatch] = {}
    out = []
    for path, j in refs:
        if path not in loaded:
            loaded[path] = load(path, dtype=dtype)
        item = loaded[path][j]
        out.append(item.tree_list()[0] if compact else item)  # as TreeFolderDataset.__getitem__ does
    return out


def _block_task(task: dict) -> np.ndarray:
    """Distances of one block, ``(rows, cols)`` float64 (a diagonal block: symmetric, zero diagonal).

    ``d(i, j)`` registers tree ``j`` (source) onto tree ``i`` (target) for
    ``i < j``, in batches of ``pairs_per_batch`` pairs, as
    :func:`treegen.pairwise_distances` does.
    """
    rows = _materialise(task["rows"])
    diagonal = task["cols"] is None
    cols = rows if diagonal else _materialise(task["cols"])
    pairs = [(i, j) for i in range(len(rows)) for j in range(len(cols)) if (i < j or not diagonal)]
    values = np.zeros((len(rows), len(cols)), dtype=np.float64)
    step = task["pairs_per_batch"]
    for start in range(0, len(pairs), step):
        chunk = pairs[start : start + step]
        results = register_pairs([rows[i] for i, _ in chunk], [cols[j] for _, j in chunk], **task["options"])
        for (i, j), r in zip(chunk, results):
            values[i, j] = r.distance
    if diagonal:
        values = values + values.T
    return values


# ----------------------------------------------------------- the progress file
def _encode(done: np.ndarray) -> str:
    return base64.b64encode(np.packbits(done.astype(np.uint8)).tobytes()).decode("ascii")


def _decode(text: str, count: int) -> np.ndarray:
    bits = np.unpackbits(np.frombuffer(base64.b64decode(text.encode("ascii"), validate=True), dtype=np.uint8))
    if len(bits) < count:
        raise ValueError(f"the done bitmap has {len(bits)} bits, expected {count}")
    return bits[:count].astype(bool)


def _write_sidecar(path: Path, meta: dict, done: np.ndarray) -> None:
    record = {**meta, "completed": int(done.sum()), "done": _encode(done)}
    with atomic_write(path, "w") as f:
        json.dump(record, f, indent=1, sort_keys=True)


def _read_sidecar(path: Path) -> dict:
    try:
        with open(path, encoding="utf-8") as f:
            record = json.load(f)
    except json.JSONDecodeError as exc:
        raise ValueError(
            f"{path}:{exc.lineno}: the progress file of the distance matrix is not valid JSON ({exc.msg}); "
            "pass resume=False to start again"
        ) from exc
    if not isinstance(record, dict) or record.get("format") != FORMAT:
        raise ValueError(f"{path}:1: not a distance-matrix progress file (format must be {FORMAT!r})")
    if record.get("version") != VERSION:
        raise ValueError(f"{path}:1: unknown version {record.get('version')!r} (this treegen reads version {VERSION})")
    try:
        record["done"] = _decode(record["done"], int(record["blocks"]))
    except (KeyError, ValueError, TypeError) as exc:
        raise ValueError(f"{path}:1: malformed done bitmap ({exc}); pass resume=False to start again") from exc
    return record


def matrix_progress(out) -> dict | None:
    """Progress of the matrix ``out`` from its sidecar, or ``None`` when there is none.

    Returns:
        ``{"n", "block", "blocks" (total), "completed", "complete" (bool),
        "done" ((blocks,) bool, row by row over the upper-triangle blocks)}``.
    """
    path = sidecar_path(out)
    if not path.is_file():
        return None
    record = _read_sidecar(path)
    return {
        "n": record["n"],
        "block": record["block"],
        "blocks": record["blocks"],
        "completed": int(record["done"].sum()),
        "complete": bool(record["done"].all()),
        "done": record["done"],
    }


# ------------------------------------------------------------- the matrix file
def _create_matrix(out: Path, n: int) -> None:
    """Write an ``(n, n)`` float64 ``.npy`` of NaN beside ``out``, then rename it onto ``out``."""
    with atomic_path(out) as tmp:
        mm = np.lib.format.open_memmap(tmp, mode="w+", dtype=np.float64, shape=(n, n))
        rows = max(1, _STRIPE_BYTES // (8 * n))
        for r in range(0, n, rows):
            mm[r : r + rows] = np.nan  # NaN marks what no block has written yet
        mm.flush()
        del mm


def _denied(exc: OSError) -> bool:
    """``exc`` says the file may not be written (permissions or a read-only file system)."""
    return isinstance(exc, PermissionError) or exc.errno in (errno.EACCES, errno.EPERM, errno.EROFS)


def _open_existing(out: Path, n: int):
    """The matrix file ``out`` opened ``r+`` (``r`` when it is read-only), or ``None`` if it is missing or not an ``(n, n)`` float64 ``.npy``."""
    try:
        try:
            mm = np.lib.format.open_memmap(out, mode="r+")
        except OSError as exc:  # a protected result (or one on a read-only disk) is not a damaged one
            if not _denied(exc):
                raise
            mm = np.lib.format.open_memmap(out, mode="r")
    except (OSError, ValueError):
        return None
    if mm.shape != (n, n) or mm.dtype != np.float64:
        return None
    return mm


def _verify(mm, blocks: list[tuple[int, int]], done: np.ndarray, block: int) -> np.ndarray:
    """``done`` without the blocks whose values (or mirrored values) in the file are not finite."""
    n = mm.shape[0]
    nb = math.ceil(n / block)
    index = {ab: k for k, ab in enumerate(blocks)}
    ok = done.copy()
    starts = np.arange(0, n, block)
    for a in range(nb):
        if not any(done[index[(min(a, b), max(a, b))]] for b in range(nb)):
            continue
        stripe = np.asarray(mm[a * block : (a + 1) * block])
        finite = np.logical_and.reduceat(np.isfinite(stripe).all(axis=0), starts)  # (nb,) per column block
        for b in range(nb):
            k = index[(min(a, b), max(a, b))]  # column block b < a holds the mirror of block (b, a)
            ok[k] &= bool(finite[b])
    return ok


def _check_options(options: dict, pairs_per_batch) -> None:
    allowed = set(inspect.signature(register_pairs).parameters) - {"targets", "sources"}
    unknown = sorted(set(options) - allowed)
    if unknown:
        raise TypeError(f"unknown registration options {unknown}; valid ones: {sorted(allowed)}")
    if not isinstance(pairs_per_batch, int) or isinstance(pairs_per_batch, bool) or pairs_per_batch < 1:
        raise ValueError(f"pairs_per_batch must be an integer >= 1, got {pairs_per_batch!r}")


def distance_matrix(
    trees,
    out,
    *,
    block: int = 32,
    backend=None,
    resume: bool = True,
    progress: bool = True,
    pairs_per_batch: int = 16,
    **register_options,
) -> np.memmap:
    """The ``(n, n)`` registered distance matrix of a collection, in the ``.npy`` file ``out``.

    Args:
        trees: a ``TreeBatch`` (``B = n``), a list of them, a
            :class:`~treegen.datasets.TreeFolderDataset` (read lazily; workers
            load their own trees), or any dataset of ``n`` ``B = 1`` trees.
        out: path of the ``.npy`` file (created, or resumed); progress is kept
            in ``out + ".done.json"``.
        block: items per block side; a task registers up to ``block**2`` pairs.
        backend: a :class:`~treegen.parallel.Backend`, a name or a config dict
            (see :func:`~treegen.parallel.get_backend`); default in-process.
            A backend made here is closed here; a given one is left open.
        resume: continue the computation recorded in the sidecar (its ``n``,
            ``block``, trees and options must match, else ``ValueError``);
            ``False`` starts again, overwriting ``out``.
        progress: tqdm bar over blocks (done / total, blocks per second).
        pairs_per_batch: pairs registered together inside a task (as in
            :func:`treegen.pairwise_distances`).
        **register_options: options of :func:`treegen.register`.

    Returns:
        the matrix, ``(n, n)`` float64 ``numpy.memmap`` opened read-only;
        symmetric with a zero diagonal. ``D[i, j]`` (``i < j``) is the
        distance of tree ``j`` registered onto tree ``i``.

    Raises:
        ValueError: bad ``block``, an empty collection, or a sidecar that
            records another computation (or is malformed: file and line named).

    One process works on a given ``out`` at a time (a lock file ``out + ".lock"`` enforces it).
    """
    check_int("block", block, 1)
    block = int(block)  # recorded in the JSON sidecar
    _check_options(register_options, pairs_per_batch)
    source = _Source(trees)
    out = Path(out)
    with contextlib.ExitStack() as stack:
        try:
            stack.enter_context(exclusive(out.with_name(out.name + ".lock"), "this distance matrix"))
        except OSError as exc:  # a read-only folder or disk: a complete matrix can still be read
            if not (_denied(exc) and resume and (matrix_progress(out) or {}).get("complete")):
                raise
        return _fill_matrix(source, out, block, resume, backend, progress, pairs_per_batch, register_options)


def _fill_matrix(source, out: Path, block, resume, backend, progress, pairs_per_batch, register_options):
    """The work of :func:`distance_matrix` on the locked ``out``."""
    n = source.n
    side = sidecar_path(out)
    blocks = _blocks(n, block)
    meta = {
        "format": FORMAT,
        "version": VERSION,
        "n": n,
        "block": block,
        "blocks": len(blocks),
        "source": source.fingerprint,
        "pairs_per_batch": pairs_per_batch,
        "options": {k: repr(v) for k, v in sorted(settled_options(register_options).items())},  # one spelling per run
    }
    for stale in (*out.parent.glob(glob.escape(temp_prefix(out.name)) + "*.tmp"),
                  *out.parent.glob(glob.escape(temp_prefix(side.name)) + "*.tmp")):
        stale.unlink(missing_ok=True)  # left by a run killed while writing (one run per matrix at a time)
    mm = None
    done = np.zeros(len(blocks), dtype=bool)
    if resume and side.is_file():
        record = _read_sidecar(side)
        # sidecars of older treegen recorded the options as given, without the defaults
        given = {k: repr(v) for k, v in sorted(register_options.items())}
        for key in ("n", "block", "source", "pairs_per_batch", "options"):
            if record.get(key) != meta[key] and not (key == "options" and record.get(key) == given):
                raise ValueError(
                    f"{side}: records another computation ({key} was {record.get(key)!r}, now {meta[key]!r}); "
                    "pass resume=False to overwrite it, or choose another out"
                )
        mm = _open_existing(out, n)
        if mm is None:
            warnings.warn(f"{out}: missing or not an ({n}, {n}) float64 .npy; starting the matrix again", stacklevel=2)
        else:
            done = _verify(mm, blocks, record["done"], block)
            if (~done & record["done"]).any():
                _write_sidecar(side, meta, done)  # forget blocks whose values are damaged
    if mm is None:
        side.unlink(missing_ok=True)  # no sidecar may describe the new file before it is complete
        _create_matrix(out, n)
        mm = np.lib.format.open_memmap(out, mode="r+")
        done[:] = False
        _write_sidecar(side, meta, done)

    todo = [k for k in range(len(blocks)) if not done[k]]
    if todo and not mm.flags.writeable:
        raise PermissionError(f"{out}: {len(todo)} of {len(blocks)} blocks are still to compute, but the file is read-only")
    if todo:

        def tasks():
            for k in todo:
                a, b = blocks[k]
                r0, r1 = a * block, min(n, (a + 1) * block)
                c0, c1 = b * block, min(n, (b + 1) * block)
                yield {
                    "rows": source.payload(r0, r1),
                    "cols": None if a == b else source.payload(c0, c1),
                    "options": register_options,
                    "pairs_per_batch": pairs_per_batch,
                }

        bar = None
        if progress:
            from tqdm.auto import tqdm

            bar = tqdm(total=len(blocks), initial=len(blocks) - len(todo), desc="distance matrix", unit="block")
        try:
            with using_backend(backend) as be:
                for t, values in be.imap_unordered(_block_task, tasks()):
                    k = todo[t]
                    a, b = blocks[k]
                    r0, c0 = a * block, b * block
                    mm[r0 : r0 + values.shape[0], c0 : c0 + values.shape[1]] = values
                    if a != b:
                        mm[c0 : c0 + values.shape[1], r0 : r0 + values.shape[0]] = values.T
                    mm.flush()  # the values reach the file before the sidecar says so
                    done[k] = True
                    _write_sidecar(side, meta, done)
                    if bar is not None:
                        bar.update(1)
        finally:
            if bar is not None:
                bar.close()
    del mm
    return np.lib.format.open_memmap(out, mode="r")
