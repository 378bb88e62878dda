"""Registration benchmark: time and peak memory by tree size, the paper's Tables 1 and 2.

Prints three tables:

1. seconds and peak memory (resident set, measured in a fresh process per
   size) to register pairs of generated trees of about 50, 500, 5,000 and
   15,000 branches (targets on 2 CPU cores: 50 branches under 0.5 s, 15,000
   under 60 s and 8 GB);
2. cycle-consistency error (share of points with ||x - x'|| > eps after
   source -> target -> source, trees in the unit sphere) over 16 pairs of one
   species, and over 16 synthetic ground-truth pairs (a tree and a rotated,
   sibling-permuted, reparameterised copy);
3. geodesic length after / before registration over the same 16 pairs;
4. the loss of the pruned (large-tree) matching against the exhaustive one
   on the same pairs.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import time
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]

SIZES = {50: ("broadleaf", 50), 500: ("broadleaf", 500), 5000: ("benchmark", 5000), 15000: ("benchmark", 15000)}


def _one_size(size: int) -> dict:
    import resource

    import torch

    from treegen.data.species import generate_tree
    from treegen.registration import register
    from treegen.runtime import tune_allocator

    tune_allocator()
    torch.set_num_threads(2)
    species, cap = SIZES[size]
    a = generate_tree(species, 1, max_branches=cap)
    b = generate_tree(species, 2, max_branches=cap)
    if size <= 500:  # warm caches (basis tables, solver) as a user's second call would
        register(generate_tree(species, 3, max_branches=20), generate_tree(species, 4, max_branches=20))
    t0 = time.perf_counter()
    r = register(a, b)
    seconds = time.perf_counter() - t0
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    return {
        "branches": [int(a.num_branches_per_tree()), int(b.num_branches_per_tree())],
        "seconds": seconds,
        "peak_gib": peak,
        "strategy": r.strategy,
        "ratio": r.distance / r.distance_before,
    }


def _pairs(species: str, n: int, grid):
    from treegen.data.species import generate_tree

    return [(generate_tree(species, 100 + 2 * i, grid=grid), generate_tree(species, 101 + 2 * i, grid=grid)) for i in range(n)]


def _synthetic_pairs(n: int):
    sys.path.insert(0, str(ROOT / "tests"))
    from conftest import smooth_pair

    out = []
    for i in range(n):
        target, source, _ = smooth_pair(depth=3, children=3, seed=i, amplitude=0.02, factor=2, rotation_seed=50 + i)
        out.append((target.to(dtype=__import__("torch").float32), source.to(dtype=__import__("torch").float32)))
    return out


def _quality(pairs, label: str) -> None:
    from treegen.metrics.registration import EPSILONS, cycle_consistency, geodesic_lengths

    cycles, ratios = [], []
    for t1, t2 in pairs:
        cycles.append(cycle_consistency(t1, t2)["errors"])
        before, after = geodesic_lengths(t1, t2)
        ratios.append(after / before)
    print(f"\ncycle-consistency error, {label} ({len(pairs)} pairs)")
    print(f"{'eps':>6}{'mean %':>10}{'median %':>10}{'std %':>10}")
    for e in EPSILONS:
        vals = [100 * c[e] for c in cycles]
        print(f"{e:>6}{statistics.mean(vals):>10.2f}{statistics.median(vals):>10.2f}{statistics.pstdev(vals):>10.2f}")
    print(f"geodesic length after / before registration: mean {statistics.mean(ratios):.3f}, "
          f"median {statistics.median(ratios):.3f}, std {statistics.pstdev(ratios):.3f} (paper: 0.49)")


def _strategy_loss(pairs) -> None:
    from treegen.registration import register

    rel, speed = [], []
    for t1, t2 in pairs:
        ex = register(t1, t2, strategy="exhaustive")
        pr = register(t1, t2, strategy="pruned")
        rel.append(pr.distance / ex.distance - 1.0)
        speed.append(ex.seconds / max(pr.seconds, 1e-9))
    print(f"\npruned (large-tree) matching against exhaustive, {len(pairs)} pairs small enough for both")
    print(f"  distance increase: mean {100 * statistics.mean(rel):.2f}%, median {100 * statistics.median(rel):.2f}%, "
          f"max {100 * max(rel):.2f}% (negative: pruned found a lower distance after reparameterisation)")
    print(f"  exhaustive / pruned time: mean {statistics.mean(speed):.2f}x")


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="*", default=list(SIZES), choices=list(SIZES))
    ap.add_argument("--pairs", type=int, default=16)
    ap.add_argument("--species", default="shrub", help="species of the 16 pairs of tables 2 and 3")
    ap.add_argument("--one-size", type=int, help=argparse.SUPPRESS)
    args = ap.parse_args()
    if args.one_size is not None:
        print(json.dumps(_one_size(args.one_size)))
        return
    print("registration time and peak memory (one fresh process per size, 2 threads)")
    print(f"{'target':>8}{'branches':>14}{'strategy':>12}{'seconds':>10}{'peak GiB':>10}{'d/d0':>8}")
    for size in args.sizes:
        out = subprocess.run([sys.executable, __file__, "--one-size", str(size)], capture_output=True, text=True)
        if out.returncode != 0:
            print(f"{size:>8}  failed: {out.stderr.strip().splitlines()[-1] if out.stderr else out.returncode}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        br = "/".join(map(str, r["branches"]))
        print(f"{size:>8}{br:>14}{r['strategy']:>12}{r['seconds']:>10.2f}{r['peak_gib']:>10.2f}{r['ratio']:>8.3f}")
    import torch

    torch.set_num_threads(2)
    if args.pairs:
        _quality(_pairs(args.species, args.pairs, (32, 32)), f"random pairs of '{args.species}'")
        _quality(_synthetic_pairs(args.pairs), "synthetic ground truth (tree vs rotated, permuted, reparameterised copy)")
        _strategy_loss(_pairs(args.species, args.pairs, (32, 32)))


if __name__ == "__main__":
    main()
