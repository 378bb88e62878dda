"""Fidelity benchmark: generated trees against held-out trees of the same species.

For every built-in plant species, with the branch cap, grid, registration,
Karcher and model settings of its config (``configs/<species>.yaml``),
fits on ``n`` training trees (seed 0, as ``treegen fit``), samples, and
compares with held-out trees of the same species (seed 1: other trees):

- per-tree statistics (:mod:`treegen.metrics.shape`: branch count, depth,
  height, crown width, total branch length, mean radius) as the two-sample
  Kolmogorov-Smirnov distance, samples (``--samples``) against held-out
  trees (``--held-out``);
- MMD, COV and 1-NNA (:mod:`treegen.metrics.generation`) on tangent-space
  distances in the model's layout: each held-out tree registered once onto
  the template (its mean) and put into the model's slots (what the slots
  do not hold is dropped, its coverage printed); samples are in the layout
  already. ``--set-size`` trees of each set (sample and held-out);
- invalid trees (:func:`treegen.metrics.tree_validity`, with the ground check
  of plants) among ``--validity-samples`` samples of a model made with the
  constructor's defaults (``PCAGaussian()``) fitted to the same trees, and
  among the configured model's samples.

Rows: ``training`` (the training trees themselves as the "generator": the
floor a model is judged against; its set metrics use ``n`` held-out trees
against the ``n`` training trees), ``treegen`` (the bounded template and
sampled presence) and ``paper`` (the union layout and the paper's
continuous presence, ``min_support=0``, ``presence="continuous"``).

Targets (issue 15): at n = 64 every KS <= 0.15, and at every n within 0.1
of the training row; 1-NNA <= 0.65; 0 invalid samples.
"""

from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import torch

from treegen.runtime import add_allocator_option, apply_allocator_option

ROOT = Path(__file__).resolve().parents[1]
PLANTS = ("conifer", "broadleaf", "shrub", "weeping", "herb")
KS_TARGET, KS_MARGIN, NNA_TARGET = 0.15, 0.1, 0.65


def _trees(species: str, cfg: dict, seed: int, n: int, offset: int = 0):
    from treegen.data.species import generate_tree, tree_seed
    from treegen.structures import TreeBatch

    cap, grid = cfg["data"]["max_branches"], tuple(cfg["grid"])
    return TreeBatch.cat([generate_tree(species, tree_seed(seed, offset + i), grid=grid, max_branches=cap)
                          for i in range(n)])


def _register_onto(mean, trees, options: dict, batch: int = 32):
    from treegen.registration import register_pairs

    items = [trees[i] for i in range(trees.batch_size)]
    out = []
    for i in range(0, len(items), batch):
        chunk = items[i : i + batch]
        out += register_pairs([mean] * len(chunk), chunk, **options)
    return out


def _in_model_layout(model, mean, trees, options: dict):
    """Held-out trees registered onto the template, in the model's slots: ``(TreeBatch, coverage)``."""
    from treegen.stats.features import features_to_tangent
    from treegen.template import project

    H, W = model.layout_.grid
    N = model.parent_.shape[0]
    at_zero = model.decode_features(model.mean_.new_zeros(1, model.n_components_))  # tangent features of z = 0
    s = features_to_tangent(at_zero, N, H, W, model._fitted_lambda_p)[2][0].clamp(0, 1)
    lay = project(mean, _register_onto(mean, trees, options), model.parent_, s)
    return lay.trees, lay.coverage


def _distances(model, a, b):
    from treegen.stats.features import tree_features

    fa = tree_features(a, model._fitted_lambda_p).double()
    fb = tree_features(b, model._fitted_lambda_p).double()
    return torch.cdist(fa, fb)


def _set_metrics(model, gen, ref) -> dict:
    from treegen.metrics.generation import set_distances

    return set_distances(_distances(model, gen, ref), _distances(model, gen, gen), _distances(model, ref, ref))


def _ks(stats_a: dict, stats_b: dict) -> dict:
    from treegen.metrics.generation import ks_distance

    return {k: ks_distance(stats_a[k], stats_b[k]) for k in stats_a}


