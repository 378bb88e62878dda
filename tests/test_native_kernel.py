"""The native sampling kernel (``treegen/geometry/_ring_inverse.c``): the torch path's trees, a cache, and a fallback."""

from __future__ import annotations

import contextlib
import warnings

import pytest
import torch

from test_pca import base_tree, perturbed_copies
from treegen import runtime
from treegen.geometry import _native
from treegen.models import PCAGaussian
from treegen.stats import decoding
from treegen.stats.decoding import decode_trees
from treegen.stats.features import Layout, feature_dim

UNAVAILABLE = "native sampling kernel is unavailable"


@pytest.fixture(scope="module")
def cache(tmp_path_factory):
    """One cache folder for the module: each grid is built once."""
    folder = tmp_path_factory.mktemp("kernels")
    with pytest.MonkeyPatch.context() as mp:
        mp.setenv("TREEGEN_CACHE_DIR", str(folder))
        mp.setattr(_native, "_libraries", {})
        yield folder


@pytest.fixture
def native(cache):
    """Compiled kernels on; skip where this machine has no C compiler at all (elsewhere a fallback is a bug)."""
    if _native._compiler() is None:
        pytest.skip("no C compiler on this machine")
    before = runtime.compiled_kernels_enabled()
    runtime.use_compiled_kernels(True)
    try:
        yield cache
    finally:
        runtime.use_compiled_kernels(before)


@contextlib.contextmanager
def kernel_calls():
    """Count the native kernel's calls from :func:`decode_trees` (a list that grows by one per call)."""
    calls = []
    made = decoding.native_ring_inverse

    def counting(*args):
        invert = made(*args)
        if invert is None:
            return None

        def counted(*operands):
            calls.append(operands[0].shape[:2])  # (trees, slots) of the call
            invert(*operands)

        return counted

    decoding.native_ring_inverse = counting
    try:
        yield calls
    finally:
        decoding.native_ring_inverse = made


def _decode(on: bool, *args, **kwargs):
    """``decode_trees`` with compiled kernels on or off; on, the native kernel must have made every branch."""
    runtime.use_compiled_kernels(on)
    try:
        with warnings.catch_warnings(record=True) as caught, kernel_calls() as calls:
            warnings.simplefilter("always")
            trees = decode_trees(*args, **kwargs)
    finally:
        runtime.use_compiled_kernels(True)
    fallbacks = [str(w.message) for w in caught if UNAVAILABLE in str(w.message)]
    assert not fallbacks, fallbacks
    real = int(args[3].mask.sum())
    assert sum(t * c for t, c in calls) == (args[0].shape[0] * real if on else 0)
    return trees  # (trees, measures) with with_measures


def _random_model(parent, grid, k, seed, mask=None):
    """Mean and components of a random model in ``parent``'s layout, float32 (values like tangent fields)."""
    g = torch.Generator().manual_seed(seed)
    N = len(parent)
    H, W = grid
    D = feature_dim(N, H, W)
    mean = torch.randn(D, generator=g) * 0.5 + 0.3
    mean[-N:] = torch.rand(N, generator=g)  # s, with lambda_p = 1
    components = torch.randn(k, D, generator=g) * 0.1
    mask = torch.ones(N, dtype=torch.bool) if mask is None else torch.tensor(mask)
    return mean, components, Layout(torch.tensor(parent), mask, grid)


# W = 32, 48, 64: whole vectors (two, three, four per ring); W = 12, 20, 3, 5: a padded last vector;
# H = 5, 2, 3: partial row blocks
@pytest.mark.parametrize("grid", [(8, 32), (5, 12), (7, 20), (2, 3), (3, 48), (4, 64), (3, 5)])
def test_native_trees_equal_the_torch_path_with_placement_pruning_and_slots_out_of_order(native, grid):
    # depths 0 1 2 1 1 2 2 1 2: runs of one and two slots between gaps; slot 8 is in no tree
    parent = [-1, 0, 1, 0, 0, 3, 4, 0, 7]
    mask = [True] * 8 + [False]
    mean, components, layout = _random_model(parent, grid, k=5, seed=sum(grid), mask=mask)
    z = torch.randn(300, 5, generator=torch.Generator().manual_seed(1))  # three blocks of trees
    energies = []

    def prune(energy):  # keeps branches below the median energy, and roots
        energies.append(energy.clone())
        return (energy < energy.median()) | (layout.parent < 0)

    for kwargs in ({}, {"prune": prune}):
        got = _decode(True, z, mean, components, layout, 1.0, **kwargs)
        want = _decode(False, z, mean, components, layout, 1.0, **kwargs)
        assert torch.equal(got.mask, want.mask)
        scale = float(want.points.abs().max())
        torch.testing.assert_close(got.points, want.points, rtol=0, atol=2e-6 * scale)
        assert bool((got.points[:, 8] == 0).all())
    torch.testing.assert_close(energies[0], energies[1], rtol=2e-6, atol=0)
    assert bool((energies[0][:, :8] > 0).all())
    assert {p.name.split("_")[2] for p in native.glob("*.so")} >= {f"{grid[0]}x{grid[1]}"}


