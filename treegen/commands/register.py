"""``treegen register``: register one tree onto another."""

from __future__ import annotations

from pathlib import Path


def cmd_register(args) -> int:
    from ..cli import _tree_index, chosen_rotation, emit
    from ..io.trees import load, save
    from ..registration import register

    targets, sources = load(args.target, dtype=_dtype(args)), load(args.source, dtype=_dtype(args))
    target = targets[_tree_index(targets, args.target_index, "--target-index")]
    source = sources[_tree_index(sources, args.source_index, "--source-index")]
    rotation = chosen_rotation(args, (target, source))
    result = register(
        target, source,
        lambda_m=args.lambda_m, lambda_p=args.lambda_p, lambda_s=args.lambda_s,
        rotation=rotation, strategy=args.strategy, reparam=not args.no_reparam, scale=args.scale,
    )
    payload = result.to_dict()
    payload["rotation_mode"] = rotation
    if args.out is not None:
        save(args.out, result.layout)
        payload["aligned"] = str(args.out)
    lines = [
        f"distance before registration: {result.distance_before:.6g}",
        f"distance after registration:  {result.distance:.6g}",
        f"matched branches: {len(result.pairs)} ({result.strategy} matching), {result.seconds:.2f} s",
        f"rotation ({rotation}{', auto' if args.rotation == 'auto' else ''}): " + "; ".join(" ".join(f"{x:+.4f}" for x in row) for row in result.rotation.tolist()),
    ]
    if args.out is not None:
        lines.append(f"wrote {args.out} (tree 0: target, tree 1: source moved onto it, common layout)")
    emit(args, payload, lines)
    return 0


def _dtype(args):
    import torch

    return torch.float64 if args.float64 else torch.float32


def add_commands(sub) -> None:
    from ..cli import add_rotation_argument, nonnegative, npz_path

    p = sub.add_parser("register", help="register SOURCE onto TARGET: distance, rotation, matching, aligned trees")
    p.add_argument("target", type=Path, help="tree file of the target")
    p.add_argument("source", type=Path, help="tree file of the source")
    p.add_argument("--out", type=npz_path, default=None, help="write both trees in their common layout here (.npz)")
    p.add_argument("--target-index", type=int, default=0)
    p.add_argument("--source-index", type=int, default=0)
    p.add_argument("--lambda-m", type=nonnegative, default=1.0, help="weight of the branch shape term")
    p.add_argument("--lambda-p", type=nonnegative, default=1.0, help="weight of the bifurcation term")
    p.add_argument("--lambda-s", type=nonnegative, default=1.0, help="weight of the subtree term")
    add_rotation_argument(p)
    p.add_argument("--strategy", choices=["auto", "exhaustive", "pruned"], default="auto")
    p.add_argument("--no-reparam", action="store_true", help="shifts only, no local reparameterisation")
    p.add_argument("--scale", action="store_true", help="scale both trees into the unit sphere first")
    p.add_argument("--float64", action="store_true", help="compute in float64")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_register)