def _invalid(trees) -> int:
    from treegen.metrics.validity import DEFAULT_GROUND, tree_validity

    return int((~tree_validity(trees, ground=DEFAULT_GROUND).valid).sum())


def _sample(model, n: int, seed: int, block: int = 1000):
    g = torch.Generator().manual_seed(seed)
    from treegen.structures import TreeBatch

    return TreeBatch.cat([model.sample(min(block, n - i), generator=g) for i in range(0, n, block)])


def _count_invalid(model, n: int, seed: int, block: int = 1000) -> int:
    g = torch.Generator().manual_seed(seed)
    return sum(_invalid(model.sample(min(block, n - i), generator=g)) for i in range(0, n, block))


def _row(name, species, n, slots, coverage, ks, sets, invalid, invalid_default, seconds):
    cov = "-" if coverage is None else f"{100 * float(coverage.mean()):.1f}"
    ks_text = "".join(f"{v:>9.3f}" for v in ks.values())
    sets_text = "".join(f"{sets[k]:>8.3f}" for k in ("mmd", "cov", "1nna")) if sets else f"{'-':>8}" * 3
    inv = lambda v: "-" if v is None else str(v)  # noqa: E731
    print(f"{species:<10}{n:>4} {name:<9}{slots:>6}{cov:>7}{ks_text}{sets_text}{inv(invalid):>9}{inv(invalid_default):>9}"
          f"{seconds:>8.0f}", flush=True)


def _header():
    from treegen.metrics.shape import TREE_STATISTICS

    short = {"branches": "n_br", "depth": "depth", "height": "height", "crown_width": "width",
             "total_length": "length", "mean_radius": "radius"}
    ks = "".join(f"{'KS ' + short[k]:>9}" for k in TREE_STATISTICS)
    print(f"{'species':<10}{'n':>4} {'row':<9}{'slots':>6}{'cov%':>7}{ks}{'MMD':>8}{'COV':>8}{'1-NNA':>8}"
          f"{'invalid':>9}{'inv.def':>9}{'seconds':>8}", flush=True)


