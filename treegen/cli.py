"""The ``treegen`` command line.

Every subcommand reads and writes the files of the design contract (tree
``.npz`` files, meshes, PNG previews); ``--json`` prints machine-readable
results on standard output.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import os
import signal
import sys
import threading
import time
import traceback
from pathlib import Path

from ._checks import check_grid_limit, check_limit

__all__ = ["main", "build_parser", "emit"]


def emit(args, payload: dict, lines: list[str]) -> None:
    """Print ``payload`` as JSON with ``--json``, else the human-readable ``lines``."""
    if getattr(args, "json", False):
        print(json.dumps(payload, indent=2, sort_keys=True))
    else:
        print("\n".join(lines))


def _load(path):
    from .io.trees import load

    return load(path)


def _tree_index(trees, index: int, arg: str = "--index") -> int:
    """``index`` into a file of trees (negative counts from the end), or a ValueError naming ``arg``."""
    if not -len(trees) <= index < len(trees):
        raise ValueError(f"{arg} must be in [-{len(trees)}, {len(trees) - 1}] for a file of {len(trees)} trees, got {index}")
    return index % len(trees)


def nonnegative(text: str) -> float:
    """argparse type of weights and scales: a finite number >= 0."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not 0 <= value < math.inf:
        raise argparse.ArgumentTypeError(f"expected a finite number >= 0, got {text!r}")
    return value


def seed(text: str) -> int:
    """argparse type of seeds: an integer in ``[0, 2**63 - 1]`` (what ``torch.Generator.manual_seed`` keeps apart)."""
    try:
        value = int(text)
    except ValueError:
        value = -1
    if not 0 <= value < 2**63:
        raise argparse.ArgumentTypeError(f"expected an integer seed in [0, 2**63 - 1], got {text!r}")
    return value


def at_least(low: int, high: int | None = None):
    """argparse type of an integer in ``[low, high]`` (counts, steps, pixel sizes)."""

    def integer(text: str) -> int:
        try:
            value = int(text)
        except ValueError:
            value = None
        if value is None or value < low or (high is not None and value > high):
            span = f">= {low}" if high is None else f"in [{low}, {high}]"
            raise argparse.ArgumentTypeError(f"expected an integer {span}, got {text!r}")
        return value

    return integer


count = at_least(1)


def check_count(n: int, option: str = "-n") -> int:
    """A command's number of trees within ``TREEGEN_MAX_TREES``."""
    return check_limit("TREEGEN_MAX_TREES", n, f"{option} {n}")


def check_grid(grid, option: str = "--grid") -> tuple[int, int]:
    """``(H, W)`` of a command's grid within ``TREEGEN_MAX_GRID_POINTS`` points per branch."""
    return check_grid_limit(grid, option)


def add_rotation_argument(parser) -> None:
    """``--rotation``, ``auto`` by default (see :func:`chosen_rotation`)."""
    parser.add_argument("--rotation", choices=["auto", "so3", "upright", "none"], default="auto",
                        help="rotation searched: auto (default) is upright (about z) where every tree stands as a "
                             "plant does (its root within 30 degrees of +z, nothing below its base), else so3")


def chosen_rotation(args, trees) -> str:
    """``args.rotation``, with ``auto`` resolved over ``trees`` (an iterable of ``TreeBatch``)."""
    if args.rotation != "auto":
        return args.rotation
    from .registration.rotation import suited_rotation

    return suited_rotation(*trees)


def positive(text: str) -> float:
    """argparse type of bounds: a number > 0 (``inf`` allowed)."""
    try:
        value = float(text)
    except ValueError:
        value = math.nan
    if not value > 0:
        raise argparse.ArgumentTypeError(f"expected a number > 0 (or inf), got {text!r}")
    return value


def _file_with_suffix(what: str, *suffixes: str):
    def path(text: str) -> Path:
        if not text.lower().endswith(suffixes):
            raise argparse.ArgumentTypeError(f"expected {what} ending in {' or '.join(suffixes)}, got {text!r}")
        return Path(text)

    return path


npz_path = _file_with_suffix("a tree file name", ".npz")  # a tree file to write
png_path = _file_with_suffix("an image file name", ".png")
# io.mesh.MESH_FORMATS, without importing trimesh to build the parser
mesh_path = _file_with_suffix("a mesh file name", ".obj", ".ply", ".glb", ".stl", ".off")


tile_size = at_least(1, 8192)  # render.MAX_TILE, without importing the renderer to build the parser


