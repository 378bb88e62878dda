"""Branch-pair costs: SRNF distances minimised over all cyclic shifts at once (FFT)."""

from __future__ import annotations

import math

import torch

__all__ = ["shift_costs", "srnf_sq_norms"]


def srnf_sq_norms(q: torch.Tensor) -> torch.Tensor:
    """``||q||^2`` with cell weights: ``(..., H-1, W, 3)`` -> ``(...)``."""
    H, W = q.shape[-3] + 1, q.shape[-2]
    return q.square().sum((-3, -2, -1)) * (1.0 / (H - 1)) * (2.0 * math.pi / W)


def shift_costs(q1: torch.Tensor, q2: torch.Tensor, i1=None, i2=None, sq1=None, sq2=None, chunk: int = 2048):
    """``min_k ||q1 - roll(q2, -k)||^2`` over the ``W`` shifts around ``v``, for ``P`` pairs.

    Args:
        q1, q2: SRNFs ``(N1, H-1, W, 3)``, ``(N2, H-1, W, 3)`` (``q2`` already rotated).
        i1, i2: ``(P,) int64`` branch indices of the pairs; ``None`` pairs ``q1[p]`` with ``q2[p]``.
        sq1, sq2: optional precomputed ``||q||^2`` ``(N1,)``, ``(N2,)``.

    Returns:
        ``cost (P,)`` and ``shift (P,) int64``: source point ``j + shift`` faces
        target point ``j``. All shifts come from one cross-correlation per
        pair; the spectra of each branch are computed once.
    """
    W = q1.shape[2]
    w = (1.0 / q1.shape[1]) * (2.0 * math.pi / W)
    if i1 is None:
        i1 = i2 = torch.arange(q1.shape[0], device=q1.device)
    sq1 = srnf_sq_norms(q1) if sq1 is None else sq1
    sq2 = srnf_sq_norms(q2) if sq2 is None else sq2
    f1 = torch.fft.rfft(q1, dim=2)  # (N1, R, K, 3)
    f2 = torch.fft.rfft(q2, dim=2)
    P = i1.shape[0]
    best = torch.empty(P, dtype=q1.dtype, device=q1.device)
    shift = torch.empty(P, dtype=torch.int64, device=q1.device)
    for start in range(0, P, chunk):  # bounded memory for very many pairs
        a, b = i1[start : start + chunk], i2[start : start + chunk]
        spectrum = (f1[a].conj() * f2[b]).sum((1, 3))  # (p, K)
        corr = torch.fft.irfft(spectrum, n=W, dim=1)  # corr[k] = sum_j q1[j] . q2[j + k]
        top, arg = corr.max(dim=1)
        best[start : start + chunk] = sq1[a] + sq2[b] - 2.0 * w * top
        shift[start : start + chunk] = arg
    return best.clamp(min=0), shift
