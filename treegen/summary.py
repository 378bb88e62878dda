"""Trees into tensorboard: meshes for the 3D view and a rendered preview, in one call.

    from torch.utils.tensorboard import SummaryWriter
    writer = SummaryWriter("runs/exp")
    treegen.log_trees(writer, "samples", model.sample(4), step)

Rendering (pyrender, offscreen) and the mesh conversion (trimesh) are
imported on first use.
"""

from __future__ import annotations

import warnings

import numpy as np

from ._checks import check_int
from .structures import TreeBatch

__all__ = ["log_trees"]


def log_trees(
    writer,
    tag: str,
    trees: TreeBatch,
    step: int | None = None,
    max_trees: int = 4,
    meshes: bool = True,
    image: bool = True,
    size: tuple[int, int] = (320, 320),
    color_by: str = "depth",
) -> None:
    """Write the first ``max_trees`` trees of ``trees`` to a tensorboard ``SummaryWriter``.

    Args:
        writer: a ``torch.utils.tensorboard.SummaryWriter`` (anything with its
            ``add_mesh`` and ``add_image``).
        tag: the name they appear under: meshes as ``tag/mesh_<i>``, the
            preview as ``tag/preview``.
        trees: a ``TreeBatch``.
        step: the global step.
        max_trees: at most this many trees are written.
        meshes: write each tree as a mesh (``add_mesh``: one closed tube per real
            branch, vertex colours by ``color_by``).
        image: write one rendered image of them side by side, on a shared scale
            (``add_image``); where no offscreen renderer is available it is left
            out with a warning, so a training loop does not stop for a picture.
        size: ``(width, height)`` of each tree's tile in the image.
        color_by: ``"depth"`` or ``"branch"`` (see :func:`treegen.io.mesh.branch_colors`).
    """
    if not isinstance(trees, TreeBatch):
        raise TypeError(f"trees must be a TreeBatch, got {type(trees).__name__}")
    if not isinstance(tag, str) or not tag:
        raise ValueError(f"tag must be a non-empty string, got {tag!r}")
    check_int("max_trees", max_trees, 1)
    for name in ("add_mesh", "add_image"):
        if not callable(getattr(writer, name, None)):
            raise TypeError(f"writer must be a tensorboard SummaryWriter (with {name}), got {type(writer).__name__}")
    shown = trees.detach().cpu()[: min(max_trees, trees.batch_size)]
    if meshes:
        from .io.mesh import tree_to_mesh

        for i in range(shown.batch_size):
            mesh = tree_to_mesh(shown, i, colors=color_by)
            vertices = np.asarray(mesh.vertices, dtype=np.float32)[None]
            faces = np.asarray(mesh.faces, dtype=np.int32)[None]
            colors = np.asarray(mesh.visual.vertex_colors)[None, :, :3]
            writer.add_mesh(f"{tag}/mesh_{i}", vertices=vertices, colors=colors, faces=faces, global_step=step)
    if image:
        from .render import render_trees

        try:
            img = render_trees(shown, size=size, layout="strip", color_by=color_by)
        except RuntimeError as exc:  # no offscreen OpenGL here
            warnings.warn(f"treegen.log_trees: no preview image for {tag!r} ({exc})", RuntimeWarning, stacklevel=2)
            return
        writer.add_image(f"{tag}/preview", img, global_step=step, dataformats="HWC")
