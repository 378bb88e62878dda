"""Generative models of trees: the :class:`TreeGenerator` interface and :class:`PCAGaussian`."""

from .base import (
    ModelFileError,
    NotFittedError,
    TreeGenerator,
    generator_class,
    generator_classes,
)
from .pca_gaussian import PCAGaussian, truncated_normal

__all__ = [
    "ModelFileError",
    "NotFittedError",
    "PCAGaussian",
    "TreeGenerator",
    "generator_class",
    "generator_classes",
    "truncated_normal",
]
