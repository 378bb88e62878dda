"""treegen inside a training pipeline: a species classifier on raw padded trees, with generated trees fed back.

1. A ``DataLoader`` with worker processes over ``SpeciesDataset`` items of
   several species, each item ``(tree, label)`` (the dataset's ``transform=``)
   and padded to a fixed slot count (``num_slots=``), collated by torch's
   default collate into ``(TreeBatch, labels)``.
2. A small classifier on the raw padded tensors: a branch encoder shared by all
   slots (each branch's surface about its base centroid, its length and ``s``),
   a masked mean over the real slots, a linear head.
3. A generator (``PCAGaussian``) fitted on registered trees of one species;
   its sampled batches are classified and fed back through the classifier's loss
   as labelled data.
4. A checkpoint of the classifier, its optimiser and the generator
   (``treegen.parallel.Checkpoint``: nested state dicts, no pickle), reloaded
   into fresh objects that give the same logits and the same samples.
5. Tensorboard: losses and accuracies as scalars, sampled trees as meshes and a
   preview (``treegen.log_trees``).

Runs in about a minute on 2 CPU cores; prints one line per epoch.
"""

from __future__ import annotations

import argparse
import tempfile
import time
from pathlib import Path

import torch
from torch.utils.data import ConcatDataset, DataLoader
from torch.utils.tensorboard import SummaryWriter

import treegen
from treegen import SpeciesDataset, TreeBatch
from treegen.metrics import branch_lengths
from treegen.parallel import Checkpoint

SPECIES = ("broadleaf", "conifer", "weeping")


class Labelled:
    """A dataset ``transform``: ``tree -> (tree, label)`` (a class, so that worker processes can pickle it)."""

    def __init__(self, label: int) -> None:
        self.label = label

    def __call__(self, tree: TreeBatch):
        return tree, self.label


class BranchSetClassifier(torch.nn.Module):
    """Logits ``(B, classes)`` of a padded ``TreeBatch``: a shared branch encoder, a masked mean over slots, a head."""

    def __init__(self, grid: tuple[int, int], classes: int, width: int = 64, rings: int = 4) -> None:
        super().__init__()
        H, W = grid
        self.rings = torch.linspace(0, H - 1, rings).round().long()  # a few rings of each branch
        self.encode = torch.nn.Sequential(
            torch.nn.Linear(rings * W * 3 + 2, width), torch.nn.ReLU(), torch.nn.Linear(width, width), torch.nn.ReLU()
        )
        self.head = torch.nn.Linear(width, classes)

    def forward(self, trees: TreeBatch) -> torch.Tensor:
        p = trees.points[:, :, self.rings]  # (B, N, rings, W, 3)
        size = trees.points.flatten(1, 3).norm(dim=-1).amax(1).clamp(min=1e-6)  # each tree's extent
        base = p[:, :, :1].mean(3, keepdim=True)
        shape = ((p - base) / size[:, None, None, None, None]).flatten(2)
        length = branch_lengths(trees) / size[:, None]
        x = torch.cat([shape, length[..., None], trees.s[..., None]], -1)
        h = self.encode(x) * trees.mask[..., None]
        pooled = h.sum(1) / trees.mask.sum(1, keepdim=True).clamp(min=1)
        return self.head(pooled)


