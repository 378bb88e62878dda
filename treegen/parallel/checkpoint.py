"""Checkpoints of iterative computations (Karcher means, long fits): atomic, pickle-free, last two kept.

Layout of a checkpoint folder::

    latest                   {"step": 12, "folder": "step-000000000012", "history": ["step-000000000012", "step-000000000011"]}
    step-000000000011/       the step before (kept: loaded, with a warning, when the latest is damaged)
    step-000000000012/
        state.json           JSON values, and the kind of every key
        arrays.npz           tensors and numpy arrays (np.savez, loaded with allow_pickle=False)
        tree-0.npz ...       TreeBatch values (treegen.io.trees.save)

:meth:`Checkpoint.save` writes all files of a step into a temporary folder,
renames it into place (``os.replace``), then replaces the ``latest``
pointer; the pointer is the commit, so a failure (an exception, a killed
process) at any moment leaves the previous latest step loadable. One
process writes to a folder at a time (:func:`treegen.karcher_mean` holds a
lock file ``lock`` in it for the whole run).
"""

from __future__ import annotations

import contextlib
import json
import os
import re
import shutil
import warnings
import zipfile
import zlib
from pathlib import Path

import numpy as np
import torch

from .._atomic import atomic_write, temp_name
from ..structures import TreeBatch

__all__ = ["Checkpoint", "CheckpointError"]

FORMAT = "treegen-checkpoint"
VERSION = 1
_STEP = re.compile(r"^step-(\d{12})$")
_KEEP = 2


class CheckpointError(ValueError):
    """A checkpoint file is missing or malformed (the message names it)."""


def _is_json(value) -> bool:
    if value is None or isinstance(value, (bool, int, str)):
        return True
    if isinstance(value, float):
        return True  # NaN and infinities are written as JSON's NaN/Infinity extension, read back by json
    if isinstance(value, (list, tuple)):
        return all(_is_json(v) for v in value)
    if isinstance(value, dict):
        return all(isinstance(k, str) and _is_json(v) for k, v in value.items())
    return False


def _fsync_dir(path: Path) -> None:
    with contextlib.suppress(OSError):  # not every platform can open a folder
        fd = os.open(path, os.O_RDONLY)
        try:
            os.fsync(fd)
        finally:
            os.close(fd)


def _encode(where: str, value, arrays: dict, trees: dict) -> tuple[dict, object]:
    """The kind record of one value, and its JSON value (``None`` unless the kind is ``"json"``).

    Tensors and arrays go into ``arrays``, trees into ``trees`` (named by the
    record); a dict that holds any of them becomes a ``"dict"`` record of its own keys.
    """
    if isinstance(value, TreeBatch):
        record = {"kind": "trees", "file": f"tree-{len(trees)}.npz"}
        trees[record["file"]] = value
        return record, None
    if isinstance(value, torch.Tensor):
        t = value.detach().cpu()
        dtype = str(t.dtype).removeprefix("torch.")
        if t.dtype == torch.bfloat16:  # numpy has no bfloat16; float32 holds it exactly
            t = t.to(torch.float32)
        try:
            a = t.numpy()
        except TypeError as exc:
            raise TypeError(f"{where}: tensors of dtype {dtype} cannot be saved ({exc})") from None
        record = {"kind": "tensor", "array": f"a{len(arrays)}", "dtype": dtype}
        arrays[record["array"]] = a
        return record, None
    if isinstance(value, np.ndarray):
        if value.dtype.hasobject or value.dtype.kind not in "biufcSU":
            raise TypeError(f"{where}: numpy arrays of dtype {value.dtype} cannot be saved without pickle; "
                            "use a numeric, bool or string array")
        record = {"kind": "ndarray", "array": f"a{len(arrays)}"}
        arrays[record["array"]] = value
        return record, None
    if isinstance(value, np.generic) and not isinstance(value, np.object_):
        return {"kind": "json"}, value.item()
    if _is_json(value):
        return {"kind": "json"}, value
    if isinstance(value, dict):  # a nested state_dict (of a model, an optimiser)
        keys, inner = _encode_dict(where, value, arrays, trees, int_keys=True)
        return {"kind": "dict", "keys": keys, "values": inner}, None
    raise TypeError(
        f"{where} must be a tensor, a numpy array, a TreeBatch, a JSON value "
        f"(None, bool, int, float, str, lists and dicts of them) or a dict of these, got {type(value).__name__}"
    )


