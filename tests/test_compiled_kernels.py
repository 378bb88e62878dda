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
from treegen.geometry.tangent import ring_row_scale, tangent_ring_rhs
from treegen.models import PCAGaussian

UNAVAILABLE = "compiled kernels are unavailable"


@pytest.fixture
def compiled():
    runtime.use_compiled_kernels(True)
    try:
        yield
    finally:
        runtime.use_compiled_kernels(False)


def _rows(H, W, n, seed):
    g = torch.Generator().manual_seed(seed)
    return torch.randn(2 * H - 1, 3, n, W + 1, generator=g, dtype=torch.float64) * ring_row_scale(H, W)[:, None, None, None]


def _compiled_rhs(rows, weight):
    """``tangent_ring_rhs`` through the compiled kernel, or a skip where this machine cannot compile."""
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        out = tangent_ring_rhs(rows.clone(), weight)
    reasons = [str(w.message) for w in caught if UNAVAILABLE in str(w.message)]
    if reasons:
        pytest.skip(reasons[0])
    H, W = (rows.shape[0] + 1) // 2, rows.shape[-1] - 1
    assert ("tangent_ring_rhs", H, W, rows.dtype, "cpu", weight is not None) in _compiled._kernels
    return out


@pytest.mark.parametrize("grid", [(5, 6), (9, 8)])
def test_compiled_rhs_and_energy_equal_the_eager_ones_for_any_number_of_branches(compiled, grid):
    H, W = grid
    weight = torch.linspace(0.5, 2.0, 2 * H - 1, dtype=torch.float64)
    for n, seed in ((7, 0), (13, 1)):  # one kernel for every n
        rows = _rows(H, W, n, seed)
        rhs, energy = _compiled_rhs(rows, weight)
        runtime.use_compiled_kernels(False)
        want_rhs, want_energy = tangent_ring_rhs(rows.clone(), weight)
        runtime.use_compiled_kernels(True)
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
    runtime.use_compiled_kernels(False)
    want = tangent_ring_rhs(rows.clone())[0]
    runtime.use_compiled_kernels(True)
    torch.testing.assert_close(tangent_ring_rhs(rows.clone())[0], want, rtol=0, atol=0)
    assert not _compiled._kernels
    _compiled_rhs(_rows(5, 6, 3, 1), None)  # compiles for n >= 2


def test_samples_with_compiled_kernels_equal_the_eager_samples(compiled):
    trees = perturbed_copies(base_tree(), 12, seed=5)
    model = PCAGaussian(n_components=0.95, min_branch_fraction=0.5).fit(trees)  # pruning uses the kernel's energy
    _compiled_rhs(_rows(*trees.grid_size, 3, 0), None)  # skips where nothing compiles
    got = model.sample(40, torch.Generator().manual_seed(1))
    runtime.use_compiled_kernels(False)
    want = model.sample(40, torch.Generator().manual_seed(1))
    assert torch.equal(got.mask, want.mask) and not bool(want.mask.all())
    torch.testing.assert_close(got.points, want.points, rtol=0, atol=1e-10)
    torch.testing.assert_close(got.s, want.s, rtol=0, atol=0)


def test_a_kernel_that_does_not_compile_warns_once_and_runs_eagerly(compiled, monkeypatch):
    def no_compiler(fn, **kwargs):
        def kernel(*args):
            raise RuntimeError("no C++ compiler found\nmore detail")

        return kernel

    monkeypatch.setattr(torch, "compile", no_compiler)
    monkeypatch.setattr(_compiled, "_kernels", {})
    monkeypatch.setattr(_compiled, "_failed", set())
    rows = _rows(5, 6, 4, 0)
    runtime.use_compiled_kernels(False)
    want = tangent_ring_rhs(rows.clone())[0]
    runtime.use_compiled_kernels(True)
    with pytest.warns(RuntimeWarning, match=r"compiled kernels are unavailable \(RuntimeError: no C\+\+ compiler found\); running eagerly"):
        got = tangent_ring_rhs(rows.clone())[0]
    torch.testing.assert_close(got, want, rtol=0, atol=0)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # no second warning: the failure is remembered
        torch.testing.assert_close(tangent_ring_rhs(rows.clone())[0], want, rtol=0, atol=0)


def test_the_switch_takes_a_bool_and_the_environment_sets_it_at_import():
    with pytest.raises(TypeError, match="enabled must be a bool, got str"):
        runtime.use_compiled_kernels("yes")
    assert runtime.compiled_kernels_enabled() is False
    assert [runtime._env_flag(v) for v in (None, "", " 0 ", "False", "no", "off", "1", "yes", "ON")] == [False] * 6 + [True] * 3
    code = "import treegen.runtime as r; print(r.compiled_kernels_enabled())"
    env = dict(os.environ, TREEGEN_COMPILE="1")
    out = subprocess.run([sys.executable, "-c", code], env=env, capture_output=True, text=True, check=True)
    assert out.stdout.strip() == "True"
