"""The iterative Karcher mean of a collection of trees, and the paper's one-pass mean for comparison.

Each iteration registers every tree onto the current mean, puts all of them
into one common layout (:func:`treegen.template.common_layout`): by default
the bounded template, whose slots are the mean's and the unmatched
branches that at least ``min_support`` of the trees share; with
``min_support=0`` the paper's union of every structure), averages the
tangent fields and bifurcation parameters (on the template, each slot over
the trees that have a branch there), and inverts the average. The energy
``sum_i d(mean, tree_i)^2`` never rises: a step that would raise it is
halved (at most ``max_halvings`` times), and the iteration stops when the
mean stops moving.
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
from .template import DEFAULT_MIN_SUPPORT, TemplateLayout, check_min_support, common_layout

__all__ = ["CheckpointMismatch", "KarcherResult", "karcher_mean", "sequential_mean", "initial_mean"]


class CheckpointMismatch(ValueError):
    """A checkpoint folder holds the state of another run (other trees, stopping rule or options)."""


@dataclass
class KarcherResult:
    """Result of :func:`karcher_mean`.

    Attributes:
        mean: the mean tree (``B = 1``); on a bounded template its slots are the template's.
        registered: every input tree registered onto the mean, ``(n, N, H, W, 3)`` in one common layout with it.
        template: the :class:`~treegen.template.TemplateLayout` of ``registered``: the support of
            every slot and the coverage of every tree.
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
    template: TemplateLayout | None = None


