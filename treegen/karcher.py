"""The iterative Karcher mean of a collection of trees, and the paper's one-pass mean for comparison.

Each iteration registers every tree onto the current mean, puts all of them
into one common layout (the mean's branches, then every branch that some
tree could not match, each as a new slot: the layout grows to the union of
the structures), averages the tangent fields and bifurcation parameters,
and inverts the average. The energy ``sum_i d(mean, tree_i)^2`` never rises:
a step that would raise it is halved (at most ``max_halvings`` times), and
the iteration stops when the mean stops moving.
"""

from __future__ import annotations

import hashlib
import json
import math
import numbers
import time
from dataclasses import dataclass, field

import numpy as np
import torch

from ._checks import check_int
from .geometry import from_tangent, tangent_inner
from .structures import TreeBatch, check_same_kind, tree_items

__all__ = ["CheckpointMismatch", "KarcherResult", "karcher_mean", "sequential_mean", "common_layout", "initial_mean"]


class CheckpointMismatch(ValueError):
    """A checkpoint folder holds the state of another run (other trees, stopping rule or options)."""


@dataclass
class KarcherResult:
    """Result of :func:`karcher_mean`.

    Attributes:
        mean: the mean tree (``B = 1``).
        registered: every input tree registered onto the mean, ``(n, N, H, W, 3)`` in one common layout with it.
        energies: ``sum_i d(mean, tree_i)^2`` of the starting mean, then after each
            accepted step (never rising; an iteration that takes no step adds none).
        iterations: iterations run, those resumed from a checkpoint included.
        converged: whether the mean stopped moving: the full step of the last
            iteration (to the mean of the registered trees) was below ``tol``.
        stalled: whether the iterations stopped before that because no step,
            halved up to ``max_halvings`` times, lowered the energy (running
            again would do the same; more halvings may get further).
        history: per iteration, its energy, the step taken (0 when none was),
            the movement of the last step tried and of the full step.
    """

    mean: TreeBatch
    registered: TreeBatch
    energies: list[float]
    iterations: int
    converged: bool
    seconds: float = 0.0
    history: list[dict] = field(default_factory=list)
    stalled: bool = False


def common_layout(mean: TreeBatch, results) -> TreeBatch:
    """All registered trees in one layout: the mean's slots, then each tree's unmatched branches.

    Row ``i`` is tree ``i``; the trees' extra slots follow in an order given
    by the registered trees' content, so the slots do not depend on the
    order of ``results``.

    Args:
        mean: ``B = 1``, ``N`` slots (all of ``results`` registered onto it).
        results: ``RegistrationResult`` per tree; each ``layout`` has the mean's
            ``N`` slots first and that tree's extra branches after.

    Returns:
        ``TreeBatch (n, N + sum U_i, H, W, 3)``; slot ``k < N`` is the mean's slot ``k``.
    """
    N = mean.num_slots
    n = len(results)
    extras = [r.layout.num_slots - N for r in results]
    # extra slots in an order given by the trees' content, not their position: the layout (and the
    # mean made from it) is then the same, slot for slot, however the trees are ordered
    order = sorted(range(n), key=lambda i: results[i].layout[1].fingerprint()) if any(extras) else range(n)
    offsets = np.zeros(n, dtype=np.int64)
    offsets[list(order)] = np.concatenate([[0], np.cumsum([extras[i] for i in order])[:-1]])
    total = N + sum(extras)
    H, W = mean.grid_size
    ref = results[0].layout
    points = ref.points.new_zeros(n, total, H, W, 3)
    s = ref.s.new_zeros(n, total)
    mask = torch.zeros(n, total, dtype=torch.bool, device=ref.device)
    parent = torch.full((total,), -1, dtype=torch.int64, device=ref.device)
    parent[:N] = mean.parent[0]
    s_default = torch.zeros(total, dtype=ref.dtype, device=ref.device)
    s_default[:N] = mean.s[0]
    for i, r in enumerate(results):  # one block copy per tree, not per branch
        lay = r.layout
        U = extras[i]
        idx = torch.cat([torch.arange(N), N + offsets[i] + torch.arange(U)]).to(ref.device)
        points[i, idx] = lay.points[1]
        s[i, idx] = lay.s[1]
        mask[i, idx] = lay.mask[1]
        if U:
            local_parent = lay.parent[0, N:]
            parent[N + offsets[i] : N + offsets[i] + U] = torch.where(local_parent < N, local_parent, local_parent - N + N + offsets[i])
            s_default[N + offsets[i] : N + offsets[i] + U] = lay.s[1, N:]
    # a tree without a branch in a slot borrows the slot's s (from the mean or from its owner)
    s = torch.where(mask, s, s_default)
    return TreeBatch(points, parent.expand(n, total).contiguous(), s, mask)


