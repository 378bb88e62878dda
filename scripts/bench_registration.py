"""Registration benchmark: time and peak memory by tree size, the paper's Tables 1 and 2, reparameterisation speed.

Prints:

1. seconds and peak memory (resident set, a fresh process per size) to
   register pairs of generated trees of about 50, 500, 5,000 and 15,000
   branches: up to 500 branches the median of ``--repeats`` calls less the
   first (which builds the basis tables), one cold call above (the table
   says which). Targets on 2 CPU cores: 50
   branches under 0.5 s, 15,000 under 60 s and 8 GiB;
2. one 32x32 surface pair's local reparameterisation, amortised over a
   batch of pairs (target: under 10 ms);
3. accuracy at the limit of the grid: continuous trees against copies
   sampled at smooth warps with sub-cell shifts (turned, siblings
   permuted), at 32x24 and 32x32, for every rotation mode: distance after /
   before, rotation error, worst mapped point, and the relative difference
   of ``d(a, b)`` and ``d(b, a)`` (targets: 1%, 0.5 degrees, 1%);
4. the cycle-consistency error (points with ``||x - x'|| > eps`` after
   source -> target -> source, trees in the unit sphere): over the points
   mapped both ways, and over all points with the unmapped ones counted as
   errors (the paper's "percentage of points"), with the share mapped;
   over 16 random pairs of one species and 16 synthetic ground-truth pairs
   (a tree and a rotated, sibling-permuted copy warped by a random
   diffeomorphism from a basis other than the registration's), where the
   error against the true correspondence is printed too. Target: under 1%
   at eps = 0.01 on the synthetic pairs;
5. the geodesic length after / before registration, as the paper's ratio
   of mean lengths (0.49) and as the mean of the per-pair ratios, with the
   mean lengths; for the random pairs as generated and for the same pairs
   with each source stored as a scan would store it (random sibling order,
   ring starts and turn about z: the same shapes), which shows how much the
   generator's stored order helps "before"; then a table of every built-in
   plant species (``--species``), "before" as the paper defines it (no
   rotation, the stored child order, no reparameterisation);
6. the loss of the pruned (large-tree) matching against the exhaustive one.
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
sys.path.insert(0, str(ROOT / "tests"))  # conftest.smooth_pair: the synthetic ground truth of the tests

SIZES = {50: ("broadleaf", 50), 500: ("broadleaf", 500), 5000: ("benchmark", 5000), 15000: ("benchmark", 15000)}
TIME_TARGETS = {50: 0.5, 15000: 60.0}  # seconds (design.md section 4); 15,000 branches also under 8 GiB
MEMORY_TARGET_GIB = 8.0
CYCLE_TARGET = 0.01  # share of points at eps = 0.01 (design.md: under 1% on synthetic ground truth)
PAPER_RATIO = 0.49
REPARAM_TARGET_MS = 10.0


def _verdict(ok: bool) -> str:
    return "yes" if ok else "NO"


def _one_size(size: int, repeats: int, allocator: str) -> dict:
    import resource

    import torch

    from treegen.data.species import generate_tree
    from treegen.registration import register
    from treegen.runtime import tune_allocator

    if allocator == "tuned":
        tune_allocator()
    torch.set_num_threads(2)
    species, cap = SIZES[size]
    a = generate_tree(species, 1, max_branches=cap)
    b = generate_tree(species, 2, max_branches=cap)
    warm = size <= 500
    times = []
    for _ in range(max(1, repeats) if warm else 1):
        t0 = time.perf_counter()
        r = register(a, b)
        times.append(time.perf_counter() - t0)
    if warm and len(times) > 1:
        times = times[1:]  # the first call builds the basis tables and solver matrices
    peak = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 2**20  # KiB -> GiB
    return {
        "branches": [int(a.num_branches_per_tree()), int(b.num_branches_per_tree())],
        "seconds": statistics.median(times),
        "runs": len(times),
        "warm": warm and repeats > 1,
        "peak_gib": peak,
        "strategy": r.strategy,
        "ratio": r.distance / r.distance_before,
    }


def _time_table(args) -> None:
    print(f"registration time and peak memory (a fresh process per size, 2 threads, allocator={args.allocator})")
    print(f"{'size':>7}{'branches':>14}{'strategy':>12}{'runs':>9}{'seconds':>9}{'peak GiB':>10}{'d/d0':>8}"
          f"{'target':>14}{'ok':>5}")
    for size in args.sizes:
        cmd = [sys.executable, __file__, "--one-size", str(size), "--repeats", str(args.repeats),
               "--allocator", args.allocator]
        out = subprocess.run(cmd, capture_output=True, text=True)
        if out.returncode != 0:
            print(f"{size:>7}  failed: {out.stderr.strip().splitlines()[-1] if out.stderr else out.returncode}")
            continue
        r = json.loads(out.stdout.strip().splitlines()[-1])
        br = "/".join(map(str, r["branches"]))
        runs = f"{r['runs']} {'warm' if r['warm'] else 'cold'}"
        target, ok = "-", "-"
        if size in TIME_TARGETS:
            target = f"< {TIME_TARGETS[size]:g} s"
            good = r["seconds"] < TIME_TARGETS[size]
            if size == 15000:
                target += f", {MEMORY_TARGET_GIB:g} GiB"
                good = good and r["peak_gib"] < MEMORY_TARGET_GIB
            ok = _verdict(good)
        print(f"{size:>7}{br:>14}{r['strategy']:>12}{runs:>9}{r['seconds']:>9.2f}{r['peak_gib']:>10.2f}"
              f"{r['ratio']:>8.3f}{target:>14}{ok:>5}")


def _reparam_speed(n_pairs: int, repeats: int) -> None:
    """One 32x32 pair's reparameterisation, amortised in a batch, as register() runs it (two rounds)."""
    import torch

    from treegen.data.species import generate_tree
    from treegen.registration.reparam import ReparamBasis, optimize_reparam

    a = generate_tree("broadleaf", 1, max_branches=n_pairs)
    b = generate_tree("broadleaf", 2, max_branches=n_pairs)
    qa, qb = a.srnf()[0], b.srnf()[0]
    P = min(qa.shape[0], qb.shape[0])
    qa, qb = qa[:P], qb[:P]
    shift = torch.zeros(P, dtype=torch.int64)
    basis = ReparamBasis()

    def run():
        coef = None
        for _ in range(2):  # register() refines twice, from the first round's result
            coef, _, _ = optimize_reparam(qa, qb, shift, basis, iterations=30, init=coef)
        return coef

    run()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        run()
        times.append(time.perf_counter() - t0)
    ms = 1000 * statistics.median(times) / P
    print(f"\nlocal reparameterisation, {P} pairs of 32x32 branch surfaces in one batch "
          f"({basis.num_coefficients} coefficients, 2 x 30 steps), median of {repeats}")
    print(f"  {ms:.2f} ms per pair (target < {REPARAM_TARGET_MS:g} ms): {_verdict(ms < REPARAM_TARGET_MS)}")