def _encode_dict(where: str, state: dict, arrays: dict, trees: dict, int_keys: bool = False) -> tuple[dict, dict]:
    """Kind records and JSON values of a dict's keys (see :func:`_encode`).

    With ``int_keys`` (nested dicts: an optimiser's state is keyed by parameter
    index) integer keys are taken too, recorded as strings with ``"int": true``.
    """
    kinds, values = {}, {}
    for key, value in state.items():
        is_int = int_keys and isinstance(key, (int, np.integer)) and not isinstance(key, bool)
        if not isinstance(key, str) and not is_int:
            allowed = "strings or integers" if int_keys else "strings"
            raise TypeError(f"{where} keys must be {allowed}, got {key!r} ({type(key).__name__})")
        name = str(int(key)) if is_int else key
        if name in kinds:
            raise TypeError(f"{where} has the key {name!r} both as a string and as an integer")
        kinds[name], json_value = _encode(f"{where}[{key!r}]", value, arrays, trees)
        if is_int:
            kinds[name]["int"] = True
        if kinds[name]["kind"] == "json":
            values[name] = json_value
    return kinds, values


class Checkpoint:
    """Snapshots ``(step, state)`` in ``folder``.

    ``state`` maps string keys to values of these kinds (top level):

    * ``torch.Tensor`` (any device, loaded on the CPU; ``requires_grad`` is
      not kept; ``bfloat16`` round-trips through float32),
    * ``numpy.ndarray`` (numeric or bool; object arrays are refused),
    * :class:`~treegen.TreeBatch` (saved as a tree file, in its dtype: float32 or float64),
    * JSON values: ``None``, bool, int, float, str, and lists/dicts of them
      (tuples come back as lists; numpy scalars come back as Python scalars),
    * dicts of all these, nested to any depth, with string or integer keys
      (a model's and an optimiser's ``state_dict()``; they come back as plain dicts).

    Nothing is pickled: arrays go to ``.npz`` loaded with ``allow_pickle=False``,
    the rest to JSON.

    Args:
        folder: the checkpoint folder (created on the first save).
        keep: steps kept, the latest and the ones saved before it (default 2).
    """

    def __init__(self, folder, keep: int = _KEEP):
        if not isinstance(keep, int) or isinstance(keep, bool) or keep < 1:
            raise ValueError(f"keep must be an integer >= 1, got {keep!r}")
        self.folder = Path(folder)
        self.keep = keep

    @property
    def _pointer(self) -> Path:
        return self.folder / "latest"

    def __repr__(self) -> str:
        return f"Checkpoint({str(self.folder)!r})"

    # ---------------------------------------------------------------- writing
    def save(self, step: int, state: dict) -> Path:
        """Write ``state`` as step ``step`` and make it the latest; returns the step's folder.

        Raises:
            TypeError: a key is not a string, or a value is of a kind not listed above
                (the message names the key); nothing is written then.
            ValueError: ``step`` is not an integer ``>= 0``.
        """
        if not isinstance(step, (int, np.integer)) or isinstance(step, bool) or step < 0:
            raise ValueError(f"step must be an integer >= 0, got {step!r}")
        if not isinstance(state, dict):
            raise TypeError(f"state must be a dict of str keys, got {type(state).__name__}")
        step = int(step)
        arrays, trees = {}, {}
        kinds, values = _encode_dict("state", state, arrays, trees)
        record = {"format": FORMAT, "version": VERSION, "step": step, "keys": kinds, "values": values}

        self.folder.mkdir(parents=True, exist_ok=True)
        self._remove_temporaries()
        name = f"step-{step:012d}"
        tmp = temp_name(self.folder, f".tmp-{name}-")
        final, old = self.folder / name, None
        try:
            tmp.mkdir()  # (inside the try: an interrupt right after still removes it)
            with atomic_write(tmp / "arrays.npz") as f:
                np.savez(f, allow_pickle=False, **arrays)
            if trees:
                from ..io.trees import save as save_trees

                for file, value in trees.items():
                    save_trees(tmp / file, value)
            with atomic_write(tmp / "state.json", "w") as f:
                json.dump(record, f, indent=1, sort_keys=True)
            _fsync_dir(tmp)
            if final.exists():  # the same step saved again: move the old copy aside first
                old = temp_name(self.folder, f".old-{name}-")
                old.mkdir()
                os.replace(final, old / name)
            os.replace(tmp, final)
            _fsync_dir(self.folder)
        except BaseException:
            shutil.rmtree(tmp, ignore_errors=True)
            if old is not None and not final.exists():  # put the old copy back
                os.replace(old / name, final)
            raise
        previous = self._read_pointer()
        history = [name] + [h for h in (previous or {}).get("history", []) if h != name]
        pointer = {"format": FORMAT, "step": step, "folder": name, "history": history[: self.keep]}
        with atomic_write(self._pointer, "w") as f:
            json.dump(pointer, f, indent=1, sort_keys=True)
        if old is not None:
            shutil.rmtree(old, ignore_errors=True)
        self._prune(set(pointer["history"]))
        return final

    def _remove_temporaries(self) -> None:
        """Drop what an interrupted save left (restoring a step it had moved aside)."""
        for p in self.folder.glob(".tmp-step-*"):
            shutil.rmtree(p, ignore_errors=True)
        self._restore_moved_aside()

    def _restore_moved_aside(self) -> None:
        """Put back a step that a save killed between its two renames had moved aside."""
        for p in self.folder.glob(".old-step-*"):
            for inner in p.iterdir():
                if _STEP.match(inner.name) and not (self.folder / inner.name).exists():
                    os.replace(inner, self.folder / inner.name)
            shutil.rmtree(p, ignore_errors=True)

    def _prune(self, keep: set[str]) -> None:
        for p in self.folder.iterdir():
            if _STEP.match(p.name) and p.name not in keep and p.is_dir():
                shutil.rmtree(p, ignore_errors=True)

    # ---------------------------------------------------------------- reading
    def _read_pointer(self) -> dict | None:
        if not self._pointer.is_file():
            return None
        try:
            with open(self._pointer, encoding="utf-8") as f:
                pointer = json.load(f)
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{self._pointer}:{exc.lineno}: not valid JSON ({exc.msg})") from exc
        if not isinstance(pointer, dict) or pointer.get("format") != FORMAT or not _STEP.match(str(pointer.get("folder"))):
            raise CheckpointError(f"{self._pointer}:1: not a treegen checkpoint pointer")
        history = pointer.setdefault("history", [pointer["folder"]])
        if not isinstance(history, list) or not history or history[0] != pointer["folder"] \
                or not all(_STEP.match(str(h)) for h in history):
            raise CheckpointError(
                f"{self._pointer}:1: history must be a list of step folders starting with {pointer['folder']!r}, got {history!r:.120}"
            )
        return pointer

    def steps(self) -> list[int]:
        """Steps on disk, oldest first (the latest is :meth:`load_latest`'s)."""
        if not self.folder.is_dir():
            return []
        return sorted(int(m.group(1)) for p in self.folder.iterdir() if (m := _STEP.match(p.name)))

    def load_latest(self) -> tuple[int, dict] | None:
        """``(step, state)`` of the latest completed save, or ``None`` when there is none.

        Tensors and ``TreeBatch`` values come back on the CPU with their dtype. When the latest
        step is damaged, the step before it is loaded instead, with a warning.

        Raises:
            CheckpointError: no kept step loads (names the latest step's problem).
        """
        pointer = self._read_pointer()
        if pointer is None:
            return None
        self._restore_moved_aside()
        first_error = None
        for name in pointer["history"]:
            try:
                loaded = self._load(self.folder / name)
            except CheckpointError as exc:
                first_error = first_error or exc
                continue
            if first_error is not None:
                warnings.warn(f"{first_error}; resuming from the step before, {name}", stacklevel=2)
            return loaded
        raise first_error

    def _load(self, folder: Path) -> tuple[int, dict]:
        path = folder / "state.json"
        if not path.is_file():
            raise CheckpointError(f"{path}: missing (the checkpoint's latest step is incomplete)")
        try:
            with open(path, encoding="utf-8") as f:
                record = json.load(f)
        except json.JSONDecodeError as exc:
            raise CheckpointError(f"{path}:{exc.lineno}: not valid JSON ({exc.msg})") from exc
        if not isinstance(record, dict) or record.get("format") != FORMAT:
            raise CheckpointError(f"{path}:1: not a treegen checkpoint (format must be {FORMAT!r})")
        if record.get("version") != VERSION:
            raise CheckpointError(f"{path}:1: unknown version {record.get('version')!r} (this treegen reads {VERSION})")
        apath = folder / "arrays.npz"
        try:
            archive = np.load(apath, allow_pickle=False)
        except (OSError, ValueError, zipfile.BadZipFile) as exc:
            raise CheckpointError(f"{apath}: not a readable .npz ({exc})") from exc
        with archive:
            state = _decode_dict(record["keys"], record["values"], archive, folder, path, apath)
        return int(record["step"]), state

    # --------------------------------------------------------------- clearing
    def clear(self) -> None:
        """Remove every step, temporary folder and the ``latest`` pointer (other files are left)."""
        if not self.folder.is_dir():
            return
        self._pointer.unlink(missing_ok=True)
        self._remove_temporaries()
        self._prune(set())