def _fit(train, cfg: dict, min_support: float, presence: str):
    from treegen import karcher_mean
    from treegen.models import PCAGaussian

    reg = dict(cfg["weights"], **cfg["registration"])
    km = karcher_mean(train, iterations=cfg["karcher"]["iterations"], tol=cfg["karcher"]["tol"],
                      min_support=min_support, progress=False, **reg)
    m = dict(cfg["model"])
    m.pop("min_support", None)
    m["presence"] = presence
    if isinstance(m["n_components"], int):
        m["n_components"] = min(m["n_components"], train.batch_size - 1)
    counts = km.template.branches if presence == "sampled" else None
    model = PCAGaussian(**m, lambda_p=cfg["weights"]["lambda_p"]).fit(km.registered, branch_counts=counts)
    default = PCAGaussian(presence=presence).fit(km.registered, branch_counts=counts)
    return km, model, default, reg


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--species", nargs="+", default=list(PLANTS), choices=PLANTS)
    ap.add_argument("--n", nargs="+", type=int, default=[16, 64], help="training trees (default: 16 64)")
    ap.add_argument("--held-out", type=int, default=500, help="held-out trees for the KS distances (default 500)")
    ap.add_argument("--samples", type=int, default=500, help="samples for the KS distances (default 500)")
    ap.add_argument("--set-size", type=int, default=200,
                    help="trees of each set for MMD, COV and 1-NNA (held-out ones are registered; default 200)")
    ap.add_argument("--validity-samples", type=int, default=10_000, help="samples checked for validity (default 10000)")
    ap.add_argument("--rows", nargs="+", default=["training", "treegen", "paper"], choices=["training", "treegen", "paper"])
    ap.add_argument("--paper-n", nargs="+", type=int, default=None,
                    help="training sizes of the paper row (default: all of --n)")
    ap.add_argument("--min-support", type=float, default=None,
                    help="the template's min_support (default: each config's karcher.min_support)")
    add_allocator_option(ap)
    args = ap.parse_args()
    apply_allocator_option(args)
    from treegen.metrics.shape import tree_statistics
    from treegen.pipeline import load_config

    torch.set_num_threads(2)
    support = "each config's" if args.min_support is None else args.min_support
    print(f"threads=2 allocator={args.allocator} held-out={args.held_out} samples={args.samples} "
          f"set size={args.set_size} validity samples={args.validity_samples} min_support={support}")
    print("KS: samples vs held-out per-tree statistics; MMD/COV/1-NNA: tangent space, model layout; "
          "invalid: configured model's KS samples; inv.def: PCAGaussian() defaults, validity samples")
    _header()
    failures = []
    for species in args.species:
        cfg = load_config(ROOT / "configs" / f"{species}.yaml")
        min_support = cfg["karcher"]["min_support"] if args.min_support is None else args.min_support
        held = _trees(species, cfg, seed=1, n=max(args.held_out, args.set_size))
        held_stats = tree_statistics(held[: args.held_out])
        for n in args.n:
            train = _trees(species, cfg, seed=0, n=n)
            fits = {}  # (min_support, presence) -> (km, model, default, reg, seconds)

            def fit(min_support, presence):
                if (min_support, presence) not in fits:
                    t0 = time.perf_counter()
                    fits[min_support, presence] = (*_fit(train, cfg, min_support, presence), time.perf_counter() - t0)
                return fits[min_support, presence]

            train_ks = None
            for row in args.rows:
                t0 = time.perf_counter()
                if row == "paper" and args.paper_n is not None and n not in args.paper_n:
                    continue
                key = (min_support, "sampled") if row != "paper" else (0.0, "continuous")
                km, model, default, reg, fit_seconds = fit(*key)
                if row == "training":  # the training trees in the template's layout, for the set metrics
                    train_ks = _ks(tree_statistics(train), held_stats)
                    ref, coverage = _in_model_layout(model, km.mean, held[:n], reg)
                    sets = _set_metrics(model, km.registered, ref)
                    _row(row, species, n, km.registered.num_slots, km.template.coverage, train_ks, sets, _invalid(train),
                         None, time.perf_counter() - t0 + fit_seconds)
                    continue
                samples = _sample(model, max(args.samples, args.set_size), seed=0)
                ks = _ks(tree_statistics(samples[: args.samples]), held_stats)
                ref, coverage = _in_model_layout(model, km.mean, held[: args.set_size], reg)
                sets = _set_metrics(model, samples[: args.set_size], ref)
                invalid = _invalid(samples[: args.samples])
                invalid_default = _count_invalid(default, args.validity_samples, seed=1)
                _row(row, species, n, km.registered.num_slots, coverage, ks, sets, invalid, invalid_default,
                     time.perf_counter() - t0 + fit_seconds)
                if row == "treegen":
                    worst = max(ks.values())
                    if n >= 64 and worst > KS_TARGET:
                        failures.append(f"{species} n={n}: KS {worst:.3f} > {KS_TARGET}")
                    if train_ks is not None:
                        over = {k: round(v - train_ks[k], 3) for k, v in ks.items() if v - train_ks[k] > KS_MARGIN}
                        if over:
                            failures.append(f"{species} n={n}: KS beyond the training row + {KS_MARGIN}: {over}")
                    if sets["1nna"] > NNA_TARGET:
                        failures.append(f"{species} n={n}: 1-NNA {sets['1nna']:.3f} > {NNA_TARGET}")
                    if invalid or invalid_default:
                        failures.append(f"{species} n={n}: {invalid} + {invalid_default} invalid samples")
    print("targets: KS <= 0.15 at n = 64 and within 0.1 of the training row; 1-NNA <= 0.65; 0 invalid")
    print("all targets met" if not failures else "targets missed:\n  " + "\n  ".join(failures))


if __name__ == "__main__":
    sys.exit(main())
