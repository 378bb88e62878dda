"""Throughput of SRNF, tangent fields and their inverse on batches of branch grids.

Prints one table row per operation: branch grids per second (median of
repeats) on the chosen device and thread count. Target: 50,000 grids/s for
each on 2 CPU cores, 32x32 grids.
"""

from __future__ import annotations

import argparse
import time

import torch

from treegen.runtime import add_allocator_option, apply_allocator_option

from treegen import geometry as G


def bench(fn, repeats):
    fn()  # warm-up (caches, allocator)
    times = []
    for _ in range(repeats):
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        t0 = time.perf_counter()
        fn()
        if torch.cuda.is_available():
            torch.cuda.synchronize()
        times.append(time.perf_counter() - t0)
    times.sort()
    return times[len(times) // 2]


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--branches", type=int, default=4096, help="branch grids per batch")
    ap.add_argument("--grid", type=int, nargs=2, default=(32, 32), metavar=("H", "W"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--repeats", type=int, default=7)
    ap.add_argument("--device", default="cpu")
    ap.add_argument("--dtype", default="float32", choices=["float32", "float64"])
    add_allocator_option(ap)
    args = ap.parse_args()
    apply_allocator_option(args)
    torch.set_num_threads(args.threads)
    dtype = getattr(torch, args.dtype)
    H, W = args.grid
    n = args.branches
    g = torch.Generator().manual_seed(0)
    # a batch of branches shaped like trees: 64 trees of n/64 slots
    points = torch.randn(64, n // 64, H, W, 3, generator=g, dtype=dtype).to(args.device)
    parent = torch.arange(-1, n // 64 - 1).expand(64, -1).to(args.device)
    s = torch.full((64, n // 64), 0.5, dtype=dtype, device=args.device)
    mask = torch.ones(64, n // 64, dtype=torch.bool, device=args.device)
    t_u, t_v = G.tangent(points)
    ops = {
        "srnf": lambda: G.srnf(points),
        "tangent": lambda: G.tangent(points),
        "inverse (per branch)": lambda: G.surface_from_tangent(t_u, t_v),
        "inverse + placement": lambda: G.from_tangent(t_u, t_v, parent, s, mask),
    }
    print(
        f"device={args.device} threads={torch.get_num_threads()} dtype={args.dtype} grid={H}x{W} "
        f"batch={n} branches allocator={args.allocator}"
    )
    print(f"{'operation':<24}{'ms/batch':>10}{'grids/s':>12}{'target':>10}{'ok':>5}  (target: issue 2)")
    for name, fn in ops.items():
        with torch.no_grad():
            t = bench(fn, args.repeats)
        rate = n / t
        print(f"{name:<24}{t * 1e3:>10.1f}{rate:>12,.0f}{50000:>10,}{'yes' if rate >= 50000 else 'NO':>5}")


if __name__ == "__main__":
    main()
