"""Branch grids from real meshes: a mesh with its skeleton, or a mesh whose branches are separate parts.

Per branch the medial axis (from the skeleton, or fitted to the part) is
smoothed and resampled uniformly in arc length; ring ``i`` lies in the plane
normal to the axis with a rotation-minimising frame, and ring point ``j`` is
where the ray from the axis point in direction ``cos v_j N1 - sin v_j N2``
leaves the surface (the convention of :func:`treegen.data.tubes.tube_surface`,
so ``n = F_u x F_v`` points out). "Leaves" uses the face orientation: the
first hit where the ray has left more surfaces than it entered, so walls of
overlapping closed parts inside the object are passed (see :func:`_cast_grid`).
End rings whose rays take a flat end cap (not exactly normal to the axis)
move inwards past it and are cast again (see :func:`_clear_end_caps`).
Rings of a flat section (a leaf blade) turn their rays by less than half a
ray spacing so one meets the blade's edge (see :func:`_align_flat_rings`).

A hit is refused when:

- the ray only enters the surface (the axis point is outside): ``missed``;
- the surface belongs to another branch: with a skeleton, the hit is closer
  to another branch's axis than to this one's, in units of each axis'
  radius and not past that axis' end caps (so a thin child's base inside a
  thick parent, or the parent's wall where a child leaves, is not taken);
  with parts, only the part's own triangles are seen: ``foreign``;
- it lies farther than ``far`` times the expected radius: ``far``.

Refused rays are filled from the valid rays: around the ring (periodic
linear interpolation) when at least half of the ring is valid, else along
``u`` from the nearest good rings, else (no good ring at all) the skeleton
radius. Children are then moved so that their base centroid lies exactly on
the parent's medial axis at ``s``.
"""

from __future__ import annotations

import os
import time
import warnings
from concurrent.futures import ThreadPoolExecutor
from dataclasses import dataclass, field
from pathlib import Path
from typing import NamedTuple

import numpy as np
import torch

from .._checks import check_limit
from ..structures import TreeBatch
from .raycast import TriangleIndex, cast_rays, cast_rings
from .swc import (
    DEFAULT_FOREST,
    _as_tree,
    _check_grid,
    _smooth_fixed_ends,
    as_paths,
    batched_frames,
    place_children,
    resample_branches,
    ring_directions,
)

__all__ = [
    "MeshImportError",
    "ImportReport",
    "MeshImport",
    "load_mesh",
    "load_parts",
    "mesh_to_tree",
    "parts_to_tree",
]

#: Fraction of rays that may find no surface before a conversion is refused.
MAX_MISSED = 0.5


class MeshImportError(ValueError):
    """A mesh and its skeleton do not fit together (the skeleton leaves the mesh, wrong units, ...)."""


@dataclass
class ImportReport:
    """What happened to the rays of a conversion, per branch.

    Every array is ``(R,) int64`` over the ``R`` branches of the result (slot
    order) unless said otherwise. A ray is counted once, in the first of:
    ``missed`` (no surface found at all, or only entered from outside),
    ``foreign`` (only other branches' surface), ``far`` (own surface, but
    beyond ``far`` times the expected radius), else valid. ``filled_ring`` and
    ``filled_u`` count how the refused ones were replaced; rays of a branch
    with no good ring take the skeleton radius (``skeleton_fallback``,
    ``(R,) bool``). ``outside_rings`` counts rings where most rays missed.
    """

    grid: tuple[int, int]
    missed: np.ndarray
    foreign: np.ndarray
    far: np.ndarray
    filled_ring: np.ndarray
    filled_u: np.ndarray
    skeleton_fallback: np.ndarray
    outside_rings: np.ndarray
    dropped_branches: int = 0
    seconds: float = 0.0
    source: str = "mesh"
    extra: dict = field(default_factory=dict)

    @property
    def branches(self) -> int:
        return len(self.missed)

    @property
    def rays(self) -> int:
        """Rays cast in all: ``R * H * W``."""
        return self.branches * self.grid[0] * self.grid[1]

    @property
    def refused(self) -> int:
        return int(self.missed.sum() + self.foreign.sum() + self.far.sum())

    def as_dict(self) -> dict:
        """Totals, JSON-ready."""
        return {
            "branches": self.branches,
            "grid": list(self.grid),
            "rays": self.rays,
            "missed": int(self.missed.sum()),
            "foreign": int(self.foreign.sum()),
            "far": int(self.far.sum()),
            "filled_ring": int(self.filled_ring.sum()),
            "filled_u": int(self.filled_u.sum()),
            "skeleton_fallback_branches": int(self.skeleton_fallback.sum()),
            "outside_rings": int(self.outside_rings.sum()),
            "dropped_branches": int(self.dropped_branches),
            "seconds": float(self.seconds),
            "source": self.source,
            **self.extra,
        }

    def __str__(self) -> str:
        d = self.as_dict()
        pct = 100.0 * self.refused / max(self.rays, 1)
        return (
            f"{d['branches']} branches at {self.grid[0]}x{self.grid[1]}: {d['rays']} rays, "
            f"{d['missed']} missed, {d['foreign']} on other branches, {d['far']} too far ({pct:.1f}% refused); "
            f"filled {d['filled_ring']} around rings, {d['filled_u']} along u, "
            f"{d['skeleton_fallback_branches']} branches from the skeleton radius; {d['seconds']:.2f} s"
        )


class MeshImport(NamedTuple):
    """Result of a conversion: unpack as ``tree, report = mesh_to_tree(...)``."""

    tree: TreeBatch
    report: ImportReport


# --------------------------------------------------------------------------- loading
def _z_up(obj, name: str):
    """A loaded mesh or scene in treegen's +Z-up frame: glTF files (GLB) are +Y up."""
    if name.lower().endswith((".glb", ".gltf")):
        from .mesh import Z_UP_TO_Y_UP

        obj.apply_transform(np.linalg.inv(Z_UP_TO_Y_UP))
    return obj


def _load_file(path: str, **kwargs):
    """``trimesh.load`` of a file, its vertices checked before trimesh's processing would drop the non-finite ones."""
    import trimesh

    try:
        obj = trimesh.load(path, process=False, **kwargs)
    except Exception as exc:  # trimesh raises many kinds for unreadable files
        raise MeshImportError(f"{path}: cannot read as a mesh ({type(exc).__name__}: {exc})") from exc
    geometries = list(obj.geometry.values()) if isinstance(obj, trimesh.Scene) else [obj]
    first = 0  # vertices of the objects before, so that indices count in file order
    for geometry in geometries:
        if isinstance(geometry, trimesh.Trimesh):
            _check_vertices(geometry, path, first)
            first += len(geometry.vertices)
            geometry.process()  # what the default load does: merge duplicate vertices
    return _z_up(obj, path)


