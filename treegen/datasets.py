"""PyTorch datasets of trees: tree files in a folder, or procedural species generated on the fly.

Every item is a :class:`~treegen.TreeBatch` of one tree (``B = 1``);
:func:`collate_trees` pads a list of them into one batch, so::

    from torch.utils.data import DataLoader
    loader = DataLoader(SpeciesDataset("shrub", n=1000, seed=0), batch_size=8, num_workers=2)

(``collate_fn=collate_trees`` is the default once treegen is imported;
``functools.partial(collate_trees, pad_to=N)`` fixes the slot count.)

Items hold plain tensors, so they travel between worker processes.
"""

from __future__ import annotations

import bisect
import zipfile
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from torch.utils.data import Dataset

from ._checks import check_float_dtype, check_int
from .data.species import (
    SpeciesParams,
    check_options,
    generate_tree,
    get_species,
    tree_seed,
)
from .io.trees import TreeFileError, load
from .structures import TreeBatch

__all__ = ["TreeFolderDataset", "SpeciesDataset", "collate_trees"]


def collate_trees(items: Sequence, pad_to: int | None = None):
    """Pad trees into one batch with :meth:`TreeBatch.cat`; other fields of tuple items by torch's ``default_collate``.

    Args:
        items: ``TreeBatch`` objects sharing one grid ``(H, W)`` (any ``B``), or
            tuples (or lists) whose first element is one, such as ``(tree, label)``.
        pad_to: the slot count ``N`` of the batch (default: the largest item's),
            so that every batch of a loader has the same ``N``.

    Returns:
        ``TreeBatch`` with ``B = sum of the items' B``, shorter trees padded with
        null slots at the end; for tuple items, a tuple of that batch and the
        collated other fields (``(trees, labels)``: labels a tensor of ``B``).

    A ``DataLoader`` without ``collate_fn`` calls this too: ``TreeBatch`` is in
    ``torch.utils.data``'s default collate map (see :mod:`treegen.structures`).
    """
    items = list(items)
    if not items:
        raise ValueError("items must hold at least one TreeBatch, got an empty list")
    check_int("pad_to", pad_to, 1, allow_none=True)
    if isinstance(items[0], (tuple, list)):
        width = len(items[0])
        if width == 0:
            raise TypeError("items[0] must be a tuple of fields with a TreeBatch first, got an empty tuple")
        for i, item in enumerate(items):
            if not isinstance(item, (tuple, list)) or len(item) != width:
                raise TypeError(f"items[{i}] must be a tuple of {width} fields like items[0] (a TreeBatch first), "
                                f"got {type(item).__name__}" + (f" of {len(item)}" if isinstance(item, (tuple, list)) else ""))
        from torch.utils.data import default_collate

        fields = []
        for f in range(width):  # trees padded (to pad_to), anything else by torch's default collate
            column = [item[f] for item in items]
            fields.append(collate_trees(column, pad_to) if isinstance(column[0], TreeBatch) else default_collate(column))
        kind = type(items[0])
        if hasattr(kind, "_fields"):  # a namedtuple stays one
            return kind(*fields)
        return fields if isinstance(items[0], list) else tuple(fields)
    for i, item in enumerate(items):
        if not isinstance(item, TreeBatch):
            first = "" if i else " or a tuple whose first element is one"
            raise TypeError(f"items[{i}] must be a TreeBatch{first}, got {type(item).__name__}")
    batch = TreeBatch.cat(items)
    if pad_to is not None:
        if batch.num_slots > pad_to:
            i = max(range(len(items)), key=lambda k: items[k].num_slots)
            raise ValueError(f"pad_to={pad_to} is smaller than the slot count of items[{i}]: {items[i].num_slots}")
        batch = batch.pad_to(int(pad_to))
    return batch


def _item(tree: TreeBatch, num_slots: int | None, transform, index: int):
    """A dataset's item: padded to ``num_slots``, then passed through ``transform``."""
    if num_slots is not None:
        if tree.num_slots > num_slots:
            raise ValueError(f"item {index} has {tree.num_slots} slots, more than the dataset's num_slots={num_slots}")
        tree = tree.pad_to(num_slots)
    return tree if transform is None else transform(tree)


