"""SWC skeletons: reading, writing, branch decomposition, and the skeleton-plus-radius baseline.

An SWC file has one node per line, seven whitespace-separated columns::

    id  type  x  y  z  radius  parent_id        # parent_id -1 (any negative) = root

Lines starting with ``#`` (and anything after a ``#``) are comments; blank
lines are skipped; ids need be neither contiguous nor sorted (a parent may
come after its child). Type codes: 0 undefined, 1 soma, 2 axon, 3 basal
dendrite, 4 apical dendrite, 5 and above custom.

:func:`skeleton_to_tree` turns a skeleton into a branch hierarchy and builds
circular tubes from the radii: the **skeleton-plus-radius** representation
of earlier work (Wang et al.), kept as the named baseline
``representation="skeleton"``. :func:`treegen.io.mesh_import.mesh_to_tree`
uses the same decomposition with surfaces cast from a mesh instead.
"""

from __future__ import annotations

import math
import warnings
from dataclasses import dataclass, field, replace
from pathlib import Path

import numpy as np
import torch

from .._atomic import atomic_write
from .._checks import check_limit
from ..structures import TreeBatch

__all__ = [
    "SWCError",
    "Skeleton",
    "BranchPaths",
    "SWC_TYPES",
    "HIERARCHIES",
    "read_swc",
    "write_swc",
    "decompose",
    "resample_branches",
    "skeleton_to_tree",
    "tree_to_skeleton",
    "tree_paths",
    "as_paths",
    "collapse_soma",
    "place_children",
    "batched_frames",
    "ring_directions",
]

#: Standard SWC type codes (5 and above are custom).
SWC_TYPES = {0: "undefined", 1: "soma", 2: "axon", 3: "basal dendrite", 4: "apical dendrite"}
#: How the main branch of every (sub)tree is chosen.
HIERARCHIES = ("longest", "thickest")
FOREST_MODES = ("error", "largest", "join")
_COLUMNS = "id type x y z radius parent"


class SWCError(ValueError):
    """A malformed SWC file or skeleton; the message names the file and line."""


# --------------------------------------------------------------------------- skeleton
DEFAULT_FOREST = "largest"  # several roots in a file: keep the largest piece, with a warning (see read_swc)


@dataclass(frozen=True, eq=False)
class Skeleton:
    """A rooted tree of skeleton nodes (one SWC file).

    Attributes:
        ids: ``(M,) int64`` node ids as written in the file.
        types: ``(M,) int64`` SWC type codes (see :data:`SWC_TYPES`).
        xyz: ``(M, 3) float64`` node positions.
        radius: ``(M,) float64`` node radii (finite, ``>= 0``).
        parent: ``(M,) int64`` index (into these arrays, not an id) of each
            node's parent, ``-1`` for the root.
        lines: ``(M,) int64`` 1-based line of each node in ``path`` (0 when
            the node was not read from a file).
        path: the file it was read from, or ``None``.
    """

    ids: np.ndarray
    types: np.ndarray
    xyz: np.ndarray
    radius: np.ndarray
    parent: np.ndarray
    lines: np.ndarray
    path: str | None = None
    _order: np.ndarray | None = field(default=None, repr=False, compare=False)

    @classmethod
    def from_arrays(cls, xyz, radius, parent, types=None, ids=None, *, forest: str = "error") -> "Skeleton":
        """A skeleton from arrays: ``xyz (M, 3)``, ``radius (M,)``, ``parent (M,)`` indices (``-1`` root).

        ``types`` defaults to 0 (undefined), ``ids`` to ``1..M``. Checked like
        a file (see :func:`read_swc`); messages name the node index.
        """
        xyz = np.asarray(xyz, dtype=np.float64)
        if xyz.ndim != 2 or xyz.shape[1] != 3:
            raise SWCError(f"xyz must have shape (M, 3), got {xyz.shape}")
        M = len(xyz)
        radius = np.asarray(radius, dtype=np.float64).reshape(-1)
        parent = np.asarray(parent, dtype=np.int64).reshape(-1)
        types = np.zeros(M, np.int64) if types is None else np.asarray(types, dtype=np.int64).reshape(-1)
        ids = np.arange(1, M + 1, dtype=np.int64) if ids is None else np.asarray(ids, dtype=np.int64).reshape(-1)
        for name, a in (("radius", radius), ("parent", parent), ("types", types), ("ids", ids)):
            if len(a) != M:
                raise SWCError(f"{name} must have {M} entries to match xyz, got {len(a)}")
        if M == 0:
            raise SWCError("a skeleton needs at least one node, got 0")
        bad = np.nonzero((parent < -1) | (parent >= M))[0]
        if len(bad):
            raise SWCError(f"node {bad[0]}: parent index {parent[bad[0]]} is not -1 or in [0, {M - 1}]")
        skel = cls(ids, types, xyz, radius, parent, np.zeros(M, np.int64), None)
        _check_values(skel)
        return _check_structure(skel, forest)

    # ---------------------------------------------------------------- structure
    @property
    def num_nodes(self) -> int:
        return len(self.ids)

    @property
    def parent_ids(self) -> np.ndarray:
        """``(M,) int64`` parent id of each node, ``-1`` for the root."""
        return np.where(self.parent >= 0, self.ids[self.parent.clip(0)], -1)

    @property
    def root(self) -> int:
        """Index of the root node."""
        return int(np.nonzero(self.parent < 0)[0][0])

    def order(self) -> np.ndarray:
        """``(M,) int64`` node indices in breadth-first order from the root (parents first)."""
        if self._order is None:
            object.__setattr__(self, "_order", _bfs_order(self.parent)[0])
        return self._order

    def depth(self) -> np.ndarray:
        """``(M,) int64`` number of edges from the root."""
        return _bfs_order(self.parent)[1]

    def num_children(self) -> np.ndarray:
        """``(M,) int64`` children per node."""
        return np.bincount(self.parent[self.parent >= 0], minlength=self.num_nodes)

    def edge_length(self) -> np.ndarray:
        """``(M,) float64`` length of the edge to the parent (0 at the root)."""
        d = np.linalg.norm(self.xyz - self.xyz[self.parent.clip(0)], axis=1)
        return np.where(self.parent >= 0, d, 0.0)

    def where(self, k: int) -> str:
        """``"file:line"`` (or ``"node k"``) of node index ``k`` for messages."""
        if self.path is not None and self.lines[k] > 0:
            return f"{self.path}:{int(self.lines[k])}"
        return f"node {k} (id {int(self.ids[k])})"

    def __repr__(self) -> str:
        src = f", path={self.path!r}" if self.path else ""
        return f"Skeleton(nodes={self.num_nodes}, leaves={int((self.num_children() == 0).sum())}{src})"