def _pairs(species: str, n: int, grid, max_branches: int | None = None):
    from treegen.data.species import generate_tree

    return [(generate_tree(species, 100 + 2 * i, grid=grid, max_branches=max_branches),
             generate_tree(species, 101 + 2 * i, grid=grid, max_branches=max_branches)) for i in range(n)]


def _as_scanned(pairs, seed: int = 0):
    """The pairs with each source as a scan would store it: its siblings in a random order, each ring
    starting at a random point and the tree turned about ``z`` by a random angle (the same shape)."""
    import math

    import torch
    from conftest import permute_siblings

    g = torch.Generator().manual_seed(seed)
    out = []
    for t1, t2 in pairs:
        t2, _ = permute_siblings(t2, seed=int(torch.randint(0, 2**31, (1,), generator=g)))
        N, H, W = t2.num_slots, *t2.grid_size
        start = torch.randint(0, W, (N,), generator=g)
        cols = torch.remainder(torch.arange(W)[None, :] + start[:, None], W)
        rolled = torch.gather(t2.points[0], 2, cols[:, None, :, None].expand(-1, H, -1, 3))
        a = 2 * math.pi * float(torch.rand((), generator=g))
        turn = torch.tensor([[math.cos(a), -math.sin(a), 0.0], [math.sin(a), math.cos(a), 0.0], [0.0, 0.0, 1.0]],
                            dtype=rolled.dtype)
        out.append((t1, t2.with_points((rolled @ turn.T)[None])))
    return out


def _synthetic_pairs(n: int, amplitude: float):

    from conftest import smooth_pair

    from treegen.registration.reparam import ReparamBasis

    out = []
    for i in range(n):
        # warps from (3, 2): the registration searches another basis, so its inverse is not simply in it
        target, source, truth = smooth_pair(depth=3, children=3, seed=i, amplitude=amplitude, factor=2,
                                            rotation_seed=50 + i, basis=ReparamBasis(3, 2))
        out.append((target, source, truth))
    return out


