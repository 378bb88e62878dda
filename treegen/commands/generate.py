"""``treegen generate``: tree files of a procedural species (:mod:`treegen.data.species`)."""

from __future__ import annotations

import time
from pathlib import Path


def add_commands(subparsers) -> None:
    from ..cli import count, seed

    p = subparsers.add_parser(
        "generate",
        help="generate random trees of a procedural species, one tree file each",
        description="Write DIR/NAME_0000.npz, ... : sample i uses the seed derived from (--seed, i), "
        "so it is the same whatever -n is. --list names the species.",
    )
    p.add_argument("--species", metavar="NAME", help="species preset (see --list); required unless --list")
    p.add_argument("-n", type=count, default=1, help="number of trees (default 1)")
    p.add_argument("--seed", type=seed, default=0, help="seed, an integer >= 0 (default 0)")
    p.add_argument("--out", type=Path, metavar="DIR", help="output folder (created if missing); required unless --list")
    p.add_argument("--grid", type=int, nargs=2, default=(32, 32), metavar=("H", "W"),
                   help="rings along each branch and points around each ring (default 32 32)")
    p.add_argument("--max-branches", type=int, default=None, metavar="K", help="cap of the branch count per tree")
    p.add_argument("--list", action="store_true", help="list the species presets and exit")
    p.add_argument("--json", action="store_true", help="print the written files and seeds as JSON")
    p.set_defaults(func=cmd_generate)


def cmd_generate(args) -> int:
    from ..cli import check_count, check_grid, emit
    from ..data.species import SPECIES, generate_tree, get_species, tree_seed

    if args.list:
        payload = {"species": {name: params.description for name, params in SPECIES.items()}}
        width = max(len(name) for name in SPECIES)
        emit(args, payload, [f"{name:<{width}}  {params.description}" for name, params in SPECIES.items()])
        return 0
    if args.species is None:
        raise ValueError(f"--species is required (one of: {', '.join(SPECIES)}), or use --list")
    params = get_species(args.species)  # unknown names: ValueError listing the valid ones
    if args.out is None:
        raise ValueError("--out is required: the folder for the tree files")
    if args.max_branches is not None and args.max_branches < 1:
        raise ValueError(f"--max-branches must be >= 1, got {args.max_branches}")
    grid = tuple(args.grid)
    if min(grid) < 3:
        raise ValueError(f"--grid must be at least 3 3, got {grid[0]} {grid[1]}")
    grid = check_grid(grid)
    check_count(args.n)

    from tqdm import tqdm

    from .._atomic import staged_outputs
    from ..io.trees import save

    out = Path(args.out)
    digits = max(4, len(str(args.n - 1)))
    files, branches = [], []
    t0 = time.perf_counter()
    # all the trees or none: they are written into a hidden staging folder (never read as data, removed by the
    # next run when this one is killed) and moved into place at the end; other files in the folder stay
    with staged_outputs(out, lambda name: False) as stage:
        for i in tqdm(range(args.n), desc=f"generate {params.name}", unit="tree", disable=args.json or None):
            tree = generate_tree(params, tree_seed(args.seed, i), grid=grid, max_branches=args.max_branches)
            name = f"{params.name}_{i:0{digits}d}.npz"
            save(stage / name, tree)
            files.append(str(out / name))
            branches.append(int(tree.num_branches_per_tree()[0]))
    seconds = time.perf_counter() - t0
    payload = {
        "species": params.name,
        "seed": args.seed,
        "grid": list(grid),
        "files": files,
        "branches": branches,
        "seconds": seconds,
    }
    lines = [
        f"wrote {len(files)} {params.name} tree(s) to {out} "
        + (f"({Path(files[0]).name})" if len(files) == 1 else f"({Path(files[0]).name} ... {Path(files[-1]).name})"),
        f"branches per tree: min {min(branches)}, mean {sum(branches) / len(branches):.1f}, max {max(branches)}",
        f"{seconds:.2f} s",
    ]
    emit(args, payload, lines)
    return 0