def load_mesh(mesh):
    """A ``trimesh.Trimesh`` from a mesh, a scene or a file (OBJ, PLY, STL, GLB, OFF, ...).

    Scenes are flattened with their transforms; GLB/glTF files (+Y up) are turned +Z up. Raises ``FileNotFoundError``
    or :class:`MeshImportError` (no triangles) naming the file.
    """
    import trimesh

    name = "mesh"
    from_file = isinstance(mesh, (str, Path))
    if from_file:
        name = str(mesh)
        if not Path(mesh).is_file():
            raise FileNotFoundError(f"{mesh}: no such mesh file")
        mesh = _load_file(name)
    if isinstance(mesh, trimesh.Scene):
        mesh = mesh.to_mesh() if len(mesh.geometry) else trimesh.Trimesh()
    if not isinstance(mesh, trimesh.Trimesh):
        raise MeshImportError(f"{name}: expected a triangle mesh, got {type(mesh).__name__}")
    if len(mesh.faces) == 0:
        raise MeshImportError(f"{name}: the mesh has no triangles")
    if not from_file:  # (a file's vertices were checked as it was read)
        _check_vertices(mesh, name)
    return mesh


def _check_vertices(mesh, name: str, first: int = 0) -> None:
    """Refuse non-finite or overflowing vertices; ``first``: the file index of this object's vertex 0."""
    from .trees import MAX_COORDINATE

    rows = np.nonzero((~np.isfinite(mesh.vertices)).any(1))[0]
    if len(rows):
        raise MeshImportError(f"{name}: the mesh has non-finite vertex coordinates (NaN or inf) at {len(rows)} of "
                              f"{len(mesh.vertices)} vertices (the first: vertex {first + int(rows[0])}, counted from 0 "
                              "in file order); expected all finite")
    rows = np.nonzero((np.abs(mesh.vertices) > MAX_COORDINATE).any(1))[0]
    if len(rows):
        raise MeshImportError(f"{name}: {len(rows)} vertices lie beyond {MAX_COORDINATE:.0e} (the first: vertex "
                              f"{first + int(rows[0])}, {mesh.vertices[rows[0]].tolist()}); their squares overflow: rescale "
                              "the mesh")


def load_parts(mesh_or_scene, min_faces: int = 8) -> list:
    """The parts of a mesh: the geometries of a scene (GLB, OBJ objects/groups), else connected components.

    Args:
        mesh_or_scene: a ``trimesh.Scene``, ``trimesh.Trimesh`` or a file.
        min_faces: parts with fewer triangles are ignored (fragments).

    Returns:
        a list of ``trimesh.Trimesh`` in world coordinates.
    """
    import trimesh

    obj = mesh_or_scene
    name = "mesh"
    if isinstance(obj, (str, Path)):
        name = str(obj)
        if not Path(obj).is_file():
            raise FileNotFoundError(f"{obj}: no such mesh file")
        kwargs = {"split_objects": True, "split_groups": True, "group_material": False} if name.lower().endswith(".obj") else {}
        obj = _load_file(name, **kwargs)
    if isinstance(obj, trimesh.Scene):
        parts = [g for g in obj.dump() if isinstance(g, trimesh.Trimesh) and len(g.faces)]
        if len(parts) == 1:
            parts = list(parts[0].split(only_watertight=False))
    elif isinstance(obj, trimesh.Trimesh):
        parts = list(obj.split(only_watertight=False)) if len(obj.faces) else []
    else:
        raise MeshImportError(f"{name}: expected a mesh or scene, got {type(obj).__name__}")
    for part in parts:
        _check_vertices(part, name)
    if not parts:
        raise MeshImportError(f"{name}: the mesh has no triangles")
    parts = [p for p in parts if len(p.faces) >= int(min_faces)]
    if not parts:
        raise MeshImportError(f"{name}: no part with at least {min_faces} triangles")
    return parts


# --------------------------------------------------------------------------- ray casting core
def _face_sign(mesh) -> float:
    """+1 when the faces point outwards, -1 inwards, 0 when the winding says nothing."""
    try:
        if not mesh.is_winding_consistent:
            return 0.0
        vol = float(mesh.volume)
    except Exception:  # volume of a broken mesh
        return 0.0
    if not np.isfinite(vol) or abs(vol) < 1e-12 * max(float(mesh.scale), 1e-300) ** 3:
        return 0.0
    return 1.0 if vol > 0 else -1.0


