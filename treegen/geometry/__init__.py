"""Geometry of branch surfaces: grids, SRNF, tangent fields and their inverse.

Pure tensor functions over any leading batch dimensions, differentiable, on
any device. Nothing here imports the learning layers.
"""

from .grid import (
    cell_weights,
    d_u,
    d_v,
    grid_steps,
    interpolate_axis,
    medial_axis,
    u_edge_weights,
    v_edge_weights,
)
from .norms import srnf_inner, srnf_norm, surface_area, tangent_inner, tangent_norm
from .srnf import normals, sqrt_scaled, srnf
from .tangent import from_tangent, place_branches, surface_from_derivatives, surface_from_tangent, tangent
from .transforms import normalization, normalize, random_rotation, rotate

__all__ = [
    "cell_weights",
    "d_u",
    "d_v",
    "grid_steps",
    "interpolate_axis",
    "medial_axis",
    "u_edge_weights",
    "v_edge_weights",
    "srnf_inner",
    "srnf_norm",
    "surface_area",
    "tangent_inner",
    "tangent_norm",
    "normals",
    "sqrt_scaled",
    "srnf",
    "from_tangent",
    "place_branches",
    "surface_from_derivatives",
    "surface_from_tangent",
    "tangent",
    "normalization",
    "normalize",
    "random_rotation",
    "rotate",
]
