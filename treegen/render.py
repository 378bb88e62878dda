"""Offscreen previews of trees with pyrender: one shaded tile per tree.

Importing this module picks the EGL platform for PyOpenGL unless
``PYOPENGL_PLATFORM`` is already set (``osmesa`` works too). pyrender, and
with it OpenGL, is imported only when :func:`render_trees` runs, and
``import treegen`` does not import this module at all.
"""

from __future__ import annotations

import math
import os
from pathlib import Path
from typing import Sequence

# Must happen before anything imports OpenGL: PyOpenGL reads it once, at import.
os.environ.setdefault("PYOPENGL_PLATFORM", "egl")

import numpy as np

from ._atomic import atomic_write
import torch

from .io.mesh import branch_colors, tube_arrays
from .structures import TreeBatch

__all__ = ["check_renderer", "render_trees"]

_HELP = (
    "offscreen rendering needs EGL with Mesa (e.g. Debian packages libegl1 and libgl1-mesa-dri) "
    "or OSMesa with PYOPENGL_PLATFORM=osmesa"
)
_YFOV = math.radians(35.0)
_MARGIN = 1.08  # keep the tree a little inside the tile edges
_PLAIN_COLOR = (158, 122, 88)  # light wood (sRGB), for color_by=None


def _gl_error(exc: BaseException) -> RuntimeError:
    platform = os.environ.get("PYOPENGL_PLATFORM", "<unset>")
    return RuntimeError(
        f"{_HELP}, but the renderer could not start with PYOPENGL_PLATFORM={platform}; "
        f"original error: {type(exc).__name__}: {exc}"
    )


def _srgb_to_linear(rgb: np.ndarray) -> np.ndarray:
    """sRGB values in ``[0, 1]`` -> linear; pyrender shades in linear light and gamma-encodes the result."""
    rgb = np.asarray(rgb, dtype=np.float64)
    return np.where(rgb <= 0.04045, rgb / 12.92, ((rgb + 0.055) / 1.055) ** 2.4)


_LINEAR = np.round(255 * _srgb_to_linear(np.arange(256) / 255.0)).astype(np.uint8)  # sRGB byte -> linear byte


def _import_pyrender():
    try:
        import pyrender
    except Exception as exc:  # ImportError, OSError, or PyOpenGL's errors for a missing platform
        raise _gl_error(exc) from exc
    return pyrender


def check_renderer() -> None:
    """Start and stop a tiny offscreen renderer: raises the error :func:`render_trees` would, before long work."""
    pyrender = _import_pyrender()
    try:
        pyrender.OffscreenRenderer(viewport_width=8, viewport_height=8).delete()
    except Exception as exc:  # EGL/OSMesa context creation
        raise _gl_error(exc) from exc


# ----------------------------------------------------------------- arguments
def _collect(trees) -> list[tuple[TreeBatch, int]]:
    """``trees`` -> ``[(batch, index), ...]``, one entry per tile."""
    if isinstance(trees, TreeBatch):
        batches = [trees]
    elif isinstance(trees, (list, tuple)):
        batches = list(trees)
        for k, t in enumerate(batches):
            if not isinstance(t, TreeBatch):
                raise TypeError(f"trees[{k}] must be a TreeBatch, got {type(t).__name__}")
    else:
        raise TypeError(f"trees must be a TreeBatch or a list of TreeBatch, got {type(trees).__name__}")
    items = [(t, b) for t in batches for b in range(t.batch_size)]
    if not items:
        raise ValueError("trees must hold at least one tree, got none")
    return items


MAX_TILE = 8192  # pixels per side of one tile: within what offscreen GL buffers take


def _check_size(size) -> tuple[int, int]:
    ok = (
        isinstance(size, (tuple, list))
        and len(size) == 2
        and all(isinstance(v, (int, np.integer)) and not isinstance(v, bool) and 0 < v <= MAX_TILE for v in size)
    )
    if not ok:
        raise ValueError(f"size must be (width, height) with two ints in [1, {MAX_TILE}], got {size!r}")
    return int(size[0]), int(size[1])


def _check_background(background) -> np.ndarray:
    arr = np.asarray(background)
    if arr.shape != (3,) or arr.dtype.kind not in "iuf" or arr.min() < 0 or arr.max() > 255:
        raise ValueError(f"background must be an (r, g, b) triple of numbers in [0, 255], got {background!r}")
    return np.round(arr).astype(np.uint8)


def _grid_shape(n: int, layout: str, columns) -> tuple[int, int]:
    """``(rows, columns)`` of the tile grid."""
    if layout == "strip":
        if columns is not None and columns != n:
            raise ValueError(f"columns only applies to layout='grid'; a strip of {n} trees has {n}, got {columns!r}")
        return 1, n
    if layout != "grid":
        raise ValueError(f"layout must be 'grid' or 'strip', got {layout!r}")
    if columns is None:
        # A few trees in one row; more in a roughly square grid.
        columns = n if n <= 4 else math.ceil(math.sqrt(n))
    elif isinstance(columns, bool) or not isinstance(columns, (int, np.integer)) or columns < 1:
        raise ValueError(f"columns must be a positive int or None, got {columns!r}")
    columns = min(int(columns), n)
    return math.ceil(n / columns), columns


