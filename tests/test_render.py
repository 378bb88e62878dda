"""Offscreen previews. Rendering tests skip where no EGL/OSMesa context can be made."""

from __future__ import annotations

import os
import subprocess
import sys

import numpy as np
import pytest
from PIL import Image

import torch

import treegen
from treegen.render import render_trees

TILE = (160, 120)  # (width, height)
WHITE = np.array([255, 255, 255], np.uint8)


@pytest.fixture(scope="module")
def tree():
    return treegen.example_tree(grid=(16, 12))


@pytest.fixture(scope="module")
def image(tree, tmp_path_factory):
    """One render of the example tree, written to a PNG; skips without a GL context."""
    path = tmp_path_factory.mktemp("render") / "tree.png"
    try:
        img = render_trees(tree, path=path, size=TILE)
    except RuntimeError as exc:
        import importlib.util

        # pyrender is a dependency: only a missing GL library or context may skip
        if importlib.util.find_spec("pyrender") is not None and "renderer could not start" in str(exc):
            pytest.skip(f"no offscreen OpenGL here: {exc}")
        raise
    return img, path


def branch_fraction(img: np.ndarray, background=WHITE) -> float:
    return float((img != background).any(-1).mean())


def test_png_of_requested_size(image):
    img, path = image
    assert img.shape == (TILE[1], TILE[0], 3) and img.dtype == np.uint8
    with Image.open(path) as png:
        assert png.size == TILE and png.mode == "RGB"
        np.testing.assert_array_equal(np.asarray(png), img)
    assert [p.name for p in path.parent.iterdir()] == [path.name]  # no temp file left


def test_not_blank(image):
    frac = branch_fraction(image[0])
    assert 0.01 <= frac <= 0.80, f"branch pixels: {frac:.1%}"


@pytest.mark.parametrize("scale, offset", [(1e-9, 0.0), (1.0, 1e6), (1e4, -3e5)])
def test_a_tree_draws_the_same_at_any_size_and_place(image, tree, scale, offset):
    moved = tree.with_points(tree.points.double() * scale + offset)
    img = render_trees(moved, size=TILE)
    same = (img != WHITE).any(-1) == (image[0] != WHITE).any(-1)
    assert float(same.mean()) > 0.99  # the silhouette of the unmoved tree, to a few edge pixels


def test_background_colour(image, tree):
    bg = (20, 40, 60)
    img = render_trees(tree, size=TILE, background=bg)
    assert tuple(img[0, 0]) == bg
    assert 0.01 <= branch_fraction(img, np.array(bg, np.uint8)) <= 0.80


def test_grid_and_strip(image, tree):
    trees = [tree, treegen.example_tree(grid=(16, 12), seed=1), treegen.example_tree(grid=(16, 12), depth=2)]
    w, h = TILE
    grid = render_trees(trees, size=TILE)
    assert grid.shape == (h, 3 * w, 3)
    for c in range(3):  # every tile shows a tree
        assert branch_fraction(grid[:, c * w : (c + 1) * w]) >= 0.01
    two = render_trees(trees, size=TILE, columns=2, shared_scale=False)
    assert two.shape == (2 * h, 2 * w, 3)
    assert (two[h:, w:] == WHITE).all()  # the unused fourth tile is background
    batch = treegen.TreeBatch.cat(trees)
    strip = render_trees(batch, size=TILE, layout="strip", color_by=None)
    assert strip.shape == (h, 3 * w, 3)
    with pytest.raises(ValueError, match="layout must be 'grid' or 'strip', got 'ring'"):
        render_trees(trees, size=TILE, layout="ring")


