"""Triangle meshes of trees, and mesh files (OBJ, PLY, GLB, STL, OFF).

Each real branch becomes one closed tube: its ``H x W`` grid vertices, two
triangles per grid quad, and both end rings capped by a fan around the
ring's centroid. Faces follow the grid orientation (``F_u x F_v`` points out
of the branch), so every branch is a watertight component with positive
volume. Branches are not welded together: where a child meets its parent
the two tubes simply overlap, which is what renderers and most tools expect.

Vertex layout of branch ``r`` (the ``r``-th real branch in slot order)::

    r * (H*W + 2) + i*W + j      grid point (ring i, point j)
    r * (H*W + 2) + H*W          centroid of the base ring (i = 0)
    r * (H*W + 2) + H*W + 1      centroid of the tip ring (i = H-1)
"""

from __future__ import annotations

import colorsys
import math
import warnings
from pathlib import Path

import numpy as np
import torch
import trimesh

from .._atomic import atomic_write
from ..structures import TreeBatch

__all__ = [
    "MESH_FORMATS",
    "Z_UP_TO_Y_UP",
    "branch_colors",
    "export_mesh",
    "grid_faces",
    "tree_to_mesh",
    "tube_arrays",
]

#: File types :func:`export_mesh` writes, keyed by file suffix.
MESH_FORMATS = {".obj": "obj", ".ply": "ply", ".glb": "glb", ".stl": "stl", ".off": "off"}

# glTF (GLB) is +Y up and treegen +Z up: rotate about x on the way out (and back on the way in)
Z_UP_TO_Y_UP = np.array([[1.0, 0, 0, 0], [0, 0, 1, 0], [0, -1, 0, 0], [0, 0, 0, 1]])

COLOR_MODES = ("depth", "branch")

# One colour per depth (trunk first), cycled for deeper trees; fixed rather
# than scaled to each tree's depth so several trees compare at a glance.
_DEPTH_PALETTE = np.array(
    [
        (121, 85, 58),  # trunk: bark brown
        (214, 137, 48),  # orange
        (98, 160, 70),  # leaf green
        (52, 146, 160),  # teal
        (80, 96, 186),  # blue
        (156, 82, 170),  # purple
        (196, 70, 92),  # red
    ],
    dtype=np.uint8,
)


def grid_faces(H: int, W: int) -> np.ndarray:
    """Triangles of one closed branch tube: ``(2*(H-1)*W + 2*W, 3) int64``.

    Indices follow the vertex layout of the module docstring for a single
    branch (``H*W`` grid points, then the base and tip centroids). Quad
    ``(i,j),(i+1,j),(i+1,j+1),(i,j+1)`` gives triangles ``(a,b,c)`` and
    ``(a,c,d)``, both with normal along ``F_u x F_v`` (outwards); the caps
    are wound so their normals point away from the branch along its axis.
    """
    if H < 2 or W < 3:
        raise ValueError(f"grid must be at least 2x3 (H rings x W points), got {H}x{W}")
    i = np.arange(H - 1)[:, None]
    j = np.arange(W)[None, :]
    jn = (j + 1) % W  # rings are periodic: the last point joins the first
    a, b, c, d = i * W + j, (i + 1) * W + j, (i + 1) * W + jn, i * W + jn
    sides = np.stack([np.stack([a, b, c], -1), np.stack([a, c, d], -1)], 2).reshape(-1, 3)
    j, jn = j[0], jn[0]
    base_c, tip_c, last = H * W, H * W + 1, (H - 1) * W
    # The base ring runs clockwise seen from outside the base, the tip ring
    # counter-clockwise seen from outside the tip: reverse one of the fans.
    base = np.stack([np.full(W, base_c), j, jn], -1)
    tip = np.stack([np.full(W, tip_c), last + jn, last + j], -1)
    return np.concatenate([sides, base, tip]).astype(np.int64)


