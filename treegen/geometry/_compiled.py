"""``torch.compile`` for hot elementwise kernels, with the eager code as the fallback.

A kernel is compiled once per key (grid, dtype, device, variant) the first
time :func:`treegen.runtime.use_compiled_kernels` is on; a failure to
compile (no C++ compiler on the CPU, no Triton on CUDA) is reported once and
the caller runs its eager code for that key from then on.
"""

from __future__ import annotations

import threading
import types
import warnings
from typing import Callable

import torch

_kernels: dict[tuple, Callable] = {}  # keys whose first call (the compile) has run
_failed: set[tuple] = set()
_first_calls = threading.Lock()  # one compile per key, and inductor's settings are global


def _own_code(fn: Callable, key: tuple) -> Callable:
    """A copy of ``fn`` with a code object of its own.

    torch.compile keeps its graphs, and its limit of recompiles, per code
    object: without a copy every key would share ``fn``'s few slots.
    """
    code = fn.__code__.replace(co_name=f"{fn.__name__}_{abs(hash(key)):x}")
    return types.FunctionType(code, fn.__globals__, code.co_name, fn.__defaults__, fn.__closure__)


def _root_cause(err: BaseException) -> BaseException:
    while err.__cause__ is not None:
        err = err.__cause__
    return err


def compiled_call(fn: Callable, key: tuple, args: tuple, dynamic: tuple[tuple[int, int], ...] = ()):
    """``torch.compile(fn)(*args)`` where compiled kernels are on; ``None`` where they are off or compiling failed.

    ``dynamic`` lists ``(argument, dimension)`` pairs whose size varies
    between calls, so one compiled kernel serves them all; where one of
    them is 0 or 1 (sizes that torch.compile would specialise on, compiling
    again for the next size) the caller runs eagerly. The caller checks its
    arguments first: any error from compiling or running the kernel is
    taken as "cannot compile here".
    """
    from .. import runtime

    if not runtime.compiled_kernels_enabled() or key in _failed:
        return None
    if any(args[arg].shape[dim] < 2 for arg, dim in dynamic):
        return None
    kernel = _kernels.get(key)
    if kernel is not None:
        return _run(kernel, args, dynamic)
    with _first_calls:
        if key in _failed:  # another thread failed to compile it meanwhile
            return None
        kernel = _kernels.get(key)
        if kernel is None:
            try:
                from torch._inductor import config

                kernel = torch.compile(_own_code(fn, key), dynamic=False, fullgraph=True)
                with config.patch(compile_threads=1):  # no pool of compile workers for one small kernel
                    out = _run(kernel, args, dynamic)
            except Exception as err:  # compile errors come in many types; any of them means: run eagerly
                _failed.add(key)
                cause = _root_cause(err)
                first_line = next(iter(str(cause).splitlines()), "")
                warnings.warn(
                    f"treegen: compiled kernels are unavailable ({type(cause).__name__}: {first_line}); running eagerly",
                    RuntimeWarning,
                    stacklevel=3,
                )
                return None
            _kernels[key] = kernel
            return out
    return _run(kernel, args, dynamic)


def _run(kernel: Callable, args: tuple, dynamic: tuple[tuple[int, int], ...]):
    for arg, dim in dynamic:
        torch._dynamo.mark_dynamic(args[arg], dim)
    return kernel(*args)
