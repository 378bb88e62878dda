"""Tree files: ``.npz`` archives loaded without pickle, written atomically.

Keys: ``points (B,N,H,W,3)`` and ``s (B,N)`` float32 (float64 for float64
trees), ``parent (B,N) int64``, ``mask (B,N) bool``, ``format = "treegen-tree"``
and an integer ``version``.
"""

from __future__ import annotations

import os
import zipfile
import zlib
from pathlib import Path

import numpy as np
import torch

from .._atomic import atomic_write
from .._checks import check_float_dtype, check_grid_limit, check_limit, env_limit
from ..structures import TreeBatch

__all__ = ["save", "load", "TreeFileError", "FORMAT", "VERSION"]

FORMAT = "treegen-tree"
VERSION = 1
_KEYS = {  # key: (dtype family, its name in messages, number of dimensions)
    "points": (np.floating, "a floating-point", 5),
    "parent": (np.integer, "an integer", 2),
    "s": (np.floating, "a floating-point", 2),
    "mask": (np.bool_, "a bool", 2),
}


class TreeFileError(ValueError):
    """A tree file is missing, malformed, of another format, or holds pickled content."""


def save(path, trees: TreeBatch) -> Path:
    """Write ``trees`` to ``path`` (``.npz``) atomically; returns the path.

    Points and ``s`` keep the trees' dtype where it is float64, else are
    stored as float32 (half precision included); a failure leaves no file behind.
    The arrays are stored as they are (deflate saves a fifth of float surfaces'
    bytes at about 25 MB/s, slower than the work that makes most files).
    """
    if not isinstance(trees, TreeBatch):
        raise TypeError(f"trees must be a TreeBatch, got {type(trees).__name__}")
    path = Path(path)
    dtype = torch.float64 if trees.dtype == torch.float64 else torch.float32
    arrays = {
        "points": trees.points.detach().cpu().to(dtype).numpy(),
        "parent": trees.parent.detach().cpu().numpy().astype(np.int64),
        "s": trees.s.detach().cpu().to(dtype).numpy(),
        "mask": trees.mask.detach().cpu().numpy().astype(bool),
        "format": np.array(FORMAT),
        "version": np.array(VERSION, dtype=np.int64),
    }
    with atomic_write(path) as f:
        np.savez(f, **arrays)
    return path


_OTHER_KINDS = {  # format -> what the file is, for a reader of the other kind
    "treegen-tree": "a treegen tree file (trees, not a model: a model comes from treegen fit)",
    "treegen-model": "a treegen model file (read it with PCAGaussian.load or treegen sample --model)",
}


def format_problem(found: np.ndarray, wanted: str) -> str | None:
    """Why a file's ``format`` entry is not ``wanted`` (``None`` when it is), naming a treegen file of another kind."""
    text = str(found) if found.dtype.kind == "U" and found.shape == () else None
    if text == wanted:
        return None
    if text in _OTHER_KINDS:
        return f"{_OTHER_KINDS[text]}, not a {wanted.removeprefix('treegen-')} file"
    return f"format must be {wanted!r}, got {text if text is not None else found.dtype.str + ' ' + str(found.shape)!r}"


def read_arrays(archive, path, error: type[Exception]) -> dict[str, np.ndarray]:
    """Every array of an open ``.npz`` archive; ``error`` names the file and key of a pickled or damaged one.

    numpy unpacks (and checks) each member only when it is read, so a
    corrupted file fails here, not when it is opened.
    """
    return read_arrays_of(archive, sorted(archive.files), path, error)


MAX_COORDINATE = 1e15  # |x| of any point: squares of differences stay far from float32's 3.4e38

# Deflate expands at most about 1032 times: a member that declares more than this says more than it holds.
_DEFLATE_MAX_RATIO = 1100
_MAX_ARRAY_BYTES = 16 * 2**30  # default of TREEGEN_MAX_ARRAY_BYTES


def max_array_bytes() -> int:
    """The largest array a file may declare, in bytes: ``TREEGEN_MAX_ARRAY_BYTES`` (default 16 GiB)."""
    return env_limit("TREEGEN_MAX_ARRAY_BYTES", _MAX_ARRAY_BYTES)


def _size(nbytes: float) -> str:
    for unit in ("bytes", "KiB", "MiB", "GiB", "TiB"):
        if nbytes < 1024 or unit == "TiB":
            return f"{nbytes:.0f} {unit}" if unit == "bytes" else f"{nbytes:.1f} {unit}"
        nbytes /= 1024


def _check_declared_size(archive, key: str, path, error: type[Exception]) -> tuple[int, ...] | None:
    """Refuse, before anything is allocated, a member whose header declares more than its file holds or the limit.

    Returns the declared shape (``None`` where the header cannot be read: the read itself then says why).
    """
    zf = getattr(archive, "zip", None)
    if zf is None:
        return None
    try:
        info = zf.getinfo(f"{key}.npy")
    except KeyError:
        return None  # not a plain .npy member: the read below says what is wrong
    if info.compress_type not in (zipfile.ZIP_STORED, zipfile.ZIP_DEFLATED):  # (no bound on what they expand to)
        raise error(f"{path}: key {key!r} is compressed with zip method {info.compress_type}; tree and model "
                    "files use deflate (numpy's savez_compressed) or none")
    try:
        with zf.open(info) as f:
            major, _ = np.lib.format.read_magic(f)
            read = np.lib.format.read_array_header_1_0 if major == 1 else np.lib.format.read_array_header_2_0
            shape, _, dtype = read(f)
    except (KeyError, ValueError, zipfile.BadZipFile, zlib.error, EOFError, OSError):
        return None  # not a plain .npy member: the read below says what is wrong
    if dtype.hasobject:
        return None  # refused as pickled below
    nbytes = int(np.prod(shape, dtype=np.float64)) * dtype.itemsize
    held = info.file_size if info.compress_type == zipfile.ZIP_STORED else info.compress_size * _DEFLATE_MAX_RATIO
    if nbytes > held + 4096:
        raise error(f"{path}: key {key!r} declares an array of shape {tuple(shape)} ({_size(nbytes)}), more than the "
                    f"{_size(info.compress_size)} it holds can give; the file is corrupt")
    limit = max_array_bytes()
    if nbytes > limit:
        raise error(f"{path}: key {key!r} is an array of shape {tuple(shape)} ({_size(nbytes)}), above the limit of "
                    f"{_size(limit)} (set TREEGEN_MAX_ARRAY_BYTES to allow more)")
    return tuple(shape)