def _check_index(trees: TreeBatch, index) -> int:
    if not isinstance(trees, TreeBatch):
        raise TypeError(f"trees must be a TreeBatch, got {type(trees).__name__}")
    if isinstance(index, bool) or not isinstance(index, (int, np.integer)):
        raise TypeError(f"index must be an int, got {type(index).__name__}")
    B = trees.batch_size
    if not -B <= int(index) < B:
        raise IndexError(f"index must be in [{-B}, {B - 1}] for a batch of {B} trees, got {index}")
    return int(index) % B


def _hsv_palette(n: int) -> np.ndarray:
    """``(n, 3) uint8`` well separated hues (golden-ratio steps), same for any ``n``."""
    hues = (np.arange(n) * 0.618033988749895 + 0.08) % 1.0
    rgb = [colorsys.hsv_to_rgb(h, 0.6, 0.85) for h in hues]
    return np.round(np.asarray(rgb, dtype=np.float64).reshape(n, 3) * 255).astype(np.uint8)


def branch_colors(trees: TreeBatch, index: int = 0, by: str = "depth") -> np.ndarray:
    """One RGBA colour per branch slot of tree ``index``: ``(N, 4) uint8``.

    Args:
        trees: a ``TreeBatch``.
        index: which tree.
        by: ``"depth"`` (a fixed colour per depth: brown trunk, then orange,
            green, teal, ...) or ``"branch"`` (a distinct hue per slot).

    Null slots get the colour their slot would have; they draw nothing.
    """
    index = _check_index(trees, index)
    N = trees.num_slots
    if by == "depth":
        depth = trees.depth()[index].cpu().numpy()
        rgb = _DEPTH_PALETTE[depth % len(_DEPTH_PALETTE)]
    elif by == "branch":
        rgb = _hsv_palette(N)
    else:
        raise ValueError(f"by must be one of {COLOR_MODES}, got {by!r}")
    return np.concatenate([rgb, np.full((N, 1), 255, np.uint8)], 1)


def _resolve_colors(trees: TreeBatch, index: int, colors) -> np.ndarray | None:
    """``colors`` argument of :func:`tree_to_mesh` -> ``(N, 4) uint8`` or ``None``."""
    if colors is None:
        return None
    if isinstance(colors, str):
        if colors not in COLOR_MODES:
            raise ValueError(f"colors must be one of {COLOR_MODES}, an (N, 3)/(N, 4) array or None, got {colors!r}")
        return branch_colors(trees, index, by=colors)
    if isinstance(colors, torch.Tensor):
        colors = colors.detach().cpu().numpy()
    arr = np.asarray(colors)
    N = trees.num_slots
    if arr.ndim != 2 or arr.shape[0] != N or arr.shape[1] not in (3, 4):
        raise ValueError(f"colors must have shape (N, 3) or (N, 4) with N = {N} branch slots, got {arr.shape}")
    if arr.dtype.kind == "f":
        if not np.isfinite(arr).all():
            raise ValueError("colors has non-finite values")
        # Floats all within [0, 1] are read as 0-1; anything larger as 0-255.
        if arr.min() >= 0 and arr.max() <= 1:
            arr = arr * 255.0
        arr = np.round(arr)
    elif arr.dtype.kind not in "iub":
        raise ValueError(f"colors must hold numbers, got dtype {arr.dtype}")
    if arr.min() < 0 or arr.max() > 255:
        raise ValueError(
            f"colors must lie in [0, 1] (floats) or [0, 255], got values in [{arr.min()}, {arr.max()}]"
        )
    arr = arr.astype(np.uint8)
    if arr.shape[1] == 3:
        arr = np.concatenate([arr, np.full((N, 1), 255, np.uint8)], 1)
    return arr


