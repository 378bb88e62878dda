"""``treegen distances``: the registered distance matrix of a folder of tree files, resumable, on any backend."""

from __future__ import annotations

from pathlib import Path


def cmd_distances(args) -> int:
    import numpy as np

    from ..cli import chosen_rotation, emit
    from ..datasets import TreeFolderDataset
    from ..parallel import distance_matrix

    if args.backend == "inprocess" and args.workers not in (None, 1):
        raise ValueError(f"--workers goes with --backend processes or dask, got --workers {args.workers} "
                         "with --backend inprocess")
    trees = TreeFolderDataset(args.folder, pattern=args.pattern)
    rotation = chosen_rotation(args, (trees[i] for i in range(len(trees))))  # auto: one pass over the trees
    backend = {"name": args.backend, "workers": args.workers}
    try:
        D = distance_matrix(
            trees, args.out, block=args.block, backend=backend, resume=not args.restart, progress=not args.json,
            lambda_m=args.lambda_m, lambda_p=args.lambda_p, lambda_s=args.lambda_s,
            rotation=rotation, reparam=not args.no_reparam,
        )
    except ValueError as exc:  # the library's advice, in this command's words
        raise ValueError(str(exc).replace("pass resume=False to overwrite it", "pass --restart to start again")) from None
    n = D.shape[0]
    off = np.asarray(D)[~np.eye(n, dtype=bool)]  # empty for one tree
    low, mid, high = (float(off.min()), float(np.median(off)), float(off.max())) if off.size else (0.0, 0.0, 0.0)
    payload = {"out": str(args.out), "trees": n, "files": [str(p) for p in trees.files], "min": low, "median": mid,
               "max": high, "rotation_mode": rotation}
    lines = [
        f"wrote the {n} x {n} distance matrix of {len(trees.files)} file(s) in {args.folder} to {args.out} "
        f"(rows in file-name order, then tree order; numpy.load reads it)",
        f"distances between different trees: min {payload['min']:.4g}, median {payload['median']:.4g}, "
        f"max {payload['max']:.4g} (rotation {rotation})",
    ]
    emit(args, payload, lines)
    return 0


def add_commands(sub) -> None:
    from ..cli import _file_with_suffix, add_rotation_argument, count, nonnegative

    p = sub.add_parser(
        "distances",
        help="the registered distance matrix of a folder of tree files (.npy), resumable, in-process, "
             "in worker processes or on Dask",
    )
    p.add_argument("folder", type=Path, help="folder of tree files (.npz)")
    p.add_argument("--out", type=_file_with_suffix("a matrix file name", ".npy"), required=True,
                   help="the matrix (.npy); progress is kept beside it (OUT.done.json), so a killed run resumes")
    p.add_argument("--pattern", default="*.npz", help="file names to take (default *.npz; **/*.npz recurses)")
    p.add_argument("--backend", choices=["inprocess", "processes", "dask"], default="inprocess",
                   help="where the pairs are registered (default: in this process)")
    p.add_argument("--workers", type=count, default=None, help="worker processes (default: the cores available)")
    p.add_argument("--block", type=count, default=32, help="trees per side of one task's block of pairs (default 32)")
    p.add_argument("--restart", action="store_true", help="start again instead of resuming OUT")
    p.add_argument("--lambda-m", type=nonnegative, default=1.0, help="weight of the branch shape term (default 1)")
    p.add_argument("--lambda-p", type=nonnegative, default=1.0, help="weight of the bifurcation term (default 1)")
    p.add_argument("--lambda-s", type=nonnegative, default=1.0, help="weight of the subtree term (default 1)")
    add_rotation_argument(p)
    p.add_argument("--no-reparam", action="store_true", help="shifts only, no local reparameterisation")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_distances)