def _truth_errors(target, source, truth, eps) -> dict:
    """Share of source grid points whose registered counterpart is farther than ``eps`` from the true one.

    Distances in units of the target scaled into the unit sphere (as the cycle
    consistency's); a point mapped to the wrong branch counts as an error.
    """
    from conftest import mapped_and_true_points

    from treegen.registration import register

    got, true_pts, right, _ = mapped_and_true_points(target, source, truth, register(target, source))
    radius = float((target.points[0] - target.points[0, 0, 0].mean(0)).norm(dim=-1).max())  # normalize(scale=True)
    dist = (got - true_pts).norm(dim=1) / radius
    return {e: float(((dist > e) | ~right).double().mean()) for e in eps}


def _quality(pairs, label: str, truth: bool = False) -> None:
    from treegen.metrics.registration import (
        EPSILONS,
        cycle_consistency,
        geodesic_lengths,
    )

    cycles, before, after, truths = [], [], [], []
    for t1, t2, *rest in pairs:
        t1f, t2f = (t.to(dtype=__import__("torch").float32) for t in (t1, t2))
        cycles.append(cycle_consistency(t1f, t2f))
        b, a = geodesic_lengths(t1f, t2f)
        before.append(b)
        after.append(a)
        if truth:
            truths.append(_truth_errors(t1, t2, rest[0], EPSILONS))
    mapped = [c["mapped"] for c in cycles]
    print(f"\ncycle-consistency error, {label} ({len(pairs)} pairs; points mapped both ways: "
          f"mean {100 * statistics.mean(mapped):.1f}%, min {100 * min(mapped):.1f}%)")
    head = f"{'eps':>6}{'mapped: mean %':>16}{'median %':>10}{'all: mean %':>13}{'median %':>10}"
    print(head + (f"{'vs truth: mean %':>18}" if truth else ""))
    for e in EPSILONS:
        m = [100 * c["errors"][e] for c in cycles]
        a = [100 * c["errors_all"][e] for c in cycles]
        line = f"{e:>6}{statistics.mean(m):>16.2f}{statistics.median(m):>10.2f}{statistics.mean(a):>13.2f}{statistics.median(a):>10.2f}"
        if truth:
            line += f"{statistics.mean(100 * t[e] for t in truths):>18.2f}"
        print(line)
    if truth:
        worst = statistics.mean(c["errors_all"][0.01] for c in cycles)
        print(f"  target: under {100 * CYCLE_TARGET:g}% at eps = 0.01 over all points: {_verdict(worst < CYCLE_TARGET)}")
    ratio_of_means = statistics.mean(after) / statistics.mean(before)
    ratios = [a / b for a, b in zip(after, before)]
    print(f"geodesic length after / before registration: {ratio_of_means:.3f} as a ratio of mean lengths "
          f"({statistics.mean(after):.4g} / {statistics.mean(before):.4g}; "
          f"paper: {PAPER_RATIO}; lower: {_verdict(ratio_of_means < PAPER_RATIO)}); per pair: mean "
          f"{statistics.mean(ratios):.3f}, median {statistics.median(ratios):.3f}, std {statistics.pstdev(ratios):.3f}")
    return {"pairs": len(pairs), "before": statistics.mean(before), "after": statistics.mean(after),
            "ratio": ratio_of_means, "cycle_mapped": statistics.mean(100 * c["errors"][0.01] for c in cycles),
            "cycle_all": statistics.mean(100 * c["errors_all"][0.01] for c in cycles)}


