"""Scaling of collection-level work over workers on one machine (treegen.parallel).

For each backend (processes, and a dask LocalCluster) and 1, 2 and 4
workers, times:

* a 200 x 200 distance matrix (19,900 pairs) with ``distance_matrix``
  (``.npy`` memory map, blocks of 25 x 25 pairs, resumable bookkeeping
  included): the cheap registration (``rotation="none", reparam=False``:
  branch matching and the distance) so the whole script runs in minutes;
* one "Karcher iteration": the 200 trees registered onto one fixed tree with
  the full registration (rotation search, matching, local
  reparameterisations) through ``backend.map``, which is what
  ``treegen.karcher_mean`` does once per iteration.

Trees: ``herb`` (11 to 16 branches), 16 x 16 grids, seed 0, float32.
Speed-ups are over 1 worker of the same backend; the in-process row is the
serial baseline. Worker start-up (spawning processes, importing torch) is
timed apart. Every run's matrix is compared with the in-process one (the max |diff| column).

More workers than cores cannot be faster: on a 2-core machine the 4-worker
rows show the cost of oversubscription, not a speed-up.
"""

from __future__ import annotations

import argparse
import functools
import hashlib
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from treegen.data.species import generate_trees
from treegen.parallel import available_cpus, distance_matrix, get_backend, split_trees
from treegen.registration import register
from treegen.runtime import add_allocator_option, apply_allocator_option

MATRIX_OPTIONS = {"rotation": "none", "reparam": False}


def source_digest() -> str:
    """Digest of treegen's sources: workers started later import the files as they are then."""
    import treegen

    h = hashlib.sha256()
    for path in sorted(Path(treegen.__file__).parent.rglob("*.py")):
        h.update(path.read_bytes())
    return h.hexdigest()


def run(spec: dict, trees, items, block: int, folder: Path, reference):
    t0 = time.perf_counter()
    backend = get_backend(spec)
    with backend:
        # warm-up: every worker started and its imports done before timing
        backend.map(time.sleep, [0.3] * (2 * backend.workers))
        start = time.perf_counter() - t0
        t0 = time.perf_counter()
        D = distance_matrix(trees, folder / f"{spec['name']}-{backend.workers}.npy", block=block,
                            backend=backend, progress=False, **MATRIX_OPTIONS)
        matrix_s = time.perf_counter() - t0
        D = np.array(D)
        t0 = time.perf_counter()
        results = backend.map(functools.partial(register, items[0]), items)
        karcher_s = time.perf_counter() - t0
    dist = np.array([r.distance for r in results])
    dev = 0.0 if reference is None else float(np.abs(D - reference[0]).max())
    kdev = 0.0 if reference is None else float(np.abs(dist - reference[1]).max())
    return {"start": start, "matrix": matrix_s, "karcher": karcher_s, "dev": max(dev, kdev)}, (D, dist)


def main():
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("-n", type=int, default=200, help="trees (default 200)")
    ap.add_argument("--species", default="herb")
    ap.add_argument("--grid", type=int, nargs=2, default=(16, 16), metavar=("H", "W"))
    ap.add_argument("--block", type=int, default=25, help="block side of the matrix (default 25)")
    ap.add_argument("--workers", type=int, nargs="+", default=[1, 2, 4])
    ap.add_argument("--backends", nargs="+", default=["processes", "dask"], choices=["processes", "dask"])
    add_allocator_option(ap)
    args = ap.parse_args()
    apply_allocator_option(args)
    print(f"allocator={args.allocator}")

    trees = generate_trees(args.species, args.n, 0, grid=tuple(args.grid))
    items = split_trees(trees)  # one tree per task, not views of the whole batch
    branches = trees.num_branches_per_tree()
    pairs = args.n * (args.n - 1) // 2
    print(f"# {args.n} {args.species} trees ({int(branches.min())}-{int(branches.max())} branches), "
          f"grid {args.grid[0]}x{args.grid[1]}; {available_cpus()} cores available")
    print(f"# matrix: {pairs} pairs, block {args.block}, options {MATRIX_OPTIONS}; "
          f"karcher iteration: {args.n} full registrations onto tree 0")
    digest = source_digest()
    folder = Path(tempfile.mkdtemp(prefix="bench_scale_"))
    try:
        base, reference = run({"name": "inprocess"}, trees, items, args.block, folder, None)
        header = (f"{'backend':<10} {'workers':>7} {'start s':>8} {'matrix s':>9} {'pairs/s':>8} {'speed-up':>8} "
                  f"{'karcher s':>9} {'speed-up':>8} {'max |diff|':>10}")
        print(header)
        print("-" * len(header))

        def row(name, w, r, one):
            print(f"{name:<10} {w:>7} {r['start']:>8.1f} {r['matrix']:>9.1f} {pairs / r['matrix']:>8.0f} "
                  f"{one['matrix'] / r['matrix']:>7.2f}x {r['karcher']:>9.1f} {one['karcher'] / r['karcher']:>7.2f}x "
                  f"{r['dev']:>10.1e}", flush=True)

        row("inprocess", 1, base, base)
        for name in args.backends:
            one = None
            for w in args.workers:
                r, _ = run({"name": name, "workers": w}, trees, items, args.block, folder, reference)
                one = one or r
                row(name, w, r, one)
    finally:
        shutil.rmtree(folder, ignore_errors=True)
    if source_digest() != digest:
        print("# warning: treegen's sources changed during the run; workers started after the change ran the new "
              "code, so differences in the last column may come from that")
    if max(args.workers) > available_cpus():
        print(f"# note: only {available_cpus()} cores here; rows with more workers than cores cannot be faster")


if __name__ == "__main__":
    main()
