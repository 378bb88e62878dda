"""Statistics benchmark: 7-step geodesics, the end-to-end fit, and the Karcher mean + fit at collection scale.

Targets (2 CPU cores): a 7-step geodesic between registered trees (design.md,
issue 5; here shrubs of 37 and 100 branches) in under 0.1 s; the fit row times
``treegen fit`` on ``configs/shrub.yaml`` (data, Karcher mean, PCA, previews)
against the 10 minutes issue 5 allows the README's main job; the scale rows
(``--scale``) time the Karcher mean and the fit of the generator on ``n``
shrubs of the config (16, 64, 256 by default) and print the template's size
and each iteration's mean time: under 5 minutes for 64 and 20 for 256
(issue 15), each iteration's time growing linearly in ``n``. Generation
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
    ap.add_argument("--scale", nargs="*", type=int, default=None, metavar="N",
                    help="time the Karcher mean + fit on N shrubs each (no value: 16 64 256)")
    ap.add_argument("--transform", type=int, default=None, metavar="N",
                    help="time PCAGaussian.transform of N new shrubs of 20 branches onto a fitted model (issue 18)")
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
    if args.scale is not None:
        _scale(args.scale or [16, 64, 256])
    if args.transform is not None:
        _transform(args.transform)


SCALE_TARGETS = {64: 300.0, 256: 1200.0}  # seconds, Karcher mean + fit (issue 15)


def _scale(sizes: list[int]) -> None:
    from treegen import karcher_mean
    from treegen.models import PCAGaussian
    from treegen.pipeline import load_config, load_trees

    cfg = load_config(ROOT / "configs" / "shrub.yaml")
    reg = dict(cfg["weights"], **cfg["registration"])
    print(f"\nKarcher mean + fit of configs/shrub.yaml's shrubs (cap {cfg['data']['max_branches']}, "
          f"min_support {cfg['karcher']['min_support']}, {cfg['karcher']['iterations']} iterations)")
    print(f"{'n':>6}{'slots':>7}{'coverage':>10}{'iterations':>12}{'s/iteration':>13}{'s/it/tree':>11}"
          f"{'karcher s':>11}{'fit s':>8}{'total s':>9}{'target':>8}{'ok':>5}")
    for n in sizes:
        cfg["data"]["n"] = n
        trees = load_trees(cfg)
        t0 = time.perf_counter()
        km = karcher_mean(trees, iterations=cfg["karcher"]["iterations"], tol=cfg["karcher"]["tol"],
                          min_support=cfg["karcher"]["min_support"], progress=False, **reg)
        t1 = time.perf_counter()
        m = cfg["model"]
        PCAGaussian(n_components=m["n_components"], lambda_p=cfg["weights"]["lambda_p"], truncation=m["truncation"],
                    min_branch_fraction=m["min_branch_fraction"], presence=m["presence"]).fit(
            km.registered, branch_counts=km.template.branches)
        t2 = time.perf_counter()
        per_it = (t1 - t0) / max(1, km.iterations)
        target = SCALE_TARGETS.get(n)
        ok = "-" if target is None else ("yes" if t2 - t0 < target else "NO")
        print(f"{n:>6}{km.template.num_slots:>7}{100 * float(km.template.coverage.mean()):>9.1f}%{km.iterations:>12}"
              f"{per_it:>13.1f}{per_it / n:>11.3f}{t1 - t0:>11.1f}{t2 - t1:>8.1f}{t2 - t0:>9.1f}"
              f"{'-' if target is None else f'{target:.0f}':>8}{ok:>5}", flush=True)


TRANSFORM_TARGET = 10.0  # new 20-branch trees per second (issue 18)


def _transform(n: int) -> None:
    from treegen import karcher_mean
    from treegen.data.species import generate_tree
    from treegen.models import PCAGaussian
    from treegen.pipeline import load_config, load_trees

    cfg = load_config(ROOT / "configs" / "shrub.yaml")
    reg = dict(cfg["weights"], **cfg["registration"])
    trees = load_trees(cfg)
    km = karcher_mean(trees, iterations=cfg["karcher"]["iterations"], tol=cfg["karcher"]["tol"],
                      min_support=cfg["karcher"]["min_support"], progress=False, **reg)
    model = PCAGaussian(n_components=cfg["model"]["n_components"], lambda_p=cfg["weights"]["lambda_p"]).fit(km)
    H, W = cfg["grid"]
    new = [generate_tree("shrub", 10_000 + i, grid=(H, W), max_branches=20) for i in range(n)]
    from treegen.parallel import ProcessBackend

    print(f"\ntransform of {n} new shrubs ({sum(t.num_branches_per_tree().item() for t in new) / n:.1f} branches, "
          f"{H}x{W}) onto a model of {len(trees)} ({model.parent_.shape[0]} slots), {cfg['registration']}")
    print(f"{'path':<28}{'trees/s':>10}{'coverage mean':>15}{'min':>8}{'target':>8}{'ok':>5}")
    with ProcessBackend(2) as workers:
        for label, backend in (("in process, batched", None), ("2 worker processes", workers)):
            model.transform(new[:2], backend=backend, **reg)  # warm caches (and the workers)
            t0 = time.perf_counter()
            _, coverage = model.transform(new, return_coverage=True, backend=backend, **reg)
            rate = n / (time.perf_counter() - t0)
            print(f"{label:<28}{rate:>10.1f}{100 * float(coverage.mean()):>14.1f}%{100 * float(coverage.min()):>7.1f}%"
                  f"{TRANSFORM_TARGET:>8.0f}{'yes' if rate >= TRANSFORM_TARGET else 'NO':>5}", flush=True)


if __name__ == "__main__":
    main()
