"""The sampler's inversion as a native kernel, built on first use with the system's C compiler.

With :func:`treegen.runtime.use_compiled_kernels` on, float32 trees on the
CPU are inverted by ``_ring_inverse.c``: each branch's decoded tangent
fields are squared, solved, placed and written while in cache, where the
torch path passes each block of branches through memory a dozen times. The
library is built once per grid and CPU (``cc -O3 -march=native``, OpenMP
where the compiler has it) into a cache folder (:func:`cache_dir`), written
atomically, and loaded with ``ctypes``; later processes load it at once.
Where no compiler works, treegen warns once and the caller runs its torch path."""

from __future__ import annotations

import ctypes
import hashlib
import os
import platform
import shlex
import shutil
import subprocess
import tempfile
import threading
import warnings
from pathlib import Path

import torch

from .._atomic import make_folder
from ._cache import tensor_cache
from .grid import grid_steps

_SOURCE = Path(__file__).with_name("_ring_inverse.c")
_libraries: dict[tuple[int, int], ctypes.CDLL | None] = {}
_building = threading.Lock()

_P, _I = ctypes.c_void_p, ctypes.c_int64
_ARGTYPES = [_P, _P, _P, _P, _P, _I, _I, _I, _I, _P, _P, _P, _P, _P, ctypes.c_float, _I, _P, _I, _I, _P, _I, _I, _P, _P, _P, _I,
             _P, _P, ctypes.c_int]


def cache_dir() -> Path:
    """Where built kernels are kept: ``TREEGEN_CACHE_DIR``, else ``$XDG_CACHE_HOME/treegen`` or ``~/.cache/treegen``."""
    env = os.environ.get("TREEGEN_CACHE_DIR")
    if env:
        return Path(env)
    base = os.environ.get("XDG_CACHE_HOME") or os.path.join(os.path.expanduser("~"), ".cache")
    return Path(base) / "treegen"


def _cpu_signature() -> str | None:
    """The CPU's model and feature flags (a ``-march=native`` build runs only where they match); ``None`` where unknown."""
    try:
        with open("/proc/cpuinfo") as f:
            info = [line for line in f if line.startswith(("model name", "flags", "Features", "CPU part"))]
    except OSError:
        return None
    return "".join(sorted(set(info))) or None


def _compiler() -> list[str] | None:
    """The C compiler's command: ``CC`` (which may carry arguments, e.g. ``ccache gcc``), else ``cc``, ``gcc`` or ``clang``."""
    cc = shlex.split(os.environ.get("CC") or "")
    if cc:
        return cc
    found = next((c for c in ("cc", "gcc", "clang") if shutil.which(c)), None)
    return None if found is None else [found]


def _flag_sets() -> list[list[str]]:
    """Compiler flags, best first: native vector width and OpenMP, then plainer builds.

    ``-march=native`` only where the CPU can be told apart in the cache key
    (a build for another CPU in a shared cache could stop on an illegal instruction).
    """
    common = ["-O3", "-fno-math-errno", "-shared", "-fPIC"]
    native = []
    if _cpu_signature() is not None:
        native = ["-march=native"] + (["-mprefer-vector-width=512"] if platform.machine() in ("x86_64", "AMD64") else [])
    sets = [common + native + ["-fopenmp"], common + native, common]
    return [f for i, f in enumerate(sets) if f not in sets[:i]]


def _umask() -> int:
    """The process's umask, read without changing it (Linux); 0o022 where it cannot be read."""
    try:
        with open("/proc/self/status") as f:
            return next(int(line.split()[1], 8) for line in f if line.startswith("Umask:"))
    except (OSError, StopIteration, ValueError, IndexError):
        return 0o022