def cmd_info(args) -> int:
    from .metrics import tree_validity

    trees = _load(args.tree)
    H, W = trees.grid_size
    lo, hi = trees.extent()
    report = tree_validity(trees, ground=args.ground)
    payload = {
        "file": str(args.tree),
        "trees": len(trees),
        "slots": trees.num_slots,
        "grid": [H, W],
        "branches": trees.num_branches_per_tree().tolist(),
        "depth": [int(d.max()) for d in (trees.depth() * trees.mask)],
        "extent": (hi - lo).tolist(),
        "validity": report.counts(),
        "faults": [report.describe(b) for b in range(len(trees))],
    }
    invalid = payload["validity"]["invalid"]
    checks = "ground checked" if args.ground is not None else "no ground check (--ground for plants)"
    lines = [f"{args.tree}: {len(trees)} tree(s), {trees.num_slots} slots, grid {H}x{W}; "
             f"{len(trees) - invalid} valid, {invalid} invalid ({checks})"]
    if len(trees) > 1 and bool((trees.parent == trees.parent[:1]).all()):  # one common layout: a template's trees
        from .template import slot_support

        support = slot_support(trees)
        payload["support"] = support.tolist()
        lines.append(f"  one common layout: slot support min {float(support.min()):.2f}, median "
                     f"{float(support.median()):.2f}; {int((support == 0).sum())} slot(s) no tree has")
    for b in range(len(trees)):
        lines.append(f"  tree {b}: {payload['branches'][b]} branches, depth {payload['depth'][b]}, {payload['faults'][b]}")
    emit(args, payload, lines)
    return 0


def cmd_export(args) -> int:
    from .io.mesh import export_mesh

    trees = _load(args.tree)
    index = _tree_index(trees, args.index)
    path = export_mesh(trees, args.out, index=index, colors=None if args.color_by == "none" else args.color_by)
    emit(args, {"mesh": str(path), "tree": index}, [f"wrote {path}"])
    return 0


def cmd_render(args) -> int:
    from .render import render_trees

    trees = _load(args.tree)
    if args.index is not None:
        trees = trees[_tree_index(trees, args.index)]
    render_trees(trees, path=args.out, size=tuple(args.size), layout=args.layout,
                 columns=args.columns, color_by=None if args.color_by == "none" else args.color_by)
    emit(args, {"image": str(args.out), "trees": len(trees)}, [f"wrote {args.out}"])
    return 0


def cmd_demo(args) -> int:
    """Main job on built-in data: an example tree, its tangent round trip, a mesh and a preview."""
    import torch

    from . import example_tree
    from .geometry import srnf_norm, tangent_norm
    from .io.mesh import export_mesh
    from .io.trees import save

    out = Path(args.out)
    t0 = time.perf_counter()
    tree = example_tree(depth=args.depth, seed=args.seed, dtype=torch.float64)
    q = tree.srnf()
    t_u, t_v = tree.tangent()
    back = type(tree).from_tangent(t_u, t_v, tree.parent, tree.s, tree.mask)
    err = float((back.points - tree.points).abs().max())
    tree_file = save(out / "example.npz", tree)
    mesh_file = export_mesh(tree, out / "example.glb", colors="depth")
    obj_file = export_mesh(tree, out / "example.obj")
    payload = {
        "tree": str(tree_file),
        "meshes": [str(mesh_file), str(obj_file)],
        "branches": int(tree.num_branches_per_tree()[0]),
        "depth": tree.max_depth(),
        "srnf_norm_squared": float((srnf_norm(q) ** 2).sum()),
        "tangent_norm": float(tangent_norm((t_u, t_v)).pow(2).sum().sqrt()),
        "round_trip_max_error": err,
    }
    lines = [
        f"example tree: {payload['branches']} branches on {payload['depth'] + 1} levels",
        f"||q||^2 (surface area) = {payload['srnf_norm_squared']:.4f}",
        f"tangent round trip max error = {err:.2e}",
        f"wrote {tree_file}, {mesh_file}, {obj_file}",
    ]
    if not args.no_render:
        from .render import render_trees

        png = out / "example.png"
        render_trees(tree, path=png, size=(640, 640))
        payload["preview"] = str(png)
        lines.append(f"wrote {png}")
    payload["seconds"] = time.perf_counter() - t0
    emit(args, payload, lines)
    return 0


