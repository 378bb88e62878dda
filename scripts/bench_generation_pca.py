"""Generation throughput of the PCA-Gaussian model: trees per second for ``sample(n)``.

Fits a :class:`treegen.models.PCAGaussian` on perturbed copies of one
~100-branch tree (a "broadleaf" from ``treegen.data.species`` when that
module is there, else ``treegen.example_tree``), then times ``sample(n)``
end to end (the fused decoder of :mod:`treegen.stats.decoding`: a few slots
at a time decoded for a block of trees and inverted while in cache) and, for
reference, the unfused path: all tangent fields first
(:meth:`PCAGaussian.decode_fields`, one matrix product), then one batched
inversion and placement (:meth:`TreeBatch.from_tangent`). ``sample`` is
timed on the default path and with :func:`treegen.runtime.use_compiled_kernels`
(for float32 on the CPU, the native kernel of :mod:`treegen.geometry._native`;
the first compiled call, which builds or loads it, is reported apart).
With ``presence="sampled"`` (the default) ``sample`` also draws each tree's
slots and keeps valid branches only (the validity measures are taken while
decoding). Prints one table per number of components; the target is 1,000
trees/s for ``sample(1000)`` on 2 CPU cores.
"""

from __future__ import annotations

import argparse
import math
import time

import torch

import treegen
from treegen import TreeBatch
from treegen.geometry import place_branches
from treegen.models import PCAGaussian
from treegen.runtime import add_allocator_option, apply_allocator_option

TARGET = 1000.0


def base_tree(max_branches: int, grid: tuple[int, int], dtype) -> tuple[TreeBatch, str]:
    try:
        from treegen.data.species import generate_tree
    except ImportError:
        generate_tree = None
    if generate_tree is not None:
        try:
            return generate_tree("broadleaf", 0, grid=grid, dtype=dtype, max_branches=max_branches), "broadleaf"
        except (TypeError, ValueError, KeyError):
            pass
    t = treegen.example_tree(depth=4, children=6, grid=grid, dtype=dtype)  # 1 + 6 + 30 + 120 slots
    keep = min(max_branches, t.num_slots)
    return TreeBatch(t.points[:, :keep], t.parent[:, :keep], t.s[:, :keep]), "example_tree"


def perturbed_copies(base: TreeBatch, n: int, seed: int) -> TreeBatch:
    """``n`` copies of ``base`` in its layout: twist, radius, length and bend changes, ``s`` jitter, a few null leaves."""
    g = torch.Generator().manual_seed(seed)
    P = base.points[0].double()
    N, H, W, _ = P.shape
    parent = base.parent[0]

    def rand(*shape):
        return torch.rand(n, *shape, generator=g, dtype=torch.float64) * 2 - 1

    u = torch.linspace(0, 1, H, dtype=torch.float64)[:, None]
    v = 2 * math.pi * torch.arange(W, dtype=torch.float64) / W
    axis = P.mean(-2)
    off = P - axis[:, :, None]
    d = axis - axis[:, :1]
    length = d[:, -1].norm(dim=-1).clamp(min=1e-9)[:, None, None]
    k = (d[:, -1] / length[:, 0])[None, :, None, None, :]
    ang = (0.4 * rand(N, 1) * u.T)[..., None, None]
    offs = off.expand(n, N, H, W, 3)
    cross = torch.cross(k.expand_as(offs), offs, dim=-1)
    dot = (offs * k).sum(-1, keepdim=True)
    off_t = offs * ang.cos() + cross * ang.sin() + k * dot * (1 - ang.cos())
    r = 1 + 0.15 * rand(N, 1, 1) + 0.15 * rand(N, 1, 1) * u[None] + 0.08 * rand(N, 1, 1) * torch.cos(2 * v)
    local = (axis[:, :1] + d * (1 + 0.2 * rand(N, 1, 1)) + 0.15 * length[None] * rand(N, 1, 3) * u[None] ** 2)[
        :, :, :, None
    ] + off_t * r[..., None]
    par = parent.expand(n, N).contiguous()
    s = base.s[0].double().expand(n, N)
    s = torch.where(par >= 0, (s + 0.03 * rand(N)).clamp(0.0, 1.0), s).contiguous()
    is_leaf = torch.zeros(N, dtype=torch.bool)
    is_leaf[:] = True
    is_leaf[parent[parent >= 0]] = False
    mask = ~((rand(N) > 0.8) & is_leaf & (par >= 0))  # about 10% of the leaves null
    pts = place_branches(local, par, s, mask)
    return TreeBatch(pts.to(base.dtype), par, s.to(base.dtype), mask)


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--samples", type=int, default=1000, help="trees per sample() call")
    ap.add_argument("--train", type=int, default=64, help="perturbed training copies")
    ap.add_argument("--branches", type=int, default=100, help="branches of the base tree (cap)")
    ap.add_argument("--grid", type=int, nargs=2, default=(32, 32), metavar=("H", "W"))
    ap.add_argument(
        "--n-components", type=float, nargs="+", default=[0.95],
        help="components kept (an int, or a fraction of the variance); several give one table each",
    )
    ap.add_argument("--truncation", type=float, default=None)
    ap.add_argument("--min-branch-fraction", type=float, default=0.0,
                    help="prune sampled branches below this share of the mean's tangent energy (the configs use 0.05)")
    ap.add_argument("--presence", default="sampled", choices=["sampled", "continuous"],
                    help="the model's presence (default: sampled, the constructor's; continuous: the paper's)")
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=3)
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    ap.add_argument("--device", default="cpu")
    add_allocator_option(ap)
    args = ap.parse_args()
    apply_allocator_option(args)
    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    H, W = args.grid
    base, source = base_tree(args.branches, (H, W), dtype)
    train = perturbed_copies(base, args.train, seed=1).to(args.device)
    for nc in args.n_components:
        table(args, train, source, int(nc) if nc >= 1 else nc)