def _build(H: int, W: int, reuse: bool = True) -> Path:
    """Compile the kernel for an ``H x W`` grid into the cache (atomically); returns the library's path.

    The file name carries a hash of everything the build depends on (source,
    compiler, its version, flags, CPU, grid), so a cached library is used
    only where it was built the same way. A build that compiles but does not
    load (say, an OpenMP runtime the loader cannot find) tries the next
    flags; ``reuse=False`` builds again over a cached library that does not
    load in this process.
    """
    cc = _compiler()
    if cc is None:
        raise RuntimeError("no C compiler found (set CC)")
    version = subprocess.run([*cc, "--version"], capture_output=True, text=True, timeout=60).stdout
    flag_sets = _flag_sets()
    parts = [_SOURCE.read_bytes(), repr(cc), version, repr(flag_sets), _cpu_signature() or platform.machine(), f"{H}x{W}"]
    key = hashlib.sha256(b"\0".join(p if isinstance(p, bytes) else p.encode() for p in parts)).hexdigest()[:16]
    folder = cache_dir()
    path = folder / f"ring_inverse_{H}x{W}_{key}.so"
    if reuse and path.exists():
        return path
    make_folder(folder)  # (a file in the way is named in the warning)
    error = ""
    for flags in flag_sets:
        fd, tmp = tempfile.mkstemp(prefix=path.stem, suffix=".so.tmp", dir=folder)
        os.close(fd)
        try:
            cmd = [*cc, *flags, f"-DGH={H}", f"-DGW={W}", "-o", tmp, str(_SOURCE), "-lm"]
            done = subprocess.run(cmd, capture_output=True, text=True, timeout=300)
            if done.returncode != 0:
                error = next(iter(done.stderr.strip().splitlines()), f"exit status {done.returncode}")
                continue
            try:
                ctypes.CDLL(tmp).treegen_ring_invert
            except (OSError, AttributeError) as err:
                error = f"the library built with {' '.join(flags)} does not load: {err}"
                continue
            os.chmod(tmp, 0o755 & ~_umask())  # mkstemp's 0600 would keep other users of a shared cache out
            os.replace(tmp, path)
            return path
        finally:
            if os.path.exists(tmp):
                os.unlink(tmp)
    raise RuntimeError(f"{' '.join(cc)} failed to build the kernel: {error}")


def _library(H: int, W: int) -> ctypes.CDLL | None:
    """The loaded kernel for an ``H x W`` grid, built on first use; ``None`` (after one warning) where it cannot be."""
    key = (H, W)
    if key in _libraries:
        return _libraries[key]
    with _building:
        if key not in _libraries:
            try:
                try:
                    lib = ctypes.CDLL(str(_build(H, W)))
                except OSError:  # cached by a process that could load it: build again for this one
                    lib = ctypes.CDLL(str(_build(H, W, reuse=False)))
                lib.treegen_ring_invert.argtypes = _ARGTYPES
                lib.treegen_ring_invert.restype = ctypes.c_int
            except Exception as err:  # no compiler, a failed build, an unloadable library: all mean "not here"
                lib = None
                warnings.warn(
                    f"treegen: the native sampling kernel is unavailable ({type(err).__name__}: {err}); "
                    "using the torch path",
                    RuntimeWarning,
                    stacklevel=4,
                )
            _libraries[key] = lib
    return _libraries[key]