def _check_item_options(num_slots, transform) -> None:
    check_int("num_slots", num_slots, 1, allow_none=True)
    if transform is not None and not callable(transform):
        raise TypeError(f"transform must be callable (a TreeBatch of one tree -> an item) or None, "
                        f"got {type(transform).__name__}")


def _index(length: int, index) -> int:
    if isinstance(index, torch.Tensor) and index.numel() == 1 and not index.is_floating_point() \
            and index.dtype != torch.bool:
        index = int(index)
    if not isinstance(index, (int, np.integer)) or isinstance(index, bool):
        raise TypeError(f"index must be an integer, got {type(index).__name__}")
    if not -length <= index < length:
        raise IndexError(f"index {index} is out of range for a dataset of {length} trees")
    return int(index) % length


def _trees_in_file(path: Path) -> int:
    """Number of trees ``B`` of a tree file, read from the header of its ``mask`` array only."""
    try:
        with zipfile.ZipFile(path) as archive:
            names = set(archive.namelist())
            if "mask.npy" not in names:
                raise TreeFileError(f"{path}: missing key 'mask' (has {sorted(n[:-4] for n in names)})")
            with archive.open("mask.npy") as f:
                version = np.lib.format.read_magic(f)
                if version == (1, 0):
                    shape, _, dtype = np.lib.format.read_array_header_1_0(f)
                else:
                    shape, _, dtype = np.lib.format.read_array_header_2_0(f)
    except TreeFileError:
        raise
    except (zipfile.BadZipFile, OSError, ValueError, EOFError) as exc:
        raise TreeFileError(f"{path}: not a treegen .npz tree file ({exc})") from exc
    if len(shape) != 2 or dtype != np.bool_:
        raise TreeFileError(f"{path}: mask must be a (B, N) bool array, got shape {shape} and dtype {dtype}")
    return int(shape[0])


class TreeFolderDataset(Dataset):
    """The trees of the tree files (``.npz``, see :mod:`treegen.io.trees`) in a folder.

    A file holding ``B`` trees gives ``B`` items, in file-name order then tree
    order. At construction only the header of each file's ``mask`` array is
    read (to count the trees); a file is loaded, and fully checked, when one
    of its items is first requested. The last file loaded is kept, so reading
    the items of a multi-tree file in order loads it once (per worker).

    Args:
        folder: the folder.
        pattern: glob pattern of the files (default ``"*.npz"``; ``"**/*.npz"`` recurses).
        dtype: floating dtype of ``points`` and ``s`` in the items.
        compact: drop null slots from each item (re-indexing its branches);
            by default items keep the slot layout of their file, so trees
            stored in a common layout stay in it.
        num_slots: pad every item to this slot count ``N`` (a fixed shape for
            models that need one); an item with more slots is refused.
        transform: applied to each item (a ``TreeBatch`` of one tree) last, as
            torchvision's datasets do; it may return anything (e.g. ``(tree, label)``).

    Items: ``TreeBatch`` with ``B = 1`` (``points (1, N, H, W, 3)``, ...), or what ``transform`` returns.

    Raises:
        FileNotFoundError: ``folder`` is not a folder.
        ValueError: no file matches ``pattern`` (the message names the folder).
        TreeFileError: a file is not a tree file (the message names the file).
    """

    def __init__(self, folder, pattern: str = "*.npz", dtype: torch.dtype = torch.float32, compact: bool = False,
                 num_slots: int | None = None, transform=None):
        _check_item_options(num_slots, transform)
        folder = Path(folder)
        if not folder.is_dir():
            what = "is not a folder" if folder.exists() else "does not exist"
            raise FileNotFoundError(f"folder {str(folder)!r} {what}")
        check_float_dtype("dtype", dtype)
        self.folder = folder
        self.pattern = pattern
        self.dtype = dtype
        self.compact = bool(compact)
        self.num_slots = None if num_slots is None else int(num_slots)
        self.transform = transform
        # hidden entries (a command's staging folders, editors' files) are never data
        self.files: list[Path] = sorted(p for p in folder.glob(pattern) if p.is_file()
                                        and not any(part.startswith(".") for part in p.relative_to(folder).parts))
        if not self.files:
            raise ValueError(f"no tree files match {pattern!r} in folder {str(folder)!r}")
        self.counts: list[int] = [_trees_in_file(p) for p in self.files]
        self._ends = np.cumsum(self.counts).tolist()
        self._cache: tuple[int, TreeBatch] | None = None

    def __len__(self) -> int:
        return self._ends[-1]

    def locate(self, index: int) -> tuple[Path, int]:
        """``(file, tree index in that file)`` of item ``index``."""
        index = _index(len(self), index)
        f = bisect.bisect_right(self._ends, index)
        start = self._ends[f - 1] if f else 0
        return self.files[f], index - start

    def __getitem__(self, index):
        index = _index(len(self), index)
        f = bisect.bisect_right(self._ends, index)
        j = index - (self._ends[f - 1] if f else 0)
        if self._cache is not None and self._cache[0] == f:
            trees = self._cache[1]
        else:
            trees = load(self.files[f], dtype=self.dtype)
            if len(trees) != self.counts[f]:  # the file changed since the dataset was built
                raise TreeFileError(
                    f"{self.files[f]}: holds {len(trees)} trees, but {self.counts[f]} when the dataset was built"
                )
            self._cache = (f, trees)
        item = trees[j]
        # a copy: a view would keep (and send between processes) the whole file's tensors
        item = item.tree_list()[0] if self.compact else item.clone()
        return _item(item, self.num_slots, self.transform, index)

    def __getstate__(self):
        state = self.__dict__.copy()
        state["_cache"] = None  # workers load their own files
        return state