def table(args, train: TreeBatch, source: str, nc) -> None:
    H, W = train.grid_size
    t0 = time.perf_counter()
    model = PCAGaussian(n_components=nc, truncation=args.truncation, min_branch_fraction=args.min_branch_fraction,
                        presence=args.presence).fit(train)
    fit_s = time.perf_counter() - t0
    n = args.samples
    sync = torch.cuda.synchronize if args.device.startswith("cuda") else (lambda: None)

    def timed(fn, seed):
        g = torch.Generator(device=args.device).manual_seed(seed)
        z = model.sample_latent(n, g)
        sync()
        a = time.perf_counter()
        fn(z)
        sync()
        return time.perf_counter() - a

    def unfused(z, invert=True):
        from treegen.models import pca_gaussian as pg

        block = max(1, pg._DECODE_ELEMENTS // model.mean_.shape[0])
        for start in range(0, n, block):
            t_u, t_v, s, mask = model.decode_fields(z[start : start + block])
            if invert:
                TreeBatch.from_tangent(t_u, t_v, model.parent_.expand(*mask.shape).contiguous(), s, mask)

    def timed_sample(seed):
        g = torch.Generator(device=args.device).manual_seed(seed)
        sync()
        a = time.perf_counter()
        model.sample(n, g)  # latent draw + fused decode
        sync()
        return time.perf_counter() - a

    def median(times):
        return sorted(times)[len(times) // 2]

    with torch.no_grad():
        treegen.runtime.use_compiled_kernels(False)  # also where TREEGEN_COMPILE is set
        model.sample(min(n, 32), torch.Generator(device=args.device).manual_seed(0))  # warm-up
        eager = median([timed_sample(r) for r in range(args.repeats)])
        treegen.runtime.use_compiled_kernels(True)
        try:
            first = timed_sample(0)  # compiles the fused kernels (cached on disk by torch for later runs)
            compiled = median([timed_sample(r) for r in range(args.repeats)])
        finally:
            treegen.runtime.use_compiled_kernels(False)
        rows = [
            (f"sample({n}) fused", eager, TARGET),
            (f"sample({n}) fused, compiled", compiled, TARGET),
            ("unfused: fields only", median([timed(lambda z: unfused(z, False), r) for r in range(args.repeats)]), None),
            ("unfused: fields + inverse", median([timed(unfused, r) for r in range(args.repeats)]), None),
        ]
    N = model.parent_.shape[0]
    real = int(model.mask_.sum())
    print(
        f"device={args.device} threads={torch.get_num_threads()} allocator={args.allocator} dtype={args.dtype} base={source} "
        f"slots={N} real={real} grid={H}x{W} train={train.batch_size} k={model.n_components_} presence={args.presence} "
        f"min_branch_fraction={args.min_branch_fraction:g} "
        f"D={model.mean_.shape[0]:,} fit={fit_s:.2f}s compiled first call={first:.2f}s"
    )
    print(f"{'path':<28}{'s/call':>9}{'trees/s':>11}{'branches/s':>13}{'target':>9}{'ok':>5}")
    for name, t, target in rows:
        rate = n / t
        tgt = f"{target:,.0f}" if target else "-"
        ok = ("yes" if rate >= target else "NO") if target else "-"
        print(f"{name:<28}{t:>9.3f}{rate:>11,.0f}{rate * real:>13,.0f}{tgt:>9}{ok:>5}")


if __name__ == "__main__":
    main()