@tensor_cache(8)
def _factors(H: int, W: int) -> dict[str, torch.Tensor]:
    """The kernel's matrices, float32, rings padded to whole vectors of 16.

    ``fwd (W, WP)`` and ``back (W, WP)``: the orthonormal ring transform
    ``U`` of :func:`treegen.geometry.tangent._ring_solver` and its inverse;
    ``lower``, ``pivot_inv``, ``upper (H, WP)``: the LU factors of each
    frequency's tridiagonal system ``L_u + lam_m C`` (the constant mode with
    ring 0 pinned, as there); ``u00`` the constant mode's value.
    """
    from .tangent import _forward_difference, _fourier_modes, _trapezoid

    f64 = torch.float64
    du, dv = grid_steps(H, W)
    lam, U = _fourier_modes(W, dv)
    Lu = _forward_difference(H, du).T @ _forward_difference(H, du)
    diag = torch.diagonal(Lu)[:, None] + lam[None, :] * _trapezoid(H)[:, None]  # (H, W)
    off = torch.diagonal(Lu, 1)[:, None].repeat(1, W)  # (H-1, W): couples rings h and h+1
    diag[0, 0], off[0, 0] = 1.0, 0.0  # constant mode: ring 0 decoupled, then zeroed
    pivot = torch.empty(H, W, dtype=f64)
    lower = torch.zeros(H, W, dtype=f64)
    pivot[0] = diag[0]
    for h in range(1, H):  # Thomas elimination, once per grid
        lower[h] = off[h - 1] / pivot[h - 1]
        pivot[h] = diag[h] - lower[h] * off[h - 1]
    pivot_inv = 1.0 / pivot
    pivot_inv[0, 0] = 0.0
    upper = torch.zeros(H, W, dtype=f64)
    upper[:-1] = off
    WP = -(-W // 16) * 16

    def padded(x: torch.Tensor) -> torch.Tensor:
        return torch.nn.functional.pad(x, (0, WP - W)).to(torch.float32).contiguous()

    mats = {"fwd": padded(U), "back": padded(U.T), "lower": padded(lower), "pivot_inv": padded(pivot_inv), "upper": padded(upper)}
    mats["u00"] = U[0, 0]
    return mats


def native_ring_inverse(
    H: int, W: int, dtype: torch.dtype, device: torch.device, row_factor: torch.Tensor, row_energy: torch.Tensor | None
):
    """The native inversion for this grid, dtype and device, or ``None`` where the caller must use its torch path.

    ``row_factor (2H-1,)``: each ring-major row's factor, so that
    ``row_factor[r] * t |t|`` are the scaled differences of
    :func:`treegen.geometry.tangent.ring_spectrum` (rows ``0 .. H-2`` the
    u-edges, then the rings); ``row_energy (2H-1,)`` or ``None``: the
    weight of each row's ``sum |t|^2`` in the tangent energy.

    Returns a function ``invert(t_u, t_v, mean_u, mean_v, slots, points, axes, trees, shift, energy,
    target=None, measures=None)``:

    - ``t_u (T, c, H-1, W, 3)`` and ``t_v (T, c, H, W, 3)``, contiguous, plus
      ``mean_u (c, H-1, W, 3)`` and ``mean_v (c, H, W, 3)``: the tangent
      fields of ``T`` trees in the slots ``slots`` (a slice of ``c``);
    - ``points (B, N, H, W, 3)`` and ``axes (B, N, H, 3)``, contiguous: the
      surfaces and ring centroids, written at trees ``trees`` (a slice of ``T``);
    - ``shift (T, c, 3)`` or ``None``: where each branch moves;
    - ``energy (B, N)``, given with ``row_energy``: each branch's tangent energy;
    - ``target (T, c)`` or ``None`` (needs ``row_energy``): each branch rescaled to that
      tangent energy (``energy`` then holds it);
    - ``measures (B, N, 3)`` or ``None``: each branch's signed volume, lowest ``z`` and
      largest distance from the origin (:func:`treegen.metrics.validity.branch_measures`).
    """
    from .. import runtime

    if not runtime.compiled_kernels_enabled() or dtype != torch.float32 or torch.device(device).type != "cpu":
        return None
    lib = _library(H, W)
    if lib is None:
        return None
    m = _factors(H, W)
    mats = [m[name].data_ptr() for name in ("fwd", "back", "lower", "pivot_inv", "upper")]
    openmp = bool(lib.treegen_ring_openmp())
    alpha = row_factor.to(torch.float32).contiguous()
    weight = None if row_energy is None else row_energy.to(torch.float32).contiguous()
    for name, x in (("row_factor", alpha), ("row_energy", weight)):
        if x is not None and x.shape != (2 * H - 1,):
            raise ValueError(f"{name} must have shape ({2 * H - 1},) for a {H} x {W} grid, got {tuple(x.shape)}")

    def run(t_u, t_v, mean_u, mean_v, slots, points, axes, trees, shift, energy, target, measures, n_threads) -> None:
        N = points.shape[1]
        status = lib.treegen_ring_invert(
            t_u.data_ptr(), t_v.data_ptr(), mean_u.data_ptr(), mean_v.data_ptr(), alpha.data_ptr(), t_u.shape[0], t_u.shape[1], t_u.stride(0),
            t_v.stride(0), *mats, float(m["u00"]), slots.start,
            points[trees].data_ptr(), N * H * W * 3, H * W * 3, axes[trees].data_ptr(), N * H * 3, H * 3,
            None if shift is None else shift.data_ptr(), None if weight is None else weight.data_ptr(),
            None if energy is None else energy[trees].data_ptr(), N,
            None if target is None else target.data_ptr(), None if measures is None else measures[trees].data_ptr(),
            n_threads,
        )  # fmt: skip
        if status != 0:
            raise MemoryError("treegen: the native sampling kernel could not allocate its scratch memory")

    def invert(t_u, t_v, mean_u, mean_v, slots: slice, points, axes, trees: slice, shift, energy, target=None,
               measures=None) -> None:
        _check_operands(H, W, t_u, t_v, mean_u, mean_v, slots, points, axes, trees, shift, weight is not None, energy,
                        target, measures)
        n_threads = torch.get_num_threads()
        T = t_u.shape[0]
        if (openmp and not _forked) or n_threads == 1 or T < 2:
            run(t_u, t_v, mean_u, mean_v, slots, points, axes, trees, shift, energy, target, measures, n_threads)
            return
        # built without OpenMP, or in a forked child (whose copy of OpenMP's threads is gone):
        # the trees in parts on threads of our own (ctypes releases the GIL)
        bounds = [T * p // n_threads for p in range(n_threads + 1)]
        parts = [(a, b) for a, b in zip(bounds, bounds[1:]) if b > a]

        def part(a, b):
            sub = slice(trees.start + a, trees.start + b)
            shift_ab = None if shift is None else shift[a:b]
            target_ab = None if target is None else target[a:b]
            run(t_u[a:b], t_v[a:b], mean_u, mean_v, slots, points, axes, sub, shift_ab, energy, target_ab, measures, 1)

        futures = [_pool(n_threads).submit(part, a, b) for a, b in parts[1:]]
        part(*parts[0])
        for future in futures:
            future.result()

    return invert


_workers: list = []
_workers_lock = threading.Lock()


def _pool(n_threads: int):
    """Worker threads for libraries built without OpenMP (one fewer than torch's threads: the caller works too)."""
    with _workers_lock:
        if not _workers or _workers[0]._max_workers < n_threads - 1:
            from concurrent.futures import ThreadPoolExecutor

            _workers[:] = [ThreadPoolExecutor(max_workers=n_threads - 1, thread_name_prefix="treegen-native")]
        return _workers[0]


_forked = False


def _after_fork_in_child() -> None:
    """A forked child has the pool and the locks as they were, but none of the threads that held them."""
    global _building, _workers_lock, _forked
    _workers.clear()
    _building, _workers_lock, _forked = threading.Lock(), threading.Lock(), True


os.register_at_fork(after_in_child=_after_fork_in_child)


def _check_operands(H, W, t_u, t_v, mean_u, mean_v, slots, points, axes, trees, shift, with_energy, energy,
                    target=None, measures=None) -> None:
    """The kernel writes through raw pointers: refuse any operand of another shape, dtype or layout."""
    T, c = t_u.shape[:2] if t_u.dim() == 5 else (0, 0)
    B, N = points.shape[:2]
    want = {
        "t_u": (t_u, (T, c, H - 1, W, 3)),
        "t_v": (t_v, (T, c, H, W, 3)),
        "mean_u": (mean_u, (c, H - 1, W, 3)),
        "mean_v": (mean_v, (c, H, W, 3)),
        "points": (points, (B, N, H, W, 3)),
        "axes": (axes, (B, N, H, 3)),
        "shift": (shift, (T, c, 3)),
        "energy": (energy, (B, N)),
        "target": (target, (T, c)),
        "measures": (measures, (B, N, 3)),
    }
    for name, (x, shape) in want.items():
        if x is None and name in ("shift", "energy", "target", "measures"):
            continue
        if x is None or tuple(x.shape) != shape or x.dtype != torch.float32 or x.device.type != "cpu" or not x.is_contiguous():
            got = "None" if x is None else f"{tuple(x.shape)} {x.dtype} on {x.device}{'' if x.is_contiguous() else ' (not contiguous)'}"
            raise ValueError(f"{name} must be a contiguous {shape} torch.float32 CPU tensor, got {got}")
    if with_energy != (energy is not None):
        raise ValueError("energy must be given exactly when the kernel was made with row_energy")
    if target is not None and not with_energy:
        raise ValueError("target needs a kernel made with row_energy (the branches' energies are what it rescales)")
    if slots.start is None or not (0 <= slots.start and slots.stop == slots.start + c <= N and slots.step in (None, 1)):
        raise ValueError(f"slots must be a slice of {c} slots within 0 .. {N}, got {slots}")
    if trees.start is None or not (0 <= trees.start and trees.stop == trees.start + T <= B and trees.step in (None, 1)):
        raise ValueError(f"trees must be a slice of {T} trees within 0 .. {B}, got {trees}")
