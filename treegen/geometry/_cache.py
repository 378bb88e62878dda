"""A cache for constant tensors (weights, solver matrices) keyed by grid, dtype and device."""

from __future__ import annotations

import functools

import torch


def tensor_cache(maxsize: int):
    """``functools.lru_cache`` for functions that build constant tensors.

    The tensors are built outside inference mode and without autograd,
    whatever the first caller's mode: a tensor cached under
    ``torch.inference_mode()`` could never again be saved for backward.
    """

    def wrap(build):
        @functools.lru_cache(maxsize=maxsize)
        @functools.wraps(build)
        def cached(*args):
            with torch.inference_mode(False), torch.no_grad():
                return build(*args)

        return cached

    return wrap
