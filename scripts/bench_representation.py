"""Representation accuracy: surfaces cast from a mesh (ours) against the skeleton-plus-radius baseline.

For every generated species (``treegen.data.species``, picked up
automatically; the built-in example tree where that module is missing) and
for the real neuron of ``tests/data``: the mesh (for generated trees, the
closed tubes of :func:`treegen.io.mesh.tree_to_mesh`) is converted back

- by :func:`treegen.io.mesh_import.mesh_to_tree` with the tree's medial-axis
  skeleton (ring centroids, radius = mean ring radius, the tree's own
  hierarchy) or the neuron's SWC: "ours";
- by :func:`treegen.io.swc.skeleton_to_tree` from the same skeleton:
  circular tubes, "skeleton";

at grids 16x16, 32x32 and 64x64, and the symmetric surface distance to the
mesh is reported in percent of the mesh's bounding-box diagonal, with the
seconds per tree. Prints one table.

    python scripts/bench_representation.py [--branches 40] [--samples 20000] [--quick]
"""

from __future__ import annotations

import argparse
import inspect
import time
import warnings
from pathlib import Path

import torch

from treegen.io.mesh import tree_to_mesh
from treegen.io.mesh_import import load_mesh, mesh_to_tree
from treegen.io.swc import read_swc, skeleton_to_tree, tree_paths
from treegen.metrics import representation_error
from treegen.runtime import add_allocator_option, apply_allocator_option

DATA = Path(__file__).resolve().parents[1] / "tests" / "data"
NEURON = ("neuron_1734350788.obj", "neuron_1734350788.swc")


def generated_sources(branches: int, grid, seed: int):
    """``(name, tree)`` for every species, or the example tree when there are none."""
    try:
        from treegen.data.species import generate_tree, list_species
    except ImportError:
        from treegen import example_tree

        yield "example", example_tree(grid=grid, seed=seed, dtype=torch.float64)
        return
    kwargs = {"grid": grid, "dtype": torch.float64}
    if "max_branches" in inspect.signature(generate_tree).parameters:
        kwargs["max_branches"] = branches
    for name in list_species():
        yield name, generate_tree(name, seed, **kwargs)


def timed(fn, *args, **kwargs):
    t0 = time.perf_counter()
    out = fn(*args, **kwargs)
    return out, time.perf_counter() - t0


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--branches", type=int, default=40, help="largest generated tree, in branches (default 40)")
    ap.add_argument("--source-grid", type=int, nargs=2, default=(48, 48), help="grid of the generated trees' meshes")
    ap.add_argument("--samples", type=int, default=20000, help="surface samples per mesh for the distance")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--quick", action="store_true", help="16x16 and 32x32 only, 5000 samples")
    add_allocator_option(ap)
    args = ap.parse_args()
    apply_allocator_option(args)
    print(f"allocator={args.allocator}")
    grids = [(16, 16), (32, 32)] if args.quick else [(16, 16), (32, 32), (64, 64)]
    samples = 5000 if args.quick else args.samples
    warnings.simplefilter("ignore")  # missed rays are reported in the table

    rows = []
    sources = [(name, tree_to_mesh(tree), tree_paths(tree), int(tree.mask.sum())) for name, tree in generated_sources(args.branches, tuple(args.source_grid), args.seed)]
    neuron_mesh = DATA / NEURON[0]
    if neuron_mesh.is_file():
        mesh = load_mesh(neuron_mesh)
        skel = read_swc(DATA / NEURON[1])
        sources.append((f"neuron (real, {len(mesh.vertices)} v / {skel.num_nodes} n)", mesh, skel, None))
    for name, mesh, skel, n_branches in sources:
        for grid in grids:
            (tree, report), t_ours = timed(mesh_to_tree, mesh, skel, grid=grid)
            base, t_base = timed(skeleton_to_tree, skel, grid=grid)
            ours = representation_error(mesh, tree, samples=samples, seed=args.seed)
            skel_err = representation_error(mesh, base, samples=samples, seed=args.seed)
            missed = 100.0 * report.missed.sum() / max(report.rays, 1)
            rows.append((name, f"{grid[0]}x{grid[1]}", tree.num_slots, ours, skel_err, t_ours, t_base, missed))
            print(f"  done {name} {grid}", flush=True)

    head = ("source", "grid", "branches", "ours mean %", "ours max %", "skel mean %", "skel max %", "skel/ours", "ours s", "skel s", "missed %")
    line = "{:<34} {:>6} {:>8} {:>11} {:>10} {:>11} {:>10} {:>9} {:>7} {:>7} {:>8}"
    print()
    print(line.format(*head))
    print("-" * 130)
    for name, g, n, o, s, to, ts, miss in rows:
        print(
            line.format(
                name[:34], g, n, f"{100 * o['mean']:.4f}", f"{100 * o['max']:.3f}", f"{100 * s['mean']:.4f}",
                f"{100 * s['max']:.3f}", f"{s['mean'] / max(o['mean'], 1e-300):.1f}", f"{to:.2f}", f"{ts:.2f}", f"{miss:.1f}",
            )
        )
    print()
    print("distances: symmetric mean / Hausdorff max of mesh-to-tree and tree-to-mesh surface distances (exact point-")
    print(f"to-triangle, {samples} area-uniform samples each way), in % of the mesh's bounding-box diagonal; the trees")
    print("are meshed as closed tubes, so both sides include end caps and the parts of children inside their parents.")


if __name__ == "__main__":
    main()