def fit_generator(species: str, n: int, grid, max_branches: int) -> treegen.PCAGaussian:
    trees = [treegen.data.generate_tree(species, 10_000 + i, grid=grid, max_branches=max_branches) for i in range(n)]
    km = treegen.karcher_mean(trees, iterations=2, rotation="upright", reparam=False, progress=False)
    return treegen.PCAGaussian(n_components=0.95, truncation=3.0).fit(km)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    ap.add_argument("--per-species", type=int, default=96, help="training trees per species")
    ap.add_argument("--epochs", type=int, default=6)
    ap.add_argument("--workers", type=int, default=2)
    ap.add_argument("--out", type=Path, default=None, help="run folder (default: a temporary one)")
    args = ap.parse_args()
    torch.manual_seed(0)
    t0 = time.perf_counter()
    grid, max_branches, num_slots = (12, 10), 20, 20
    out = args.out or Path(tempfile.mkdtemp(prefix="treegen-train-"))

    def species_data(seed: int, n: int):
        return ConcatDataset([SpeciesDataset(s, n=n, seed=seed, grid=grid, max_branches=max_branches,
                                             num_slots=num_slots, transform=Labelled(i)) for i, s in enumerate(SPECIES)])

    train = DataLoader(species_data(0, args.per_species), batch_size=32, shuffle=True, num_workers=args.workers,
                       persistent_workers=args.workers > 0)
    test = DataLoader(species_data(1, 32), batch_size=64, num_workers=args.workers)
    net = BranchSetClassifier(grid, len(SPECIES))
    optimiser = torch.optim.Adam(net.parameters(), lr=3e-3)
    generator = fit_generator("conifer", 12, grid, max_branches)
    conifer = SPECIES.index("conifer")
    g = torch.Generator().manual_seed(0)
    writer = SummaryWriter(str(out / "tensorboard"))
    print(f"{len(SPECIES)} species x {args.per_species} training trees, {args.workers} workers, grid {grid}, "
          f"{num_slots} slots; generator: {generator.n_components_} components on conifers "
          f"({time.perf_counter() - t0:.1f} s)")
    print(f"{'epoch':>5}{'train loss':>12}{'test acc':>10}{'generated acc':>15}{'seconds':>9}")
    step = 0
    for epoch in range(args.epochs):
        net.train()
        total = 0.0
        for trees, labels in train:
            fake = generator.sample(8, generator=g)  # generated conifers, fed back as labelled data
            batch = treegen.collate_trees([trees, fake.to(dtype=trees.dtype)])  # (the classifier takes any N)
            targets = torch.cat([labels, torch.full((fake.batch_size,), conifer)])
            loss = torch.nn.functional.cross_entropy(net(batch), targets)
            optimiser.zero_grad()
            loss.backward()
            optimiser.step()
            total += float(loss.detach()) * len(targets)
            writer.add_scalar("train/loss", float(loss.detach()), step)
            step += 1
        acc, gen_acc = evaluate(net, test, generator, conifer)
        writer.add_scalar("test/accuracy", acc, epoch)
        writer.add_scalar("test/generated_accuracy", gen_acc, epoch)
        n_seen = len(train.dataset) + 8 * len(train)
        print(f"{epoch:>5}{total / n_seen:>12.4f}{acc:>10.3f}{gen_acc:>15.3f}{time.perf_counter() - t0:>9.1f}",
              flush=True)
    treegen.log_trees(writer, "generated", generator.sample(4, generator=g), step)
    writer.close()

    ck = Checkpoint(out / "checkpoint")
    ck.save(step, {"net": net.state_dict(), "optimiser": optimiser.state_dict(), "generator": generator.state_dict()})
    _, state = ck.load_latest()
    net2 = BranchSetClassifier(grid, len(SPECIES))
    net2.load_state_dict(state["net"])
    optimiser2 = torch.optim.Adam(net2.parameters(), lr=3e-3)
    optimiser2.load_state_dict(state["optimiser"])
    generator2 = treegen.PCAGaussian(**generator.get_params())
    generator2.load_state_dict(state["generator"])
    trees, _ = next(iter(test))
    same_logits = torch.equal(net.eval()(trees), net2.eval()(trees))
    a = generator.sample(4, generator=torch.Generator().manual_seed(5))
    b = generator2.sample(4, generator=torch.Generator().manual_seed(5))
    print(f"checkpoint {ck.folder}: reloaded logits equal: {same_logits}; reloaded samples equal: "
          f"{torch.equal(a.points, b.points)}; tensorboard in {out / 'tensorboard'}; "
          f"total {time.perf_counter() - t0:.1f} s")


@torch.no_grad()
def evaluate(net, loader, generator, label: int) -> tuple[float, float]:
    net.eval()
    right = seen = 0
    for trees, labels in loader:
        right += int((net(trees).argmax(1) == labels).sum())
        seen += len(labels)
    fake = generator.sample(64, generator=torch.Generator().manual_seed(1))
    gen_right = int((net(fake).argmax(1) == label).sum())
    return right / seen, gen_right / fake.batch_size


if __name__ == "__main__":
    main()
