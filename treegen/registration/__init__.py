"""Registration of trees: rotation, shifts, local reparameterisations, branch matching, correspondences."""

from .reparam import ReparamBasis
from .register import RegistrationResult, register, register_pairs

__all__ = ["ReparamBasis", "RegistrationResult", "register", "register_pairs"]
