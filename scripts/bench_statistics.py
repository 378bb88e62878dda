"""Statistics benchmark: 7-step geodesics between registered trees, and the end-to-end fit of the default species.

Targets (2 CPU cores): a 7-step geodesic between registered trees (design.md,
issue 5; here shrubs of 37 and 100 branches) in under 0.1 s; the fit row times
``treegen fit`` on ``configs/shrub.yaml`` (data, Karcher mean, PCA, previews)
against the 10 minutes issue 5 allows the README's main job. Generation
throughput is measured by ``scripts/bench_generation_pca.py``.
"""

from __future__ import annotations

import argparse
import time
from pathlib import Path

import torch

from treegen.runtime import add_allocator_option, apply_allocator_option

ROOT = Path(__file__).resolve().parents[1]


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--repeats", type=int, default=20)
    ap.add_argument("--no-fit", action="store_true", help="skip the end-to-end fit")
    add_allocator_option(ap)
    args = ap.parse_args()
    from treegen.data.species import generate_tree
    from treegen.geodesic import geodesic
    from treegen.registration import register
    apply_allocator_option(args)
    torch.set_num_threads(2)
    print(f"threads=2 allocator={args.allocator}")
    a = generate_tree("shrub", 11, max_branches=100)
    b = generate_tree("shrub", 12, max_branches=100)
    layout = register(a, b, rotation="upright").layout
    geodesic(layout, steps=7)
    times = []
    for _ in range(args.repeats):
        t0 = time.perf_counter()
        geodesic(layout, steps=7)
        times.append(time.perf_counter() - t0)
    times.sort()
    med = times[len(times) // 2]
    print(f"{'task':<52}{'seconds':>10}{'target':>10}{'ok':>5}")
    label = f"7-step geodesic, registered trees ({layout.num_slots} slots)"
    print(f"{label:<52}{med:>10.4f}{0.1:>10.1f}{'yes' if med < 0.1 else 'NO':>5}")
    if not args.no_fit:
        import tempfile

        from treegen.pipeline import load_config, run_fit

        cfg = load_config(ROOT / "configs" / "shrub.yaml")
        with tempfile.TemporaryDirectory() as tmp:
            t0 = time.perf_counter()
            summary = run_fit(cfg, Path(tmp) / "run", progress=False)
            total = time.perf_counter() - t0
        s = summary["seconds"]
        print(f"{'fit configs/shrub.yaml (' + str(summary['trees']) + ' trees), total':<52}{total:>10.1f}{600:>10}{'yes' if total < 600 else 'NO':>5}")
        for key in ("data", "karcher_mean", "pca", "previews"):
            if key in s:
                print(f"{'  ' + key:<52}{s[key]:>10.1f}")


if __name__ == "__main__":
    main()
