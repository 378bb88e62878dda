"""How close generated trees are to real ones: the two-sample measures of 3D generative modelling.

- :func:`ks_distance`: the two-sample Kolmogorov-Smirnov distance of one
  per-tree statistic (see :mod:`treegen.metrics.shape`), 0 for equal
  empirical distributions, 1 for disjoint ones;
- :func:`set_distances`: from distances between a generated set ``S`` and a
  reference set ``R`` (held-out trees): minimum matching distance (MMD, the
  mean over ``R`` of the distance to the nearest generated tree: lower is
  closer), coverage (COV, the share of ``R`` that is the nearest reference
  of some generated tree: higher covers more of the data) and the
  1-nearest-neighbour accuracy (1-NNA, the leave-one-out accuracy of a
  1-NN classifier telling ``S`` from ``R``: 0.5 when they cannot be told
  apart, 1 when every tree's neighbour is of its own set).

Distances are any metric; treegen uses the tangent-space distance of trees
in one common layout (feature vectors, :mod:`treegen.stats.features`).
"""

from __future__ import annotations

import numpy as np
import torch

__all__ = ["ks_distance", "set_distances"]


def ks_distance(a, b) -> float:
    """Two-sample Kolmogorov-Smirnov distance ``sup_x |F_a(x) - F_b(x)|`` of two 1-D samples."""
    a = np.sort(np.asarray(a, dtype=np.float64).ravel())
    b = np.sort(np.asarray(b, dtype=np.float64).ravel())
    if not len(a) or not len(b):
        raise ValueError(f"both samples must be non-empty, got {len(a)} and {len(b)} values")
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        raise ValueError("samples must be finite")
    x = np.concatenate([a, b])
    fa = np.searchsorted(a, x, side="right") / len(a)
    fb = np.searchsorted(b, x, side="right") / len(b)
    return float(np.abs(fa - fb).max())


def set_distances(d_sr: torch.Tensor, d_ss: torch.Tensor, d_rr: torch.Tensor) -> dict[str, float]:
    """MMD, COV and 1-NNA of a generated set ``S`` against a reference set ``R``.

    Args:
        d_sr: ``(S, R)`` distances from each generated to each reference tree.
        d_ss: ``(S, S)`` and d_rr: ``(R, R)`` distances within each set (the
            diagonal is ignored).

    Returns:
        ``{"mmd", "cov", "1nna", "1nna_generated", "1nna_reference"}``: the
        last two are the accuracies on each set (their mean is ``"1nna"``).
    """
    d_sr, d_ss, d_rr = (torch.as_tensor(x, dtype=torch.float64) for x in (d_sr, d_ss, d_rr))
    S, R = d_sr.shape
    if d_ss.shape != (S, S) or d_rr.shape != (R, R):
        raise ValueError(f"d_ss and d_rr must be ({S}, {S}) and ({R}, {R}) for d_sr of shape {(S, R)}, "
                         f"got {tuple(d_ss.shape)} and {tuple(d_rr.shape)}")
    if S < 2 or R < 2:
        raise ValueError(f"both sets need at least 2 trees, got S = {S} and R = {R}")
    mmd = float(d_sr.amin(0).mean())
    cov = len(torch.unique(d_sr.argmin(1))) / R
    inf = torch.tensor(float("inf"), dtype=torch.float64)
    own_s = d_ss.clone().fill_diagonal_(inf).amin(1)
    own_r = d_rr.clone().fill_diagonal_(inf).amin(1)
    right_s = (own_s < d_sr.amin(1)).double().mean()  # a generated tree whose neighbour is generated
    right_r = (own_r < d_sr.amin(0)).double().mean()
    return {"mmd": mmd, "cov": cov, "1nna": float((right_s * S + right_r * R) / (S + R)),
            "1nna_generated": float(right_s), "1nna_reference": float(right_r)}