@pytest.mark.parametrize("grid", [(8, 32), (5, 12), (3, 5), (4, 64)])
def test_native_sizes_and_measures_equal_the_torch_path_and_the_validity_metric(native, grid):
    """Branches rescaled to given tangent norms, and what validity is judged on, taken in the kernel."""
    from treegen.metrics.validity import branch_measures

    parent = [-1, 0, 1, 0, 0, 3, 4, 0, 7]
    mean, components, layout = _random_model(parent, grid, k=5, seed=3 + sum(grid))
    z = torch.randn(150, 5, generator=torch.Generator().manual_seed(2))
    sizes = 0.3 * torch.randn(150, len(parent), generator=torch.Generator().manual_seed(3))
    got, m_got = _decode(True, z, mean, components, layout, 1.0, sizes=sizes, with_measures=True)
    want, m_want = _decode(False, z, mean, components, layout, 1.0, sizes=sizes, with_measures=True)
    scale = float(want.points.abs().max())
    torch.testing.assert_close(got.points, want.points, rtol=0, atol=4e-6 * scale)
    # the inverse of each branch's decoded fields rescaled to the tangent norm it was given (float64 feature path)
    from treegen.models.pca_gaussian import _from_sizes
    from treegen.stats.pca import _features_to_trees

    H, W = grid
    x = torch.cat([torch.addmm(mean[None].double(), z.double(), components.double()), sizes.double()], 1)
    ref_trees = _features_to_trees(_from_sizes(x, len(parent), H, W), layout, 1.0, layout.mask)
    torch.testing.assert_close(want.points.double(), ref_trees.points, rtol=0, atol=4e-6 * scale)
    ref = branch_measures(want)  # float64, from the surfaces
    for key, tol in (("volume", 1e-4), ("low", 1e-5), ("reach", 1e-5), ("length", 1e-5)):
        size = float(ref[key].abs().max())
        for m in (m_got, m_want):
            torch.testing.assert_close(m[key].double(), ref[key], rtol=0, atol=tol * size, msg=key)
    assert bool(m_got["finite"].all()) and not bool(m_got["gap"].any())


def test_a_mean_that_is_not_contiguous_is_decoded_as_well(native):
    parent = [-1, 0, 0]
    mean, components, layout = _random_model(parent, (5, 16), k=3, seed=2)
    strided = torch.stack([mean, mean], 1)[:, 0]
    z = torch.randn(9, 3, generator=torch.Generator().manual_seed(0))
    got = _decode(True, z, strided, components, layout, 1.0)
    want = _decode(False, z, mean, components, layout, 1.0)
    torch.testing.assert_close(got.points, want.points, rtol=0, atol=2e-6 * float(want.points.abs().max()))


def test_native_samples_equal_the_torch_path_and_do_not_depend_on_the_number_of_threads(native):
    trees = perturbed_copies(base_tree(dtype=torch.float32, grid=(6, 16)), 16, seed=3)
    model = PCAGaussian(n_components=0.95, min_branch_fraction=0.3).fit(trees)
    with warnings.catch_warnings(), kernel_calls() as calls:
        warnings.simplefilter("error")  # no fallback
        got = model.sample(64, torch.Generator().manual_seed(2))
    assert sum(t * c for t, c in calls) == 64 * int(model.mask_.sum())  # every branch by the native kernel
    runtime.use_compiled_kernels(False)
    want = model.sample(64, torch.Generator().manual_seed(2))
    runtime.use_compiled_kernels(True)
    assert torch.equal(got.mask, want.mask) and not bool(want.mask.all())
    torch.testing.assert_close(got.points, want.points, rtol=0, atol=2e-6 * float(want.points.abs().max()))
    with runtime.torch_threads(1):
        one = model.sample(64, torch.Generator().manual_seed(2))
    assert torch.equal(one.points, got.points)  # each branch is computed alone, whatever thread runs it


def test_float64_and_a_switch_that_is_off_use_the_torch_path(native):
    ones = torch.ones(15)
    assert _native.native_ring_inverse(8, 8, torch.float64, torch.device("cpu"), ones, None) is None
    assert _native.native_ring_inverse(8, 8, torch.float32, torch.device("cpu"), ones, None) is not None
    runtime.use_compiled_kernels(False)
    assert _native.native_ring_inverse(8, 8, torch.float32, torch.device("cpu"), ones, None) is None