def _mean_of(layout: TreeBatch, weights: torch.Tensor | None = None) -> TreeBatch:
    """Tangent-space average of a common layout: ``(n, N, ...)`` -> ``B = 1``.

    Summed in row order: in float32 the order of a sum moves it by rounding,
    and the registrations that follow magnify that (means 5e-3 apart were
    seen), so :func:`karcher_mean` gives the rows in an order given by the
    trees' content.
    """
    n = layout.batch_size
    t_u, t_v = layout.tangent()
    w = torch.full((n,), 1.0 / n, dtype=layout.dtype, device=layout.device) if weights is None else weights
    f_u = torch.einsum("i,i...->...", w, t_u)[None]
    f_v = torch.einsum("i,i...->...", w, t_v)[None]
    s = torch.einsum("i,in->n", w, layout.s)[None].clamp(0, 1)
    mask = layout.mask.any(0, keepdim=True)
    parent = layout.parent[:1]
    return TreeBatch(from_tangent(f_u, f_v, parent, s, mask), parent, s, mask)


def initial_mean(items: list[TreeBatch]) -> int:
    """Index of an order-independent starting tree: the median by (area, branch count)."""
    keys = []
    for t in items:
        q = t.srnf()
        keys.append((float(q.square().sum()), int(t.num_branches_per_tree()[0])))
    order = sorted(range(len(items)), key=lambda i: keys[i])
    return order[len(order) // 2]


def _register_all(mean, items, backend, options):
    from .registration import register_pairs

    if backend is None:
        return register_pairs([mean] * len(items), items, **options)
    from .parallel import split_trees

    # own copies: a view of a batch would carry the whole batch to every worker
    mean, = split_trees(mean)
    return backend.map(_register_one, [(mean, t, options) for t in split_trees(items)])


def _register_one(args):
    from .registration import register

    mean, tree, options = args
    return register(mean, tree, **options)


def _compact(mean: TreeBatch) -> TreeBatch:
    return mean.tree_list()[0]


def karcher_mean(
    trees,
    *,
    iterations: int = 10,
    tol: float = 1e-3,
    max_halvings: int = 3,
    backend=None,
    checkpoint=None,
    progress: bool = True,
    **options,
) -> KarcherResult:
    """Iterative Karcher mean of trees (a ``TreeBatch`` or a list of them).

    Args:
        iterations: most iterations; tol: stop when the mean moves less than
            ``tol`` times the mean's norm (tangent space).
        max_halvings: how often a step that would raise the energy is halved before
            stopping (``stalled`` in the result, not ``converged``).
        backend: a :mod:`treegen.parallel` backend, or its name or config, to register the trees with
            (default: in-process, batched).
        checkpoint: a :class:`treegen.parallel.Checkpoint` (or folder): state saved after
            every iteration and resumed from when present (a converged or stalled run runs no
            iteration again; it registers the trees onto the saved mean once, for ``registered``);
            a checkpoint of other trees, ``tol``, ``max_halvings`` or options is refused.
        options: passed on to :func:`treegen.register` (weights, rotation, ...).

    Returns:
        a :class:`KarcherResult`. The result does not depend on the order of the trees.
    """
    _check_arguments(iterations, tol, max_halvings, backend, checkpoint)
    from .registration.register import check_registration_options

    check_registration_options(options, "karcher_mean")
    if isinstance(backend, (str, dict)):  # a name or config: made, and closed, here
        from .parallel import using_backend

        with using_backend(backend) as made:
            return karcher_mean(trees, iterations=iterations, tol=tol, max_halvings=max_halvings, backend=made,
                                checkpoint=checkpoint, progress=progress, **options)
    t0 = time.perf_counter()
    items = tree_items(trees)
    check_same_kind(items)
    # worked on in an order given by the trees' content: a batched float32 registration can depend on
    # a pair's position in the batch (seen with AVX2 kernels), and the mean must not depend on the order
    prints = [_compact(t).fingerprint() for t in items]
    order = sorted(range(len(items)), key=prints.__getitem__)
    items = [items[i] for i in order]
    if isinstance(checkpoint, (str, bytes)) or hasattr(checkpoint, "__fspath__"):
        from .parallel.checkpoint import Checkpoint

        checkpoint = Checkpoint(checkpoint)
    back = np.argsort(order, kind="stable").tolist()  # registered row i is input tree i again
    if checkpoint is None:
        return _karcher(items, back, iterations, tol, max_halvings, backend, None, progress, options, t0)
    from ._atomic import exclusive

    with exclusive(checkpoint.folder / "lock", "this Karcher checkpoint"):
        return _karcher(items, back, iterations, tol, max_halvings, backend, checkpoint, progress, options, t0)


def _check_arguments(iterations, tol, max_halvings, backend, checkpoint) -> None:
    check_int("iterations", iterations, 1)
    check_int("max_halvings", max_halvings, 0)
    if isinstance(tol, bool) or not isinstance(tol, numbers.Real) or not 0 <= float(tol) < math.inf:
        raise ValueError(f"tol must be a finite number >= 0, got {tol!r}")
    from .parallel import Backend, Checkpoint

    if backend is not None and not isinstance(backend, (str, dict, Backend)):
        raise TypeError(f"backend must be None, a backend name or config, or a Backend, got {type(backend).__name__}")
    if checkpoint is not None and not isinstance(checkpoint, (str, bytes, Checkpoint)) and not hasattr(checkpoint, "__fspath__"):
        raise TypeError(f"checkpoint must be None, a folder or a Checkpoint, got {type(checkpoint).__name__}")


def _karcher(items, back, iterations, tol, max_halvings, backend, checkpoint, progress, options, t0) -> KarcherResult:
    """The iterations of :func:`karcher_mean` (the checkpoint, if any, locked by the caller).

    ``items`` in the order the work uses; ``back[i]`` is the position of input tree ``i`` among them.
    """
    mean = _compact(items[initial_mean(items)])  # without its padding: registration layouts drop null slots
    energies: list[float] = []
    start = 0
    converged = stalled = False
    history: list[dict] = []
    run_key = _run_key(items, tol, max_halvings, options) if checkpoint is not None else None
    if checkpoint is not None:
        state = checkpoint.load_latest()
        if state is not None:
            start, saved = state
            _check_run_key(checkpoint, saved, run_key)
            mean = _unpack_mean(saved, like=items[0])
            energies, history, converged = list(saved["energies"]), list(saved["history"]), bool(saved["converged"])
            stalled = bool(saved.get("stalled", False))  # (not recorded by older versions)
    bar = None
    if progress:
        from tqdm.auto import tqdm

        bar = tqdm(total=iterations, initial=start, desc="karcher mean", unit="it")
    results = _register_all(mean, items, backend, options)
    energy = float(sum(r.distance**2 for r in results))
    if not energies:
        energies.append(energy)
    ran = 0  # iterations run by this call (after ``start`` resumed ones)
    for it in range(start, start if converged or stalled else iterations):
        ran += 1
        layout = common_layout(mean, results)
        target = _mean_of(layout)
        # the current mean in the same layout (its slots come first)
        current = mean.pad_to(layout.num_slots)
        current = TreeBatch(current.points, layout.parent[:1], torch.where(current.mask, current.s, layout.s[:1]),
                            current.mask, validate=False)
        step = 1.0
        accepted = False
        for _ in range(max_halvings + 1):
            candidate = target if step == 1.0 else _blend(current, target, step)
            cand_results = _register_all(_compact(candidate), items, backend, options)
            cand_energy = float(sum(r.distance**2 for r in cand_results))
            if cand_energy <= energy:
                accepted = True
                break
            step *= 0.5
        movement = _movement(current, candidate)
        full = movement if step == 1.0 else _movement(current, target)
        history.append({"iteration": it, "energy": energy, "step": step if accepted else 0.0, "movement": movement,
                        "full_movement": full})
        if accepted:
            mean, results, energy = _compact(candidate), cand_results, cand_energy
            energies.append(energy)
        # judged on the full step: a halved step moves little although the mean has not settled
        converged = full < tol
        stalled = not accepted and not converged
        if checkpoint is not None:
            checkpoint.save(it + 1, {**_pack_mean(mean), "energies": energies, "history": history,
                                     "converged": converged, "stalled": stalled, **run_key})
        if bar is not None:
            bar.update(1)
            bar.set_postfix(energy=f"{energy:.4g}")
        if converged or stalled:
            break
    if bar is not None:
        bar.close()
    registered = common_layout(mean, [results[j] for j in back])  # (its slots do not depend on the order)
    return KarcherResult(mean, registered, energies, start + ran, converged,
                         time.perf_counter() - t0, history, stalled)


def _run_key(items: list[TreeBatch], tol: float, max_halvings: int, options: dict) -> dict:
    """What a checkpointed run depends on: the trees (in any order), the stopping rule and the registration options."""
    from .registration.register import settled_options

    # the same run however it is spelled: padded or compact trees, defaults given or not, 1 or 1.0
    trees = hashlib.sha256("".join(sorted(_compact(t).fingerprint() for t in items)).encode()).hexdigest()
    return {"key_trees": trees, "key_tol": float(tol), "key_max_halvings": int(max_halvings),
            "key_options": json.dumps(settled_options(options), sort_keys=True, default=repr)}


def _check_run_key(checkpoint, saved: dict, key: dict) -> None:
    for name, value in key.items():
        if saved.get(name) != value:
            what = name.removeprefix("key_")
            if name not in saved:
                was = "not recorded (an older treegen)"
            elif name == "key_options":  # name the options that differ, not two long strings
                old, new = json.loads(saved[name]), json.loads(value)
                diff = sorted(k for k in old.keys() | new.keys() if old.get(k) != new.get(k))
                was = "; ".join(f"{k} saved {old.get(k)!r}, now {new.get(k)!r}" for k in diff)
                value = None
            else:
                was = f"saved {saved[name]!r:.80}"
            now = "" if value is None else f", now {value!r:.80}"
            raise CheckpointMismatch(
                f"{checkpoint.folder}: holds the Karcher mean of another run ({what} differs: {was}{now}); "
                "remove that folder (or call clear()) to start afresh"
            )


def _pack_mean(mean: TreeBatch) -> dict:
    """The mean as tensors (a ``TreeBatch`` value would be stored in float32)."""
    return {"mean_points": mean.points, "mean_parent": mean.parent, "mean_s": mean.s, "mean_mask": mean.mask}


def _unpack_mean(saved: dict, like: TreeBatch) -> TreeBatch:
    return TreeBatch(*(saved[f"mean_{k}"].to(like.device) for k in ("points", "parent", "s", "mask")))


def _blend(a: TreeBatch, b: TreeBatch, step: float) -> TreeBatch:
    """``a + step (b - a)`` in tangent space, for two ``B = 1`` trees in one layout."""
    both = TreeBatch(torch.cat([a.points, b.points]), torch.cat([a.parent, b.parent]), torch.cat([a.s, b.s]),
                     torch.cat([a.mask, b.mask]), validate=False)
    w = torch.tensor([1.0 - step, step], dtype=a.dtype, device=a.device)
    return _mean_of(both, w)


def _movement(a: TreeBatch, b: TreeBatch) -> float:
    """Tangent-space distance between two ``B = 1`` trees in one layout, relative to ``b``'s norm."""
    (au, av), (bu, bv) = a.tangent(), b.tangent()
    d = tangent_inner((au - bu, av - bv), (au - bu, av - bv)).sum()
    nb = tangent_inner((bu, bv), (bu, bv)).sum()
    return float((d / nb.clamp(min=1e-30)).sqrt())


def sequential_mean(trees, **options) -> TreeBatch:
    """The paper's one-pass mean: register tree ``i`` onto the running mean, then ``mean += (tree - mean) / i``.

    Depends on the order of the trees (kept as the baseline that
    :func:`karcher_mean` improves on).
    """
    from .registration import register
    from .registration.register import check_registration_options

    check_registration_options(options, "sequential_mean")
    items = tree_items(trees)
    check_same_kind(items)
    mean = items[0]
    for i, tree in enumerate(items[1:], start=2):
        r = register(mean, tree, **options)
        both = r.layout
        mean = _compact(_mean_of(both, torch.tensor([1.0 - 1.0 / i, 1.0 / i], dtype=both.dtype, device=both.device)))
    return mean
