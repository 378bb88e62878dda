"""Process-level settings for CPU throughput.

On glibc, large tensors are served by ``mmap`` and handed back to the kernel
as soon as they are freed, and the heap is trimmed eagerly: every batch then
page-faults its memory afresh, which on virtual machines costs more than the
arithmetic. :func:`tune_allocator` keeps freed memory in the process for
reuse. The ``treegen`` command line and the benchmark scripts call it; call
it yourself at the start of a long-running job. It changes nothing else.

:func:`use_compiled_kernels` compiles the sampler's hot path (a native
kernel on the CPU, ``torch.compile`` elsewhere), for large generation jobs.
"""

from __future__ import annotations

import contextlib
import ctypes
import ctypes.util
import os
import sys

__all__ = [
    "tune_allocator",
    "torch_threads",
    "use_compiled_kernels",
    "compiled_kernels_enabled",
    "add_allocator_option",
    "apply_allocator_option",
]


def _env_flag(value: str | None) -> bool:
    """An environment switch: unset, empty, ``0``, ``false``, ``no`` and ``off`` are off; anything else is on."""
    return (value or "").strip().lower() not in ("", "0", "false", "no", "off")


_compiled_kernels = _env_flag(os.environ.get("TREEGEN_COMPILE"))

_M_TRIM_THRESHOLD = -1
_M_MMAP_THRESHOLD = -3


def tune_allocator(keep_bytes: int = 2**31 - 1) -> bool:
    """Let glibc's ``malloc`` serve and keep up to ``keep_bytes`` of memory for reuse.

    Sets ``M_MMAP_THRESHOLD`` (allocations below ``keep_bytes`` come from the
    reusable heap, not from ``mmap``) and ``M_TRIM_THRESHOLD`` (free heap kept
    before returning it to the system). The default, just under 2 GiB (the
    largest value glibc takes), covers a ``sample(1000)`` of 100-branch trees
    (1.2 GB), so a loop of such calls writes into warm pages. Returns ``True``
    when applied, ``False`` where the C library is not glibc (nothing is
    changed there).
    """
    if not sys.platform.startswith("linux"):
        return False
    name = ctypes.util.find_library("c")
    try:
        libc = ctypes.CDLL(name or "libc.so.6")
        mallopt = libc.mallopt
    except (OSError, AttributeError):
        return False
    mallopt.argtypes = [ctypes.c_int, ctypes.c_int]
    keep = int(min(keep_bytes, 2**31 - 1))
    ok = mallopt(_M_MMAP_THRESHOLD, keep) == 1
    ok = (mallopt(_M_TRIM_THRESHOLD, keep) == 1) and ok
    return ok


@contextlib.contextmanager
def torch_threads(n: int | None):
    """Run a block with ``n`` intra-op threads (``None``: unchanged), restoring the setting after.

    Registration works on many small tensors, where a second thread only adds
    synchronisation, and on a loaded machine each parallel region can wait a
    whole scheduler slice for it (ten times slower seen here); such stages
    run on one thread.
    """
    import torch

    if n is None:
        yield
        return
    before = torch.get_num_threads()
    torch.set_num_threads(max(1, int(n)))
    try:
        yield
    finally:
        torch.set_num_threads(before)


def use_compiled_kernels(enabled: bool = True) -> None:
    """Compile the hot path of tree decoding (``True``) or run it in plain torch operations (``False``).

    With it, :meth:`treegen.PCAGaussian.sample` and ``decode``:

    - for float32 on the CPU, invert the decoded tangent fields with a native
      kernel (:mod:`treegen.geometry._native`), built once per grid and CPU
      with the system C compiler (``CC``, else ``cc``) and cached in
      ``TREEGEN_CACHE_DIR`` or ``~/.cache/treegen``: about twice the trees
      per second on 100-branch trees (``scripts/bench_generation_pca.py``);
    - elsewhere, square the fields and build the normal equations'
      right-hand side in one ``torch.compile`` kernel (5-10% faster; a few
      seconds of compiling per grid, dtype and device in each process, with
      Triton on CUDA).

    Where a compiler is missing or fails, treegen warns once and takes the
    next path. Results equal the plain ones to float rounding (so with
    ``min_branch_fraction`` a branch whose energy lies right at the
    threshold may be kept on one path and dropped on the other). Off by default;
    ``TREEGEN_COMPILE`` in the environment turns it on at import for any
    value but empty, ``0``, ``false``, ``no`` or ``off``.
    """
    if not isinstance(enabled, bool):
        raise TypeError(f"enabled must be a bool, got {type(enabled).__name__}")
    global _compiled_kernels
    _compiled_kernels = enabled


def compiled_kernels_enabled() -> bool:
    """Whether :func:`use_compiled_kernels` is on."""
    return _compiled_kernels


def add_allocator_option(parser) -> None:
    """``--allocator tuned|default`` for benchmark scripts; see :func:`apply_allocator_option`."""
    parser.add_argument("--allocator", default="tuned", choices=["tuned", "default"],
                        help="tuned: treegen.runtime.tune_allocator(), as the treegen CLI does")


def apply_allocator_option(args) -> None:
    if args.allocator == "tuned":
        tune_allocator()
