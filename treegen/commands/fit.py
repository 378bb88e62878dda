"""``treegen fit`` and ``treegen sample``: fit a generative model from a config, sample from a run."""

from __future__ import annotations

from pathlib import Path


def cmd_fit(args) -> int:
    from ..cli import emit
    from ..pipeline import load_config, run_fit

    cfg = load_config(args.config)
    if args.out is not None:
        cfg["output"] = str(args.out)
    if args.no_render:
        cfg["render"] = False
    summary = run_fit(cfg, progress=not args.json)
    out = Path(cfg["output"])
    t = summary["template"]
    q = t["coverage_quartiles"]
    v = summary["validity"]
    ks = summary["fidelity"]["ks"]
    lines = [
        f"fitted {summary['trees']} trees: Karcher energy {summary['karcher_energies'][0]:.4g} -> "
        f"{summary['karcher_energies'][-1]:.4g} in {summary['karcher_iterations']} iteration(s)",
        f"template: {t['slots']} slots (min_support {t['min_support']:g}), {t['branches_kept']} of "
        f"{t['branches_given']} branches; coverage of the trees' area: min {100 * t['coverage_min']:.1f}%, "
        f"quartiles {100 * q[0]:.1f} / {100 * q[1]:.1f} / {100 * q[2]:.1f}%, mean {100 * t['coverage_mean']:.1f}%",
        f"{summary['n_components']} components explain {100 * summary['description_length'][-1]:.1f}% of the variance",
        f"{v['samples']} samples: {v['invalid']} invalid; KS distance to the training trees: "
        + ", ".join(f"{k.replace('_', ' ')} {x:.2f}" for k, x in ks.items()),
        f"wrote {out}/model.npz, mean.npz, registered.npz, summary.json, {'previews/, ' if cfg['render'] else ''}tensorboard/ "
        f"({summary['seconds']['total']:.1f} s)",
    ]
    emit(args, dict(summary, output=str(out)), lines)
    warning = karcher_warning(summary, cfg)
    if warning:
        import sys

        print(f"warning: {warning}", file=sys.stderr)
    return 0


def karcher_warning(summary: dict, cfg: dict) -> str | None:
    """What a user should know about a Karcher mean that did not converge (``None`` when it did)."""
    if summary.get("karcher_converged", True):
        return None
    energies = summary["karcher_energies"]
    change = f"{energies[-2]:.4g} -> {energies[-1]:.4g}" if len(energies) > 1 else f"{energies[-1]:.4g}, no step taken"
    iterations = summary["karcher_iterations"]
    if summary.get("karcher_stalled"):
        return (f"the Karcher mean stalled after {iterations} iteration(s) (energy {change}): no halved step lowered "
                "the energy, so running longer would not help; the mean is the best one found")
    return (f"the Karcher mean did not converge in {iterations} iteration(s) (energy {change}, tol "
            f"{cfg['karcher']['tol']:g}): raise karcher.iterations in the config and fit again")


def cmd_sample(args) -> int:
    from ..cli import check_count, emit
    from ..pipeline import run_sample

    check_count(args.n)
    payload = run_sample(args.model, args.n, args.seed, args.out, truncation=args.truncation,
                         render=not args.no_render, meshes=not args.no_meshes, progress=not args.json)
    emit(args, payload, [f"wrote {args.n} sampled trees to {args.out}" + (f" and {payload['preview']}" if "preview" in payload else "")])
    return 0


def add_commands(sub) -> None:
    from ..cli import count, positive, seed

    p = sub.add_parser("fit", help="register a collection to its Karcher mean and fit a PCA-Gaussian (from a YAML config)")
    p.add_argument("--config", type=Path, required=True, help="YAML config (see configs/)")
    p.add_argument("--out", type=Path, default=None, help="run folder (default: the config's output)")
    p.add_argument("--no-render", action="store_true", help="skip the previews")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_fit)

    p = sub.add_parser("sample", help="sample trees from a fitted run: tree files, OBJ and GLB meshes, a preview grid")
    p.add_argument("--model", type=Path, required=True, help="run folder (or its model.npz)")
    p.add_argument("-n", type=count, default=8, help="number of trees (default 8)")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--out", type=Path, required=True)
    p.add_argument("--truncation", type=positive, default=None, help="bound in standard deviations (default: the model's; inf: no bound)")
    p.add_argument("--no-render", action="store_true")
    p.add_argument("--no-meshes", action="store_true")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_sample)