def _cast_grid(index, axis, radius, owner, W, far, face_sign, progress=None, same_part=None, recenter=None, own_part=None):
    """Ray-cast ring grids around axes.

    Along each ray, hits count +1 where the ray leaves a surface and -1
    where it enters one (face orientation); the ring point is the first hit
    where that count reaches its largest value (at least 1): the point
    where the ray leaves the union of the volumes around the axis. On a
    welded mesh that is the first exit; on overlapping closed parts (the
    meshes of :func:`treegen.io.mesh.tree_to_mesh`) the walls inside other
    branches are passed; a ray that only enters (the axis point is outside)
    has none. Where the orientation says nothing, the first hit is taken.
    Hits closer to the axis point than 1% of the expected radius are
    ignored: the axis point lies on them (the base caps of children meet
    there), so which side it is on says nothing.

    Args:
        index: :class:`TriangleIndex` of the mesh.
        axis: ``(R, H, 3)`` axis points, ``radius: (R, H)`` expected radii.
        owner: callable ``(branch (P,), ring (P,), points (P, 3), face (P,)) -> (P,) bool``
            saying whether a hit is this branch's own surface.
        W: points per ring. far: farthest accepted hit, in expected radii.
        face_sign: ``(F,)`` +1/-1/0 per face: orientation of its normal (0 = unknown).
        same_part: ``(F,) int64`` part of each face; when given, a branch
            only sees the faces of its own part (branch ``b`` = part ``b``).
        recenter: ``None``, or a callable ``(points (Q, 3), rings (Q,) flat
            ring indices) -> (new points (Q, 3), moved (Q,) bool)``: rings where most rays
            missed are moved by it (in their own plane's normal direction
            too) and cast again, with the same frames.
        own_part: ``None``, or ``(F,) int64`` the connected part of each
            face; a branch's part is the one most of its valid hits of the
            first cast lie on. When the union exit lies on another part
            than the branch's, the ray takes the union exit of its
            hits on its own part alone: the wall of a branch inside its
            parent or its child, on meshes of overlapping closed parts (a
            welded mesh has no such wall, and is left as it was).

    Returns:
        ``(r (R, H, W) distances, status (R, H, W) int8, origin (R, H, 3),
        frames (T, N1, N2; N1, N2 turned on flat rings), recentred (R, H) bool)`` with status 0 valid, 1 missed,
        2 foreign, 3 far.
    """
    R, H, _ = axis.shape
    L = np.linalg.norm(np.diff(axis, axis=1), axis=2).sum(1)
    T, N1, N2 = batched_frames(axis)
    # end rings sit a hair inside the branch, so their rays do not graze an end cap
    origin = axis.copy()
    nudge = 1e-4 * L[:, None]
    origin[:, 0] += nudge * T[:, 0]
    origin[:, -1] -= nudge * T[:, -1]
    recentred = np.zeros(R * H, bool)
    flat = lambda a: a.reshape(R * H, 3)  # noqa: E731
    r_flat = radius.reshape(-1)
    t_far = far * r_flat
    O, Tf, N1f, N2f = flat(origin), flat(T), flat(N1), flat(N2)
    status = np.ones((R * H, W), np.int8)  # missed unless a surface is found
    dist = np.zeros((R * H, W))
    hit_face = np.full((R * H, W), -1, np.int64)
    branch_part = [None]

    def cast(rings, bar=None, K=1):
        """Cast ``rings``: into ``dist``/``status``/``hit_face``, or (``K`` > 1) return ``K W`` rays each."""
        Wc = K * W
        hits = cast_rings(index, O[rings], Tf[rings], N1f[rings], N2f[rings], Wc, 2.0 * t_far[rings], progress=bar)
        ring, ray, tt, face, exiting = hits.ring, hits.ray, hits.t, hits.face, hits.exiting
        if same_part is not None:
            keep = same_part[face] == rings[ring] // H
            ring, ray, tt, face, exiting = ring[keep], ray[keep], tt[keep], face[keep], exiting[keep]
        keep = tt >= 1e-2 * r_flat[rings[ring]]  # the axis point lies on these (children's base caps)
        ring, ray, tt, face, exiting = ring[keep], ray[keep], tt[keep], face[keep], exiting[keep]
        g = rings[ring]  # flat ring index
        sel = _union_exit(ring * Wc + ray, face_sign[face], exiting)
        pts = O[g[sel]] + tt[sel, None] * _dirs(N1, N2, g[sel], ray[sel], Wc, H)
        own = owner(g[sel] // H, g[sel] % H, pts, face[sel])
        if own_part is not None:
            if branch_part[0] is None:  # from the first (full) cast: the part of each branch's own valid hits
                mine = own & (tt[sel] <= t_far[g[sel]])
                branch_part[0] = _branch_parts(g[sel][mine] // H, own_part[face[sel][mine]], R)
            sel, own = _own_part_exit(ring * Wc + ray, sel, own, face_sign[face], exiting, own_part[face], branch_part[0][g // H])
        d_out = np.zeros((len(rings), Wc))
        s_out = np.ones((len(rings), Wc), np.int8)
        f_out = np.full((len(rings), Wc), -1, np.int64)
        d_out[ring[sel], ray[sel]] = tt[sel]
        f_out[ring[sel], ray[sel]] = face[sel]
        s_out[ring[sel], ray[sel]] = np.where(~own, 2, np.where(tt[sel] <= t_far[g[sel]], 0, 3))
        if K > 1:
            return d_out, s_out
        dist[rings], status[rings], hit_face[rings] = d_out, s_out, f_out

    cast(np.arange(R * H), progress)
    if recenter is not None:
        outside = np.nonzero((status == 1).mean(1) > 0.5)[0]
        if len(outside):
            new_o, moved = recenter(O[outside], outside)
            if moved.any():
                rings = outside[moved]
                O[rings] = new_o[moved]
                recentred[rings] = True
                cast(rings)
    _clear_end_caps(index, O, Tf, status, hit_face, cast, L, H)
    N1, N2 = _align_flat_rings(dist, status, N1, N2, cast, K=max(2, -(-256 // W)))  # 256 fine rays a turn
    origin = O.reshape(R, H, 3)
    return dist.reshape(R, H, W), status.reshape(R, H, W), origin, (T, N1, N2), recentred.reshape(R, H)


def _align_flat_rings(dist, status, N1, N2, cast, ratio: float = 3.0, K: int = 8):
    """Turn the rays of flat rings (a leaf blade) by less than half their spacing so that one meets the widest point.

    With ``W`` rays at fixed angles, the two thin edges of a flat section
    fall between rays and are cut off (a ray a few degrees off the edge
    leaves through the face of the blade). Rings whose rays all found
    their surface, whose largest ray is more than ``ratio`` times the
    smallest and whose opposite ray is at least half the largest (a blade
    reaches out on both sides) are cast again with ``K W`` rays; the ring takes
    every ``K``-th of them, starting next to the longest one. The turn
    fades in as the finer rays' ratio goes from ``ratio`` to twice it, so
    neighbouring rings stay in step. Points stay on the mesh; ``dist``/``status`` are updated in place.

    Returns:
        ``(N1, N2)`` with the turned frames (``cos v N1 - sin v N2`` is ray ``v``'s direction).
    """
    R, H, _ = N1.shape
    W = dist.shape[1]
    full = (status == 0).all(1)
    flatness = dist.max(1) / np.maximum(dist.min(1), 1e-300)
    # a blade reaches out on both sides; one long ray alone is a child leaving (a junction), not a blade
    j = dist.argmax(1)
    both = dist[np.arange(len(dist)), (j + W // 2) % W] > 0.5 * dist.max(1)
    rings = np.nonzero(full & both & (flatness > ratio))[0]
    if len(rings) == 0:
        return N1, N2
    d, st = cast(rings, K=K)
    longest = np.where(st == 0, d, -np.inf).argmax(1)
    fine = d.max(1) / np.maximum(np.where(st == 0, d, np.inf).min(1), 1e-300)  # the fixed rays underrate it
    fade = np.clip(fine / ratio - 1.0, 0.0, 1.0)
    shift = np.round(fade * (((longest + K // 2) % K) - K // 2)).astype(np.int64)  # in fine rays, |shift| <= K/2
    k = (np.arange(W)[None] * K + shift[:, None]) % (K * W)
    rows = np.arange(len(rings))[:, None]
    ok = (st[rows, k] == 0).all(1)
    rings, shift, k = rings[ok], shift[ok], k[ok]
    dist[rings] = d[ok][np.arange(len(rings))[:, None], k]
    phi = 2.0 * np.pi * shift / (K * W)
    n1, n2 = N1.reshape(R * H, 3).copy(), N2.reshape(R * H, 3).copy()
    c, s_ = np.cos(phi)[:, None], np.sin(phi)[:, None]
    a, b = n1[rings], n2[rings]
    n1[rings], n2[rings] = c * a - s_ * b, s_ * a + c * b  # cos v N1' - sin v N2' = direction of v + phi
    return n1.reshape(R, H, 3), n2.reshape(R, H, 3)


def _clear_end_caps(index, O, T, status, hit_face, cast, L, H, rounds: int = 3):
    """Move end rings whose rays took an end cap inwards, past the cap, and cast them again (in place).

    A flat cap that is not exactly normal to the axis crosses the end
    ring's plane: rays on one side take a point of the cap, inside the rim,
    and the ring comes out shrunk and off-centre. A ray meets a cap, not a
    wall, when the face normal is within 60 degrees of the axis; a ring
    moves when some rays meet a cap and at least a quarter meet the wall
    (a rounded tip, where all meet the cap, is its true section). It moves
    by the height of the cap faces above its plane (a tilted flat cap is
    cleared in one step), at most half a ring spacing in all.
    """
    R = len(L)
    i = np.arange(R * H) % H
    rings = np.nonzero((i == 0) | (i == H - 1))[0]
    inward = np.where(i[rings] == 0, 1.0, -1.0)[:, None] * T[rings]  # (E, 3)
    budget = 0.5 * L[rings // H] / (H - 1)
    moved = np.zeros(len(rings))
    for _ in range(rounds):  # a tilted flat cap needs one step, a dome a few
        f = hit_face[rings]
        ok = (status[rings] == 0) & (f >= 0)
        tilt = np.abs(np.einsum("ewc,ec->ew", index.normal[f.clip(0)], T[rings]))
        cap = ok & (tilt > 0.9)
        # a flat cap across the plane leaves the other rays on the wall; a rounded tip bends gradually
        mixed = cap.any(1) & ((ok & (tilt < 0.5)).sum(1) >= 0.25 * status.shape[1])
        todo = np.nonzero(mixed & (moved < budget))[0]
        if len(todo) == 0:
            break
        # height of the cap faces' vertices above the ring plane, inwards
        tri = index.triangles[f[todo].clip(0)]  # (n, W, 3, 3)
        h = np.einsum("nwkc,nc->nwk", tri - O[rings[todo], None, None, :], inward[todo]).max(2)
        h = np.where(cap[todo], h, 0.0).max(1)
        step = np.minimum(np.maximum(1.05 * h, 1e-3 * budget[todo]), budget[todo] - moved[todo])
        O[rings[todo]] += step[:, None] * inward[todo]
        moved[todo] += step
        cast(rings[todo])


def _union_exit(ray_id: np.ndarray, sign: np.ndarray, exiting: np.ndarray) -> np.ndarray:
    """Index of the chosen hit of each ray (hits sorted by ray, then distance).

    Exits count +1, entries -1 (``sign`` is the face orientation, 0 when
    unknown); the choice is the first hit where the running count reaches
    its largest value, if that value is at least 1. Rays whose faces have
    no orientation take their first hit.
    """
    if len(ray_id) == 0:
        return np.zeros(0, np.int64)
    step = np.where(sign == 0, 0, np.where(exiting == (sign > 0), 1, -1))
    start = np.ones(len(ray_id), bool)
    start[1:] = ray_id[1:] != ray_id[:-1]
    seg = np.cumsum(start) - 1
    heads = np.nonzero(start)[0]
    total = np.cumsum(step)
    c = total - (total[heads] - step[heads])[seg]  # running count within each ray
    peak = np.maximum.reduceat(c, heads)[seg]
    oriented = np.maximum.reduceat(np.abs(step), heads)[seg] > 0
    pick = np.where(oriented, (c == peak) & (peak >= 1), start)
    run = np.cumsum(pick)
    before = (run - pick)[heads][seg]  # picks before this ray's first hit
    return np.nonzero(pick & (run - before == 1))[0]


def _own_part_exit(ray_id, sel, own, sign, exiting, hit_part, branch_part):
    """Replace picks on another part than the branch's own by the ray's exit from its own part.

    That exit is the union exit (:func:`_union_exit`) of the ray's hits on
    its own part alone: on a closed part the axis point is inside once.

    Args:
        ray_id, sign, exiting: per hit, as for :func:`_union_exit`; ``sel`` the picked hit of
            each ray (sorted), ``own`` its owner test.
        hit_part: ``(P,)`` part of each hit's face; branch_part: ``(P,)`` part of the casting branch (-1 unknown).

    Returns:
        ``(sel, own)`` with the replaced picks marked own.
    """
    if len(sel) == 0:
        return sel, own
    start = np.ones(len(ray_id), bool)
    start[1:] = ray_id[1:] != ray_id[:-1]
    seg = np.cumsum(start) - 1
    redo = np.zeros(seg[-1] + 1, bool)
    redo[seg[sel]] = (branch_part[sel] >= 0) & (hit_part[sel] != branch_part[sel])
    idx = np.nonzero(redo[seg] & (hit_part == branch_part))[0]
    if len(idx) == 0:
        return sel, own
    new = idx[_union_exit(ray_id[idx], sign[idx], exiting[idx])]
    ray_sel = np.full(seg[-1] + 1, -1, np.int64)
    ray_sel[seg[sel]] = np.arange(len(sel))
    pos = ray_sel[seg[new]]
    ok = pos >= 0
    sel, own = sel.copy(), own.copy()
    sel[pos[ok]] = new[ok]
    own[pos[ok]] = True
    return sel, own


def _dirs(N1, N2, ring, ray, W, H):
    R = N1.shape[0]
    n1 = N1.reshape(R * H, 3)[ring]
    n2 = N2.reshape(R * H, 3)[ring]
    v = 2.0 * np.pi * ray / W
    return np.cos(v)[:, None] * n1 - np.sin(v)[:, None] * n2


def _fill(r, valid, fallback):
    """Replace refused rays: around good rings, along ``u`` for the others, else the fallback radius.

    Args:
        r: ``(R, H, W)`` ray distances, ``valid: (R, H, W) bool``, ``fallback: (R, H)``.

    Returns:
        ``(r_filled, filled_ring (R,), filled_u (R,), skeleton (R,) bool)``.
    """
    R, H, W = r.shape
    good = valid.mean(2) >= 0.5  # (R, H) rings whose shape is known
    out = r.copy()
    # around the ring: periodic linear interpolation between the nearest valid rays
    j = np.arange(W)
    big = 10 * W
    prev_idx = np.where(valid, j, -big)
    prev_idx = np.maximum.accumulate(np.concatenate([prev_idx - W, prev_idx], 2), axis=2)[..., W:]
    next_idx = np.where(valid, j, 2 * big)
    next_idx = np.minimum.accumulate(np.concatenate([next_idx, next_idx + W], 2)[..., ::-1], axis=2)[..., ::-1][..., :W]
    ok = good[..., None] & ~valid & (prev_idx > -big) & (next_idx < big)
    pv = np.take_along_axis(r, (prev_idx % W).clip(0, W - 1), 2)
    nv = np.take_along_axis(r, (next_idx % W).clip(0, W - 1), 2)
    span = (next_idx - prev_idx).clip(1)
    w = (j - prev_idx) / span
    out = np.where(ok, pv * (1 - w) + nv * w, out)
    filled_ring = ok.sum((1, 2))
    # along u: rings without enough valid rays, per column, from the nearest good rings
    have = good.any(1)
    i = np.arange(H)
    gi_prev = np.maximum.accumulate(np.where(good, i, -1), axis=1)  # (R, H)
    gi_next = np.minimum.accumulate(np.where(good, i, H)[:, ::-1], axis=1)[:, ::-1]
    lo = np.where(gi_prev >= 0, gi_prev, gi_next).clip(0, H - 1)
    hi = np.where(gi_next < H, gi_next, gi_prev).clip(0, H - 1)
    wu = np.where(hi > lo, (i - lo) / np.maximum(hi - lo, 1), 0.0)
    rows = np.arange(R)[:, None]
    along = out[rows, lo] * (1 - wu[..., None]) + out[rows, hi] * wu[..., None]
    need = (~good & have[:, None])[..., None] & ~valid
    out = np.where(need, along, out)
    filled_u = need.sum((1, 2))
    # no good ring at all: the skeleton's circular section
    skel = ~have
    out = np.where(skel[:, None, None], fallback[..., None], out)
    return out, filled_ring, filled_u, skel


def _attach_weights(valid: np.ndarray, attach: str) -> np.ndarray | None:
    """Per-ring share ``(R, H)`` of the move that puts a child's base centroid on its parent's axis.

    ``"translate"``: rigid (all ones). ``"blend"``: 1 on the base ring,
    falling smoothly (half cosine) to 0 at the first ring measured from the
    mesh past the base, at least 2 rings later. The rings that move are
    the child's base inside its parent, extrapolated along ``u``; the
    measured part of the branch stays on the mesh.
    """
    if attach == "translate":
        return None
    if attach != "blend":
        raise ValueError(f"attach must be 'blend' or 'translate', got {attach!r}")
    R, H, _ = valid.shape
    good = valid.mean(2) >= 0.5
    i = np.arange(H)
    later = np.where(good & (i[None, :] >= 1), i[None, :], H)
    end = np.clip(later.min(1), 2, H - 1)  # (R,)
    x = (i[None, :] / end[:, None]).clip(0, 1)
    return 0.5 * (1.0 + np.cos(np.pi * x))


def _finish(r, status, origin, frames, fallback, parent, s, grid, dtype, t0, dropped, source, warn_missing=True, extra=None,
            attach="blend", names=""):
    R, H, W = r.shape
    valid = status == 0
    n_missed = int((status == 1).sum())
    total = r.size
    if n_missed > MAX_MISSED * total:
        share = f"{n_missed} of {total} rays ({100.0 * n_missed / total:.0f}%) found no surface around the axis"
        if source == "parts":
            raise MeshImportError(f"{names}: the axes fitted to the parts leave them: {share}; are the parts tubes?")
        raise MeshImportError(f"{names}: the skeleton leaves the mesh: {share}; check that they share coordinates and units")
    r, filled_ring, filled_u, skel = _fill(r, valid, fallback)
    _, N1, N2 = frames
    pts = origin[:, :, None, :] + r[..., None] * ring_directions(N1, N2, W)
    pts = place_children(pts, parent, s, _attach_weights(valid, attach))
    outside = ((status == 1).mean(2) > 0.5).sum(1)
    report = ImportReport(
        grid=(H, W),
        missed=(status == 1).sum((1, 2)),
        foreign=(status == 2).sum((1, 2)),
        far=(status == 3).sum((1, 2)),
        filled_ring=filled_ring,
        filled_u=filled_u,
        skeleton_fallback=skel,
        outside_rings=outside,
        dropped_branches=dropped,
        source=source,
        extra=extra or {},
    )
    if warn_missing and n_missed:
        warnings.warn(
            f"{n_missed} of {total} rays ({100.0 * n_missed / total:.1f}%) found no surface around the axis "
            f"({int(outside.sum())} rings mostly outside the mesh); they were filled from their neighbours",
            stacklevel=3,
        )
    tree = _as_tree(pts, parent, s, dtype)
    report.seconds = time.perf_counter() - t0
    return MeshImport(tree, report)


def _progress_bar(total, progress, desc):
    if not progress:
        return None, None
    from tqdm import tqdm

    bar = tqdm(total=total, desc=desc, unit="ring", leave=False)
    return bar, bar.update


# --------------------------------------------------------------------------- mesh + skeleton
def mesh_to_tree(
    mesh,
    skeleton,
    grid=(32, 32),
    hierarchy: str = "longest",
    smooth: float = 1.0,
    min_branch_nodes: int = 2,
    soma: bool = True,
    far: float = 2.5,
    forest: str = DEFAULT_FOREST,
    recenter: bool = True,
    attach: str = "blend",
    dtype: torch.dtype = torch.float32,
    progress: bool = False,
) -> MeshImport:
    """Branch grids of a mesh, cut into branches by its skeleton.

    Args:
        mesh: ``trimesh.Trimesh``, ``trimesh.Scene`` or a mesh file (OBJ, PLY, STL, GLB, ...).
        skeleton: a :class:`~treegen.io.swc.Skeleton`, an SWC path, or
            :class:`~treegen.io.swc.BranchPaths` (already decomposed), in the
            mesh's coordinates.
        grid: ``(H, W)`` rings per branch and points per ring.
        hierarchy: ``"longest"`` or ``"thickest"`` (see :func:`treegen.io.swc.decompose`).
        smooth: Gaussian smoothing of each axis, in units of its mean radius.
        min_branch_nodes: side branches with fewer skeleton nodes are dropped.
        soma: collapse the soma (type-1 nodes) into the root.
        far: hits beyond ``far`` times the expected radius are refused.
        forest: several roots in the SWC file: ``"largest"`` (default, with a warning), ``"join"`` or ``"error"``.
        recenter: rings where most rays find no surface (the skeleton runs
            just outside the mesh, as on decimated meshes) are moved into
            the mesh, when it is within two radii, and cast again (see
            :func:`_recenter`).
        attach: how a child's base centroid is put on its parent's axis:
            ``"blend"`` (move the base rings inside the parent, keep the
            measured rings; see :func:`_attach_weights`) or ``"translate"``
            (move the whole child rigidly).
        dtype: float dtype of the tree.
        progress: show a progress bar over the rings.

    Returns:
        :class:`MeshImport` ``(tree, report)``: ``tree`` a ``TreeBatch`` of
        one tree (``B = 1``, ``N = R`` branches) in the mesh's coordinates,
        ``report`` an :class:`ImportReport`.

    Raises:
        MeshImportError: more than half of the rays find no surface (the
            skeleton is not inside the mesh). When only some miss, a
            ``UserWarning`` gives their count.
    """
    t0 = time.perf_counter()
    H, W = _check_grid(grid)
    names = [str(x) if isinstance(x, (str, Path)) else f"the {what}" for x, what in ((mesh, "mesh"), (skeleton, "skeleton"))]
    mesh = load_mesh(mesh)
    paths = as_paths(skeleton, hierarchy=hierarchy, min_branch_nodes=min_branch_nodes, soma=soma, forest=forest)
    axis, r_skel, s = resample_branches(paths, H, smooth=smooth)
    R = len(paths)
    index = TriangleIndex(mesh.vertices, mesh.faces)
    sign = _face_sign(mesh)
    # expected radius: the skeleton's, but never below the typical distance to the surface
    d_near = index.closest(axis.reshape(-1, 3))[0].reshape(R, H)
    # (the distance may raise it at most to 3 skeleton radii: a skeleton far from its mesh stays far)
    typical = np.median(r_skel, axis=1, keepdims=True)
    near = np.median(d_near, axis=1, keepdims=True)
    _check_units(d_near, r_skel, *names)
    r_ref = np.maximum(r_skel, np.where(typical > 0, np.minimum(near, 3.0 * typical), near))
    r_ref = np.maximum(r_ref, 1e-6 * float(mesh.scale))
    r_search = np.maximum(r_ref, d_near)
    owner = _AxisOwner(axis, r_ref)
    face_sign = np.full(len(mesh.faces), sign)
    bar, cb = _progress_bar(R * H, progress, "casting rays")
    try:
        move = (lambda p, rings: _recenter(index, p, r_ref.reshape(-1)[rings], sign)) if recenter else None
        r, status, origin, frames, moved = _cast_grid(index, axis, r_search, owner, W, far, face_sign, cb, recenter=move, own_part=_face_parts(mesh))
    finally:
        if bar is not None:
            bar.close()
    n_moved = int(moved.sum())
    share = f"{n_moved} of {moved.size} rings ({100.0 * n_moved / moved.size:.1f}%) lay outside the mesh"
    if n_moved > MAX_MISSED * moved.size:  # rings moved back inside do not miss, but the skeleton does not fit
        raise MeshImportError(f"{' and '.join(names)}: the skeleton leaves the mesh: {share} and had to be moved "
                              f"into it (at most {MAX_MISSED:.0%} may be); check that they share coordinates and units")
    if n_moved:
        warnings.warn(f"{share} and were moved into it (recenter=True); where the tree looks wrong, check the skeleton",
                      stacklevel=2)
    extra = {"recentered_rings": n_moved}
    return _finish(r, status, origin, frames, r_skel, paths.parent, s, (H, W), dtype, t0, paths.dropped, "mesh+skeleton",
                   attach=attach, extra=extra, names=" and ".join(names))


def _check_units(d_near: np.ndarray, r_skel: np.ndarray, mesh_name: str, skeleton_name: str) -> None:
    """Refuse a mesh and skeleton in different units or places: the surface should lie about a skeleton radius off the axis.

    Matching units give medians of 0.4-1 on tubes and a neuron, a factor of 2
    or more between the units 15 and above. Only "too far" is refused: flat
    parts (leaf blades, whose radius is their half-width) bring the surface
    much nearer than the radius (a herb: 0.15).
    """
    has_radius = r_skel > 0
    if not has_radius.any():
        return  # a skeleton without radii says nothing about its units
    ratio = float(np.median(d_near[has_radius] / r_skel[has_radius]))
    if ratio > 5.0:
        raise MeshImportError(
            f"{mesh_name} and {skeleton_name} do not fit: the surface lies a median {ratio:.3g} skeleton radii "
            "from the axis (about 1 expected); check that they share coordinates and units"
        )


def _face_parts(mesh) -> np.ndarray:
    """Connected part of each face (faces sharing an edge): ``(F,) int64``.

    Not faces sharing a vertex: loaders merge coincident vertices, and the
    end caps of sibling tubes that leave their parent at one point share
    their centre vertex, which would join the siblings into one part.
    """
    from scipy.sparse import coo_matrix
    from scipy.sparse.csgraph import connected_components

    F = len(mesh.faces)
    pairs = np.asarray(mesh.face_adjacency, np.int64).reshape(-1, 2)
    graph = coo_matrix((np.ones(len(pairs), np.int8), (pairs[:, 0], pairs[:, 1])), shape=(F, F))
    _, label = connected_components(graph, directed=False)
    return label.astype(np.int64)


def _branch_parts(branch: np.ndarray, part: np.ndarray, R: int) -> np.ndarray:
    """The part most of each branch's own hits lie on: ``(R,)`` (-1 where it has none)."""
    if len(branch) == 0:
        return np.full(R, -1, np.int64)
    P = int(part.max()) + 1
    pairs, counts = np.unique(branch.astype(np.int64) * P + part, return_counts=True)  # 1-D keys sort fast
    b, p = pairs // P, pairs % P
    order = np.lexsort((-counts, b))  # per branch, most counted first
    first = np.ones(len(order), bool)
    first[1:] = b[order[1:]] != b[order[:-1]]
    out = np.full(R, -1, np.int64)
    out[b[order[first]]] = p[order[first]]
    return out


def _recenter(index, points: np.ndarray, radius: np.ndarray, sign: float, reach: float = 2.0):
    """Move ring centres that lie outside the mesh into the middle of the mesh's nearest thickness.

    Called for rings where most rays found no surface. The ray from the
    point through its closest surface point (at most ``reach`` expected
    radii away) enters the mesh there; the point moves to the middle
    between that entry and the next exit.

    Args:
        points: ``(Q, 3)``; radius: ``(Q,)`` expected radii; sign: face orientation (+1/-1; 0 = unknown: nothing moves).

    Returns:
        ``(new points (Q, 3), moved (Q,) bool)``.
    """
    points = np.asarray(points, dtype=np.float64)
    moved = np.zeros(len(points), bool)
    if sign == 0 or len(points) == 0:
        return points, moved
    d, cp, _ = index.closest(points)
    cand = np.nonzero((d > 1e-9 * radius) & (d <= reach * radius))[0]
    if len(cand) == 0:
        return points, moved
    u = (cp[cand] - points[cand]) / d[cand, None]
    ray, tt, _, exiting = cast_rays(index, points[cand], u, d[cand] + 4.0 * radius[cand])
    leaves = (exiting == (sign > 0)) & (tt > d[cand[ray]] * (1 + 1e-9))
    ray, tt = ray[leaves], tt[leaves]
    first = np.ones(len(ray), bool)
    first[1:] = ray[1:] != ray[:-1]
    k, t_exit = ray[first], tt[first]
    new = points.copy()
    new[cand[k]] = points[cand[k]] + u[k] * (0.5 * (d[cand[k]] + t_exit))[:, None]
    moved[cand[k]] = True
    return new, moved


class _AxisOwner:
    """Does a hit belong to the branch that cast it? Nearest axis in units of each axis' radius.

    The own distance is exact (segments of the casting branch near the
    casting ring); the others come from a KD-tree of densely sampled axes.
    """

    def __init__(self, axis: np.ndarray, radius: np.ndarray, ratio: float = 0.9, k: int = 16) -> None:
        R, H, _ = axis.shape
        self.axis, self.radius, self.ratio = axis, radius, ratio
        # two samples per segment of a 32-ring axis: the same spacing (and reach of the k nearest) at any H
        per = max(1, round(62 / max(H - 1, 1)))
        f = np.arange(per) / per
        a0, a1 = axis[:, :-1], axis[:, 1:]
        dense = (a0[:, :, None] * (1 - f)[:, None] + a1[:, :, None] * f[:, None]).reshape(R, -1, 3)
        dense = np.concatenate([dense, axis[:, -1:]], 1)
        rr = (radius[:, :-1, None] * (1 - f) + radius[:, 1:, None] * f).reshape(R, -1)
        rr = np.concatenate([rr, radius[:, -1:]], 1)
        self.samples = dense.reshape(-1, 3)
        self.sample_r = rr.reshape(-1)
        # the segments of every branch, flat (R (H-1)), for the own distance
        self.seg_start = a0.reshape(-1, 3)
        self.seg_dir = (a1 - a0).reshape(-1, 3)
        self.seg_inv_len2 = 1.0 / np.einsum("sc,sc->s", self.seg_dir, self.seg_dir).clip(1e-300)
        self.seg_r0 = radius[:, :-1].reshape(-1)
        self.seg_dr = (radius[:, 1:] - radius[:, :-1]).reshape(-1)
        # a branch ends in flat caps: past its end planes it claims nothing
        t0 = axis[:, 0] - axis[:, 1]
        t1 = axis[:, -1] - axis[:, -2]
        self.ends = np.stack([axis[:, 0], axis[:, -1]], 1)  # (R, 2, 3)
        self.end_dir = np.stack([t0, t1], 1) / np.linalg.norm(np.stack([t0, t1], 1), axis=2, keepdims=True).clip(1e-300)
        self.label = np.repeat(np.arange(R), dense.shape[1])
        self.k = min(k, len(self.samples))
        self.tree = None if R == 1 else __import__("scipy.spatial", fromlist=["cKDTree"]).cKDTree(self.samples)

    def own_rho(self, branch, ring, pts):
        H = self.axis.shape[1]
        best = np.full(len(pts), np.inf)
        for off in range(-3, 3):  # segments around the casting ring
            seg = branch * (H - 1) + (ring + off).clip(0, H - 2)
            rel = pts - self.seg_start[seg]
            ab = self.seg_dir[seg]
            w = (np.einsum("pc,pc->p", rel, ab) * self.seg_inv_len2[seg]).clip(0, 1)
            rel -= w[:, None] * ab
            rho = np.sqrt(np.einsum("pc,pc->p", rel, rel)) / (self.seg_r0[seg] + w * self.seg_dr[seg])
            np.minimum(best, rho, out=best)
        return best

    def __call__(self, branch, ring, pts, face):
        if self.tree is None:
            return np.ones(len(pts), bool)
        workers = min(8, len(os.sched_getaffinity(0)) if hasattr(os, "sched_getaffinity") else os.cpu_count() or 1)
        if workers == 1 or len(pts) < 100_000:
            return self._owned(branch, ring, pts)
        # NumPy and the KD-tree release the GIL: halves of the hits on threads of their own
        parts = np.array_split(np.arange(len(pts)), workers)
        with ThreadPoolExecutor(workers) as pool:
            done = pool.map(lambda p: self._owned(branch[p], ring[p], pts[p]), parts)
            return np.concatenate(list(done))

    def _owned(self, branch, ring, pts):
        rho_own = self.own_rho(branch, ring, pts)
        d, nb = self.tree.query(pts, self.k)  # one thread: the caller splits large batches
        # samples of other branches first (the few), then those that would claim the hit
        i, j = np.nonzero(self.label[nb] != branch[:, None])
        s_ij = nb[i, j]
        near = d[i, j] < self.ratio * rho_own[i] * self.sample_r[s_ij]
        i, e = i[near], self.label[s_ij[near]]
        # ... and are not past their branch's end caps
        past = (((pts[i, None, :] - self.ends[e]) * self.end_dir[e]).sum(-1) > 0).any(-1)
        claim = np.zeros(len(pts), bool)
        claim[i[~past]] = True
        return ~claim


# --------------------------------------------------------------------------- part meshes
def _fit_part_axis(points: np.ndarray, K: int, iterations: int = 4):
    """Principal curve of a tube's surface samples: ``(axis (K, 3), radius (K,))`` from one end to the other.

    Start from slabs along the principal direction, then alternate:
    project the samples on the polyline, re-centre each slab of the
    projection, smooth. The ends reach the extreme projections.
    """
    c = points.mean(0)
    X = points - c
    _, _, Vt = np.linalg.svd(X[:: max(1, len(X) // 4000)], full_matrices=False)
    lam = X @ Vt[0]
    line = None
    for it in range(iterations + 1):
        lo, hi = lam.min(), lam.max()
        edges = np.linspace(lo, hi, K + 1)
        b = np.clip(np.searchsorted(edges, lam, "right") - 1, 0, K - 1)
        cnt = np.bincount(b, minlength=K)
        cen = np.stack([np.bincount(b, points[:, d], K) for d in range(3)], 1) / cnt.clip(1)[:, None]
        mid = np.stack([np.bincount(b, lam, K)], 1)[:, 0] / cnt.clip(1)
        ok = cnt > 0
        cen, mid = cen[ok], mid[ok]
        if len(cen) < 2:
            cen = np.stack([c + lo * Vt[0], c + hi * Vt[0]])
            mid = np.array([lo, hi])
        # extend to the extreme projections along the end tangents
        t0 = cen[1] - cen[0]
        t1 = cen[-1] - cen[-2]
        t0 /= max(np.linalg.norm(t0), 1e-300)
        t1 /= max(np.linalg.norm(t1), 1e-300)
        line = np.concatenate([[cen[0] - (mid[0] - lo) * t0], cen, [cen[-1] + (hi - mid[-1]) * t1]])
        if len(line) > 4:
            line = _smooth_fixed_ends(line[None], np.array([1.0]))[0]
        if it == iterations:
            break
        lam, _ = _project(points, line)
    # uniform in arc length, the ends pulled in by a quarter radius: an end cap
    # is never exactly normal to the fitted axis, so its rim projects past its centre
    seg = np.linalg.norm(np.diff(line, axis=0), axis=1)
    arc = np.concatenate([[0.0], np.cumsum(seg)])
    lam, dist = _project(points, line)
    end_r = [np.median(dist[lam <= lam.min() + 0.1 * arc[-1]]), np.median(dist[lam >= lam.max() - 0.1 * arc[-1]])]
    cut = np.minimum(0.25 * np.asarray(end_r), 0.05 * arc[-1])
    u = np.linspace(cut[0], arc[-1] - cut[1], K)
    axis = np.stack([np.interp(u, arc, line[:, d]) for d in range(3)], 1)
    lam, dist = _project(points, axis)
    b = np.clip(np.round(lam / max(arc[-1], 1e-300) * (K - 1)).astype(int), 0, K - 1)
    cnt = np.bincount(b, minlength=K)
    med = np.bincount(b, dist, K) / cnt.clip(1)
    radius = np.interp(np.arange(K), np.nonzero(cnt)[0], med[cnt > 0]) if cnt.any() else np.zeros(K)
    return axis, radius


def _project(points: np.ndarray, line: np.ndarray, chunk: int = 4096):
    """Arc-length parameter of each point's closest point on a polyline, and the distance: ``(lam (n,), dist (n,))``."""
    a, b = line[:-1], line[1:]
    ab = b - a
    ll = (ab * ab).sum(1).clip(1e-300)
    arc0 = np.concatenate([[0.0], np.cumsum(np.sqrt(ll))])[:-1]
    lam = np.empty(len(points))
    dist = np.empty(len(points))
    for s in range(0, len(points), chunk):  # bounded memory: points x segments
        p = points[s : s + chunk]
        w = (np.einsum("nsc,sc->ns", p[:, None] - a[None], ab) / ll).clip(0, 1)
        q = a[None] + w[..., None] * ab[None]
        d = np.linalg.norm(p[:, None] - q, axis=2)
        k = d.argmin(1)
        r = np.arange(len(p))
        lam[s : s + chunk] = arc0[k] + w[r, k] * np.sqrt(ll[k])
        dist[s : s + chunk] = d[r, k]
    return lam, dist


def _segment_distance(points: np.ndarray, axes: np.ndarray, radii: np.ndarray):
    """Distance of points to every part's tube: ``(n, P)`` of ``max(0, d_axis - r)``, and ``(n, P)`` axis distances and parameters."""
    n = len(points)
    P, K, _ = axes.shape
    a, b = axes[:, :-1], axes[:, 1:]  # (P, K-1, 3)
    ab = b - a
    ll = (ab * ab).sum(2).clip(1e-300)
    w = (np.einsum("npkc,pkc->npk", points[:, None, None] - a[None], ab) / ll[None]).clip(0, 1)  # (n, P, K-1)
    q = a[None] + w[..., None] * ab[None]
    d = np.linalg.norm(points[:, None, None] - q, axis=3)
    k = d.argmin(2)
    rows = np.arange(n)[:, None]
    cols = np.arange(P)[None, :]
    dk = d[rows, cols, k]
    wk = w[rows, cols, k]
    rk = radii[cols, k] * (1 - wk) + radii[cols, k + 1] * wk
    u = (k + wk) / (K - 1)
    return np.maximum(dk - rk, 0.0), dk, u


def _part_hierarchy(axes: np.ndarray, radii: np.ndarray, root: str):
    """Parent of every part, which end is its base, and where on the parent it starts.

    The root is the thickest part (largest median radius) or the lowest
    (smallest z). Its base is its lower end with ``"lowest"``; with
    ``"thickest"`` its thicker end where it tapers (by more than 10%), else the
    end farther from the other parts. Other
    parts are attached one at a time, nearest first (Prim's algorithm on the
    distance from a part's end to an attached part's tube, ties broken by
    the distance to that part's axis), the attaching end being the base.

    Returns:
        ``(parent (P,), base_end (P,) 0/1, u (P,) position on the parent's axis, order (P,) attach order)``.
    """
    P, K, _ = axes.shape
    if root == "thickest":
        r0 = int(np.argmax(np.median(radii, 1)))
    elif root == "lowest":
        r0 = int(np.argmin(axes[..., 2].min(1)))
    else:
        raise ValueError(f"root must be 'thickest' or 'lowest', got {root!r}")
    ends = axes[:, [0, -1]].reshape(2 * P, 3)
    gap, dax, u = _segment_distance(ends, axes, radii)  # (2P, P)
    score = gap + 1e-2 * dax
    own = np.repeat(np.arange(P), 2)
    score[np.arange(2 * P), own] = np.inf
    score = score.reshape(P, 2, P)
    u = u.reshape(P, 2, P)
    parent = np.full(P, -1, np.int64)
    base = np.zeros(P, np.int64)
    at = np.zeros(P)
    k = max(1, K // 5)
    r_first, r_last = float(np.median(radii[r0, :k])), float(np.median(radii[r0, -k:]))
    if root == "lowest":
        base[r0] = int(axes[r0, -1, 2] < axes[r0, 0, 2])
    elif max(r_first, r_last) > 1.1 * min(r_first, r_last):  # trunks taper towards their tip
        base[r0] = int(r_last > r_first)
    elif P > 1:
        free = score[r0].min(1)  # else the end farther from the rest (branches crowd the crown)
        base[r0] = int(np.argmax(free)) if free[0] != free[1] else int(axes[r0, -1, 2] < axes[r0, 0, 2])
    attached = np.zeros(P, bool)
    attached[r0] = True
    order = [r0]
    best = np.full((P, 2), np.inf)
    best_q = np.full((P, 2), -1, np.int64)
    new = r0
    for _ in range(P - 1):  # Prim: attach the nearest part, update with the part just attached
        sc = score[:, :, new]
        upd = sc < best
        best = np.where(upd, sc, best)
        best_q = np.where(upd, new, best_q)
        cand = np.where(attached[:, None], np.inf, best)
        p, e = np.unravel_index(np.argmin(cand), cand.shape)
        q = int(best_q[p, e])
        parent[p], base[p], at[p] = q, e, u[p, e, q]
        attached[p] = True
        order.append(int(p))
        new = int(p)
    return parent, base, at, np.asarray(order, np.int64)


def parts_to_tree(
    mesh_or_scene,
    grid=(32, 32),
    root: str = "thickest",
    samples: int = 4000,
    min_faces: int = 8,
    far: float = 2.5,
    seed: int = 0,
    dtype: torch.dtype = torch.float32,
    progress: bool = False,
) -> MeshImport:
    """Branch grids of a mesh whose branches are separate parts.

    Parts are the geometries of a scene (GLB, OBJ objects/groups) or the
    connected components of a mesh (see :func:`load_parts`). Per part: an
    axis fitted to area-uniform surface samples (principal curve); the
    hierarchy by proximity (see :func:`_part_hierarchy`: a part's parent is
    the part whose tube is nearest to its base end, the root the thickest or
    lowest part); then the grids by ray casting against the part's own
    triangles.

    Args:
        mesh_or_scene: ``trimesh.Scene``, ``trimesh.Trimesh`` or a file.
        grid: ``(H, W)``.
        root: ``"thickest"`` or ``"lowest"``.
        samples: surface samples per part for the axis fit.
        min_faces: ignore parts with fewer triangles.
        far: hits beyond ``far`` times the part's radius are refused.
        seed: seed of the surface sampling.
        dtype: float dtype of the tree.
        progress: progress bars.

    Returns:
        :class:`MeshImport` ``(tree, report)``; ``report.extra["part_of_branch"]``
        gives the part index of each branch slot.
    """
    import trimesh

    t0 = time.perf_counter()
    H, W = _check_grid(grid)
    parts = load_parts(mesh_or_scene, min_faces=min_faces)
    P = len(parts)
    check_limit("TREEGEN_MAX_SLOTS", P, f"a tree of {P} parts (one branch each)")
    K = max(H, 8)
    axes = np.empty((P, K, 3))
    radii = np.empty((P, K))
    iterator = range(P)
    if progress:
        from tqdm import tqdm

        iterator = tqdm(iterator, desc="fitting part axes", unit="part", leave=False)
    for p in iterator:  # one fit per part (a few numpy passes over its samples)
        pts, _ = trimesh.sample.sample_surface(parts[p], int(samples), seed=seed + p)
        pts = np.concatenate([pts, parts[p].vertices])
        axes[p], radii[p] = _fit_part_axis(np.asarray(pts, np.float64), K)
    parent, base, at, order = _part_hierarchy(axes, radii, root)
    flip = base == 1
    axes[flip] = axes[flip, ::-1]
    radii[flip] = radii[flip, ::-1]
    at = np.where(parent >= 0, at, 0.0)
    # the parent's axis runs the other way when it was flipped
    at = np.where((parent >= 0) & flip[parent.clip(0)], 1.0 - at, at)
    # slots: attach order (parents first)
    slot = np.empty(P, np.int64)
    slot[order] = np.arange(P)
    par_slot = np.where(parent[order] >= 0, slot[parent[order].clip(0)], -1)
    axes, radii, at = axes[order], radii[order], at[order]
    # resample each axis to H rings uniform in arc length
    seg = np.linalg.norm(np.diff(axes, axis=1), axis=2)
    arc = np.concatenate([np.zeros((P, 1)), np.cumsum(seg, 1)], 1)
    u = np.linspace(0.0, 1.0, H)
    ax_h = np.stack([np.stack([np.interp(u * arc[p, -1], arc[p], axes[p, :, d]) for d in range(3)], 1) for p in range(P)])
    r_h = np.stack([np.interp(u * arc[p, -1], arc[p], radii[p]) for p in range(P)])
    s = at  # the fitted axes are uniform in arc length, so the axis parameter is s
    # one index over all parts, faces labelled by slot
    verts = np.concatenate([p.vertices for p in parts])
    offs = np.cumsum([0] + [len(p.vertices) for p in parts])[:-1]
    faces = np.concatenate([p.faces + o for p, o in zip(parts, offs)])
    label = np.concatenate([np.full(len(p.faces), slot[i]) for i, p in enumerate(parts)])
    sign = np.concatenate([np.full(len(p.faces), _face_sign(p)) for p in parts])
    index = TriangleIndex(verts, faces)
    owner = lambda branch, ring, pts, face: np.ones(len(pts), bool)  # noqa: E731  (faces are filtered by part)
    r_ref = np.maximum(r_h, 1e-6 * float(np.ptp(verts, axis=0).max()))
    bar, cb = _progress_bar(P * H, progress, "casting rays")
    try:
        r, status, origin, frames, _ = _cast_grid(index, ax_h, r_ref, owner, W, far, sign, cb, same_part=label)
    finally:
        if bar is not None:
            bar.close()
    extra = {"parts": P, "part_of_branch": order.tolist()}
    name = str(mesh_or_scene) if isinstance(mesh_or_scene, (str, Path)) else "the mesh"
    return _finish(r, status, origin, frames, r_h, par_slot, s, (H, W), dtype, t0, 0, "parts", extra=extra, names=name)