def _real_points(trees: TreeBatch, index: int) -> torch.Tensor:
    """The grid points of tree ``index``'s real branches, ``(M, 3)`` float64."""
    return trees.points[index][trees.mask[index]].detach().cpu().to(torch.float64).reshape(-1, 3)


MAX_TILE_TRIANGLES = 2_000_000  # more than a tile has pixels many times over: larger trees are drawn on a coarser grid


def _within_budget(trees: TreeBatch, index: int) -> TreeBatch:
    """Tree ``index`` alone, on every ``k``-th ring (and the last) and column where its tubes would have more than
    ``MAX_TILE_TRIANGLES`` triangles (at least 3 columns; a tile of a few hundred pixels shows no difference)."""
    H, W = trees.grid_size
    R = int(trees.mask[index].sum())
    k = 1
    while R * 2 * ((H - 1) // k + 1) * (W // k) > MAX_TILE_TRIANGLES and W // (k + 1) >= 3:
        k += 1
    rings = sorted(set(range(0, H, k)) | {H - 1})
    one = slice(index, index + 1)
    points = trees.points[one][:, :, rings][:, :, :, ::k][:, :, :, : W // k]
    return TreeBatch(points, trees.parent[one], trees.s[one], trees.mask[one], validate=False)


def _slot_colors(trees: TreeBatch, index: int, color_by):
    return None if color_by is None else branch_colors(trees, index, by=color_by)


def _tile_mesh(pyrender, trees: TreeBatch, index: int, color_by, centre: np.ndarray, radius: float, material):
    """Tree ``index`` as a pyrender mesh in its tile's unit sphere, straight from the grid (no trimesh on the way:
    a 2,000-branch tree has 4 million faces), smooth-shaded by the surface's own normals."""
    tubes = tube_arrays(_within_budget(trees, index), 0, colors=_slot_colors(trees, index, color_by), normals=True,
                        name=index)
    # into the unit sphere in float64 before pyrender's float32: trees far from the origin or of any size draw the same
    positions = ((tubes["vertices"] - centre) / radius).astype(np.float32)
    color = tubes["colors"]
    if color is not None:
        # Shading multiplies vertex colours in linear light, then gamma-encodes:
        # linearise so the drawn colours match the palette instead of washing out.
        color = color.copy()
        color[:, :3] = _LINEAR[color[:, :3]]
    primitive = pyrender.Primitive(positions=positions, normals=tubes["normals"].astype(np.float32), color_0=color,
                                   indices=tubes["faces"].astype(np.uint32), material=material, mode=4)  # triangles
    return pyrender.Mesh([primitive])


# -------------------------------------------------------------------- camera
def _bounding_sphere(points: Sequence[torch.Tensor]) -> tuple[np.ndarray, float]:
    """Centre (of the bounding box) and radius enclosing all ``(M_k, 3)`` point sets."""
    bounds = [p.aminmax(dim=0) for p in points]
    lo = torch.stack([b.min for b in bounds]).amin(0)
    hi = torch.stack([b.max for b in bounds]).amax(0)
    centre = 0.5 * (lo + hi)
    radius = max(float(torch.linalg.vector_norm(p - centre, dim=1).max()) for p in points)
    return centre.numpy(), radius if radius > 0 else 1.0


def _direction(elevation_deg: float, azimuth_deg: float) -> np.ndarray:
    """Unit vector from the target towards the eye; azimuth from +x towards +y, elevation above xy."""
    el, az = math.radians(elevation_deg), math.radians(azimuth_deg)
    return np.array([math.cos(el) * math.cos(az), math.cos(el) * math.sin(az), math.sin(el)])


def _look_at(eye: np.ndarray, target: np.ndarray) -> np.ndarray:
    """``(4, 4)`` camera/light pose at ``eye`` looking at ``target`` (OpenGL: looks down -z), +z up."""
    z = eye - target
    z = z / np.linalg.norm(z)
    x = np.cross([0.0, 0.0, 1.0], z)
    if np.linalg.norm(x) < 1e-8:  # looking straight up or down: any horizontal x will do
        x = np.cross([0.0, 1.0, 0.0], z)
    x = x / np.linalg.norm(x)
    pose = np.eye(4)
    pose[:3, 0], pose[:3, 1], pose[:3, 2], pose[:3, 3] = x, np.cross(z, x), z, eye
    return pose


def _camera_distance(radius: float, aspect: float) -> float:
    """Distance at which a sphere of ``radius`` fits both the vertical and horizontal field of view."""
    half_y = _YFOV / 2
    half_x = math.atan(math.tan(half_y) * aspect)
    return _MARGIN * radius / math.sin(min(half_x, half_y))


# -------------------------------------------------------------------- render
def render_trees(
    trees,
    path=None,
    size: tuple[int, int] = (640, 480),
    layout: str = "grid",
    columns: int | None = None,
    color_by: str | None = "depth",
    background=(255, 255, 255),
    shared_scale: bool = True,
    elevation_deg: float = 20.0,
    azimuth_deg: float = -90.0,
) -> np.ndarray:
    """Render trees offscreen, one tile per tree.

    Args:
        trees: a ``TreeBatch`` (every tree of it is drawn) or a list of them.
        path: if given, also write the image there as a PNG (atomically).
        size: ``(width, height)`` of one tile in pixels.
        layout: ``"grid"`` (``columns`` per row; by default all trees in one
            row up to 4, else about ``sqrt(n)``) or ``"strip"`` (one row).
        columns: tiles per row for ``layout="grid"``.
        color_by: ``"depth"``, ``"branch"`` (see
            :func:`treegen.io.mesh.branch_colors`) or ``None`` (one plain colour).
        background: ``(r, g, b)`` in ``[0, 255]``; also fills unused tiles.
        shared_scale: one camera, fitted to a sphere around all the trees, for
            every tile, so that sizes and positions compare across tiles
            (modes, geodesics); otherwise each tile is fitted to its own tree.
        elevation_deg: camera height above the horizontal plane, in degrees.
        azimuth_deg: camera direction around ``+z``, from ``+x`` towards
            ``+y``; the default ``-90`` looks from ``-y`` along ``+y``.

    Returns:
        ``(rows * height, columns * width, 3) uint8`` RGB image.

    Raises:
        RuntimeError: when no offscreen OpenGL context can be made (no EGL /
            OSMesa); the message says what to install.
    """
    items = _collect(trees)
    width, height = _check_size(size)
    bg = _check_background(background)
    rows, cols = _grid_shape(len(items), layout, columns)
    if color_by is not None and color_by not in ("depth", "branch"):
        raise ValueError(f"color_by must be 'depth', 'branch' or None, got {color_by!r}")
    if path is not None:
        path = Path(path)
        if path.suffix.lower() != ".png":
            raise ValueError(f"path must end in .png, got {str(path)!r}")

    # one tree's mesh at a time (a strip of large trees would otherwise hold all of them), framed by
    # spheres from the points alone (the end caps' centres lie inside their rings)
    points = [_real_points(t, b) for t, b in items]
    for (t, b), p in zip(items, points):
        if not len(p):
            tube_arrays(t, b)  # raises: the tree has no real branch
    spheres = [_bounding_sphere([p]) for p in points]
    if shared_scale:
        spheres = [_bounding_sphere(points)] * len(items)
    del points
    pyrender = _import_pyrender()
    try:
        renderer = pyrender.OffscreenRenderer(viewport_width=width, viewport_height=height)
    except Exception as exc:  # EGL/OSMesa context creation
        raise _gl_error(exc) from exc

    image = np.empty((rows * height, cols * width, 3), np.uint8)
    image[:] = bg
    view = _direction(elevation_deg, azimuth_deg)
    # Key light from the upper left of the camera, a weaker fill from the
    # lower right, plus ambient so no side goes black.
    key_dir = _direction(elevation_deg + 35.0, azimuth_deg - 40.0)
    fill_dir = _direction(elevation_deg - 15.0, azimuth_deg + 60.0)
    plain = None
    if color_by is None:
        plain = pyrender.MetallicRoughnessMaterial(
            baseColorFactor=[*_srgb_to_linear(np.array(_PLAIN_COLOR) / 255.0), 1.0],
            metallicFactor=0.0,
            roughnessFactor=0.8,
            alphaMode="OPAQUE",
        )
    origin = np.zeros(3)  # every tile's sphere (its own or the shared one) is now the unit sphere: one camera for all
    dist = _camera_distance(1.0, width / height)
    near = max(dist - 1.5, 1e-3 * dist)
    colored = pyrender.MetallicRoughnessMaterial(baseColorFactor=[1.0, 1.0, 1.0, 1.0], metallicFactor=0.2,
                                                 roughnessFactor=0.8, alphaMode="OPAQUE")
    try:
        for k, ((tree, b), (centre, radius)) in enumerate(zip(items, spheres)):
            scene = pyrender.Scene(bg_color=np.append(bg / 255.0, 1.0), ambient_light=np.full(3, 0.3))
            scene.add(_tile_mesh(pyrender, tree, b, color_by, centre, radius, plain or colored))
            camera = pyrender.PerspectiveCamera(yfov=_YFOV, aspectRatio=width / height, znear=near, zfar=dist + 1.5)
            scene.add(camera, pose=_look_at(dist * view, origin))
            scene.add(pyrender.DirectionalLight(intensity=3.0), pose=_look_at(key_dir, origin))
            scene.add(pyrender.DirectionalLight(intensity=1.2), pose=_look_at(fill_dir, origin))
            color, _ = renderer.render(scene)
            r, c = divmod(k, cols)
            image[r * height : (r + 1) * height, c * width : (c + 1) * width] = color[..., :3]
    finally:
        renderer.delete()

    if path is not None:
        from PIL import Image

        with atomic_write(path, "wb") as f:
            Image.fromarray(image).save(f, format="PNG")
    return image
