"""Built-in tree data."""

from .example import example_tree
from .tubes import rotation_minimizing_frames, tube_surface

__all__ = ["example_tree", "rotation_minimizing_frames", "tube_surface"]
