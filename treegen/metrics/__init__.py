"""Metrics of trees: validity, shape statistics, representation and registration quality, generation fidelity."""

from .generation import ks_distance, set_distances
from .registration import cycle_consistency, geodesic_lengths, layout_tangent_distance
from .representation import representation_error, surface_distance
from .shape import TREE_STATISTICS, branch_lengths, branch_radii, tree_statistics
from .validity import DEFAULT_GROUND, DEFAULT_MIN_LENGTH, ValidityReport, branch_volumes, tree_validity

__all__ = [
    "DEFAULT_GROUND",
    "DEFAULT_MIN_LENGTH",
    "TREE_STATISTICS",
    "ValidityReport",
    "branch_lengths",
    "branch_radii",
    "branch_volumes",
    "cycle_consistency",
    "geodesic_lengths",
    "ks_distance",
    "layout_tangent_distance",
    "representation_error",
    "set_distances",
    "surface_distance",
    "tree_statistics",
    "tree_validity",
]