def test_depth_colours_have_several_hues(image):
    img = image[0]
    hsv = np.asarray(Image.fromarray(img).convert("HSV")).reshape(-1, 3).astype(int)
    coloured = hsv[(img.reshape(-1, 3) != WHITE).any(-1) & (hsv[:, 1] > 60)]
    hist = np.bincount(coloured[:, 0] * 12 // 256, minlength=12)  # 12 bins of 30 degrees
    assert (hist >= 0.02 * len(coloured)).sum() >= 2, f"hue histogram {hist.tolist()}"


def test_bad_arguments(tree):
    with pytest.raises(ValueError, match=r"size must be \(width, height\)"):
        render_trees(tree, size=(0, 10))
    with pytest.raises(ValueError, match=r"size must be \(width, height\) with two ints in \[1, 8192\], got \(100000, 100000\)"):
        render_trees(tree, size=(100000, 100000))  # refused before any buffer is made
    with pytest.raises(ValueError, match="color_by must be"):
        render_trees(tree, color_by="age")
    with pytest.raises(ValueError, match="path must end in .png"):
        render_trees(tree, path="tree.jpg")
    with pytest.raises(TypeError, match="trees must be a TreeBatch"):
        render_trees(tree.points)


def test_renderer_failure_message(tree, monkeypatch):
    try:
        import pyrender
    except ImportError as exc:  # (without libEGL its import fails with an ImportError, not a missing module)
        pytest.skip(f"pyrender cannot be imported here: {exc}")

    def broken(*args, **kwargs):
        raise ValueError("eglInitialize failed (simulated)")

    monkeypatch.setattr(pyrender, "OffscreenRenderer", broken)
    with pytest.raises(RuntimeError, match="EGL") as info:
        render_trees(tree, size=TILE)
    msg = str(info.value)
    assert "libegl1" in msg and "PYOPENGL_PLATFORM=osmesa" in msg
    assert "eglInitialize failed (simulated)" in msg


def test_missing_pyrender_message(tree, monkeypatch):
    monkeypatch.setitem(sys.modules, "pyrender", None)  # makes `import pyrender` raise ImportError
    with pytest.raises(RuntimeError, match="EGL with Mesa.*ModuleNotFoundError"):
        render_trees(tree, size=TILE)


def _run(code: str, **env) -> str:
    clean = {k: v for k, v in os.environ.items() if k != "PYOPENGL_PLATFORM"}
    out = subprocess.run([sys.executable, "-c", code], env={**clean, **env}, capture_output=True, text=True, check=True)
    return out.stdout.strip()


def test_import_treegen_loads_no_gl():
    code = (
        "import os, sys, treegen\n"
        "print([m for m in ('OpenGL', 'pyrender', 'treegen.render') if m in sys.modules],"
        " os.environ.get('PYOPENGL_PLATFORM'))\n"
        "treegen.render_trees\n"  # the lazy attribute imports the module, still not OpenGL
        "print([m for m in ('OpenGL', 'pyrender') if m in sys.modules], os.environ.get('PYOPENGL_PLATFORM'))\n"
    )
    assert _run(code).splitlines() == ["[] None", "[] egl"]


def test_user_platform_kept():
    code = "import os, treegen.render; print(os.environ['PYOPENGL_PLATFORM'])"
    assert _run(code, PYOPENGL_PLATFORM="osmesa") == "osmesa"


def test_a_large_tree_is_drawn_on_a_coarser_grid_that_looks_the_same(image, monkeypatch):
    """Above the triangle budget a tile's tubes use every k-th ring and column: one tree's mesh at a time, bounded."""
    import treegen.render as render

    tree = treegen.data.generate_trees("shrub", n=1, seed=2, grid=(32, 32), max_branches=24)
    full = render_trees(tree, size=(320, 320))
    monkeypatch.setattr(render, "MAX_TILE_TRIANGLES", 20_000)
    coarse_tree = render._within_budget(tree, 0)
    assert coarse_tree.grid_size == (17, 16)  # every other ring (and the last) and column: 13,056 triangles
    assert torch.equal(coarse_tree.points[0, :, -1], tree.points[0, :, -1, ::2])  # the tips are kept
    coarse = render_trees(tree, size=(320, 320))
    drawn, drawn_coarse = (full != WHITE).any(-1), (coarse != WHITE).any(-1)
    assert float((drawn == drawn_coarse).mean()) > 0.99 and float(np.abs(full / 1.0 - coarse).mean()) < 2.0