def read_arrays_of(archive, keys, path, error: type[Exception]) -> dict[str, np.ndarray]:
    """The arrays ``keys`` of an open ``.npz`` archive, read as :func:`read_arrays` reads them.

    Each member's declared size is checked first (:func:`_check_declared_size`),
    so a header that lies, or asks for more than ``TREEGEN_MAX_ARRAY_BYTES``,
    fails naming the file and key instead of allocating.
    """
    data = {}
    for key in keys:
        _check_declared_size(archive, key, path, error)
        try:
            data[key] = archive[key]
        except ValueError as exc:
            if "pickle" in str(exc):  # object arrays
                raise error(f"{path}: key {key!r} holds pickled objects, which are refused ({exc})") from exc
            raise error(f"{path}: key {key!r} is damaged ({exc}); the file is corrupt") from exc
        except (zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
            raise error(f"{path}: key {key!r} is damaged ({type(exc).__name__}: {exc}); the file is corrupt") from exc
    return data


def load(path, device=None, dtype: torch.dtype = torch.float32) -> TreeBatch:
    """Read a tree file written by :func:`save`; checks everything and names the file on error."""
    if dtype is not None:  # None: as stored
        check_float_dtype("dtype", dtype)
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: a folder, not a tree file (treegen.TreeFolderDataset reads a folder of them)")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such tree file")
    try:
        archive = np.load(path, allow_pickle=False)
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        # numpy's own text for a non-archive suggests loading it with pickle: not ours to repeat
        raise TreeFileError(f"{path}: not a treegen .npz tree file (not a NumPy .npz archive)") from exc
    if not isinstance(archive, np.lib.npyio.NpzFile):
        raise TreeFileError(f"{path}: not a treegen .npz tree file (a single .npy array)")
    with archive:
        keys = set(archive.files)
        if "format" in keys:  # a file of another kind is named as such, before its missing keys
            problem = format_problem(read_arrays_of(archive, ["format"], path, TreeFileError)["format"], FORMAT)
            if problem is not None:
                raise TreeFileError(f"{path}: {problem}")
        for key in ("format", "version", *_KEYS):
            if key not in keys:
                raise TreeFileError(f"{path}: missing key {key!r} (has {sorted(keys)})")
        shape = _check_declared_size(archive, "points", path, TreeFileError)
        if shape is not None and len(shape) == 5:  # (B, N, H, W, 3): the layout's bounds, before it is read
            try:
                check_limit("TREEGEN_MAX_SLOTS", shape[1], f"{path}: a tree of {shape[1]} branch slots")
                check_grid_limit(shape[2:4], f"{path}: grid")
            except ValueError as exc:
                raise TreeFileError(str(exc)) from None
        data = read_arrays(archive, path, TreeFileError)
    version = data["version"]
    if version.dtype.kind not in "iu" or version.shape != ():
        raise TreeFileError(f"{path}: version must be an integer scalar, got {version!r}")
    if int(version) != VERSION:
        raise TreeFileError(f"{path}: unknown version {int(version)} (this treegen reads version {VERSION})")
    for key, (kind, kind_name, ndim) in _KEYS.items():
        a = data[key]
        if not np.issubdtype(a.dtype, kind):
            raise TreeFileError(f"{path}: {key} must have {kind_name} dtype, got {a.dtype}")
        if a.ndim != ndim:
            raise TreeFileError(f"{path}: {key} must have {ndim} dimensions, got shape {a.shape}")
    points = data["points"]
    if points.size and points.ndim == 5:
        # per slot, finite values only (non-finite ones are refused by TreeBatch, naming tree and slot)
        reach = np.where(np.isfinite(points), np.abs(points), 0.0).max(axis=(2, 3, 4))
        if float(reach.max()) > MAX_COORDINATE:
            b, n = np.unravel_index(int(reach.argmax()), reach.shape)
            raise TreeFileError(f"{path}: points of tree {b}, branch slot {n} reach {float(reach[b, n]):.3g}; "
                                f"coordinates beyond {MAX_COORDINATE:.0e} overflow the squared lengths the SRNF is "
                                "made of: rescale the trees (any unit will do)")
    try:
        return TreeBatch(
            torch.from_numpy(data["points"]).to(device=device, dtype=dtype),
            torch.from_numpy(data["parent"].astype(np.int64)).to(device),
            torch.from_numpy(data["s"]).to(device=device, dtype=dtype),
            torch.from_numpy(data["mask"]).to(device),
        )
    except ValueError as exc:
        raise TreeFileError(f"{path}: {exc}") from exc
