"""``TreeBatch``: a padded batch of trees whose branches are surfaces on a grid.

Conventions (see ``docs/conventions.md``):

- ``points: (B, N, H, W, 3) float`` branch surfaces on an ``H x W`` cylinder
  grid (``H`` rings along the branch, ``W`` points around each ring); zeros
  for null branches.
- ``parent: (B, N) int64`` parent slot, ``-1`` for the root; a parent slot
  always precedes its child slot.
- ``s: (B, N) float`` bifurcation parameter on the parent's medial axis.
- ``mask: (B, N) bool`` real (``True``) or null (``False``) branch.

Each tree has exactly one real root. A null branch may sit in any slot, but
a real branch never hangs from a null one.
"""

from __future__ import annotations

from typing import Sequence

import numpy as np
import torch

from ._checks import check_float_dtype

__all__ = ["TreeBatch", "tree_items", "branch_depth"]

MIN_GRID = 3


class TreeBatch:
    """A batch of ``B`` trees padded to ``N`` branch slots.

    Build it from padded tensors::

        TreeBatch(points, parent, s, mask)        # (B,N,H,W,3), (B,N), (B,N), (B,N)

    or from lists of per-tree tensors with different branch counts, which are
    padded with null branches::

        TreeBatch([p0, p1], [parent0, parent1], [s0, s1])   # p_i: (N_i,H,W,3)

    Args:
        points: ``(B, N, H, W, 3)`` float tensor, or a list of ``(N_i, H, W, 3)``.
        parent: ``(B, N)`` int64 tensor, or a list of ``(N_i,)``.
        s: ``(B, N)`` float tensor in ``[0, 1]``, or a list of ``(N_i,)``.
        mask: ``(B, N)`` bool tensor (or a list of ``(N_i,)``); ``None`` means
            every given branch is real.
        validate: check every convention and raise ``ValueError`` naming the
            argument and the problem. Internal code that builds trees from
            already valid ones may pass ``False``.
    """

    def __init__(
        self,
        points,
        parent,
        s,
        mask=None,
        *,
        validate: bool = True,
    ) -> None:
        if isinstance(points, (list, tuple)):
            points, parent, s, mask = _pad_lists(points, parent, s, mask)
        elif mask is None and isinstance(points, torch.Tensor):
            mask = torch.ones(points.shape[:2], dtype=torch.bool, device=points.device)
        self.points: torch.Tensor = points
        self.parent: torch.Tensor = parent
        self.s: torch.Tensor = s
        self.mask: torch.Tensor = mask
        self._depth: torch.Tensor | None = None
        if validate:
            self._validate()

    def __getstate__(self) -> dict:
        return {"points": self.points, "parent": self.parent, "s": self.s, "mask": self.mask}

    def __setstate__(self, state: dict) -> None:
        """Unpickling (``torch.load``, copies, DataLoader workers) checks the structure: four tensors of matching
        shapes and kinds. Values are not checked again (a copy of any batch must work, and workers' batches are many):
        ``TreeBatch(t.points, t.parent, t.s, t.mask)`` checks them all, :func:`treegen.metrics.tree_validity` the geometry."""
        # (pickles of earlier versions also hold the cached "_depth", which is rebuilt)
        if not isinstance(state, dict) or not {"points", "parent", "s", "mask"} <= set(state) <= {
                "points", "parent", "s", "mask", "_depth"}:
            keys = sorted(state) if isinstance(state, dict) else type(state).__name__
            raise ValueError(f"a pickled TreeBatch must hold points, parent, s and mask, got {keys}")
        self.__init__(*(state[k] for k in ("points", "parent", "s", "mask")), validate=False)
        try:
            self._validate_structure()
        except (TypeError, ValueError) as exc:
            raise type(exc)(f"a pickled TreeBatch: {exc}") from None

    # ------------------------------------------------------------------ checks
    def _validate_structure(self) -> None:
        """Four tensors of matching shapes, dtypes and device (what unpickling checks; values are not looked at)."""
        p, parent, s, mask = self.points, self.parent, self.s, self.mask
        for name, value in (("points", p), ("parent", parent), ("s", s), ("mask", mask)):
            if not isinstance(value, torch.Tensor):
                raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
        if p.dim() != 5 or p.shape[-1] != 3:
            raise ValueError(
                f"points must have shape (B, N, H, W, 3), got {tuple(p.shape)}"
            )
        if not p.is_floating_point():
            raise ValueError(f"points must be a floating-point tensor, got dtype {p.dtype}")
        B, N = p.shape[:2]
        for name, value, dtype in (
            ("parent", parent, torch.int64),
            ("s", s, p.dtype),
            ("mask", mask, torch.bool),
        ):
            if tuple(value.shape) != (B, N):
                raise ValueError(
                    f"{name} must have shape (B, N) = {(B, N)} to match points, got {tuple(value.shape)}"
                )
            if value.dtype != dtype:
                raise ValueError(f"{name} must have dtype {dtype}, got {value.dtype}")
            if value.device != p.device:
                raise ValueError(
                    f"{name} is on {value.device} but points is on {p.device}; put all on one device"
                )

    def _validate(self) -> None:
        self._validate_structure()
        p, parent, s, mask = self.points, self.parent, self.s, self.mask
        B, N, H, W, _ = p.shape
        if H < MIN_GRID or W < MIN_GRID:
            raise ValueError(
                f"points grid must be at least {MIN_GRID}x{MIN_GRID} (H rings x W points), got {H}x{W}"
            )
        if not bool(torch.isfinite(p).all()):
            bad = torch.nonzero(~torch.isfinite(p).flatten(2).all(-1))[0].tolist()
            raise ValueError(f"points has non-finite values (first in tree {bad[0]}, branch slot {bad[1]})")
        if not bool(torch.isfinite(s).all()):
            bad = torch.nonzero(~torch.isfinite(s))[0].tolist()
            raise ValueError(f"s has non-finite values (first in tree {bad[0]}, branch slot {bad[1]})")
        if N == 0:
            raise ValueError("points must have at least one branch slot (N >= 1), got N = 0")
        out_of_range = (s < 0) | (s > 1)
        if bool(out_of_range.any()):
            b, k = torch.nonzero(out_of_range)[0].tolist()
            raise ValueError(f"s must lie in [0, 1], got s[{b}, {k}] = {float(s[b, k])}")
        slot = torch.arange(N, device=p.device).expand(B, N)
        bad_parent = (parent < -1) | (parent >= slot)
        if bool(bad_parent.any()):
            b, k = torch.nonzero(bad_parent)[0].tolist()
            raise ValueError(
                f"parent[{b}, {k}] = {int(parent[b, k])} is invalid: a parent must be -1 (root) "
                f"or a slot before its child, i.e. in [-1, {k - 1}]"
            )
        parent_mask = torch.gather(mask, 1, parent.clamp(min=0))
        orphan = mask & (parent >= 0) & ~parent_mask
        if bool(orphan.any()):
            b, k = torch.nonzero(orphan)[0].tolist()
            raise ValueError(
                f"real branch {k} of tree {b} hangs from null branch {int(parent[b, k])}; "
                "a real branch must have a real parent"
            )
        roots = (mask & (parent == -1)).sum(1)
        if bool((roots != 1).any()):
            b = int(torch.nonzero(roots != 1)[0])
            raise ValueError(
                f"tree {b} must have exactly one real root branch (parent -1), got {int(roots[b])}"
            )
        root_s = mask & (parent == -1) & (s != 0)
        if bool(root_s.any()):
            b, k = torch.nonzero(root_s)[0].tolist()
            raise ValueError(f"s of the root branch must be 0 (it hangs from nothing), got s[{b}, {k}] = {float(s[b, k])}")
        nonzero_null = ~mask & p.abs().amax(dim=(2, 3, 4)).ne(0) if not bool(mask.all()) else None
        if nonzero_null is not None and bool(nonzero_null.any()):
            b, k = torch.nonzero(nonzero_null)[0].tolist()
            raise ValueError(f"null branches are stored as zeros, got non-zero points in null slot {k} of tree {b}")

    # -------------------------------------------------------------- properties
    @property
    def batch_size(self) -> int:
        return self.points.shape[0]

    @property
    def num_slots(self) -> int:
        """``N``, the number of branch slots per tree (real and null)."""
        return self.points.shape[1]

    @property
    def grid_size(self) -> tuple[int, int]:
        """``(H, W)``: rings along each branch and points around each ring."""
        return tuple(self.points.shape[2:4])

    @property
    def device(self) -> torch.device:
        return self.points.device

    @property
    def dtype(self) -> torch.dtype:
        return self.points.dtype

    def __len__(self) -> int:
        return self.batch_size

    def __repr__(self) -> str:
        H, W = self.grid_size
        counts = self.num_branches_per_tree().tolist()
        shown = counts if len(counts) <= 8 else counts[:8] + ["..."]
        return (
            f"TreeBatch(B={self.batch_size}, N={self.num_slots}, grid={H}x{W}, "
            f"branches={shown}, dtype={self.dtype}, device={self.device})"
        )

    # --------------------------------------------------------------- structure
    def num_branches_per_tree(self) -> torch.Tensor:
        """Real branches in each tree: ``(B,) int64``."""
        return self.mask.sum(1)

    def depth(self) -> torch.Tensor:
        """Depth of each slot: ``(B, N) int64``, root 0, children of the root 1, ...

        Null slots get the depth their position in the layout implies (their
        parent chain), or 0 when they hang from nothing.
        """
        if self._depth is None:
            self._depth = branch_depth(self.parent)
        return self._depth

    def max_depth(self) -> int:
        """Largest depth of a real branch (0 for a tree that is only a root)."""
        d = self.depth()[self.mask]
        return int(d.max()) if d.numel() else 0

    def children(self, tree: int, branch: int, *, real_only: bool = True) -> torch.Tensor:
        """Slots of the children of ``branch`` in tree ``tree``: ``(C,) int64``, in slot order."""
        sel = self.parent[tree] == branch
        if real_only:
            sel = sel & self.mask[tree]
        return torch.nonzero(sel).flatten()

    def num_children(self) -> torch.Tensor:
        """Number of real children of each slot: ``(B, N) int64``."""
        counts = torch.zeros_like(self.parent)
        src = (self.mask & (self.parent >= 0)).long()
        return counts.scatter_add_(1, self.parent.clamp(min=0), src)

    # -------------------------------------------------------------- list views
    def _compact(self, b: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        keep = torch.nonzero(self.mask[b]).flatten()
        new_index = torch.full((self.num_slots,), -1, dtype=torch.int64, device=self.device)
        new_index[keep] = torch.arange(keep.numel(), device=self.device)
        par = self.parent[b, keep]
        par = torch.where(par >= 0, new_index[par.clamp(min=0)], par)
        return self.points[b, keep], par, self.s[b, keep]

    def points_list(self) -> list[torch.Tensor]:
        """Per tree, the real branches only: list of ``(N_b, H, W, 3)``."""
        return [self._compact(b)[0] for b in range(self.batch_size)]

    def parent_list(self) -> list[torch.Tensor]:
        """Per tree, parents re-indexed into the compacted real branches: list of ``(N_b,)``."""
        return [self._compact(b)[1] for b in range(self.batch_size)]

    def s_list(self) -> list[torch.Tensor]:
        return [self._compact(b)[2] for b in range(self.batch_size)]

    def tree_list(self) -> list["TreeBatch"]:
        """One ``TreeBatch`` of size 1 per tree, with null branches removed."""
        out = []
        for b in range(self.batch_size):
            p, par, s = self._compact(b)
            out.append(TreeBatch(p[None], par[None], s[None], validate=False))
        return out

    # ------------------------------------------------------ indexing and moves
    def __getitem__(self, index) -> "TreeBatch":
        """Select trees: an int (also numpy's or a 0-d tensor), a slice, a list of ints, or a 1-D bool/int tensor.

        Every result keeps the batch dimension (``batch[0]`` is a batch of one tree).
        """
        B = self.batch_size
        if isinstance(index, tuple) and len(index) == 1 and isinstance(index[0], slice):  # batch[(a:b,)] is batch[a:b]
            index = index[0]
        integer_tensor = isinstance(index, torch.Tensor) and index.dim() == 0 and not index.is_floating_point() \
            and index.dtype != torch.bool
        if integer_tensor or isinstance(index, np.integer):  # one tree, as an int would select
            index = int(index)
        if isinstance(index, bool):
            raise TypeError("TreeBatch index must be int, slice, list or tensor, got bool (use a bool tensor as a mask)")
        if isinstance(index, int):
            if not -B <= index < B:
                raise IndexError(f"tree index {index} out of range for a batch of {B}")
            index = slice(index, index + 1 if index != -1 else None)
        elif isinstance(index, tuple) and any(isinstance(i, (slice, type(Ellipsis), type(None))) for i in index):
            raise IndexError(f"a TreeBatch index selects trees only (one axis), got the tuple {index!r}; "
                             "index slots through the tensors, e.g. batch.points[:, 0]")
        elif isinstance(index, (list, tuple, np.ndarray, torch.Tensor)):
            empty = len(index) == 0 if not isinstance(index, torch.Tensor) else index.numel() == 0 and index.dtype != torch.bool
            index = torch.as_tensor(index, dtype=torch.int64 if empty else None, device=self.device)
            if index.dtype == torch.bool:
                if index.shape != (B,):
                    raise IndexError(f"a bool index must have shape ({B},) (one per tree), got {tuple(index.shape)}")
            elif index.is_floating_point() or index.is_complex() or index.dim() != 1:
                raise IndexError(f"an index tensor must be 1-D of integers or bools, got {index.dtype} of shape {tuple(index.shape)}")
            elif len(index) and not bool(((index >= -B) & (index < B)).all()):
                raise IndexError(f"tree indices must lie in [-{B}, {B - 1}], got {index.tolist()[:8]}")
            index = index.to(torch.int64) if index.dtype != torch.bool else index
        elif not isinstance(index, slice):
            raise TypeError(f"TreeBatch index must be int, slice, list or tensor, got {type(index).__name__}")
        elif index.step is not None and index.step <= 0:  # torch tensors cannot be sliced backwards
            raise IndexError(f"a TreeBatch slice must have a positive step, got {index!r}; "
                             "to reverse, index with a list, e.g. batch[list(range(len(batch)))[::-1]]")
        out = TreeBatch(self.points[index], self.parent[index], self.s[index], self.mask[index], validate=False)
        if self._depth is not None:
            out._depth = self._depth[index]
        return out

    def _new(self, fn) -> "TreeBatch":
        out = TreeBatch(fn(self.points), fn(self.parent), fn(self.s), fn(self.mask), validate=False)
        if self._depth is not None:
            out._depth = fn(self._depth)
        return out

    def to(self, device=None, dtype: torch.dtype | None = None, non_blocking: bool = False) -> "TreeBatch":
        """Move to ``device`` and/or cast ``points`` and ``s`` to the float ``dtype`` (``to(torch.float64)`` works too).

        ``non_blocking`` as for ``Tensor.to`` (asynchronous copies from pinned memory).
        """
        if isinstance(device, torch.dtype):
            device, dtype = None, device if dtype is None else dtype
        if dtype is not None:
            check_float_dtype("dtype", dtype)
        nb = bool(non_blocking)
        out = TreeBatch(
            self.points.to(device=device, dtype=dtype, non_blocking=nb),
            self.parent.to(device=device, non_blocking=nb),
            self.s.to(device=device, dtype=dtype, non_blocking=nb),
            self.mask.to(device=device, non_blocking=nb),
            validate=False,
        )
        return out

    def pin_memory(self) -> "TreeBatch":
        """A copy in page-locked memory, which ``DataLoader(pin_memory=True)`` calls on each batch."""
        return self._new(torch.Tensor.pin_memory)

    def cpu(self) -> "TreeBatch":
        return self.to("cpu")

    def clone(self) -> "TreeBatch":
        return self._new(torch.clone)

    def detach(self) -> "TreeBatch":
        return self._new(torch.Tensor.detach)

    def with_points(self, points: torch.Tensor) -> "TreeBatch":
        """Same structure, new surfaces ``(B, N, H, W, 3)``; null branches are zeroed."""
        if points.shape[:2] != self.points.shape[:2] or points.shape[-1] != 3 or points.dim() != 5:
            raise ValueError(
                f"points must have shape (B, N, H, W, 3) with (B, N) = {tuple(self.points.shape[:2])}, "
                f"got {tuple(points.shape)}"
            )
        if not points.is_floating_point():
            raise ValueError(f"points must be a floating-point tensor, got dtype {points.dtype}")
        points = points * self.mask[:, :, None, None, None].to(points.dtype)
        out = TreeBatch(points, self.parent, self.s.to(points.dtype), self.mask, validate=False)
        out._depth = self._depth
        return out

    def pad_to(self, num_slots: int) -> "TreeBatch":
        """Append null slots (parent -1, s 0) so that ``N == num_slots``."""
        N = self.num_slots
        if num_slots < N:
            raise ValueError(f"num_slots={num_slots} is smaller than the current N={N}")
        if num_slots == N:
            return self
        extra = num_slots - N
        B, _, H, W, _ = self.points.shape
        p = torch.cat([self.points, self.points.new_zeros(B, extra, H, W, 3)], 1)
        par = torch.cat([self.parent, self.parent.new_full((B, extra), -1)], 1)
        s = torch.cat([self.s, self.s.new_zeros(B, extra)], 1)
        m = torch.cat([self.mask, self.mask.new_zeros(B, extra)], 1)
        return TreeBatch(p, par, s, m, validate=False)

    @staticmethod
    def cat(batches: Sequence["TreeBatch"]) -> "TreeBatch":
        """Concatenate batches along ``B``, padding ``N`` to the largest with null slots."""
        batches = list(batches)
        if not batches:
            raise ValueError("batches must hold at least one TreeBatch, got an empty sequence")
        grids = {b.grid_size for b in batches}
        if len(grids) > 1:
            raise ValueError(f"all batches must share one grid (H, W), got {sorted(grids)}")
        kinds = [(b.dtype, b.device) for b in batches]
        if len(set(kinds)) > 1:  # as for lists of trees: no silent promotion or rounding
            raise ValueError(
                "all batches must share a dtype and device; got "
                + ", ".join(f"batch {i}: {d} on {dev}" for i, (d, dev) in enumerate(kinds))
            )
        n = max(b.num_slots for b in batches)
        padded = [b.pad_to(n) for b in batches]
        return TreeBatch(
            torch.cat([b.points for b in padded]),
            torch.cat([b.parent for b in padded]),
            torch.cat([b.s for b in padded]),
            torch.cat([b.mask for b in padded]),
            validate=False,
        )

    # --------------------------------------------------------------- geometry
    def medial_axis(self) -> torch.Tensor:
        """Ring centroids: ``(B, N, H, 3)``; zeros on null branches."""
        from .geometry import medial_axis

        return medial_axis(self.points)

    def srnf(self) -> torch.Tensor:
        """Square-root normal field on grid cells: ``(B, N, H-1, W, 3)``; zeros on null branches."""
        from .geometry import srnf

        return srnf(self.points) * self.mask[:, :, None, None, None].to(self.dtype)

    def tangent(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Tangent fields ``(t_u (B,N,H-1,W,3), t_v (B,N,H,W,3))`` (paper eq. 8); zeros on null branches."""
        from .geometry import tangent

        m = self.mask[:, :, None, None, None].to(self.dtype)
        t_u, t_v = tangent(self.points)
        return t_u * m, t_v * m

    @classmethod
    def from_tangent(cls, t_u, t_v, parent, s, mask=None, origin=None) -> "TreeBatch":
        """Invert tangent fields to a tree (see :func:`treegen.geometry.from_tangent`)."""
        from .geometry import from_tangent

        if mask is None:
            mask = torch.ones(parent.shape, dtype=torch.bool, device=parent.device)
        points = from_tangent(t_u, t_v, parent, s, mask, origin=origin)
        return cls(points, parent, s.to(points.dtype), mask)  # checks s and the masks as any TreeBatch

    def fingerprint(self) -> str:
        """SHA-256 (hex) of the four tensors' dtypes, shapes and values: equal for equal batches on any device."""
        import hashlib

        h = hashlib.sha256()
        for x in (self.points, self.parent, self.s, self.mask):
            h.update(f"{x.dtype}{tuple(x.shape)}".encode())
            h.update(x.detach().cpu().contiguous().view(torch.uint8).numpy().tobytes())  # any dtype, bfloat16 too
        return h.hexdigest()

    def extent(self) -> tuple[torch.Tensor, torch.Tensor]:
        """Axis-aligned bounds of the real branches: ``(lo (B, 3), hi (B, 3))``."""
        m = self.mask[:, :, None, None, None]
        big = torch.finfo(self.dtype).max
        lo = torch.where(m, self.points, big).flatten(1, 3).amin(1)
        hi = torch.where(m, self.points, -big).flatten(1, 3).amax(1)
        return lo, hi


def tree_items(trees, name: str = "trees") -> list["TreeBatch"]:
    """A ``TreeBatch`` or a sequence of them as a list of ``B = 1`` trees (views, no copies)."""
    batches = [trees] if isinstance(trees, TreeBatch) else list(trees)
    out = []
    for i, t in enumerate(batches):
        if not isinstance(t, TreeBatch):
            raise TypeError(f"{name}[{i}] must be a TreeBatch, got {type(t).__name__}")
        out.extend(t[j] for j in range(t.batch_size))
    if not out:
        raise ValueError(f"{name} must hold at least one tree, got none")
    return out


def check_same_kind(items: list["TreeBatch"], name: str = "trees") -> None:
    """Refuse trees (from :func:`tree_items`) that do not share a grid, dtype and device, naming the first misfit."""
    def kind(t):
        return f"{tuple(t.grid_size)} {t.dtype} on {t.device}"

    first = kind(items[0])
    for i, t in enumerate(items[1:], 1):
        if kind(t) != first:
            raise ValueError(f"{name} must share a grid (H, W), dtype and device: tree 0 is {first}, "
                             f"tree {i} is {kind(t)} (trees counted across the inputs)")


def branch_depth(parent: torch.Tensor) -> torch.Tensor:
    """Depth of every slot from its parent chain: ``parent (..., N) int64`` -> ``(..., N) int64``.

    Pointer jumping, so it takes ``O(log depth)`` batched gathers, not a loop
    over branches.
    """
    depth = (parent >= 0).long()
    ptr = parent.clone()
    while bool((ptr >= 0).any()):
        safe = ptr.clamp(min=0)
        has = ptr >= 0
        depth = depth + torch.where(has, torch.gather(depth, -1, safe), 0)
        ptr = torch.where(has, torch.gather(ptr, -1, safe), ptr)
    return depth


def _is_integer(dtype: torch.dtype) -> bool:
    return not dtype.is_floating_point and not dtype.is_complex and dtype != torch.bool


def _pad_lists(points, parent, s, mask):
    n = len(points)
    if n == 0:
        raise ValueError("points must hold at least one tree, got an empty list")
    for name, value in (("parent", parent), ("s", s)):
        if not isinstance(value, (list, tuple)) or len(value) != n:
            got = len(value) if isinstance(value, (list, tuple)) else type(value).__name__
            raise ValueError(f"{name} must be a list of {n} tensors to match points, got {got}")
    if mask is not None and (not isinstance(mask, (list, tuple)) or len(mask) != n):
        got = f"a list of {len(mask)}" if isinstance(mask, (list, tuple)) else type(mask).__name__
        raise ValueError(f"mask must be None or a list of {n} tensors to match points, got {got}")
    grids = []
    for i, p in enumerate(points):
        if not isinstance(p, torch.Tensor) or p.dim() != 4 or p.shape[-1] != 3:
            shape = tuple(p.shape) if isinstance(p, torch.Tensor) else type(p).__name__
            raise ValueError(f"points[{i}] must have shape (N_i, H, W, 3), got {shape}")
        grids.append(tuple(p.shape[1:3]))
    if len(set(grids)) > 1:
        raise ValueError(
            "all trees in one list must share a grid (H, W); got "
            + ", ".join(f"tree {i}: {g[0]}x{g[1]}" for i, g in enumerate(grids))
        )
    kinds = [(p.dtype, p.device) for p in points]
    if len(set(kinds)) > 1:  # padding into the first tree's dtype would round the others silently
        raise ValueError(
            "all trees in one list must share a dtype and device; got "
            + ", ".join(f"tree {i}: {d} on {dev}" for i, (d, dev) in enumerate(kinds))
        )
    n_max = max(p.shape[0] for p in points)
    H, W = grids[0]
    ref = points[0]
    P = ref.new_zeros(n, n_max, H, W, 3)
    PAR = torch.full((n, n_max), -1, dtype=torch.int64, device=ref.device)
    S = ref.new_zeros(n, n_max)
    M = torch.zeros(n, n_max, dtype=torch.bool, device=ref.device)
    for i in range(n):
        k = points[i].shape[0]
        for name, value in (("parent", parent[i]), ("s", s[i])):
            if tuple(torch.as_tensor(value).shape) != (k,):
                raise ValueError(
                    f"{name}[{i}] must have shape ({k},) to match points[{i}], got {tuple(torch.as_tensor(value).shape)}"
                )
        for name, value in (("parent", parent[i]), ("mask", None if mask is None else mask[i])):
            value = None if value is None else torch.as_tensor(value)
            if value is None or value.numel() == 0:
                continue
            if name == "parent" and not _is_integer(value.dtype):  # a cast would truncate silently
                raise ValueError(f"parent[{i}] must hold integers, got dtype {value.dtype}")
            if name == "mask" and value.dtype != torch.bool and not (_is_integer(value.dtype) and bool(((value == 0) | (value == 1)).all())):
                raise ValueError(f"mask[{i}] must hold bools (or 0 and 1), got {value.dtype} values {value.tolist()[:8]}")
        P[i, :k] = points[i]
        PAR[i, :k] = torch.as_tensor(parent[i], device=ref.device)
        S[i, :k] = torch.as_tensor(s[i], dtype=ref.dtype, device=ref.device)
        M[i, :k] = True if mask is None else torch.as_tensor(mask[i], dtype=torch.bool, device=ref.device)
    return P, PAR, S, M


def _collate(batch, *, collate_fn_map=None):
    from .datasets import collate_trees

    return collate_trees(batch)


def _register_with_torch() -> None:
    """``TreeBatch`` in torch's documented extension points: a ``DataLoader`` without ``collate_fn`` pads trees with
    :func:`treegen.datasets.collate_trees`, and ``torch.load(weights_only=True)`` rebuilds a ``TreeBatch`` (its
    tensors and attributes only: nothing else is unpickled)."""
    try:
        from torch.utils.data._utils.collate import default_collate_fn_map
    except ImportError:  # a torch without the map: collate_fn=collate_trees still works
        pass
    else:
        default_collate_fn_map.setdefault(TreeBatch, _collate)
    add = getattr(torch.serialization, "add_safe_globals", None)
    if add is not None:
        add([TreeBatch])


_register_with_torch()