def test_a_built_kernel_is_loaded_from_the_cache_without_compiling(native, monkeypatch):
    path = _native._build(4, 16)
    assert path.exists() and not list(native.glob("*.tmp"))
    assert path.stat().st_mode & 0o755 == 0o755  # loadable by other users of a shared cache
    real_run = _native.subprocess.run

    def version_only(cmd, **kwargs):
        if "--version" not in cmd:
            raise RuntimeError("no compile expected")
        return real_run(cmd, **kwargs)

    monkeypatch.setattr(_native.subprocess, "run", version_only)
    with pytest.raises(RuntimeError, match="no compile expected"):
        _native._build(4, 17)  # a new grid compiles
    assert _native._build(4, 16) == path  # a built one does not
    assert not list(native.glob("*.tmp"))
    flag_sets = _native._flag_sets
    monkeypatch.setattr(_native, "_flag_sets", lambda: flag_sets()[1:])
    with pytest.raises(RuntimeError, match="no compile expected"):
        _native._build(4, 16)  # other flags: another library


def _fake_compiler(tmp_path, body: str) -> str:
    """A compiler script that answers ``--version`` and runs ``body`` for a build (``$REAL``: the real compiler)."""
    script = tmp_path / "fake-cc"
    real = " ".join(_native._compiler())
    script.write_text(f"#!/bin/sh\nREAL='{real}'\nif [ \"$1\" = --version ]; then echo fake-cc 1.0; exit 0; fi\n{body}\n")
    script.chmod(0o755)
    return str(script)


def test_a_build_that_does_not_load_tries_the_next_flags(native, monkeypatch, tmp_path):
    # with -fopenmp the fake compiler writes a file that is no library, and succeeds
    body = 'case "$*" in *-fopenmp*) for a; do [ "$prev" = -o ] && echo junk > "$a"; prev=$a; done; exit 0;; esac\nexec $REAL "$@"'
    monkeypatch.setenv("CC", _fake_compiler(tmp_path, body))
    monkeypatch.setattr(_native, "_libraries", {})
    lib = _native._library(4, 16)
    assert lib is not None and lib.treegen_ring_openmp() == 0
    assert not list(native.glob("*.tmp"))


def test_cc_may_carry_arguments_and_a_blank_one_is_unset(native, monkeypatch):
    default = _native._compiler()
    monkeypatch.setenv("CC", " ".join(default) + " -w")
    monkeypatch.setattr(_native, "_libraries", {})
    assert _native._library(3, 16) is not None
    monkeypatch.setenv("CC", "  ")
    assert _native._compiler() == default


def test_a_cached_library_that_does_not_load_here_is_built_again(native, monkeypatch):
    path = _native._build(3, 17)  # loaded once here, by the build's own check
    # replaced, not rewritten: truncating a file this process has mapped kills it with SIGBUS at exit
    junk = path.with_name(path.name + ".junk")
    junk.write_bytes(b"not a library")
    junk.replace(path)
    monkeypatch.setattr(_native, "_libraries", {})
    lib = _native._library(3, 17)
    assert lib is not None and path.read_bytes() != b"not a library"


def test_an_empty_batch_builds_nothing(native):
    parent = [-1, 0]
    mean, components, layout = _random_model(parent, (3, 19), k=2, seed=1)
    trees = decode_trees(torch.zeros(0, 2), mean, components, layout, 1.0)
    assert trees.points.shape == (0, 2, 3, 19, 3) and (3, 19) not in _native._libraries


def test_a_forked_child_gets_worker_threads_and_locks_of_its_own(native):
    import multiprocessing

    _native._pool(3).submit(int).result()
    ctx = multiprocessing.get_context("fork")
    queue = ctx.Queue()
    child = ctx.Process(target=_child_uses_pool_and_locks, args=(queue,))
    with _native._building:  # held by a thread of the parent while it forks
        child.start()
    child.join(60)
    alive = child.is_alive()
    if alive:
        child.kill()
    assert not alive and queue.get(timeout=5) == (7, True)


def _child_uses_pool_and_locks(queue):
    free = _native._building.acquire(timeout=10)
    queue.put((_native._pool(3).submit(int, "7").result(timeout=30), free))


