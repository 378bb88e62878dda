"""Collection-level work at scale: backends, memory-mapped distance matrices, checkpoints.

* :func:`get_backend` (``"inprocess"``, ``"processes"``, ``"dask"``) and
  :meth:`Backend.map`: one function over many items, results in order and
  independent of the backend;
* :func:`distance_matrix`: an ``n x n`` matrix in a ``.npy`` file, filled
  block by block and resumable after a crash;
* :class:`Checkpoint`: atomic, pickle-free snapshots of an iterative
  computation's state.

See ``docs/scaling.md``.
"""

from .backends import (
    BACKENDS,
    Backend,
    DaskBackend,
    InProcessBackend,
    ProcessBackend,
    available_cpus,
    get_backend,
    single_threaded,
    split_trees,
    using_backend,
)
from .checkpoint import Checkpoint, CheckpointError
from .matrix import distance_matrix, matrix_progress

__all__ = [
    "BACKENDS",
    "Backend",
    "Checkpoint",
    "CheckpointError",
    "DaskBackend",
    "InProcessBackend",
    "ProcessBackend",
    "available_cpus",
    "distance_matrix",
    "get_backend",
    "matrix_progress",
    "single_threaded",
    "split_trees",
    "using_backend",
]
