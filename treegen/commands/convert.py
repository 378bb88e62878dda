"""``treegen convert``: real data (SWC skeletons, meshes with skeletons, part meshes) to a tree file."""

from __future__ import annotations

import time
import warnings
from pathlib import Path

SKELETON_SUFFIXES = (".swc",)


def add_commands(subparsers) -> None:
    from ..cli import at_least, nonnegative, npz_path

    p = subparsers.add_parser(
        "convert",
        help="convert an SWC skeleton, a mesh with its SWC skeleton, or a part mesh to a tree file",
        description=(
            "INPUT is an SWC file (circular tubes from the radii: the skeleton-plus-radius representation) "
            "or a mesh (OBJ, PLY, STL, GLB, OFF) with --skeleton SWC (surfaces cast from the mesh) or --parts "
            "(each connected component or scene geometry is one branch). Nothing is written when the conversion fails."
        ),
    )
    p.add_argument("input", type=Path, metavar="INPUT", help="an .swc file or a mesh file")
    p.add_argument("--out", type=npz_path, required=True, help="tree file to write (.npz)")
    p.add_argument("--skeleton", type=Path, default=None, help="SWC skeleton of the mesh, in the mesh's coordinates")
    p.add_argument("--parts", action="store_true", help="the mesh's separate parts are its branches (no skeleton)")
    p.add_argument("--grid", type=at_least(3), nargs=2, default=(32, 32), metavar=("H", "W"), help="rings per branch and points per ring (default 32 32)")
    p.add_argument("--hierarchy", choices=["longest", "thickest"], default="longest", help="how the main branch is chosen at every fork")
    p.add_argument(
        "--representation",
        choices=["surface", "skeleton"],
        default=None,
        help="surface: grids cast from the mesh (default with a mesh); skeleton: circular tubes from the SWC radii (default for an SWC input)",
    )
    p.add_argument("--smooth", type=nonnegative, default=1.0, help="axis smoothing, in branch radii (default 1; 0 = none)")
    p.add_argument("--min-branch-nodes", type=at_least(1), default=2, help="drop side branches with fewer skeleton nodes (default 2)")
    p.add_argument("--forest", nargs="?", choices=["error", "largest", "join"], default="largest", const="join",
                   help="an SWC file of several pieces (roots): keep the largest (default, with a warning), "
                        "join every piece (--forest alone, or join), or refuse (error)")
    p.add_argument("--root", choices=["thickest", "lowest"], default=None, help="root part with --parts (default thickest)")
    p.add_argument("--error", action="store_true", help="also measure the representation error against the mesh")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_convert)


def _is_skeleton(path: Path) -> bool:
    return path.suffix.lower() in SKELETON_SUFFIXES


def cmd_convert(args) -> int:
    from ..cli import check_grid, emit
    from ..io.trees import save

    t0 = time.perf_counter()
    import trimesh

    src = args.input
    if src.is_dir():
        raise IsADirectoryError(f"{src}: a folder, not an input file")
    if not src.is_file():
        raise FileNotFoundError(f"{src}: no such input file")
    grid = check_grid(args.grid)
    swc_input = _is_skeleton(src)
    readable = sorted(trimesh.available_formats())
    if not swc_input and not any(src.name.lower().endswith("." + f) for f in readable):
        hint = " (a treegen tree file needs no conversion)" if src.suffix.lower() == ".npz" else ""
        raise ValueError(f"INPUT {src} must be an .swc skeleton or a mesh that trimesh reads ({', '.join(readable)}), "
                         f"got a {src.suffix or 'suffix-less'!s} file{hint}")
    if args.root is not None and not args.parts:
        raise ValueError("--root chooses the root part of a part mesh: it goes with --parts")
    representation = args.representation or ("skeleton" if swc_input else "surface")
    if swc_input and (args.skeleton is not None or args.parts):
        raise ValueError(f"INPUT {src} is a skeleton: --skeleton and --parts go with a mesh INPUT")
    if args.parts and args.skeleton is not None:
        raise ValueError("--parts and --skeleton exclude each other: a part mesh needs no skeleton")
    if swc_input and representation == "surface":
        raise ValueError(f"--representation surface needs a mesh INPUT with --skeleton; {src} is a skeleton")
    if not swc_input and not args.parts and args.skeleton is None:
        raise ValueError(f"INPUT {src} is a mesh: give its skeleton with --skeleton SWC, or --parts if its branches are separate parts")
    if args.parts and representation == "skeleton":
        raise ValueError("--representation skeleton needs an SWC skeleton, not --parts")

    report = None
    mesh = None if swc_input else src
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        if representation == "skeleton":
            from ..io.swc import skeleton_to_tree

            swc = src if swc_input else args.skeleton
            tree = skeleton_to_tree(
                swc, grid=grid, hierarchy=args.hierarchy, min_branch_nodes=args.min_branch_nodes,
                smooth=args.smooth, forest=args.forest,
            )
        elif args.parts:
            from ..io.mesh_import import parts_to_tree

            tree, report = parts_to_tree(src, grid=grid, root=args.root or "thickest", progress=not args.json)
        else:
            from ..io.mesh_import import mesh_to_tree

            tree, report = mesh_to_tree(
                src, args.skeleton, grid=grid, hierarchy=args.hierarchy, smooth=args.smooth,
                min_branch_nodes=args.min_branch_nodes, forest=args.forest, progress=not args.json,
            )
    error = None
    if args.error:
        if mesh is None:
            raise ValueError("--error needs a mesh to compare with; INPUT is a skeleton")
        from ..metrics import representation_error

        error = representation_error(mesh, tree)
    path = save(args.out, tree)  # atomic: nothing is left behind if this fails
    H, W = tree.grid_size
    payload = {
        "input": str(src),
        "tree": str(path),
        "representation": "parts" if args.parts else representation,
        "branches": int(tree.num_branches_per_tree()[0]),
        "depth": tree.max_depth(),
        "grid": [H, W],
        "warnings": [str(w.message) for w in caught],
        "seconds": time.perf_counter() - t0,
    }
    if report is not None:
        payload["rays"] = report.as_dict()
    if error is not None:
        payload["error"] = error
    lines = [f"{src} -> {path}: {payload['branches']} branches, depth {payload['depth']}, grid {H}x{W} ({payload['representation']})"]
    if report is not None:
        lines.append(f"  {report}")
    if error is not None:
        lines.append(f"  representation error: mean {error['mean']:.3%}, max {error['max']:.3%} of the mesh diagonal")
    lines += [f"  warning: {w}" for w in payload["warnings"]]
    emit(args, payload, lines)
    return 0
