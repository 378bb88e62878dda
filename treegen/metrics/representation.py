"""Representation accuracy: how far a tree's surfaces are from the mesh they were made from.

Distances are exact point-to-triangle distances (not point-to-sample), from
area-uniform samples of each surface to the other surface; see
:class:`treegen.io.raycast.TriangleIndex`.
"""

from __future__ import annotations

import numpy as np

__all__ = ["surface_distance", "representation_error"]


def _as_mesh(obj, name: str):
    import trimesh

    from ..structures import TreeBatch

    if isinstance(obj, TreeBatch):
        from ..io.mesh import tree_to_mesh

        return tree_to_mesh(obj, 0)
    if isinstance(obj, trimesh.Trimesh):
        if len(obj.faces) == 0:
            raise ValueError(f"{name} has no triangles")
        return obj
    from ..io.mesh_import import load_mesh

    try:
        return load_mesh(obj)
    except (TypeError, AttributeError) as exc:
        raise TypeError(f"{name} must be a trimesh.Trimesh, a TreeBatch or a mesh file, got {type(obj).__name__}") from exc


def surface_distance(mesh_a, mesh_b, samples: int = 20000, seed: int = 0) -> dict:
    """Symmetric surface-to-surface distance between two meshes.

    ``samples`` area-uniform points are drawn on each surface (seeded) and
    their exact distances to the other surface computed.

    Args:
        mesh_a, mesh_b: ``trimesh.Trimesh``, mesh files, or ``TreeBatch``
            (tree 0, as :func:`treegen.io.mesh.tree_to_mesh` makes it).
        samples: points per surface.
        seed: seed of the sampling.

    Returns:
        ``dict`` of floats: ``mean`` (mean of the two directed means),
        ``max`` (Hausdorff distance: the larger directed max),
        ``mean_a_to_b``, ``mean_b_to_a``, ``max_a_to_b``, ``max_b_to_a``,
        ``rms`` (over both sample sets).
    """
    import trimesh

    from ..io.raycast import TriangleIndex

    if int(samples) < 1:
        raise ValueError(f"samples must be >= 1, got {samples}")
    a = _as_mesh(mesh_a, "mesh_a")
    b = _as_mesh(mesh_b, "mesh_b")
    pa, _ = trimesh.sample.sample_surface(a, int(samples), seed=seed)
    pb, _ = trimesh.sample.sample_surface(b, int(samples), seed=seed + 1)
    d_ab = TriangleIndex(b.vertices, b.faces).closest(np.asarray(pa))[0]
    d_ba = TriangleIndex(a.vertices, a.faces).closest(np.asarray(pb))[0]
    return {
        "mean": 0.5 * float(d_ab.mean() + d_ba.mean()),
        "max": float(max(d_ab.max(), d_ba.max())),
        "mean_a_to_b": float(d_ab.mean()),
        "mean_b_to_a": float(d_ba.mean()),
        "max_a_to_b": float(d_ab.max()),
        "max_b_to_a": float(d_ba.max()),
        "rms": float(np.sqrt(0.5 * ((d_ab**2).mean() + (d_ba**2).mean()))),
    }


def representation_error(mesh, tree, samples: int = 20000, seed: int = 0, index: int = 0) -> dict:
    """Surface distance between a mesh and a tree, relative to the mesh's size.

    Args:
        mesh: the input ``trimesh.Trimesh`` (or a mesh file).
        tree: a ``TreeBatch``; tree ``index`` is meshed with
            :func:`treegen.io.mesh.tree_to_mesh` (closed tubes, end caps
            included).
        samples, seed: as in :func:`surface_distance`.

    Returns:
        ``dict``: every entry of :func:`surface_distance` divided by the
        diagonal of the mesh's bounding box (so ``0.01`` is 1% of the object's
        size), plus ``diagonal`` (absolute).
    """
    from ..io.mesh import tree_to_mesh
    from ..structures import TreeBatch

    if not isinstance(tree, TreeBatch):
        raise TypeError(f"tree must be a TreeBatch, got {type(tree).__name__}")
    m = _as_mesh(mesh, "mesh")
    diag = float(np.linalg.norm(m.bounds[1] - m.bounds[0]))
    if not diag > 0:
        raise ValueError(f"mesh has a zero-size bounding box, got bounds {m.bounds.tolist()}")
    d = surface_distance(m, tree_to_mesh(tree, index), samples=samples, seed=seed)
    out = {k: v / diag for k, v in d.items()}
    out["diagonal"] = diag
    return out
