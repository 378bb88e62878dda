"""Fit one tree to another by gradient descent, as a training pipeline would, and keep it a tree.

Registers two trees of a species into one common layout, then runs Adam on
:class:`treegen.TreeParameters` of the first (tangent fields, ``s``, root
position; points through ``from_tangent``) against :class:`treegen.ElasticTreeLoss`
to the second, and, for comparison, Adam on the first tree's points
themselves. Prints the loss curve of both and the largest gap between a
branch's base and its parent's axis: zero for the parameterisation, growing
for raw points (the loss cannot see where a branch is).
"""

from __future__ import annotations

import argparse

import torch

import treegen
from treegen import ElasticTreeLoss, TreeBatch, TreeParameters
from treegen.data.species import SPECIES, generate_tree
from treegen.geometry import srnf_inner
from treegen.metrics.validity import branch_measures


def largest_gap(trees: TreeBatch) -> float:
    m = branch_measures(trees.detach(), torch.float64)
    return float((m["gap"] * trees.mask).max())


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__)
    ap.add_argument("--species", default="shrub", choices=sorted(SPECIES))
    ap.add_argument("--seeds", type=int, nargs=2, default=(0, 1), metavar=("START", "TARGET"))
    ap.add_argument("--max-branches", type=int, default=20)
    ap.add_argument("--grid", type=int, nargs=2, default=(16, 16), metavar=("H", "W"))
    ap.add_argument("--steps", type=int, default=200)
    ap.add_argument("--lr", type=float, default=1e-2)
    args = ap.parse_args()
    grid = tuple(args.grid)
    a, b = (generate_tree(args.species, s, grid=grid, dtype=torch.float64, max_branches=args.max_branches)
            for s in args.seeds)
    layout = treegen.register(a, b, rotation="upright", reparam=False).layout
    start, target = layout[0:1], layout[1:2]
    loss_fn = ElasticTreeLoss()
    q = target.srnf()
    floor = float((srnf_inner(q, q) * (~start.mask & target.mask)).sum())  # target branches the start lacks

    params = TreeParameters(start)
    points = start.points.clone().requires_grad_(True)
    opt_params = torch.optim.Adam(params.parameters(), lr=args.lr)
    opt_points = torch.optim.Adam([points], lr=args.lr)
    print(f"{args.species} seeds {args.seeds[0]} -> {args.seeds[1]}: {start.num_slots} slots on a {grid[0]}x{grid[1]} "
          f"grid; loss floor {floor:.4f} (target branches in slots the start has null)")
    print(f"{'step':>6}{'loss (TreeParameters)':>23}{'gap':>10}{'loss (raw points)':>19}{'gap':>10}")
    every = max(1, args.steps // 10)
    for step in range(args.steps + 1):
        tree = params()
        raw = TreeBatch(points, start.parent, start.s, start.mask, validate=False)
        loss_p, loss_r = loss_fn(tree, target), loss_fn(raw, target)
        if step % every == 0:
            print(f"{step:>6}{float(loss_p.detach()):>23.5f}{largest_gap(tree):>10.2e}"
                  f"{float(loss_r.detach()):>19.5f}{largest_gap(raw):>10.2e}", flush=True)
        if step == args.steps:
            break
        opt_params.zero_grad()
        opt_points.zero_grad()
        loss_p.backward()
        loss_r.backward()
        opt_params.step()
        opt_points.step()


if __name__ == "__main__":
    main()
