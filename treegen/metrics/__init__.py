"""Metrics of trees: how well a tree represents a surface, and how well two trees are registered."""

from .registration import cycle_consistency, geodesic_lengths, layout_tangent_distance
from .representation import representation_error, surface_distance

__all__ = ["cycle_consistency", "geodesic_lengths", "layout_tangent_distance", "representation_error", "surface_distance"]
