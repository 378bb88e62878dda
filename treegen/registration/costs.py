"""Branch-pair costs: SRNF distances minimised over all cyclic shifts at once (FFT)."""

from __future__ import annotations

import math

import torch

__all__ = ["all_shift_costs", "candidate_costs", "coarse_spectra", "shift_costs", "spectra", "srnf_sq_norms"]


def srnf_sq_norms(q: torch.Tensor) -> torch.Tensor:
    """``||q||^2`` with cell weights: ``(..., H-1, W, 3)`` -> ``(...)``."""
    H, W = q.shape[-3] + 1, q.shape[-2]
    return q.square().sum((-3, -2, -1)) * (1.0 / (H - 1)) * (2.0 * math.pi / W)


def spectra(q: torch.Tensor) -> torch.Tensor:
    """Fourier coefficients around ``v`` of SRNFs ``(N, H-1, W, 3)`` -> ``(N, H-1, W//2+1, 3)`` complex.

    Rotating the SRNFs rotates their spectra (``rfft(q @ O.T) = rfft(q) @ O.T``),
    so a tree's spectra are computed once, whatever rotation is tried.
    """
    return torch.fft.rfft(q, dim=2)


def coarse_spectra(spec: torch.Tensor, rings: int = 4, harmonics: int = 6) -> torch.Tensor:
    """Low-pass spectra for cheap candidate costs: rings averaged in groups of ``rings``, harmonics up to ``harmonics``.

    ``(N, R, K, 3)`` -> ``(N, ceil(R / rings), harmonics + 1, 3)``, scaled so that
    ``||.||^2`` sums match the full spectra's for fields that are smooth along ``u``.
    """
    N, R, K, C = spec.shape
    pad = (-R) % rings
    s = spec[:, :, : harmonics + 1]
    if pad:
        s = torch.cat([s, s[:, -1:].expand(N, pad, *s.shape[2:])], 1)
    return s.reshape(N, -1, rings, s.shape[2], C).mean(2) * math.sqrt(rings)


def candidate_costs(c1: torch.Tensor, c2: torch.Tensor, i1, i2, sq1, sq2, W: int, chunk: int = 16384) -> torch.Tensor:
    """Approximate :func:`shift_costs` from :func:`coarse_spectra`, for pruning candidate pairs: ``(P,)``."""
    R = c1.shape[1]
    w = (1.0 / (R * 4)) * (2.0 * math.pi / W)
    out = torch.empty(i1.shape[0], dtype=sq1.dtype, device=sq1.device)
    for start in range(0, i1.shape[0], chunk):
        a, b = i1[start : start + chunk], i2[start : start + chunk]
        spectrum = (c1[a].conj() * c2[b]).sum((1, 3))
        corr = torch.fft.irfft(spectrum, n=W, dim=1)
        out[start : start + chunk] = sq1[a] + sq2[b] - 2.0 * w * corr.amax(1)
    return out.clamp(min=0)


def shift_costs(f1: torch.Tensor, f2: torch.Tensor, i1, i2, sq1: torch.Tensor, sq2: torch.Tensor, W: int, chunk: int = 4096):
    """``min_k ||q1 - roll(q2, -k)||^2`` over the ``W`` shifts around ``v``, for ``P`` pairs.

    Args:
        f1, f2: spectra (:func:`spectra`) of the two trees' SRNFs, ``f2`` already rotated.
        i1, i2: ``(P,) int64`` branch indices of the pairs.
        sq1, sq2: ``||q||^2`` of every branch, ``(N1,)``, ``(N2,)``.
        W: points around each ring.

    Returns:
        ``cost (P,)`` and ``shift (P,) int64``: source point ``j + shift`` faces
        target point ``j``. All shifts come from one cross-correlation per pair.
    """
    w = (1.0 / f1.shape[1]) * (2.0 * math.pi / W)
    P = i1.shape[0]
    best = torch.empty(P, dtype=sq1.dtype, device=sq1.device)
    shift = torch.empty(P, dtype=torch.int64, device=sq1.device)
    for start in range(0, P, chunk):  # bounded memory for very many pairs
        a, b = i1[start : start + chunk], i2[start : start + chunk]
        spectrum = (f1[a].conj() * f2[b]).sum((1, 3))  # (p, K)
        best[start : start + chunk], shift[start : start + chunk] = _best_shift(spectrum, sq1[a] + sq2[b], w, W)
    return best.clamp(min=0), shift


def _best_shift(spectrum: torch.Tensor, sq: torch.Tensor, w: float, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """``sq - 2 w max_k corr[k]`` and its ``k``, from cross-spectra ``(..., K)``.

    ``corr[k] = sum_j q1[j] . q2[j + k]``: one inverse transform gives every shift.
    """
    top, arg = torch.fft.irfft(spectrum, n=W, dim=-1).max(dim=-1)
    return sq - 2.0 * w * top, arg


def all_shift_costs(f1: torch.Tensor, f2: torch.Tensor, sq1: torch.Tensor, sq2: torch.Tensor, W: int, chunk: int = 256):
    """:func:`shift_costs` of every pair of ``f1 (N1, ...)`` and ``f2 (N2, ...)``: ``cost, shift (N1, N2)``.

    The cross-spectra of all pairs are one complex matrix product per
    harmonic, rather than a product of two gathered copies per pair.
    """
    N1, R, K, C = f1.shape
    N2 = f2.shape[0]
    w = (1.0 / R) * (2.0 * math.pi / W)
    right = f2.permute(2, 1, 3, 0).reshape(K, R * C, N2)  # (K, R C, N2)
    best = sq1.new_empty(N1, N2)
    shift = torch.empty(N1, N2, dtype=torch.int64, device=sq1.device)
    for start in range(0, N1, chunk):  # bounded memory for very wide levels
        rows = slice(start, min(N1, start + chunk))
        left = f1[rows].conj().permute(2, 0, 1, 3).reshape(K, -1, R * C)  # (K, n, R C)
        spectrum = torch.bmm(left, right).permute(1, 2, 0)  # (n, N2, K)
        best[rows], shift[rows] = _best_shift(spectrum, sq1[rows, None] + sq2[None, :], w, W)
    return best.clamp(min=0), shift