def _mean_of(layout: TreeBatch, weights: torch.Tensor | None = None, conditional: bool = False) -> TreeBatch:
    """Tangent-space average of a common layout: ``(n, N, ...)`` -> ``B = 1``.

    ``conditional``: each slot averaged over the trees with a branch there
    (the template's shape of a slot when present), not over all trees with
    zeros for the others (the paper's, which shrinks a slot that few trees
    have into a sliver).

    Summed in row order: in float32 the order of a sum moves it by rounding,
    and the registrations that follow magnify that (means 5e-3 apart were
    seen), so :func:`karcher_mean` gives the rows in an order given by the
    trees' content.
    """
    n = layout.batch_size
    t_u, t_v = layout.tangent()
    w = torch.full((n,), 1.0 / n, dtype=layout.dtype, device=layout.device) if weights is None else weights
    w = w[:, None].expand(n, layout.num_slots)
    if conditional:
        w = w * layout.mask.to(w.dtype)
        w = w / w.sum(0, keepdim=True).clamp(min=torch.finfo(w.dtype).tiny)
    f_u = torch.einsum("in,in...->n...", w, t_u)[None]
    f_v = torch.einsum("in,in...->n...", w, t_v)[None]
    s = torch.einsum("in,in->n", w, layout.s)[None].clamp(0, 1)
    if conditional:  # a slot no tree has keeps the s it borrowed
        s = torch.where(layout.mask.any(0, keepdim=True), s, layout.s[:1])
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
    min_support: float = DEFAULT_MIN_SUPPORT,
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
        min_support: the share of the trees a slot of the template must be
            present in (:mod:`treegen.template`); ``0`` for the paper's union of
            every structure, which grows with the trees.
        backend: a :mod:`treegen.parallel` backend, or its name or config, to register the trees with
            (default: in-process, batched).
        checkpoint: a :class:`treegen.parallel.Checkpoint` (or folder): state saved after
            every iteration and resumed from when present (a converged or stalled run runs no
            iteration again; it registers the trees onto the saved mean once, for ``registered``);
            a checkpoint of other trees, ``tol``, ``max_halvings``, ``min_support`` or options is refused.
        options: passed on to :func:`treegen.register` (weights, rotation, ...).

    Returns:
        a :class:`KarcherResult`. The result does not depend on the order of the trees.
    """
    _check_arguments(iterations, tol, max_halvings, backend, checkpoint)
    min_support = check_min_support(min_support)
    from .registration.register import check_registration_options

    check_registration_options(options, "karcher_mean")
    if isinstance(backend, (str, dict)):  # a name or config: made, and closed, here
        from .parallel import using_backend

        with using_backend(backend) as made:
            return karcher_mean(trees, iterations=iterations, tol=tol, max_halvings=max_halvings,
                                min_support=min_support, backend=made, checkpoint=checkpoint, progress=progress,
                                **options)
    t0 = time.perf_counter()
    items = tree_items(trees)
    check_same_kind(items)
    # worked on in an order given by the trees' content: the mean must not depend on the order
    prints = [_compact(t).fingerprint() for t in items]
    order = sorted(range(len(items)), key=prints.__getitem__)
    items = [items[i] for i in order]
    if isinstance(checkpoint, (str, bytes)) or hasattr(checkpoint, "__fspath__"):
        from .parallel.checkpoint import Checkpoint

        checkpoint = Checkpoint(checkpoint)
    back = np.argsort(order, kind="stable").tolist()  # registered row i is input tree i again
    rule = {"iterations": iterations, "tol": tol, "max_halvings": max_halvings, "min_support": min_support}
    if checkpoint is None:
        return _karcher(items, back, rule, backend, None, progress, options, t0)
    from ._atomic import exclusive

    with exclusive(checkpoint.folder / "lock", "this Karcher checkpoint"):
        return _karcher(items, back, rule, backend, checkpoint, progress, options, t0)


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


def _in_layout(mean: TreeBatch, layout: TemplateLayout) -> TreeBatch:
    """The current mean (``B = 1``) in the slots of a layout made on it; its branches where they came from."""
    src = layout.mean_slot.to(mean.device)
    from_mean = src >= 0
    idx = src.clamp(min=0)
    points = torch.where(from_mean[:, None, None, None], mean.points[0, idx], 0.0)[None]
    mask = (from_mean & mean.mask[0, idx])[None]
    s = torch.where(mask, mean.s[:, idx], layout.trees.s[:1])
    return TreeBatch(points, layout.trees.parent[:1], s, mask, validate=False)


def _karcher(items, back, rule, backend, checkpoint, progress, options, t0) -> KarcherResult:
    """The iterations of :func:`karcher_mean` (the checkpoint, if any, locked by the caller).

    ``items`` in the order the work uses; ``back[i]`` is the position of input tree ``i`` among them.
    """
    iterations, tol, max_halvings, min_support = (rule[k] for k in ("iterations", "tol", "max_halvings", "min_support"))
    bounded = min_support > 0
    lambda_p = float(options.get("lambda_p", 1.0))
    mean = _compact(items[initial_mean(items)])  # without its padding: registration layouts drop null slots
    energies: list[float] = []
    start = 0
    converged = stalled = False
    history: list[dict] = []
    run_key = _run_key(items, rule, options) if checkpoint is not None else None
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
    energy = _energy(results, bounded)
    if not energies:
        energies.append(energy)
    ran = 0  # iterations run by this call (after ``start`` resumed ones)
    for it in range(start, start if converged or stalled else iterations):
        ran += 1
        layout = common_layout(mean, results, min_support, lambda_p)
        target = _mean_of(layout.trees, conditional=bounded)
        current = _in_layout(mean, layout)  # the current mean in the same layout
        step = 1.0
        accepted = False
        for _ in range(max_halvings + 1):
            candidate = target if step == 1.0 else _blend(current, target, step, bounded)
            cand_results = _register_all(_compact(candidate), items, backend, options)
            cand_energy = _energy(cand_results, bounded)
            if cand_energy <= energy:
                accepted = True
                break
            step *= 0.5
        movement = _movement(current, candidate)
        full = movement if step == 1.0 else _movement(current, target)
        history.append({"iteration": it, "energy": energy, "step": step if accepted else 0.0, "movement": movement,
                        "full_movement": full, "slots": layout.num_slots})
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
            bar.set_postfix(energy=f"{energy:.4g}", slots=mean.num_slots)
        if converged or stalled:
            break
    if bar is not None:
        bar.close()
    # the template is the mean's slots that enough trees share (its slots do not depend on the order)
    template = common_layout(mean, [results[j] for j in back], min_support, lambda_p, grow=not bounded)
    if bounded:
        mean = _restrict(mean, template)
    return KarcherResult(mean, template.trees, energies, start + ran, converged,
                         time.perf_counter() - t0, history, stalled, template)


def _energy(results, bounded: bool) -> float:
    """``sum_i d(mean, tree_i)^2``; on a bounded template without the mean's branches a tree has no counterpart for.

    A template's slot is there for the trees that have it: its absence from
    a tree is the generator's presence model, not a difference of shape, so
    the template's energy does not charge it (the conditional mean of each
    slot, the template's step, lowers that energy, not the paper's).
    """
    if not bounded:
        return float(sum(r.distance**2 for r in results))
    return float(sum(r.distance**2 - r.energy_terms["target_only"] for r in results))


def _restrict(mean: TreeBatch, template: TemplateLayout) -> TreeBatch:
    """The mean's branches in the template's slots (those that enough trees share)."""
    idx = template.mean_slot.to(mean.device)
    return TreeBatch(mean.points[:, idx], template.trees.parent[:1], mean.s[:, idx], mean.mask[:, idx])


def _run_key(items: list[TreeBatch], rule: dict, options: dict) -> dict:
    """What a checkpointed run depends on: the trees (in any order), the stopping rule, the template and the registration options."""
    from .registration.register import settled_options

    # the same run however it is spelled: padded or compact trees, defaults given or not, 1 or 1.0
    trees = hashlib.sha256("".join(sorted(_compact(t).fingerprint() for t in items)).encode()).hexdigest()
    return {"key_trees": trees, "key_tol": float(rule["tol"]), "key_max_halvings": int(rule["max_halvings"]),
            "key_min_support": float(rule["min_support"]),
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


def _blend(a: TreeBatch, b: TreeBatch, step: float, conditional: bool = False) -> TreeBatch:
    """``a + step (b - a)`` in tangent space, for two ``B = 1`` trees in one layout.

    ``conditional``: a slot only one of them has keeps that one's branch.
    """
    both = TreeBatch(torch.cat([a.points, b.points]), torch.cat([a.parent, b.parent]), torch.cat([a.s, b.s]),
                     torch.cat([a.mask, b.mask]), validate=False)
    w = torch.tensor([1.0 - step, step], dtype=a.dtype, device=a.device)
    return _mean_of(both, w, conditional)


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
