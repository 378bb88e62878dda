"""Compiled kernels (``treegen.runtime.use_compiled_kernels``): the eager results, and an eager fallback that warns once."""

from __future__ import annotations

import os
import subprocess
import sys
import warnings

import pytest
import torch

from test_pca import base_tree, perturbed_copies
from treegen import runtime
from treegen.geometry import _compiled
from treegen.geometry.tangent import _rhs_kernel_key, ring_row_scale, tangent_ring_rhs
from treegen.models import PCAGaussian

UNAVAILABLE = "compiled kernels are unavailable"


@pytest.fixture(scope="module")
def compiler_works():
    """Skip where torch.compile itself cannot compile (no C++ compiler): a failure of treegen's kernels is then a bug."""
    try:
        torch.compile(lambda x: x * 2 + 1, fullgraph=True)(torch.ones(3))
    except Exception as err:
        pytest.skip(f"torch.compile does not work on this machine: {type(err).__name__}: {err}")


@pytest.fixture
def compiled(compiler_works):
    before = runtime.compiled_kernels_enabled()
    runtime.use_compiled_kernels(True)
    try:
        yield
    finally:
        runtime.use_compiled_kernels(before)


def _rows(H, W, n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(2 * H - 1, 3, n, W + 1, generator=g, dtype=torch.float64) * ring_row_scale(H, W)[:, None, None, None]


def _eager_rhs(rows, weight=None):
    runtime.use_compiled_kernels(False)
    try:
        return tangent_ring_rhs(rows.clone(), weight)
    finally:
        runtime.use_compiled_kernels(True)


def _compiled_rhs(rows, weight):
    """``tangent_ring_rhs`` through its compiled kernel; fails if treegen fell back to the eager code."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = tangent_ring_rhs(rows.clone(), weight)
    fallbacks = [str(w.message) for w in caught if UNAVAILABLE in str(w.message)]
    assert not fallbacks, fallbacks
    key = _rhs_kernel_key(rows, weight is not None)
    assert key in _compiled._kernels and key not in _compiled._failed
    return out


@pytest.mark.parametrize("grid", [(5, 6), (9, 8)])
def test_compiled_rhs_and_energy_equal_the_eager_ones_with_one_kernel_for_any_number_of_branches(compiled, grid):
    from torch._dynamo.utils import counters

    H, W = grid
    weight = torch.linspace(0.5, 2.0, 2 * H - 1, dtype=torch.float64)
    graphs = None
    for n, seed in ((7, 0), (13, 1), (2, 2)):
        rows = _rows(H, W, n, seed)
        rhs, energy = _compiled_rhs(rows, weight)
        if graphs is None:
            graphs = counters["stats"]["unique_graphs"]
        assert counters["stats"]["unique_graphs"] == graphs  # no new graph for another n
        want_rhs, want_energy = _eager_rhs(rows, weight)
        torch.testing.assert_close(rhs, want_rhs, rtol=0, atol=1e-12)
        torch.testing.assert_close(energy, want_energy, rtol=1e-12, atol=0)
        # the energy is the weighted |t|^2 of each branch's points 1..W
        want = (rows[..., 1:].square().sum((1, 3)) * weight[:, None]).sum(0)
        torch.testing.assert_close(energy, want, rtol=1e-12, atol=0)
    _, none = _compiled_rhs(_rows(H, W, 4, 2), None)
    assert none is None


def test_one_branch_runs_eagerly_so_the_kernel_is_not_specialised_to_it(compiled, monkeypatch):
    monkeypatch.setattr(_compiled, "_kernels", {})
    rows = _rows(5, 6, 1, 0)
    torch.testing.assert_close(tangent_ring_rhs(rows.clone())[0], _eager_rhs(rows)[0], rtol=0, atol=0)
    assert not _compiled._kernels
    _compiled_rhs(_rows(5, 6, 3, 1), None)  # compiles for n >= 2


def test_every_grid_gets_its_own_kernel_whatever_torch_compiles_per_function(compiled, monkeypatch):
    # torch.compile allows a few graphs per code object; with one graph allowed, two grids still compile
    config = torch._dynamo.config
    limit = "recompile_limit" if hasattr(config, "recompile_limit") else "cache_size_limit"  # renamed in torch 2.6
    monkeypatch.setattr(_compiled, "_kernels", {})
    with config.patch(**{limit: 1}):
        for grid in ((3, 4), (4, 3)):
            rows = _rows(*grid, 5, 0)
            torch.testing.assert_close(_compiled_rhs(rows, None)[0], _eager_rhs(rows)[0], rtol=0, atol=1e-12)


def test_threads_that_meet_a_kernel_first_compile_it_once(compiled, monkeypatch):
    import threading

    from torch._dynamo.utils import counters

    monkeypatch.setattr(_compiled, "_kernels", {})
    rows = [_rows(6, 5, 4, seed) for seed in range(4)]
    out = [None] * 4
    graphs = counters["stats"]["unique_graphs"]

    def run(i):
        out[i] = tangent_ring_rhs(rows[i].clone())[0]

    threads = [threading.Thread(target=run, args=(i,)) for i in range(4)]
    for t in threads:
        t.start()
    for t in threads:
        t.join()
    assert counters["stats"]["unique_graphs"] == graphs + 1
    for got, r in zip(out, rows):
        torch.testing.assert_close(got, _eager_rhs(r)[0], rtol=0, atol=1e-12)


def test_samples_with_compiled_kernels_equal_the_eager_samples(compiled):
    trees = perturbed_copies(base_tree(), 12, seed=5)
    model = PCAGaussian(n_components=0.95, min_branch_fraction=0.5).fit(trees)  # pruning uses the kernel's energy
    got = model.sample(40, torch.Generator().manual_seed(1))
    H, W = trees.grid_size
    key = _rhs_kernel_key(torch.empty(2 * H - 1, 3, 1, W + 1, dtype=torch.float64), True)
    assert key in _compiled._kernels and key not in _compiled._failed  # the compiled kernel ran
    runtime.use_compiled_kernels(False)
    want = model.sample(40, torch.Generator().manual_seed(1))
    assert torch.equal(got.mask, want.mask) and not bool(want.mask.all())
    torch.testing.assert_close(got.points, want.points, rtol=0, atol=1e-10)
    torch.testing.assert_close(got.s, want.s, rtol=0, atol=0)


def test_bad_arguments_are_refused_before_any_kernel_runs(compiled):
    rows = _rows(5, 6, 4, 0)
    with pytest.raises(ValueError, match=r"energy_weight must be a \(9,\) tensor of the rows' dtype torch.float64 on cpu, got \(8,\) torch.float64"):
        tangent_ring_rhs(rows.clone(), torch.ones(8, dtype=torch.float64))
    with pytest.raises(ValueError, match="rows must not require grad"):
        tangent_ring_rhs(rows.clone().requires_grad_(True))
    with pytest.raises(ValueError, match=r"rows must be a contiguous .* with H >= 2 and W >= 1, got \(9, 3, 4, 7\) \(not contiguous\)"):
        tangent_ring_rhs(rows.transpose(2, 3).contiguous().transpose(2, 3))
    assert _rhs_kernel_key(rows, True) not in _compiled._failed


def test_a_kernel_that_does_not_compile_warns_once_with_its_cause_and_runs_eagerly(compiled, monkeypatch):
    def no_compiler(fn, **kwargs):
        def kernel(*args):
            raise RuntimeError("backend compiler failed\nmore detail") from OSError("no C++ compiler found")

        return kernel

    monkeypatch.setattr(torch, "compile", no_compiler)
    monkeypatch.setattr(_compiled, "_kernels", {})
    monkeypatch.setattr(_compiled, "_failed", set())
    rows = _rows(5, 6, 4, 0)
    want = _eager_rhs(rows)[0]
    with pytest.warns(RuntimeWarning, match=r"compiled kernels are unavailable \(OSError: no C\+\+ compiler found\); running eagerly"):
        got = tangent_ring_rhs(rows.clone())[0]
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning: the failure is remembered
        torch.testing.assert_close(tangent_ring_rhs(rows.clone())[0], want, rtol=0, atol=0)


def test_the_switch_takes_a_bool_and_the_environment_sets_it_at_import():
    with pytest.raises(TypeError, match="enabled must be a bool, got str"):
        runtime.use_compiled_kernels("yes")
    before = runtime.compiled_kernels_enabled()
    try:
        runtime.use_compiled_kernels(not before)
        assert runtime.compiled_kernels_enabled() is (not before)
    finally:
        runtime.use_compiled_kernels(before)
    assert [runtime._env_flag(v) for v in (None, "", " 0 ", "False", "no", "off", "1", "yes", "ON")] == [False] * 6 + [True] * 3
    code = "import treegen.runtime as r; print(r.compiled_kernels_enabled())"
    env = dict(os.environ, TREEGEN_COMPILE="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"
