"""treegen: statistical shape analysis and generation of tree-shaped 3D objects (TreeSRNF).

Heavy or optional parts (rendering, mesh export) are imported lazily, so
``import treegen`` needs no GL library.
"""

from __future__ import annotations

from . import geometry
from .data import example_tree
from .geometry import (
    medial_axis,
    normalize,
    random_rotation,
    srnf_inner,
    srnf_norm,
    surface_area,
    tangent_inner,
    tangent_norm,
)
from .io.trees import load, save
from .geodesic import geodesic
from .karcher import karcher_mean, sequential_mean
from .registration import distance, pairwise_distances, register
from .structures import TreeBatch

__version__ = "0.1.0"


def srnf(trees):
    """SRNF of a ``TreeBatch`` (masked) or of surfaces ``(..., H, W, 3)``; see :func:`treegen.geometry.srnf`."""
    if isinstance(trees, TreeBatch):
        return trees.srnf()
    return geometry.srnf(trees)


def tangent(trees):
    """Tangent fields ``(t_u, t_v)`` of a ``TreeBatch`` (masked) or of surfaces ``(..., H, W, 3)``."""
    if isinstance(trees, TreeBatch):
        return trees.tangent()
    return geometry.tangent(trees)


def from_tangent(t_u, t_v, parent=None, s=None, mask=None, origin=None):
    """Invert tangent fields.

    With ``parent`` and ``s`` (``(B, N)``), returns a :class:`TreeBatch` whose
    children sit on their parents' medial axes; without them, returns the
    per-branch surfaces ``(..., H, W, 3)`` with base rings centred at 0.
    """
    if parent is None:
        if s is not None or mask is not None:
            raise ValueError("s and mask need parent: pass parent, s (and mask) together")
        return geometry.surface_from_tangent(t_u, t_v)
    if s is None:
        raise ValueError("s is required with parent: pass the (B, N) bifurcation parameters")
    return TreeBatch.from_tangent(t_u, t_v, parent, s, mask, origin)


_LAZY = {
    # learning layers: imported on first use, so geometry never pulls them in
    "PCAGaussian": ("models", "PCAGaussian"),
    "TreeGenerator": ("models", "TreeGenerator"),
    "TangentPCA": ("stats", "TangentPCA"),
    "tree_features": ("stats", "tree_features"),
    "features_to_tangent": ("stats", "features_to_tangent"),
    "ElasticTreeLoss": ("losses", "ElasticTreeLoss"),
    "TreeParameters": ("parameters", "TreeParameters"),
    "elastic_distance": ("losses", "elastic_distance"),
    "TreeFolderDataset": ("datasets", "TreeFolderDataset"),
    "SpeciesDataset": ("datasets", "SpeciesDataset"),
    "collate_trees": ("datasets", "collate_trees"),
    "log_trees": ("summary", "log_trees"),
}


def __getattr__(name):
    if name in _LAZY:
        import importlib

        module, attr = _LAZY[name]
        return getattr(importlib.import_module(f"{__name__}.{module}"), attr)
    if name == "render_trees":
        from .render import render_trees

        return render_trees
    if name in ("export_mesh", "tree_to_mesh"):
        from .io import mesh

        return getattr(mesh, name)
    raise AttributeError(f"module 'treegen' has no attribute {name!r}")


__all__ = [
    "TreeBatch",
    "geodesic",
    "karcher_mean",
    "sequential_mean",
    *_LAZY,
    "distance",
    "pairwise_distances",
    "register",
    "example_tree",
    "from_tangent",
    "geometry",
    "load",
    "medial_axis",
    "normalize",
    "random_rotation",
    "save",
    "srnf",
    "srnf_inner",
    "srnf_norm",
    "surface_area",
    "tangent",
    "tangent_inner",
    "tangent_norm",
]
