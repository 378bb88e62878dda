"""Speed of the procedural species generator (treegen.data.species).

Prints one row per species: mean branches per tree, trees per second and
branch grids per second (each tree generated alone, seeds 0, 1, ...), then
the target for trees of about 100 branches (>= 10 trees/s on 2 CPU cores,
32x32 grids) and the time for one ``benchmark`` tree of about 15,000 branches.
"""

from __future__ import annotations

import argparse
import time

import torch

from treegen.runtime import add_allocator_option, apply_allocator_option

from treegen.data.species import SPECIES, generate_tree, list_species


def measure(name, grid, trees):
    """``(mean branches, trees/s, branch grids/s)`` over seeds ``0 .. trees-1`` of one species."""
    generate_tree(name, 10_000, grid=grid)  # warm-up (allocator, caches)
    branches = 0
    t0 = time.perf_counter()
    for seed in range(trees):
        branches += int(generate_tree(name, seed, grid=grid).num_branches_per_tree()[0])
    dt = time.perf_counter() - t0
    return branches / trees, trees / dt, branches / dt


def main():
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--grid", type=int, nargs=2, default=(32, 32), metavar=("H", "W"))
    ap.add_argument("--threads", type=int, default=2)
    ap.add_argument("--trees", type=int, default=30, help="trees per species (seeds 0 .. trees-1)")
    ap.add_argument("--target-species", default="shrub", help="species of about 100 branches for the target line")
    add_allocator_option(ap)
    args = ap.parse_args()
    apply_allocator_option(args)
    torch.set_num_threads(args.threads)
    grid = tuple(args.grid)
    print(f"treegen procedural species, grid {grid[0]}x{grid[1]}, {args.threads} threads, float32, "
          f"allocator {args.allocator}")
    print(f"{'species':<10} {'trees':>5} {'branches/tree':>14} {'trees/s':>9} {'branch grids/s':>15}")
    results = {}
    for name in list_species():
        if name == "benchmark":
            continue
        mean, tps, bps = measure(name, grid, args.trees)
        results[name] = (mean, tps)
        print(f"{name:<10} {args.trees:>5} {mean:>14.1f} {tps:>9.1f} {bps:>15,.0f}")
    mean, tps = results.get(args.target_species) or measure(args.target_species, grid, args.trees)[:2]
    verdict = "met" if tps >= 10 else "NOT met"
    print(f"target: trees of ~100 branches ({args.target_species}, mean {mean:.0f} branches): "
          f"{tps:.1f} trees/s (issue 3's target >= 10 trees/s): {verdict}")
    times = []
    for seed in range(4):  # the first one also pays for fresh memory (page faults); median of the others
        t0 = time.perf_counter()
        tree = generate_tree("benchmark", seed, grid=grid)
        times.append(time.perf_counter() - t0)
    count = int(tree.num_branches_per_tree()[0])
    warm = sorted(times[1:])[1]
    print(f"benchmark tree: {count:,} branches (cap {SPECIES['benchmark'].max_branches:,}) in {warm:.2f} s "
          f"(median of 3, {count / warm:,.0f} branch grids/s); the first one, with fresh memory: {times[0]:.2f} s")


if __name__ == "__main__":
    main()