def _continuous_table(n: int) -> None:
    """Continuous trees against copies sampled at warped, sub-cell shifted points (tests/continuous.py)."""
    import numpy as np
    from continuous import continuous_pair, mapped_point_errors, rotation_error_degrees

    from treegen.registration import register

    print(f"\ncontinuous surfaces vs copies sampled at smooth warps with sub-cell shifts, turned and sibling-permuted "
          f"({n} seeds per row; targets: after/before <= 1%, rotation <= 0.5 deg, every point within 1% of the tree)")
    print(f"{'grid':>7} {'rotation':>9} {'after/before %':>15} {'max':>7} {'rotation deg':>13} {'max':>7} "
          f"{'points max %':>13} {'d(a,b) vs d(b,a)':>17} {'s/pair':>7}  ok")
    for grid in ((32, 24), (32, 32)):
        for rotation in ("none", "upright", "so3"):
            ratio, angle, worst, asym, secs = [], [], [], [], []
            for seed in range(n):
                target, source, truth = continuous_pair(grid, seed=seed, rotation=rotation)
                t0 = time.perf_counter()
                r = register(target, source, rotation=rotation)
                secs.append(time.perf_counter() - t0)
                back = register(source, target, rotation=rotation)
                ratio.append(100 * r.distance / r.distance_before)
                angle.append(rotation_error_degrees(r, truth))
                worst.append(100 * float(np.max(mapped_point_errors(target, source, truth, r))))
                asym.append(abs(r.distance - back.distance) / r.distance)
            ok = max(ratio) <= 1.0 and max(angle) <= 0.5 and max(worst) <= 1.0
            print(f"{grid[0]}x{grid[1]:<4} {rotation:>9} {statistics.mean(ratio):>15.3f} {max(ratio):>7.3f} "
                  f"{statistics.mean(angle):>13.3f} {max(angle):>7.3f} {max(worst):>13.3f} {max(asym):>17.1e} "
                  f"{statistics.median(secs):>7.2f}  {_verdict(ok)}")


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
    from treegen.runtime import add_allocator_option

    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--sizes", type=int, nargs="*", default=list(SIZES), choices=list(SIZES))
    ap.add_argument("--repeats", type=int, default=5, help="warm timing runs per size up to 500 branches")
    ap.add_argument("--pairs", type=int, default=16)
    ap.add_argument("--species", nargs="*", default=None,
                    help="species of the random pairs (default: every built-in plant species)")
    ap.add_argument("--max-branches", type=int, default=40, help="branch cap of the random pairs (default 40)")
    ap.add_argument("--amplitudes", type=float, nargs="*", default=[0.02, 0.05],
                    help="warp amplitudes of the synthetic pairs (the tests use 0.02 and 0.05)")
    ap.add_argument("--reparam-pairs", type=int, default=256)
    ap.add_argument("--continuous", type=int, default=4, help="seeds per row of the continuous-surface table")
    ap.add_argument("--one-size", type=int, help=argparse.SUPPRESS)
    add_allocator_option(ap)
    args = ap.parse_args()
    if args.one_size is not None:
        print(json.dumps(_one_size(args.one_size, args.repeats, args.allocator)))
        return
    import torch

    from treegen.runtime import apply_allocator_option

    apply_allocator_option(args)
    torch.set_num_threads(2)
    if args.sizes:
        _time_table(args)
    if args.reparam_pairs:
        _reparam_speed(args.reparam_pairs, 3)
    if args.continuous:
        _continuous_table(args.continuous)
    if args.pairs:
        from treegen.data.species import list_species

        species = args.species or [name for name in list_species() if name != "benchmark"]
        summary = []
        for k, name in enumerate(species):
            pairs = _pairs(name, args.pairs, (32, 32), args.max_branches)
            summary.append((name, _quality(pairs, f"random pairs of '{name}' (at most {args.max_branches} branches)")))
            if k == 0:
                _quality(_as_scanned(pairs), f"the same pairs, each source stored as a scan would store it "
                                             f"(random sibling order, ring starts and turn about z)")
        _species_table(summary)
        for amplitude in args.amplitudes:
            _quality(_synthetic_pairs(args.pairs, amplitude),
                     f"synthetic ground truth, warp amplitude {amplitude:g} (tree vs rotated, permuted, warped copy)",
                     truth=True)
        _strategy_loss(_pairs(species[0], args.pairs, (32, 32), args.max_branches))


def _species_table(summary) -> None:
    """The paper's Tables 1 and 2 side by side for every species: geodesic lengths before (no rotation, stored
    child order, no reparameterisation) and after registration, and the cycle-consistency error at eps = 0.01."""
    print(f"\nby species (before: the paper's definition; paper: ratio {PAPER_RATIO}, cycle error 3% at eps = 0.01)")
    print(f"{'species':<11}{'pairs':>6}{'before':>10}{'after':>10}{'ratio':>8}{'cycle % mapped':>16}{'cycle % all':>13}")
    for name, row in summary:
        print(f"{name:<11}{row['pairs']:>6}{row['before']:>10.4g}{row['after']:>10.4g}{row['ratio']:>8.3f}"
              f"{row['cycle_mapped']:>16.2f}{row['cycle_all']:>13.2f}")


if __name__ == "__main__":
    main()