def tree_to_mesh(trees: TreeBatch, index: int = 0, colors=None) -> trimesh.Trimesh:
    """One triangle mesh of tree ``index``: a closed, outward-facing tube per real branch.

    Args:
        trees: a ``TreeBatch`` with points ``(B, N, H, W, 3)``.
        index: which tree of the batch.
        colors: vertex colours: ``"depth"``, ``"branch"`` (see
            :func:`branch_colors`), an ``(N, 3)`` or ``(N, 4)`` array of
            per-slot RGB(A) (floats in ``[0, 1]`` or numbers in ``[0, 255]``),
            or ``None`` for none.

    Returns:
        a ``trimesh.Trimesh`` (not processed, so no vertex is merged) with
        ``R * (H*W + 2)`` vertices and ``R * (2*(H-1)*W + 2*W)`` faces for
        ``R`` real branches. ``mesh.face_attributes["branch"]`` is the slot of
        each face ``(F,) int32``; ``mesh.metadata`` holds ``"tree_index"``,
        ``"grid"`` ``(H, W)`` and ``"branch_slots"`` (the real slots, in
        component order).

    Raises:
        ValueError: where the tree has no surface (no real branch, or every
            point on one point or one line).
    """
    tubes = tube_arrays(trees, index, colors)
    mesh = trimesh.Trimesh(
        vertices=tubes["vertices"],
        faces=tubes["faces"],
        vertex_colors=tubes["colors"],
        face_attributes={"branch": np.repeat(tubes["slots"].astype(np.int32), len(grid_faces(*trees.grid_size)))},
        process=False,  # keep the documented vertex layout; tubes must not be welded
    )
    mesh.metadata.update(tree_index=tubes["index"], grid=list(trees.grid_size), branch_slots=tubes["slots"].tolist())
    return mesh


def tube_arrays(trees: TreeBatch, index: int = 0, colors=None, normals: bool = False, name: int | None = None) -> dict:
    """The arrays of :func:`tree_to_mesh`'s mesh, without building it (for drawing large trees).

    Returns ``{"vertices": (V, 3) float64, "faces": (F, 3) int64, "colors": (V, 4) uint8 or None,
    "slots": (R,), "index": int}``, and with ``normals`` also ``"normals" (V, 3)``: unit outward
    normals from the surface itself (``F_u x F_v`` on the grid, the axis at the end caps), as a
    smooth shading of the tubes would use them. Raises ``ValueError`` for a tree with no surface, naming it
    ``tree {name}`` (by default its index).
    """
    index = _check_index(trees, index)
    rgba = _resolve_colors(trees, index, colors)
    H, W = trees.grid_size
    slots = torch.nonzero(trees.mask[index]).flatten().cpu().numpy()
    R = len(slots)
    real = trees.points[index].detach().cpu().to(torch.float64)[torch.as_tensor(slots)]  # (R, H, W, 3)
    # (the end centroids lie inside their rings: the extent is the points')
    extent = float(torch.sub(*real.reshape(-1, 3).aminmax(dim=0)[::-1]).max()) if R else 0.0
    pts = real.numpy()
    ends = pts[:, [0, H - 1]].mean(2)  # (R, 2, 3) base and tip ring centroids
    vertices = np.concatenate([pts.reshape(R, H * W, 3), ends], 1).reshape(-1, 3)
    normal, length = _surface_normals(pts)
    area = 0.5 * float(length.sum())  # about the side area (the v-differences span two columns)
    if not area > 1e-12 * extent**2:  # no surface: nothing to draw or write
        what = "it has no real branch" if not R else f"its surface area is {area:.3g} (extent {extent:.3g})"
        raise ValueError(f"tree {index if name is None else name} is degenerate: {what}; there is no surface to mesh")
    template = grid_faces(H, W)  # (F0, 3) for one branch
    per_branch = H * W + 2
    out = {
        "vertices": vertices,
        "faces": (template[None] + (np.arange(R) * per_branch)[:, None, None]).reshape(-1, 3),
        "colors": None if rgba is None else np.repeat(rgba[slots], per_branch, axis=0),
        "slots": slots,
        "index": index,
    }
    if normals:
        out["normals"] = _unit_normals(normal, length, ends)
    return out