@pytest.mark.parametrize("compiler", ["missing", "failing"])
def test_without_a_compiler_treegen_warns_once_and_samples_on_the_torch_path(native, monkeypatch, tmp_path, compiler):
    if compiler == "missing":
        cc, cause = str(tmp_path / "no-such-cc"), "FileNotFoundError: .*no-such-cc"
    else:
        cc, cause = _fake_compiler(tmp_path, "echo 'fake-cc: cannot compile' >&2; exit 1"), "RuntimeError: .*cannot compile"
    monkeypatch.setenv("CC", cc)
    monkeypatch.setenv("TREEGEN_CACHE_DIR", str(tmp_path / "cache"))
    monkeypatch.setattr(_native, "_libraries", {})
    parent = [-1, 0, 0]
    mean, components, layout = _random_model(parent, (5, 12), k=3, seed=0)
    z = torch.randn(9, 3, generator=torch.Generator().manual_seed(0))
    runtime.use_compiled_kernels(False)
    want = decode_trees(z, mean, components, layout, 1.0)
    runtime.use_compiled_kernels(True)
    with pytest.warns(RuntimeWarning, match=rf"native sampling kernel is unavailable \({cause}"):
        got = decode_trees(z, mean, components, layout, 1.0)
    torch.testing.assert_close(got.points, want.points, rtol=0, atol=1e-5)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # the failure is remembered: no second warning
        decode_trees(z, mean, components, layout, 1.0)
    assert not list((tmp_path / "cache").glob("*"))  # nothing half-built is left


def test_the_kernel_refuses_operands_it_would_write_past(native):
    H, W = 5, 12
    R = 2 * H - 1
    invert = _native.native_ring_inverse(H, W, torch.float32, torch.device("cpu"), torch.ones(R), None)
    t_u, t_v = torch.zeros(3, 2, H - 1, W, 3), torch.zeros(3, 2, H, W, 3)
    mean_u, mean_v = t_u[0], t_v[0]
    points, axes = torch.zeros(4, 6, H, W, 3), torch.zeros(4, 6, H, 3)
    ok = (t_u, t_v, mean_u, mean_v, slice(1, 3), points, axes, slice(1, 4), None, None)
    invert(*ok)  # fits

    def refused(match, **changes):
        names = ["t_u", "t_v", "mean_u", "mean_v", "slots", "points", "axes", "trees", "shift", "energy"]
        args = dict(zip(names, ok), **changes)
        with pytest.raises(ValueError, match=match):
            invert(*args.values())

    refused(r"t_u must be a contiguous \(3, 2, 4, 12, 3\) torch.float32 CPU tensor, got \(3, 2, 4, 12, 3\) torch.float64", t_u=t_u.double())
    refused(r"t_v must be a contiguous \(3, 2, 5, 12, 3\) .*, got \(3, 2, 5, 12, 2\)", t_v=t_v[..., :2])
    refused(r"mean_v must be a contiguous \(2, 5, 12, 3\) .*, got \(1, 5, 12, 3\)", mean_v=mean_v[:1])
    refused(r"trees must be a slice of 3 trees within 0 .. 4, got slice\(2, 5, None\)", trees=slice(2, 5))
    refused(r"slots must be a slice of 2 slots within 0 .. 6, got slice\(5, 7, None\)", slots=slice(5, 7))
    refused(r"axes must be a contiguous \(4, 6, 5, 3\) .* \(not contiguous\)", axes=axes.transpose(0, 1).contiguous().transpose(0, 1))
    refused("energy must be given exactly when the kernel was made with row_energy", energy=torch.zeros(4, 6))
    with pytest.raises(ValueError, match=r"row_factor must have shape \(9,\) for a 5 x 12 grid, got \(8,\)"):
        _native.native_ring_inverse(H, W, torch.float32, torch.device("cpu"), torch.ones(8), None)
    with pytest.raises(ValueError, match=r"row_energy must have shape \(9,\) for a 5 x 12 grid, got \(10,\)"):
        _native.native_ring_inverse(H, W, torch.float32, torch.device("cpu"), torch.ones(R), torch.ones(10))


def test_a_kernel_built_without_openmp_splits_the_trees_over_threads_of_its_own(native, monkeypatch, tmp_path):
    parent = [-1, 0, 1, 0]
    mean, components, layout = _random_model(parent, (6, 16), k=4, seed=4)
    z = torch.randn(23, 4, generator=torch.Generator().manual_seed(3))
    with runtime.torch_threads(2):
        want = _decode(True, z, mean, components, layout, 1.0)
        monkeypatch.setenv("TREEGEN_CACHE_DIR", str(tmp_path))
        monkeypatch.setattr(_native, "_libraries", {})
        flag_sets = _native._flag_sets
        monkeypatch.setattr(_native, "_flag_sets", lambda: [f for f in flag_sets() if "-fopenmp" not in f])
        lib = _native._library(6, 16)
        assert lib is not None and lib.treegen_ring_openmp() == 0
        got = _decode(True, z, mean, components, layout, 1.0)
    assert torch.equal(got.points, want.points) and torch.equal(got.mask, want.mask)
