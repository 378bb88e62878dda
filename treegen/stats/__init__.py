"""Statistics of trees in one common layout: tangent-space features and PCA.

Learning-side code: it imports :mod:`treegen.geometry`, never the reverse.
"""

from .features import (
    Layout,
    as_tree_batch,
    check_common_layout,
    feature_dim,
    features_to_tangent,
    layout_of,
    slot_energy,
    tangent_features,
    tree_features,
)
from .pca import TangentPCA, pca_svd, select_n_components

__all__ = [
    "Layout",
    "TangentPCA",
    "as_tree_batch",
    "check_common_layout",
    "feature_dim",
    "features_to_tangent",
    "layout_of",
    "pca_svd",
    "select_n_components",
    "slot_energy",
    "tangent_features",
    "tree_features",
]