class SpeciesDataset(Dataset):
    """``n`` trees of a procedural species, item ``i`` generated on demand.

    Item ``i`` is ``generate_tree(species, tree_seed(seed, i), grid, dtype,
    max_branches)``: it depends only on ``(species, seed, i)``, so it is the
    same in every worker and every epoch, and equals tree ``i`` of
    ``generate_trees(species, n, seed)`` and file ``i`` of ``treegen generate``.

    Args:
        species: preset name or :class:`~treegen.data.species.SpeciesParams`.
        n: number of items.
        seed: integer ``>= 0``.
        grid: ``(H, W)`` of every branch.
        dtype: floating dtype of the items.
        max_branches: cap of the branch count (default: the species').
        num_slots: pad every item to this slot count ``N`` (at least the
            largest tree's branch count, ``max_branches`` where given).
        transform: applied to each item last (see :class:`TreeFolderDataset`).
    """

    def __init__(
        self,
        species: str | SpeciesParams,
        n: int,
        seed: int,
        grid: tuple[int, int] = (32, 32),
        dtype: torch.dtype = torch.float32,
        max_branches: int | None = None,
        num_slots: int | None = None,
        transform=None,
    ):
        _check_item_options(num_slots, transform)
        if not isinstance(n, (int, np.integer)) or isinstance(n, bool) or n < 1:
            raise ValueError(f"n must be an integer >= 1, got {n!r}")
        self.params = get_species(species)
        tree_seed(seed, 0)  # checks the seed
        check_options(self.params, grid, dtype, max_branches)  # here, not in a worker's first item
        self.n = int(n)
        self.seed = int(seed)
        self.grid = tuple(grid)
        self.dtype = dtype
        self.max_branches = max_branches
        self.num_slots = None if num_slots is None else int(num_slots)
        self.transform = transform

    def __len__(self) -> int:
        return self.n

    def __getitem__(self, index):
        index = _index(self.n, index)
        tree = generate_tree(self.params, tree_seed(self.seed, index), grid=self.grid, dtype=self.dtype,
                             max_branches=self.max_branches)
        return _item(tree, self.num_slots, self.transform, index)