def _decode_dict(kinds: dict, values: dict, archive, folder: Path, path: Path, apath: Path) -> dict:
    """The dict that :func:`_encode_dict` recorded as ``(kinds, values)``."""
    if not isinstance(kinds, dict) or not isinstance(values, dict):
        raise CheckpointError(f"{path}:1: keys and values must be JSON objects, got {type(kinds).__name__} and "
                              f"{type(values).__name__}")
    state = {}
    for name, info in kinds.items():
        kind = info.get("kind") if isinstance(info, dict) else None
        key = name
        if kind is not None and info.get("int"):
            try:
                key = int(name)
            except ValueError:
                raise CheckpointError(f"{path}:1: key {name!r} is marked as an integer") from None
        if kind == "json":
            if name not in values:
                raise CheckpointError(f"{path}:1: the value of key {key!r} is missing")
            state[key] = values[name]
        elif kind in ("tensor", "ndarray"):
            try:
                a = archive[info["array"]]
            except (KeyError, ValueError, zipfile.BadZipFile, zlib.error, EOFError, OSError) as exc:
                raise CheckpointError(f"{apath}: array of key {key!r} missing or unreadable "
                                      f"({type(exc).__name__}: {exc})") from exc
            if kind == "ndarray":
                state[key] = a
            else:
                dtype = getattr(torch, str(info.get("dtype")), None)
                if not isinstance(dtype, torch.dtype):
                    raise CheckpointError(f"{path}:1: unknown tensor dtype {info.get('dtype')!r} of key {key!r}")
                state[key] = torch.from_numpy(np.array(a)).to(dtype)
        elif kind == "trees":
            from ..io.trees import load as load_trees

            try:
                state[key] = load_trees(folder / str(info.get("file")), dtype=None)
            except (ValueError, OSError) as exc:  # a damaged or missing tree file: this step does not load
                raise CheckpointError(f"trees of key {key!r}: {exc}") from exc
        elif kind == "dict":
            state[key] = _decode_dict(info.get("keys"), info.get("values"), archive, folder, path, apath)
        else:
            raise CheckpointError(f"{path}:1: unknown kind {kind!r} of key {key!r}")
    return state
