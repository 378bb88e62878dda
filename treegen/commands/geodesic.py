"""``treegen geodesic``: the trees along the geodesic between two trees, and a preview strip."""

from __future__ import annotations

import re
import time
from pathlib import Path

from .._atomic import staged_outputs


def cmd_geodesic(args) -> int:
    import torch

    from .._checks import check_limit
    from ..cli import _tree_index, chosen_rotation, emit
    from ..geodesic import geodesic
    from ..io.trees import load, save

    check_limit("TREEGEN_MAX_STEPS", args.steps, f"--steps {args.steps}")

    if not args.no_render:  # before the work, not after it
        from ..render import check_renderer

        check_renderer()
    dtype = torch.float64 if args.float64 else torch.float32
    a, b = load(args.a, dtype=dtype), load(args.b, dtype=dtype)
    a, b = a[_tree_index(a, args.a_index, "--a-index")], b[_tree_index(b, args.b_index, "--b-index")]
    if a.grid_size != b.grid_size:
        raise ValueError(f"A ({args.a}) and B ({args.b}) must share a grid (H, W), got {a.grid_size} and {b.grid_size}")
    t0 = time.perf_counter()
    rotation = chosen_rotation(args, (a, b))
    path = geodesic(a, b, steps=args.steps, rotation=rotation,
                    lambda_m=args.lambda_m, lambda_p=args.lambda_p, lambda_s=args.lambda_s)
    seconds = time.perf_counter() - t0
    out = Path(args.out)
    png = out / "geodesic.png"
    with staged_outputs(out, _is_geodesic_output) as stage:  # a re-run replaces every file of the last one
        save(stage / "geodesic.npz", path.trees)
        from tqdm.auto import tqdm

        for k in tqdm(range(len(path.trees)), desc="write steps", unit="tree", disable=args.json or None):
            save(stage / f"step_{k:02d}.npz", path.trees[k])
        if not args.no_render:
            from ..render import render_trees

            render_trees(path.trees, path=stage / png.name, size=tuple(args.size), layout="strip")
    files = [str(out / "geodesic.npz")] + [str(out / f"step_{k:02d}.npz") for k in range(len(path.trees))]
    payload = {
        "length": path.length,
        "distance_before": path.registration.distance_before,
        "distance": path.registration.distance,
        "tangent_distance": path.registration.tangent_distance,
        "steps": args.steps,
        "rotation_mode": rotation,
        "seconds": seconds,
        "files": files,
    }
    lines = [f"geodesic of {args.steps} trees, length {path.length:.6g} (tangent metric), "
             f"registered elastic distance {path.registration.distance:.6g} (rotation {rotation}), {seconds:.2f} s",
             f"wrote {out / 'geodesic.npz'} and {args.steps} step files"]
    if not args.no_render:
        payload["preview"] = str(png)
        lines.append(f"wrote {png}")
    emit(args, payload, lines)
    return 0


def _is_geodesic_output(name: str) -> bool:
    return name in ("geodesic.npz", "geodesic.png") or re.fullmatch(r"step_\d{2,}\.npz", name) is not None


def add_commands(sub) -> None:
    from ..cli import add_rotation_argument, at_least, nonnegative, tile_size

    p = sub.add_parser("geodesic", help="trees along the geodesic from A to B, and a preview strip")
    p.add_argument("a", type=Path, help="tree file of the start")
    p.add_argument("b", type=Path, help="tree file of the end")
    p.add_argument("--steps", type=at_least(2), default=7, help="trees along the path, both ends included (default 7)")
    p.add_argument("--out", type=Path, required=True, help="output folder")
    p.add_argument("--a-index", type=int, default=0)
    p.add_argument("--b-index", type=int, default=0)
    add_rotation_argument(p)
    p.add_argument("--lambda-m", type=nonnegative, default=1.0)
    p.add_argument("--lambda-p", type=nonnegative, default=1.0)
    p.add_argument("--lambda-s", type=nonnegative, default=1.0)
    p.add_argument("--size", type=tile_size, nargs=2, default=(240, 320), metavar=("WIDTH", "HEIGHT"), help="tile size")
    p.add_argument("--no-render", action="store_true")
    p.add_argument("--float64", action="store_true")
    p.add_argument("--json", action="store_true", help="print the result as JSON")
    p.set_defaults(func=cmd_geodesic)
