"""Run a per-grid kernel over many branches in cache-sized blocks.

Elementwise kernels over tens of thousands of grids are limited by memory
traffic: every intermediate is a fresh allocation far larger than the
caches. Without autograd the branches are processed in blocks of ``BLOCK``
grids, each result written straight into one preallocated output; with
autograd (or off the CPU) the kernel runs on the whole batch at once.

Kernels work in the *plane* layout ``(3, n, ...)`` (coordinates first),
where cross products and norms are plain elementwise work on contiguous
planes; :func:`blockwise` returns results in the usual ``(..., 3)`` layout.
"""

from __future__ import annotations

from typing import Callable

import torch

BLOCK = 128


def planes(x: torch.Tensor) -> torch.Tensor:
    """``(..., 3)`` -> contiguous ``(3, ...)``."""
    return x.movedim(-1, 0).contiguous()


def blockwise(kernel: Callable, *grids: torch.Tensor, block: int = BLOCK):
    """Apply ``kernel`` to grids ``(..., R, C, 3)`` sharing a leading shape.

    ``kernel`` takes ``(n, R, C, 3)`` tensors and returns a tuple of
    plane-layout tensors ``(3, n, ...)``. Returns them as ``(..., ..., 3)``
    with the inputs' leading shape.
    """
    lead = grids[0].shape[:-3]
    n = 1
    for d in lead:
        n *= d
    flat = [g.reshape(n, *g.shape[-3:]) for g in grids]
    needs_grad = torch.is_grad_enabled() and any(g.requires_grad for g in grids)
    if n <= block or needs_grad or grids[0].device.type != "cpu":
        outs = [o.movedim(0, -1).contiguous() for o in kernel(*flat)]
    else:
        outs = None
        for start in range(0, n, block):
            res = kernel(*(f[start : start + block] for f in flat))
            if outs is None:
                outs = [r.new_empty((n, *r.shape[2:], 3)) for r in res]
            for o, r in zip(outs, res):
                o[start : start + block].copy_(r.movedim(0, -1))
    return tuple(o.reshape(*lead, *o.shape[1:]) for o in outs)
