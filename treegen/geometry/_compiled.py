"""``torch.compile`` for hot elementwise kernels, with the eager code as the fallback.

A kernel is compiled once per key (grid, dtype, device, variant) the first
time :func:`treegen.runtime.use_compiled_kernels` is on; a failure to
compile (no C++ compiler, an unsupported backend) is reported once and the
caller runs its eager code from then on.
"""

from __future__ import annotations

import warnings
from typing import Callable

import torch

_kernels: dict[tuple, Callable] = {}
_failed: set[tuple] = set()


def compiled_call(fn: Callable, key: tuple, args: tuple, dynamic: tuple[tuple[int, int], ...] = ()):
    """``torch.compile(fn)(*args)`` where compiled kernels are on; ``None`` where they are off or compiling failed.

    ``dynamic`` lists ``(argument, dimension)`` pairs whose size varies
    between calls, so one compiled kernel serves them all; where one of
    them is 0 or 1 (sizes that torch.compile would specialise on, compiling
    again for the next size) the caller runs eagerly.
    """
    from .. import runtime

    if not runtime.compiled_kernels_enabled() or key in _failed:
        return None
    if any(args[arg].shape[dim] < 2 for arg, dim in dynamic):
        return None
    kernel = _kernels.get(key)
    if kernel is None:
        kernel = _kernels[key] = torch.compile(fn, dynamic=False, fullgraph=True)
    for arg, dim in dynamic:
        torch._dynamo.mark_dynamic(args[arg], dim)
    try:
        from torch._inductor import config

        with config.patch(compile_threads=1):  # no pool of compile workers for one small kernel
            return kernel(*args)
    except Exception as err:  # compile errors come in many types; any of them means: run eagerly
        _failed.add(key)
        _kernels.pop(key, None)
        first_line = next(iter(str(err).splitlines()), "")
        warnings.warn(
            f"treegen: compiled kernels are unavailable ({type(err).__name__}: {first_line}); running eagerly",
            RuntimeWarning,
            stacklevel=3,
        )
        return None
