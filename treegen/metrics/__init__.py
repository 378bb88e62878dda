"""Metrics of trees: how well a tree represents a surface."""

from .representation import representation_error, surface_distance

__all__ = ["representation_error", "surface_distance"]