def build_parser() -> argparse.ArgumentParser:
    parser = argparse.ArgumentParser(prog="treegen", description="Statistical shape analysis and generation of 3D trees.")
    parser.add_argument("--version", action="version", version=f"treegen {_version()}")
    sub = parser.add_subparsers(dest="command", required=True, metavar="COMMAND")

    p = sub.add_parser("demo", help="run the main job on the built-in example tree")
    p.add_argument("--out", type=Path, default=Path("runs/demo"), help="output folder (default runs/demo)")
    p.add_argument("--depth", type=at_least(1, 40), default=3, help="levels of the example tree, 1 to 40 (default 3)")
    p.add_argument("--seed", type=seed, default=0)
    p.add_argument("--no-render", action="store_true", help="skip the PNG preview")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_demo)

    p = sub.add_parser("info", help="summarise a tree file and check every tree's validity")
    p.add_argument("tree", type=Path)
    p.add_argument("--ground", type=nonnegative, nargs="?", const=0.02, default=None,
                   help="plants: also flag branches reaching below the root base by more than this share of the "
                        "tree's size (0.02 when given without a value; default: no ground check)")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_info)

    p = sub.add_parser("export", help="export one tree of a file as a mesh (OBJ, PLY, GLB, STL, OFF)")
    p.add_argument("tree", type=Path)
    p.add_argument("--out", type=mesh_path, required=True, help="mesh file; the suffix picks the format")
    p.add_argument("--index", type=int, default=0, help="which tree of the file (default 0)")
    p.add_argument("--color-by", choices=["depth", "branch", "none"], default="depth",
                   help="vertex colours: by branch depth (default), one hue per branch, or none")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_export)

    p = sub.add_parser("render", help="render trees offscreen to a PNG")
    p.add_argument("tree", type=Path)
    p.add_argument("--out", type=png_path, required=True, help="PNG file")
    p.add_argument("--index", type=int, default=None, help="render only this tree (default: all, one tile each)")
    p.add_argument("--size", type=tile_size, nargs=2, default=(640, 480), metavar=("WIDTH", "HEIGHT"), help="tile size")
    p.add_argument("--layout", choices=["grid", "strip"], default="grid")
    p.add_argument("--columns", type=count, default=None)
    p.add_argument("--color-by", choices=["depth", "branch", "none"], default="depth")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_render)

    from .commands import command_modules

    for module in command_modules():
        module.add_commands(sub)
    parser.add_argument("--debug", action="store_true",
                        help="show the traceback of a failure (also TREEGEN_DEBUG=1)")
    for command in sub.choices.values():  # also after the command's name; SUPPRESS keeps the global one
        command.add_argument("--debug", action="store_true", default=argparse.SUPPRESS,
                             help="show the traceback of a failure")
        command.set_defaults(size_options=[(action.option_strings[0] if action.option_strings else
                                            action.dest.upper(), action.dest)
                                           for action in command._actions if action.dest in _SIZE_DESTS])
    return parser


def _version() -> str:
    from . import __version__

    return __version__


class _Terminated(KeyboardInterrupt):
    """SIGTERM (what ``kill`` and ``timeout`` send), handled as Ctrl-C is: temporary files are cleaned up."""


def _terminate(signum, frame):
    raise _Terminated()


def main(argv: list[str] | None = None) -> int:
    from .runtime import tune_allocator

    tune_allocator()
    args = build_parser().parse_args(argv)
    debug = args.debug or os.environ.get("TREEGEN_DEBUG", "") not in ("", "0")
    if not debug:  # dask's client logs a lost scheduler as tracebacks; the error itself is our one line
        logging.getLogger("distributed").setLevel(logging.CRITICAL)
    # SIGTERM as Ctrl-C, where nobody else handles it (not off the main thread, not over an inherited SIG_IGN)
    ours = threading.current_thread() is threading.main_thread() and signal.getsignal(signal.SIGTERM) is signal.SIG_DFL
    if ours:
        signal.signal(signal.SIGTERM, _terminate)
    try:
        return args.func(args)
    except KeyboardInterrupt as exc:
        print(f"treegen {args.command}: interrupted (files are written atomically: none is half-written)", file=sys.stderr)
        return 143 if isinstance(exc, _Terminated) else 130
    except Exception as exc:  # noqa: BLE001 - every failure ends in one line; the traceback only with --debug
        if debug:
            traceback.print_exc()
        code, line = _failure(args, exc)
        print(f"treegen {args.command}: {line}", file=sys.stderr)
        return code
    finally:
        if ours:
            signal.signal(signal.SIGTERM, signal.SIG_DFL)


def _one_line(text: str) -> str:
    return "; ".join(part.strip() for part in text.splitlines() if part.strip())


def _failure(args, exc: Exception) -> tuple[int, str]:
    """Exit status and message of a failed command: 2 for what the user can cause, 1 for a bug of treegen's."""
    text = _one_line(str(exc))
    # numpy's MemoryError says the size it asked for; torch's CPU allocator raises a RuntimeError
    if isinstance(exc, MemoryError) or type(exc).__name__ == "OutOfMemoryError" or _ALLOCATOR in text:
        text = text[text.find(_ALLOCATOR):] if _ALLOCATOR in text else text  # not its source file and line
        given = [f"{option} {_shown(getattr(args, dest))}" for option, dest in args.size_options
                 if getattr(args, dest, None) is not None]
        source = f"; the sizes come from {', '.join(given)}" if given else ""
        return 2, f"error: out of memory: {text or 'an allocation failed'}{source} (smaller ones need less)"
    if isinstance(exc, (ValueError, OSError, RuntimeError, ImportError)):
        return 2, f"error: {text}"
    return 1, (f"internal error: {type(exc).__name__}: {text} (a bug in treegen: please report it with the "
               "traceback that --debug prints)")


_ALLOCATOR = "DefaultCPUAllocator: "  # torch's CPU allocator (CUDA's raises torch.OutOfMemoryError)


def _shown(value) -> str:
    return " ".join(map(str, value)) if isinstance(value, (list, tuple)) else str(value)


# arguments that set how much a command allocates: named by an out-of-memory error
_SIZE_DESTS = ("config", "model", "tree", "a", "b", "target", "source", "input", "skeleton", "folder",
               "grid", "n", "steps", "size", "block", "depth", "max_branches", "columns")


if __name__ == "__main__":
    sys.exit(main())