def _bfs_order(parent: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Breadth-first order and depth of a parent-index forest; unreachable nodes are left out."""
    M = len(parent)
    depth = np.full(M, -1, np.int64)
    kids_order = np.argsort(parent, kind="stable")
    sorted_par = parent[kids_order]
    start = np.searchsorted(sorted_par, np.arange(M), "left")
    stop = np.searchsorted(sorted_par, np.arange(M), "right")
    level = np.nonzero(parent < 0)[0]
    out = []
    d = 0
    while len(level):  # one pass per tree level
        depth[level] = d
        out.append(level)
        counts = stop[level] - start[level]
        if counts.sum() == 0:
            break
        idx = np.repeat(start[level], counts) + (np.arange(counts.sum()) - np.repeat(np.cumsum(counts) - counts, counts))
        level = kids_order[idx]
        level = level[depth[level] < 0]  # guards against cycles through a root
        d += 1
    return (np.concatenate(out) if out else np.zeros(0, np.int64)), depth


# --------------------------------------------------------------------------- reading
def read_swc(path, *, forest: str = DEFAULT_FOREST) -> Skeleton:
    """Read an SWC file.

    Args:
        path: the ``.swc`` file.
        forest: what to do with several roots (several pieces in one file, as
            many real tracings have): ``"largest"`` (the default: keep the
            component with the most nodes, with a warning that says what was left
            out), ``"join"`` (attach every other component, re-rooted at its node
            closest to the rest, to that nearest node) or ``"error"`` (raise).

    Returns:
        a :class:`Skeleton`, one root.

    Raises:
        SWCError: naming ``path`` and the line, for: a wrong column count, a
            non-numeric field, a duplicate id, an unknown parent id, a cycle,
            a negative or non-finite radius or coordinate, a negative type
            code, several roots (with ``forest="error"``), or no node at all.
        FileNotFoundError: ``path`` does not exist.
    """
    if forest not in FOREST_MODES:
        raise ValueError(f"forest must be one of {FOREST_MODES}, got {forest!r}")
    path = Path(path)
    if path.is_dir():
        raise IsADirectoryError(f"{path}: a folder, not an SWC file")
    if not path.is_file():
        raise FileNotFoundError(f"{path}: no such SWC file")
    try:
        text = path.read_text(encoding="utf-8-sig", errors="replace")
    except OSError as exc:
        raise SWCError(f"{path}: cannot read ({exc})") from exc
    if "\x00" in text:  # (a text file has no NUL bytes; its lines would be quoted as garbage)
        raise SWCError(f"{path}: not an SWC text file (it holds binary data)")
    rows, lines = [], []
    n_lines = 0
    for n_lines, raw in enumerate(text.splitlines(), start=1):
        body = raw.split("#", 1)[0].strip()
        if not body:
            continue
        fields = body.split()
        if len(fields) != 7:
            raise SWCError(
                f"{path}:{n_lines}: expected 7 columns ({_COLUMNS}), got {len(fields)}: {body[:80]!r}"
            )
        rows.append(fields)
        lines.append(n_lines)
    if not rows:
        raise SWCError(f"{path}: no nodes (the file has {n_lines} lines, all blank or comments)")
    M = len(rows)
    ids = np.empty(M, np.int64)
    types = np.empty(M, np.int64)
    parent_ids = np.empty(M, np.int64)
    xyzr = np.empty((M, 4), np.float64)
    names = _COLUMNS.split()
    for k, fields in enumerate(rows):
        try:
            vals = [float(f) for f in fields]
        except ValueError:
            for c, f in enumerate(fields):
                try:
                    float(f)
                except ValueError:
                    raise SWCError(f"{path}:{lines[k]}: column {c + 1} ({names[c]}) is not a number: {f!r}") from None
        for c in (0, 1, 6):
            if not math.isfinite(vals[c]) or vals[c] != int(vals[c]) or abs(vals[c]) >= 2**53:
                raise SWCError(
                    f"{path}:{lines[k]}: column {c + 1} ({names[c]}) must be an integer below 2^53, got {fields[c]!r}"
                )
        ids[k], types[k], parent_ids[k] = int(vals[0]), int(vals[1]), int(vals[6])
        xyzr[k] = vals[2:6]
    line_arr = np.asarray(lines, np.int64)
    skel = Skeleton(ids, types, xyzr[:, :3], xyzr[:, 3], np.zeros(M, np.int64), line_arr, str(path))
    _check_values(skel)
    # ids -> indices
    order = np.argsort(ids, kind="stable")
    sid = ids[order]
    dup = np.nonzero(sid[1:] == sid[:-1])[0]
    if len(dup):
        a, b = sorted((order[dup[0]], order[dup[0] + 1]))
        raise SWCError(f"{path}:{lines[b]}: node id {ids[b]} is already defined at line {lines[a]}")
    is_root = parent_ids < 0
    pos = np.searchsorted(sid, parent_ids).clip(0, M - 1)
    found = sid[pos] == parent_ids
    unknown = np.nonzero(~is_root & ~found)[0]
    if len(unknown):
        k = unknown[0]
        raise SWCError(f"{path}:{lines[k]}: node {ids[k]} has parent id {parent_ids[k]}, which is not a node of the file")
    parent = np.where(is_root, -1, order[pos])
    skel = replace(skel, parent=parent)
    return _check_structure(skel, forest)


def _check_values(skel: Skeleton) -> None:
    bad_xyz = np.nonzero(~np.isfinite(skel.xyz).all(1))[0]
    if len(bad_xyz):
        k = bad_xyz[0]
        raise SWCError(f"{skel.where(k)}: coordinates must be finite, got {skel.xyz[k].tolist()}")
    bad_r = np.nonzero(~np.isfinite(skel.radius) | (skel.radius < 0))[0]
    if len(bad_r):
        k = bad_r[0]
        raise SWCError(f"{skel.where(k)}: radius must be finite and >= 0, got {skel.radius[k]}")
    from .trees import MAX_COORDINATE

    far = np.nonzero((np.abs(skel.xyz) > MAX_COORDINATE).any(1) | (skel.radius > MAX_COORDINATE))[0]
    if len(far):
        k = far[0]
        raise SWCError(f"{skel.where(k)}: coordinates and radii must be within {MAX_COORDINATE:.0e} (their squares "
                       f"overflow beyond it: rescale the file), got {skel.xyz[k].tolist()} and radius {skel.radius[k]}")
    bad_t = np.nonzero(skel.types < 0)[0]
    if len(bad_t):
        k = bad_t[0]
        raise SWCError(f"{skel.where(k)}: type code must be >= 0 (0 undefined, 1 soma, 2 axon, 3 basal, 4 apical, 5+ custom), got {skel.types[k]}")


def _check_structure(skel: Skeleton, forest: str) -> Skeleton:
    """Cycles and roots; applies the ``forest`` policy."""
    parent = skel.parent
    self_loop = np.nonzero(parent == np.arange(len(parent)))[0]
    if len(self_loop):
        k = self_loop[0]
        raise SWCError(f"{skel.where(k)}: node {skel.ids[k]} is its own parent (a cycle)")
    order, depth = _bfs_order(parent)
    if len(order) < skel.num_nodes:
        k = int(np.nonzero(depth < 0)[0][0])
        seen = []
        while k not in seen:  # walk up until the walk repeats: that node is on the cycle
            seen.append(k)
            k = int(parent[k])
        cycle = seen[seen.index(k):]
        ids = " -> ".join(str(skel.ids[c]) for c in cycle[:8]) + (" ..." if len(cycle) > 8 else "")
        first = min(cycle, key=lambda c: skel.lines[c]) if skel.path else cycle[0]
        raise SWCError(f"{skel.where(first)}: parent links form a cycle ({ids} -> {skel.ids[cycle[0]]}); a skeleton must be a tree")
    roots = np.nonzero(parent < 0)[0]
    object.__setattr__(skel, "_order", order)
    if len(roots) == 1:
        return skel
    if forest == "error":
        where = ", ".join(skel.where(r).rsplit(":", 1)[-1] if skel.path else str(r) for r in roots[:6])
        more = " ..." if len(roots) > 6 else ""
        head = f"{skel.where(roots[1])}" if skel.path else "skeleton"
        what = "lines" if skel.path else "nodes"
        raise SWCError(
            f"{head}: {len(roots)} root nodes (parent -1) at {what} {where}{more}; one tree needs one root: "
            "pass forest='largest' (treegen convert --forest largest) to keep the largest component "
            "or forest='join' (--forest join) to join them"
        )
    comp = _component_of(parent, order)
    sizes = np.bincount(comp, minlength=len(parent))[roots]
    main = roots[np.argmax(sizes)]
    if forest == "largest":
        keep = np.nonzero(comp == main)[0]
        where = str(skel.path) if skel.path else "skeleton"
        warnings.warn(
            f"{where}: {len(roots)} pieces (root nodes); kept the largest ({len(keep)} of {skel.num_nodes} nodes), "
            f"left out {len(roots) - 1} piece(s) with {skel.num_nodes - len(keep)} node(s); forest='join' "
            "(treegen convert --forest) keeps every piece",
            UserWarning,
            stacklevel=4,
        )
        return _subset(skel, keep)
    return _join_forest(skel, comp, roots, sizes)


def _component_of(parent: np.ndarray, order: np.ndarray) -> np.ndarray:
    """Root index of every node (nodes processed parents-first)."""
    comp = np.arange(len(parent))
    for k in order:  # parents come first in BFS order
        if parent[k] >= 0:
            comp[k] = comp[parent[k]]
    return comp


def _subset(skel: Skeleton, keep: np.ndarray) -> Skeleton:
    """The skeleton restricted to ``keep`` (a union of whole subtrees)."""
    new = np.full(skel.num_nodes, -1, np.int64)
    new[keep] = np.arange(len(keep))
    par = skel.parent[keep]
    par = np.where(par >= 0, new[par.clip(0)], -1)
    out = Skeleton(skel.ids[keep], skel.types[keep], skel.xyz[keep], skel.radius[keep], par, skel.lines[keep], skel.path)
    object.__setattr__(out, "_order", _bfs_order(par)[0])
    return out


def _reroot(parent: np.ndarray, node: int) -> None:
    """Make ``node`` the root of its tree by reversing the links on its path to the old root (in place)."""
    prev, cur = -1, node
    while cur >= 0:
        nxt = int(parent[cur])
        parent[cur] = prev
        prev, cur = cur, nxt


def _join_forest(skel: Skeleton, comp, roots, sizes) -> Skeleton:
    from scipy.spatial import cKDTree

    parent = skel.parent.copy()
    by_size = roots[np.argsort(-sizes, kind="stable")]
    joined = comp == by_size[0]
    for r in by_size[1:]:  # one pass per extra tree of the file
        members = np.nonzero(comp == r)[0]
        inside = np.nonzero(joined)[0]
        dist, near = cKDTree(skel.xyz[inside]).query(skel.xyz[members])
        k = int(np.argmin(dist))
        _reroot(parent, int(members[k]))
        parent[members[k]] = inside[near[k]]
        joined[members] = True
    out = replace(skel, parent=parent)
    object.__setattr__(out, "_order", _bfs_order(parent)[0])
    return out


# --------------------------------------------------------------------------- writing
def write_swc(path, skel: Skeleton, comment: str | None = None) -> Path:
    """Write ``skel`` as an SWC file, atomically; returns the path."""
    path = Path(path)
    head = ["# SWC written by treegen", f"# {_COLUMNS.replace(' ', '  ')}"]
    if comment:
        head += [f"# {line}" for line in comment.splitlines()]
    pid = skel.parent_ids
    body = [
        f"{i} {t} {x:.9g} {y:.9g} {z:.9g} {r:.9g} {p}"
        for i, t, (x, y, z), r, p in zip(skel.ids.tolist(), skel.types.tolist(), skel.xyz.tolist(), skel.radius.tolist(), pid.tolist())
    ]
    with atomic_write(path, "w") as f:
        f.write("\n".join(head + body) + "\n")
    return path


# --------------------------------------------------------------------------- decomposition
@dataclass(frozen=True, eq=False)
class BranchPaths:
    """A skeleton cut into branches (the main path of each (sub)tree).

    Attributes:
        nodes: per branch, ``(n_b,) int64`` skeleton node indices from base to
            tip; a child branch starts with its junction node on the parent.
        parent: ``(R,) int64`` parent branch, ``-1`` for the root branch;
            parents come before their children.
        junction: ``(R,) float64`` arc length of the junction along the parent
            branch's polyline (0 for the root).
        skeleton: the (soma-collapsed) skeleton the indices refer to.
        dropped: number of side branches removed by ``min_branch_nodes``
            (each with everything that hangs from it).
    """

    nodes: list
    parent: np.ndarray
    junction: np.ndarray
    skeleton: Skeleton
    dropped: int = 0

    def __len__(self) -> int:
        return len(self.nodes)

    def polylines(self) -> list[np.ndarray]:
        """Per branch, ``(n_b, 3) float64`` node positions."""
        return [self.skeleton.xyz[n] for n in self.nodes]

    def length(self) -> np.ndarray:
        """``(R,) float64`` arc length of each branch polyline."""
        return np.array([np.linalg.norm(np.diff(p, axis=0), axis=1).sum() for p in self.polylines()])


def collapse_soma(skel: Skeleton) -> Skeleton:
    """Merge the soma (the largest connected set of type-1 nodes) into one root node.

    The merged node sits at the soma nodes' mean position with their largest
    radius, and the skeleton is re-rooted there. A skeleton without type-1
    nodes is returned unchanged.
    """
    soma = skel.types == 1
    if not soma.any():
        return skel
    parent = skel.parent
    # connected type-1 sets: a soma node whose parent is also soma joins its parent's set
    label = np.arange(skel.num_nodes)
    for k in skel.order():
        p = parent[k]
        if soma[k] and p >= 0 and soma[p]:
            label[k] = label[p]
    sizes = np.bincount(label[soma], minlength=skel.num_nodes)
    head = int(np.argmax(sizes))
    members = np.nonzero(soma & (label == head))[0]
    par = parent.copy()
    _reroot(par, head)  # the head's ancestors become its descendants
    keep = np.ones(skel.num_nodes, bool)
    keep[members] = False
    keep[head] = True
    # children of removed soma nodes hang from the head now
    par = np.where(np.isin(par, members) & keep, head, par)
    par[head] = -1
    xyz = skel.xyz.copy()
    rad = skel.radius.copy()
    xyz[head] = skel.xyz[members].mean(0)
    rad[head] = skel.radius[members].max()
    tmp = Skeleton(skel.ids, skel.types, xyz, rad, par, skel.lines, skel.path)
    return _subset(tmp, np.nonzero(keep)[0])


def decompose(
    skel: Skeleton,
    hierarchy: str = "longest",
    min_branch_nodes: int = 2,
    soma: bool = True,
) -> BranchPaths:
    """Cut a skeleton into a hierarchy of branches.

    The main branch starts at the root (the soma when ``soma`` and the
    skeleton has type-1 nodes) and at every fork continues into one child:

    - ``"longest"``: the child with the longest path (arc length) to a leaf;
    - ``"thickest"``: the child whose segment (the nodes up to the next fork
      or leaf) has the largest length-weighted mean radius, ties broken by
      the longest path.

    Every other child starts a side branch (its first node is the fork node
    on the parent), decomposed the same way, recursively.

    Args:
        skel: the skeleton.
        hierarchy: ``"longest"`` or ``"thickest"``.
        min_branch_nodes: side branches with fewer own nodes (not counting
            the fork node) are dropped, with whatever hangs from them.
        soma: collapse the soma into the root first (see :func:`collapse_soma`).
    """
    if hierarchy not in HIERARCHIES:
        raise ValueError(f"hierarchy must be one of {HIERARCHIES}, got {hierarchy!r}")
    if int(min_branch_nodes) < 1:
        raise ValueError(f"min_branch_nodes must be >= 1, got {min_branch_nodes}")
    if soma:
        skel = collapse_soma(skel)
    M = skel.num_nodes
    if M < 2:
        raise SWCError(f"{skel.path or 'skeleton'}: a tree needs at least 2 nodes (one edge), got {M}")
    parent = skel.parent
    order, depth = _bfs_order(parent)
    el = skel.edge_length()
    has_par = parent >= 0
    # longest path to a leaf, leaves up, one tree level at a time
    down = np.zeros(M)
    levels = [order[depth[order] == d] for d in range(int(depth.max()) + 1)]
    for lev in reversed(levels[1:]):
        np.maximum.at(down, parent[lev], el[lev] + down[lev])
    reach = el + down  # from a node's parent through the node to its farthest leaf
    if hierarchy == "longest":
        score = reach
    else:
        seg = np.arange(M)  # segment head: a node whose parent is a fork or the root
        nkids = skel.num_children()
        for lev in levels[1:]:
            p = parent[lev]
            cont = (nkids[p] == 1) & (parent[p] >= 0)
            seg[lev] = np.where(cont, seg[p], lev)
        w = np.where(has_par, el, 0.0) + 1e-12
        mean_r = np.bincount(seg, w * skel.radius, M) / np.bincount(seg, w, M).clip(1e-300)
        score = mean_r[seg] + 1e-9 * reach / max(reach.max(), 1e-300)
    # the continuing child of every node: highest score among its children
    kids = np.nonzero(has_par)[0]
    srt = kids[np.lexsort((-score[kids], parent[kids]))]
    first = np.ones(len(srt), bool)
    first[1:] = parent[srt[1:]] != parent[srt[:-1]]
    best = np.full(M, -1, np.int64)
    best[parent[srt[first]]] = srt[first]
    # chain head of every node
    head = np.arange(M)
    for lev in levels[1:]:
        p = parent[lev]
        head[lev] = np.where(best[p] == lev, head[p], lev)
    heads = order[head[order] == order]  # BFS order: parent chains first
    # nodes of each chain ordered by depth
    members = np.lexsort((depth, head))
    h_sorted = head[members]
    bounds = np.searchsorted(h_sorted, heads, "left"), np.searchsorted(h_sorted, heads, "right")
    chain_slot = np.full(M, -1, np.int64)
    chain_slot[heads] = np.arange(len(heads))
    nodes, par_chain, junction_node = [], [], []
    for c, h in enumerate(heads):  # assemble the index lists (cheap; the geometry is batched later)
        own = members[bounds[0][c] : bounds[1][c]]
        if parent[h] >= 0:
            nodes.append(np.concatenate([[parent[h]], own]))
            par_chain.append(chain_slot[head[parent[h]]])
            junction_node.append(parent[h])
        else:
            nodes.append(own)
            par_chain.append(-1)
            junction_node.append(-1)
    par_chain = np.asarray(par_chain, np.int64)
    n_own = np.array([len(n) for n in nodes]) - (par_chain >= 0)
    keep = np.ones(len(heads), bool)
    keep[(par_chain >= 0) & (n_own < int(min_branch_nodes))] = False
    # arc length of each node along its own chain (a child chain starts at its fork node)
    arc = np.zeros(M)
    for c, n in enumerate(nodes):  # index bookkeeping per chain
        own = n if par_chain[c] < 0 else n[1:]
        run = np.cumsum(el[own])
        arc[own] = run - run[0] if par_chain[c] < 0 else run
    size = float(np.linalg.norm(skel.xyz.max(0) - skel.xyz.min(0)))
    chain_len = np.array([arc[n[-1]] for n in nodes])
    if chain_len[0] <= 1e-12 * max(size, 1e-300):
        raise SWCError(f"{skel.path or 'skeleton'}: the main branch has zero length (all its nodes coincide)")
    keep[(par_chain >= 0) & (chain_len <= 1e-9 * size)] = False
    for c in range(len(heads)):  # parents first: a dropped chain drops its children
        if par_chain[c] >= 0 and not keep[par_chain[c]]:
            keep[c] = False
    slots = np.nonzero(keep)[0]
    new = np.full(len(heads), -1, np.int64)
    new[slots] = np.arange(len(slots))
    out_nodes = [nodes[c] for c in slots]
    out_parent = np.where(par_chain[slots] >= 0, new[par_chain[slots].clip(0)], -1)
    junc = np.array([arc[junction_node[c]] if par_chain[c] >= 0 else 0.0 for c in slots])
    return BranchPaths(out_nodes, out_parent, junc, skel, dropped=int((~keep).sum()))


# --------------------------------------------------------------------------- resampling
def _ragged_interp(x_list, y_list, xq_list):
    """Many 1-D interpolations in one call: for each b, ``np.interp(xq_b, x_b, y_b)``.

    The abscissae of branch ``b`` are shifted by an offset larger than every
    range, so one sorted array serves all branches.
    """
    spans = np.array([x[-1] - x[0] for x in x_list] + [0.0])
    gap = 2.0 * (spans.max() + 1.0)
    off = np.arange(len(x_list)) * gap
    X = np.concatenate([x - x[0] + o for x, o in zip(x_list, off)])
    Xq = np.concatenate([np.clip(q - x[0], 0, x[-1] - x[0]) + o for q, x, o in zip(xq_list, x_list, off)])
    Y = np.concatenate(y_list)
    if Y.ndim == 1:
        return np.interp(Xq, X, Y)
    return np.stack([np.interp(Xq, X, Y[:, c]) for c in range(Y.shape[1])], -1)


def resample_branches(paths: BranchPaths, H: int, smooth: float = 1.0, samples: int = 128):
    """Branch axes and radii resampled to ``H`` rings uniform in arc length.

    Each polyline is first resampled to ``samples`` points, smoothed with a
    Gaussian of standard deviation ``smooth`` times the branch's mean radius
    (both end points kept), then resampled uniformly in the smoothed arc
    length.

    Returns:
        ``(axis (R, H, 3) float64, radius (R, H) float64, s (R,) float64)``:
        ``s`` is the junction's arc-length position on the parent axis,
        mapped through the smoothing.
    """
    R = len(paths)
    K = max(int(samples), 2 * H)
    xyz = paths.polylines()
    rad = [paths.skeleton.radius[n] for n in paths.nodes]
    arcs = [np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(p, axis=0), axis=1))]) for p in xyz]
    L = np.array([a[-1] for a in arcs])
    uq = np.linspace(0.0, 1.0, H)
    if smooth <= 0:  # straight to the rings: exact at nodes that fall on rings
        axis = _ragged_interp(arcs, xyz, [uq * l for l in L]).reshape(R, H, 3)
        radius = _ragged_interp(arcs, rad, [uq * l for l in L]).reshape(R, H)
        s = np.zeros(R)
        child = np.nonzero(paths.parent >= 0)[0]
        s[child] = (paths.junction[child] / np.maximum(L[paths.parent[child]], 1e-300)).clip(0.0, 1.0)
        return axis, radius, s
    t = np.linspace(0.0, 1.0, K)
    q = [t * l for l in L]
    dense = _ragged_interp(arcs, xyz, q).reshape(R, K, 3)
    dense_r = _ragged_interp(arcs, rad, q).reshape(R, K)
    step = L / (K - 1)
    sigma = float(smooth) * dense_r.mean(1) / np.maximum(step, 1e-300)  # in samples
    both = _smooth_fixed_ends(np.concatenate([dense, dense_r[..., None]], 2), sigma)
    dense, dense_r = both[..., :3], both[..., 3].clip(min=0.0)
    seg = np.linalg.norm(np.diff(dense, axis=1), axis=2)
    arc2 = np.concatenate([np.zeros((R, 1)), np.cumsum(seg, 1)], 1)  # (R, K) smoothed arc length
    L2 = arc2[:, -1]
    flat = lambda a: [row for row in a]  # noqa: E731
    axis = _ragged_interp(flat(arc2), flat(dense), [uq * l for l in L2]).reshape(R, H, 3)
    radius = _ragged_interp(flat(arc2), flat(dense_r), [uq * l for l in L2]).reshape(R, H)
    # junction arc length on the parent: original -> dense sample index -> smoothed arc length
    s = np.zeros(R)
    child = np.nonzero(paths.parent >= 0)[0]
    if len(child):
        p = paths.parent[child]
        k = paths.junction[child] / np.maximum(L[p], 1e-300) * (K - 1)
        k0 = np.floor(k).astype(int).clip(0, K - 2)
        f = k - k0
        a = arc2[p, k0] * (1 - f) + arc2[p, k0 + 1] * f
        s[child] = (a / np.maximum(L2[p], 1e-300)).clip(0.0, 1.0)
    return axis, radius, s


def _smooth_fixed_ends(x: np.ndarray, sigma: np.ndarray) -> np.ndarray:
    """Gaussian smoothing along axis 1 of ``x (R, K, C)`` with per-row ``sigma (R,)`` in samples; ends fixed.

    The straight chord between the end points is removed and the remainder
    (zero at both ends) extended oddly past them, which makes the smoothing
    a multiplication of its sine-transform (DST-I) coefficients: batched
    over rows whatever their ``sigma``. The ends stay put and a straight
    polyline stays straight.
    """
    from scipy.fft import dst, idst

    R, K, C = x.shape
    if K < 3:
        return x.copy()
    t = np.linspace(0.0, 1.0, K)[None, :, None]
    chord = x[:, :1] * (1 - t) + x[:, -1:] * t
    inner = (x - chord)[:, 1:-1]
    omega = np.pi * np.arange(1, K - 1) / (K - 1)  # angular frequency per sample of each sine mode
    gain = np.exp(-0.5 * (np.asarray(sigma, np.float64)[:, None] * omega[None, :]) ** 2)
    inner = idst(dst(inner, type=1, axis=1) * gain[..., None], type=1, axis=1)
    out = chord.copy()
    out[:, 1:-1] += inner
    return out


# --------------------------------------------------------------------------- frames and tubes
def batched_frames(axis: np.ndarray, first_normal: np.ndarray | None = None):
    """Rotation-minimising frames of many polylines at once.

    Same method and defaults as :func:`treegen.data.tubes.rotation_minimizing_frames`
    (double reflection), vectorised over branches.

    Args:
        axis: ``(R, H, 3) float64`` axis points.
        first_normal: ``(R, 3)`` or ``None`` (x, or y where the first tangent is near x).

    Returns:
        ``(T, N1, N2)``, each ``(R, H, 3)``, right-handed (``T x N1 = N2``).
    """
    axis = np.asarray(axis, dtype=np.float64)
    R, H, _ = axis.shape
    seg = np.diff(axis, axis=1)
    seg = seg / np.linalg.norm(seg, axis=2, keepdims=True).clip(1e-12)
    T = np.empty_like(axis)
    T[:, 0], T[:, -1] = seg[:, 0], seg[:, -1]
    if H > 2:
        mid = seg[:, :-1] + seg[:, 1:]
        T[:, 1:-1] = mid / np.linalg.norm(mid, axis=2, keepdims=True).clip(1e-12)
    if first_normal is None:
        near_x = np.abs(T[:, 0, 0]) >= 0.9
        first_normal = np.where(near_x[:, None], [0.0, 1.0, 0.0], [1.0, 0.0, 0.0])
    n = first_normal - T[:, 0] * (first_normal * T[:, 0]).sum(1, keepdims=True)
    n /= np.linalg.norm(n, axis=1, keepdims=True)
    N1 = np.empty_like(axis)
    N1[:, 0] = n
    dot = lambda a, b: (a * b).sum(-1, keepdims=True)  # noqa: E731
    for i in range(H - 1):  # the frame is a recurrence along the rings
        v1 = axis[:, i + 1] - axis[:, i]
        c1 = dot(v1, v1).clip(1e-300)
        r_l = N1[:, i] - (2.0 / c1) * dot(v1, N1[:, i]) * v1
        t_l = T[:, i] - (2.0 / c1) * dot(v1, T[:, i]) * v1
        v2 = T[:, i + 1] - t_l
        c2 = dot(v2, v2)
        refl = r_l - (2.0 / c2.clip(1e-300)) * dot(v2, r_l) * v2
        N1[:, i + 1] = np.where(c2 > 1e-24, refl, r_l)
    N2 = np.cross(T, N1)
    return T, N1, N2


def ring_directions(N1: np.ndarray, N2: np.ndarray, W: int) -> np.ndarray:
    """Unit directions of the ``W`` ring points: ``(..., H, W, 3)``, ``cos v N1 - sin v N2``.

    This is the convention of :func:`treegen.data.tubes.tube_surface`: with
    a positive radius the ring runs clockwise seen from the tip, so
    ``F_u x F_v`` points out of the branch.
    """
    v = 2.0 * np.pi * np.arange(W) / W
    return np.cos(v)[:, None] * N1[..., None, :] - np.sin(v)[:, None] * N2[..., None, :]


def place_children(points: np.ndarray, parent: np.ndarray, s: np.ndarray, weights: np.ndarray | None = None) -> np.ndarray:
    """Move every child so its base-ring centroid lies on its parent's medial axis at ``s``.

    Args:
        points: ``(R, H, W, 3)`` branch surfaces, parents before children.
        parent: ``(R,) int64`` (``-1`` root).
        s: ``(R,)`` bifurcation parameters.
        weights: ``(R, H)`` share of the move taken by each ring; ``None``
            (all ones) translates each child rigidly. Ring 0 must have weight
            1 so the base centroid lands exactly.

    Returns:
        ``(R, H, W, 3)`` placed surfaces (one batched step per tree level).
    """
    from ..structures import branch_depth

    points = np.array(points, dtype=np.float64, copy=True)
    R, H = points.shape[:2]
    w = np.ones((R, H)) if weights is None else np.asarray(weights, dtype=np.float64)
    depth = branch_depth(torch.as_tensor(np.asarray(parent, dtype=np.int64))).numpy()
    for d in range(1, int(depth.max(initial=0)) + 1):  # level by level, so parents are final
        kids = np.nonzero(depth == d)[0]
        pax = points[parent[kids]].mean(2)  # (k, H, 3) parents' medial axes
        x = s[kids] * (H - 1)
        i0 = np.floor(x).astype(int).clip(0, H - 2)
        f = (x - i0)[:, None]
        rows = np.arange(len(kids))
        target = pax[rows, i0] + f * (pax[rows, i0 + 1] - pax[rows, i0])
        delta = target - points[kids, 0].mean(1)
        points[kids] += w[kids, :, None, None] * delta[:, None, None, :]
    return points


def as_paths(skel, hierarchy="longest", min_branch_nodes=2, soma=True, forest=DEFAULT_FOREST) -> BranchPaths:
    """``skel`` (a :class:`BranchPaths`, a :class:`Skeleton` or an SWC path) as branch paths."""
    if isinstance(skel, BranchPaths):
        return skel
    if isinstance(skel, (str, Path)):
        skel = read_swc(skel, forest=forest)
    if not isinstance(skel, Skeleton):
        raise TypeError(f"skeleton must be a Skeleton, BranchPaths or SWC path, got {type(skel).__name__}")
    paths = decompose(skel, hierarchy=hierarchy, min_branch_nodes=min_branch_nodes, soma=soma)
    check_limit("TREEGEN_MAX_SLOTS", len(paths), f"{skel.path or 'the skeleton'}: a tree of {len(paths)} branches")
    return paths


def _check_grid(grid) -> tuple[int, int]:
    try:
        H, W = (int(g) for g in grid)
    except (TypeError, ValueError):
        raise ValueError(f"grid must be (H, W), two integers, got {grid!r}") from None
    if H < 3 or W < 3:
        raise ValueError(f"grid must be at least (3, 3) (H rings, W points per ring), got {(H, W)}")
    return H, W


def skeleton_to_tree(
    skel,
    grid=(32, 32),
    hierarchy: str = "longest",
    min_branch_nodes: int = 2,
    smooth: float = 1.0,
    soma: bool = True,
    dtype: torch.dtype = torch.float32,
    forest: str = DEFAULT_FOREST,
) -> TreeBatch:
    """The skeleton-plus-radius representation (baseline ``"skeleton"``): circular tubes around a skeleton.

    Args:
        skel: a :class:`Skeleton`, an SWC path, or :class:`BranchPaths`
            (already decomposed, e.g. by :func:`tree_paths`).
        grid: ``(H, W)`` rings per branch and points per ring.
        hierarchy: ``"longest"`` or ``"thickest"`` (see :func:`decompose`).
        min_branch_nodes: drop side branches with fewer own nodes.
        smooth: Gaussian smoothing of each axis, in units of its mean radius (0 = none).
        soma: collapse the soma (type-1 nodes) into the root.
        dtype: float dtype of the result.
        forest: policy for several roots when ``skel`` is a path (see :func:`read_swc`).

    Returns:
        a ``TreeBatch`` of one tree (``B = 1``) in the skeleton's coordinates:
        each branch is a tube with the interpolated node radius, rings normal
        to the axis (rotation-minimising frames), outward normals; every
        child's base centroid is on its parent's medial axis at ``s``.
    """
    H, W = _check_grid(grid)
    paths = as_paths(skel, hierarchy=hierarchy, min_branch_nodes=min_branch_nodes, soma=soma, forest=forest)
    axis, radius, s = resample_branches(paths, H, smooth=smooth)
    flat = np.nonzero(radius.max(1) <= 0)[0]
    if len(flat):  # a tube of radius 0 has no area: the SRNF, and so every distance, sees nothing of it
        first = paths.nodes[int(flat[0])]
        warnings.warn(
            f"{len(flat)} of {len(radius)} branches have radius 0 at every node (the first from "
            f"{paths.skeleton.where(int(first[min(1, len(first) - 1)]))}): they become tubes without area",
            stacklevel=2,
        )
    _, N1, N2 = batched_frames(axis)
    pts = axis[:, :, None, :] + radius[:, :, None, None] * ring_directions(N1, N2, W)
    pts = place_children(pts, paths.parent, s)
    return _as_tree(pts, paths.parent, s, dtype)


def _as_tree(points: np.ndarray, parent: np.ndarray, s: np.ndarray, dtype) -> TreeBatch:
    return TreeBatch(
        torch.as_tensor(points, dtype=dtype)[None],
        torch.as_tensor(parent, dtype=torch.int64)[None],
        torch.as_tensor(s, dtype=dtype)[None],
    )


def tree_to_skeleton(trees: TreeBatch, index: int = 0) -> Skeleton:
    """The medial-axis skeleton of one tree: ring centroids as nodes, mean ring radius as radius.

    Each branch contributes its ``H`` ring centroids; a child's first node
    is its junction, inserted into the parent's chain at ``s`` (so the
    skeleton forks exactly where the tree does). Node types: 0 for the root
    branch, 3 (dendrite) for the others. Write it with :func:`write_swc`;
    :func:`tree_paths` keeps the tree's own hierarchy, which an SWC file
    cannot store.
    """
    return tree_paths(trees, index).skeleton


def tree_paths(trees: TreeBatch, index: int = 0) -> BranchPaths:
    """The medial-axis skeleton of one tree (see :func:`tree_to_skeleton`) cut into the tree's own branches.

    Branch ``k`` of the result is the ``k``-th real branch of tree ``index``
    (slot order), with the same parent and junction, so
    :func:`skeleton_to_tree` and :func:`treegen.io.mesh_import.mesh_to_tree`
    rebuild the tree's exact hierarchy from it.
    """
    if not isinstance(trees, TreeBatch):
        raise TypeError(f"trees must be a TreeBatch, got {type(trees).__name__}")
    b = int(index)
    pts = trees.points[b].detach().cpu().to(torch.float64).numpy()
    mask = trees.mask[b].cpu().numpy()
    par = trees.parent[b].cpu().numpy()
    s = trees.s[b].detach().cpu().to(torch.float64).numpy()
    slots = np.nonzero(mask)[0]
    H = pts.shape[1]
    axis = pts[slots].mean(2)  # (R, H, 3)
    rad = np.linalg.norm(pts[slots] - axis[:, :, None], axis=3).mean(2)  # (R, H)
    new = np.full(len(mask), -1)
    new[slots] = np.arange(len(slots))
    rpar = np.where(par[slots] >= 0, new[par[slots].clip(0)], -1)
    rs = s[slots]
    R = len(slots)
    u = np.linspace(0.0, 1.0, H)
    children = [[] for _ in range(R)]
    for c in np.nonzero(rpar >= 0)[0]:
        children[int(rpar[c])].append(int(c))
    xyz, radius, parent, types = [], [], [], []
    junction_node = {}
    nodes = []
    for r in range(R):  # branches in slot order (parents first); builds index lists only
        entries = [(u[i], 0, i) for i in range(1 if rpar[r] >= 0 else 0, H)]
        entries += [(float(rs[c]), -1, c) for c in children[r]]  # a fork before a ring at the same u
        entries.sort()
        own = [junction_node[r]] if rpar[r] >= 0 else []
        for uu, kind, k in entries:
            if kind == 0:
                p, rr = axis[r, k], rad[r, k]
            else:
                x = uu * (H - 1)
                i0 = min(int(np.floor(x)), H - 2)
                f = x - i0
                p = axis[r, i0] * (1 - f) + axis[r, i0 + 1] * f
                rr = rad[r, i0] * (1 - f) + rad[r, i0 + 1] * f
            if kind == -1:  # the fork is the child's base: its radius is the child's
                rr = rad[k, 0]
            xyz.append(p)
            radius.append(rr)
            parent.append(own[-1] if own else -1)
            types.append(0 if rpar[r] < 0 else 3)
            own.append(len(xyz) - 1)
            if kind == -1:
                junction_node[k] = own[-1]
        nodes.append(np.asarray(own, np.int64))
    skel = Skeleton.from_arrays(np.array(xyz), np.array(radius), np.array(parent), np.array(types))
    junction = np.zeros(R)
    for c in np.nonzero(rpar >= 0)[0]:
        line = skel.xyz[nodes[rpar[c]]]
        arc = np.concatenate([[0.0], np.cumsum(np.linalg.norm(np.diff(line, axis=0), axis=1))])
        junction[c] = arc[int(np.nonzero(nodes[rpar[c]] == junction_node[c])[0][0])]
    return BranchPaths(nodes, rpar.astype(np.int64), junction, skel)