def _surface_normals(pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """``F_u x F_v`` by differences on the grid (outwards, see :func:`grid_faces`) and its length, at every node
    of tubes ``pts (R, H, W, 3)``: ``(R, H, W, 3)``, ``(R, H, W)``."""
    d_u = np.gradient(pts, axis=1)
    d_v = np.roll(pts, -1, axis=2) - np.roll(pts, 1, axis=2)
    n = np.cross(d_u, d_v)
    return n, np.sqrt(np.einsum("...i,...i->...", n, n))


def _unit_normals(n: np.ndarray, length: np.ndarray, ends: np.ndarray) -> np.ndarray:
    """Unit normals ``(R * (H*W + 2), 3)`` of the tubes' vertices, from :func:`_surface_normals` and the end
    centroids ``ends (R, 2, 3)``: where a ring shrinks to a point (a closed tip) the axis instead."""
    R, H, W, _ = n.shape
    axis = ends[:, 1] - ends[:, 0]
    axis = axis / np.maximum(np.linalg.norm(axis, axis=-1, keepdims=True), 1e-300)
    fallback = np.where(np.arange(H)[None, :, None, None] < H / 2, -axis[:, None, None], axis[:, None, None])
    scale = np.maximum(length.max(axis=(1, 2), keepdims=True), 1e-300)[..., None]
    length = length[..., None]
    unit = np.where(length > 1e-9 * scale, n / np.maximum(length, 1e-300), fallback)
    caps = np.stack([-axis, axis], 1)  # the base cap faces back along the axis, the tip cap forwards
    return np.concatenate([unit.reshape(R, H * W, 3), caps], 1).reshape(-1, 3)


def _file_type(path: Path, file_type) -> str:
    if file_type is None:
        suffix = path.suffix.lower()
        if suffix not in MESH_FORMATS:
            raise ValueError(
                f"path must end in one of {sorted(MESH_FORMATS)} (or pass file_type), got {str(path)!r}"
            )
        return MESH_FORMATS[suffix]
    kind = str(file_type).lower().lstrip(".")
    if kind not in MESH_FORMATS.values():
        raise ValueError(f"file_type must be one of {sorted(MESH_FORMATS.values())} or None, got {file_type!r}")
    return kind


def export_mesh(trees: TreeBatch, path, index: int = 0, colors=None, file_type: str | None = None) -> Path:
    """Write tree ``index`` as a mesh file, atomically; returns the path.

    Args:
        trees: a ``TreeBatch``.
        path: target file; its suffix (``.obj``, ``.ply``, ``.glb``, ``.stl``,
            ``.off``) picks the format unless ``file_type`` is given.
        index: which tree of the batch.
        colors: as in :func:`tree_to_mesh` (STL and OFF files keep no colours).
        file_type: ``"obj"``, ``"ply"``, ``"glb"``, ``"stl"`` or ``"off"``
            to override the suffix.

    GLB files are written +Y up, as glTF viewers expect (treegen is +Z up);
    :mod:`treegen.io.mesh_import` turns them back.

    The whole file is encoded in memory first, so a failure (of the mesh,
    the encoder or the disk) leaves no file and no partial file behind.
    """
    path = Path(path)
    kind = _file_type(path, file_type)
    mesh = tree_to_mesh(trees, index=index, colors=colors)
    if kind == "glb":
        mesh.apply_transform(Z_UP_TO_Y_UP)
    extent = float(np.ptp(mesh.vertices, axis=0).max()) if len(mesh.vertices) else 0.0
    kw = {}
    if kind in ("obj", "off") and extent > 0:
        # fixed decimals: enough for 8 significant digits of the tree's size, however small it is
        # (and never fewer than trimesh's own defaults, 8 for OBJ and 10 for OFF)
        kw["digits"] = max(8 if kind == "obj" else 10, 8 - math.floor(math.log10(extent)))
    elif kind in ("ply", "glb", "stl") and extent > 0:
        top = float(np.abs(mesh.vertices).max())
        lost = top * np.finfo(np.float32).eps / extent
        if lost > 1e-4:  # these formats store float32 coordinates
            warnings.warn(
                f"{path}: {kind.upper()} stores float32 coordinates, which round this tree (extent {extent:.3g}, "
                f"coordinates up to {top:.3g}) by {lost:.1e} of its size; "
                "move it near the origin first, or write OBJ",
                stacklevel=2,
            )
    data = mesh.export(file_type=kind, **kw)
    if isinstance(data, str):  # text formats come back as str
        data = data.encode("utf-8")
    with atomic_write(path, "wb") as f:
        f.write(data)
    return path
