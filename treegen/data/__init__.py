"""Built-in tree data: an example tree, tube surfaces, and procedural botanical species."""

from .example import example_tree
from .species import (
    SPECIES,
    LeafParams,
    LevelParams,
    SectionParams,
    SpeciesParams,
    generate_tree,
    generate_trees,
    get_species,
    list_species,
    tree_seed,
)
from .tubes import rotation_minimizing_frames, tube_surface

__all__ = [
    "example_tree",
    "rotation_minimizing_frames",
    "tube_surface",
    "SPECIES",
    "LeafParams",
    "LevelParams",
    "SectionParams",
    "SpeciesParams",
    "generate_tree",
    "generate_trees",
    "get_species",
    "list_species",
    "tree_seed",
]
