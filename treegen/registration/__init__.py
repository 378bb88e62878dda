"""Registration of trees: rotation, shifts, local reparameterisations, branch matching, correspondences."""

from .distance import distance, pairwise_distances
from .reparam import ReparamBasis
from .register import RegistrationResult, register, register_pairs

__all__ = ["ReparamBasis", "RegistrationResult", "distance", "pairwise_distances", "register", "register_pairs"]
