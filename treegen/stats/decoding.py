"""Trees from PCA coordinates: the linear decode and the inversion, fused slot by slot.

``x = mean + z @ components`` followed by the least-squares inverse of the
tangent fields and the placement of every branch. Decoding all of ``x``
first and inverting it afterwards moves every feature through main memory
several times; here the columns of ``components`` of a run of a few
consecutive slots of one depth are decoded for a block of trees, inverted
while they are in cache, placed on their parents (placed already: shallower
slots come first) and written once into the output. The loops run over
these runs of slots and blocks of trees; each step is batched over both.

With :func:`treegen.runtime.use_compiled_kernels` on, float32 on the CPU,
a run's two column ranges (``t_u``, ``t_v``) are decoded by one product
each and inverted by the native kernel of :mod:`treegen.geometry._native`;
otherwise they are gathered into the ring-major layout of
:func:`treegen.geometry.tangent.ring_spectrum` and inverted by torch.
"""

from __future__ import annotations

import math
from typing import Callable

import torch

from ..geometry import interpolate_axis, u_edge_weights, v_edge_weights
from ..geometry._cache import tensor_cache
from ..geometry._native import native_ring_inverse
from ..metrics.validity import branch_volumes
from ..geometry.tangent import ring_row_scale, rhs_spectrum, spectrum_to_surface, tangent_ring_rhs, translate_spectrum
from ..structures import TreeBatch, branch_depth
from .features import Layout

__all__ = ["decode_trees", "pack_runs"]

# Trees per block: enough rows to reuse each run's columns of `components`;
# slots per run: a few, so one block of one run stays near the caches. Fewer
# trees than a block take longer runs (the same branches per step, fewer steps).
TREES_PER_BLOCK = 128
SLOTS_PER_RUN = 2


def slots_per_run(n_trees: int) -> int:
    """Slots per run for a decode of ``n_trees``: :data:`SLOTS_PER_RUN`, longer for fewer trees than a block."""
    return max(SLOTS_PER_RUN, TREES_PER_BLOCK * SLOTS_PER_RUN // max(1, n_trees))


@tensor_cache(8)
def _ring_columns(H: int, W: int) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Feature columns of slot 0 in ring-major order, the factor of each row, and the energy weights.

    Returns ``(cols_u (H-1, 3, 1, W+1), cols_v (H, 3, 1, W+1), scale (2H-1,), energy (2H-1,))``:
    the offsets of ``t_u[i, j, c]`` within the slot's ``t_u`` block and of
    ``t_v[i, j, c]`` within its ``t_v`` block, arranged ``(row, c, slot, point)``
    with the last point repeated in front; the factor taking a feature row
    (``sqrt(weight) * t``) to the rows of :func:`ring_spectrum`; and the
    weight of ``|row|^2`` in the tangent energy.
    """
    i = torch.arange(H)[:, None, None]
    c = torch.arange(3)[None, :, None]
    j = torch.cat([torch.tensor([W - 1]), torch.arange(W)])[None, None, :]
    cols = ((i * W + j) * 3 + c)[:, :, None]  # (H, 3, 1, W+1)
    f64 = torch.float64
    weight = torch.cat([u_edge_weights(H, W, f64)[:, 0], v_edge_weights(H, W, f64)[:, 0]])
    alpha = ring_row_scale(H, W)
    return cols[: H - 1].contiguous(), cols, alpha * weight.rsqrt(), weight / alpha.square()


def _slot_runs(layout: Layout, size: int) -> list[slice]:
    """Real slots in runs of at most ``size`` consecutive slots of one depth, shallow runs first.

    A run never holds a parent and its child, and every parent is in an
    earlier run, so each run is placed on parents placed already. Its
    features are two column ranges of the components (``t_u`` and ``t_v``).
    """
    depth = branch_depth(layout.parent.cpu())
    real = layout.mask.cpu()
    runs = []
    for d in range(int(depth[real].max()) + 1):
        level = torch.nonzero(real & (depth == d)).flatten().tolist()
        start = 0
        for i in range(1, len(level) + 1):
            if i == len(level) or level[i] != level[i - 1] + 1 or i - start == size:
                runs.append(slice(level[start], level[i - 1] + 1))
                start = i
    return runs


def _pack_run(mean: torch.Tensor, components: torch.Tensor, layout: Layout, run: slice) -> torch.Tensor:
    """The columns of one run for the torch path: ``(R*3, k+1, c*(W+1))``, ring-major, scaled to the solve's rows.

    Row blocks ``(ring or u-edge, coordinate)``, then the ``k`` components and
    the mean as a last one (its coordinate is 1), then slot and point.
    """
    N = layout.num_slots
    H, W = layout.grid
    R, k, c = 2 * H - 1, components.shape[0], run.stop - run.start
    dev, dt = mean.device, mean.dtype
    nu = N * (H - 1) * W * 3
    cols_u, cols_v, row_scale, _ = _ring_columns(H, W)
    scale = row_scale.to(dev, dt).repeat_interleave(3)[:, None, None]  # (R*3, 1, 1): features -> rows
    slots = torch.arange(run.start, run.stop, device=dev)[:, None]
    cols = torch.cat([cols_u.to(dev) + slots * ((H - 1) * W * 3), cols_v.to(dev) + nu + slots * (H * W * 3)])
    cols = cols.flatten()  # (R, 3, c, W+1): ring-major, then coordinate, slot, point
    comp = mean.new_empty((R * 3, k + 1, c * (W + 1)))
    torch.mul(components[:, cols].view(k, R * 3, -1).transpose(0, 1), scale, out=comp[:, :k])
    torch.mul(mean[cols].view(R * 3, -1), scale[:, 0], out=comp[:, k])
    return comp


def pack_runs(mean: torch.Tensor, components: torch.Tensor, layout: Layout, size: int) -> dict[int, torch.Tensor]:
    """Every run's packed columns for :func:`decode_trees`' torch path, by first slot (as much memory as ``components``).

    ``size``: slots per run (:func:`slots_per_run`). Gathering them is the part
    of a decode that does not shrink with the number of trees: a model that
    samples small batches keeps them.
    """
    with torch.no_grad():
        return {run.start: _pack_run(mean, components, layout, run) for run in _slot_runs(layout, size)}


def decode_trees(
    z: torch.Tensor,
    mean: torch.Tensor,
    components: torch.Tensor,
    layout: Layout,
    lambda_p: float,
    prune: Callable[[torch.Tensor], torch.Tensor] | None = None,
    mask: torch.Tensor | None = None,
    sizes: torch.Tensor | None = None,
    with_measures: bool = False,
    packed: Callable[[int], dict[int, torch.Tensor]] | None = None,
):
    """Trees of PCA coordinates: ``decode(mean + z @ components)``, inverted and placed (no autograd).

    Args:
        z: ``(B, k)`` coordinates.
        mean: ``(D,)`` and components: ``(k, D)``, in the feature layout of
            :mod:`treegen.stats.features` for ``layout``.
        layout: the common layout (``N`` slots, ``H x W`` grid).
        lambda_p: the weight of ``s`` in the features.
        prune: maps the slots' tangent norm^2 ``(B, N)`` to the sample masks
            ``(B, N) bool``; ``None`` keeps the union mask.
        mask: ``(B, N) bool`` slots each tree has (within the union mask; and
            within ``prune``'s where both are given); only these are decoded.
        sizes: ``(B, N)`` log tangent norms: each branch's fields are rescaled
            to that norm before they are inverted (``prune`` then sees the
            rescaled norms).
        with_measures: also return what validity is judged on, taken while each
            branch is in cache: the dict of
            :func:`treegen.metrics.validity.branch_measures` of every decoded slot
            (of the surfaces before ``mask`` and ``prune`` drop any).
        packed: a function of the run size returning :func:`pack_runs` of
            ``mean`` and ``components`` (the torch path's columns in its order),
            called only where that path runs: a caller that decodes often keeps them.

    Returns:
        ``TreeBatch (B, N, H, W, 3)``: the same trees as inverting the decoded
        features with :func:`treegen.geometry.from_tangent` (to rounding),
        ``s`` clamped to ``[0, 1]``, zeros on null slots; with ``with_measures``
        the pair ``(trees, measures)``.
    """
    B = z.shape[0]
    N = layout.num_slots
    H, W = layout.grid
    R = 2 * H - 1
    dev, dt = mean.device, mean.dtype
    nu, nv = N * (H - 1) * W * 3, N * H * W * 3
    parent = layout.parent.to(dev)
    s = torch.addmm(mean[nu + nv :][None], z, components[:, nu + nv :])
    s = s.mul_(1.0 / math.sqrt(float(lambda_p))).clamp_(0.0, 1.0).masked_fill_(parent < 0, 0.0)  # roots: s = 0
    _, _, row_scale, row_energy = _ring_columns(H, W)
    energy_weight = row_energy.to(dev, dt) if prune is not None or sizes is not None else None  # (R,)
    points = torch.empty((B, N, H, W, 3), dtype=dt, device=dev)
    axes = torch.zeros((B, N, H, 3), dtype=dt, device=dev)  # placed medial axes
    need_energy = prune is not None or sizes is not None
    energy = torch.zeros((B, N), dtype=dt, device=dev) if need_energy else None
    found = torch.zeros((B, N, 3), dtype=dt, device=dev) if with_measures else None  # volume, lowest z, reach
    # rows of features f: (scale f) |scale f| are the solve's differences; sum_rows weight |scale f|^2 the energy
    row_weight = row_energy * row_scale.square() if need_energy else None
    native = native_ring_inverse(H, W, dt, dev, row_scale.square(), row_weight) if B else None
    # torch path: the mean as a last component with coordinate 1 (one product, no broadcast copy of the mean)
    z1 = torch.cat([z, z.new_ones(B, 1)], 1) if native is None else None
    bt = max(1, min(B, TREES_PER_BLOCK))
    size = slots_per_run(B)
    runs = packed(size) if packed is not None and native is None and B else None  # the torch path's columns
    for run in _slot_runs(layout, size) if B else []:
        c = run.stop - run.start
        par = parent[run]
        placed = par >= 0
        shifts = None  # where every tree's branches of this run go: (B, c, 3), parents are placed
        if bool(placed.any()):
            shifts = interpolate_axis(axes[:, par.clamp(min=0)], s[:, run]) * placed[:, None].to(dt)
        if native is not None:  # the run's features are two column ranges: no gather, one kernel call per block
            cu = slice(run.start * (H - 1) * W * 3, run.stop * (H - 1) * W * 3)
            cv = slice(nu + run.start * H * W * 3, nu + run.stop * H * W * 3)
            mean_u, mean_v = mean[cu].reshape(c, H - 1, W, 3).contiguous(), mean[cv].reshape(c, H, W, 3).contiguous()
            for b0 in range(0, B, bt):
                b1 = min(B, b0 + bt)
                t_u = torch.mm(z[b0:b1], components[:, cu]).view(b1 - b0, c, H - 1, W, 3)
                t_v = torch.mm(z[b0:b1], components[:, cv]).view(b1 - b0, c, H, W, 3)
                shift = None if shifts is None else shifts[b0:b1]
                target = None if sizes is None else torch.exp(2.0 * sizes[b0:b1, run]).contiguous()
                native(t_u, t_v, mean_u, mean_v, run, points, axes, slice(b0, b1), shift, energy, target, found)
            continue
        comp = runs[run.start] if runs is not None else _pack_run(mean, components, layout, run)
        for b0 in range(0, B, bt):
            b1 = min(B, b0 + bt)
            n = (b1 - b0) * c  # branches: trees outer, slots inner
            rows = torch.matmul(z1[b0:b1], comp).view(R, 3, n, W + 1)
            rhs, slot_energy = tangent_ring_rhs(rows, energy_weight)
            if sizes is not None:  # t -> a t squares to a^2 F, and the solve is linear in F
                target = torch.exp(2.0 * sizes[b0:b1, run]).reshape(n)
                rhs.mul_((target / slot_energy.clamp(min=torch.finfo(dt).tiny))[None, None, :, None])
                slot_energy = target
            if energy is not None:
                energy[b0:b1, run] = slot_energy.view(b1 - b0, c)
            spec, axis = rhs_spectrum(rhs)  # axis (3, n, H)
            if shifts is not None:  # roots stay at the origin
                shift = shifts[b0:b1].reshape(n, 3)
                translate_spectrum(spec, shift)
                axis = axis + shift.t()[:, :, None]
            axes[b0:b1, run] = axis.view(3, b1 - b0, c, H).permute(1, 2, 3, 0)
            spectrum_to_surface(spec, out=points[b0:b1, run])
            if found is not None:  # while the block is in cache
                block = points[b0:b1, run]
                found[b0:b1, run, 0] = branch_volumes(block)
                found[b0:b1, run, 1] = block[..., 2].flatten(2).amin(2)
                found[b0:b1, run, 2] = block.square().sum(-1).flatten(2).amax(2).sqrt()
    union = layout.mask.to(dev)
    keep = union.expand(B, N) if prune is None else prune(energy)
    if mask is not None:
        keep = keep & mask.to(dev)
    null = ~union
    if bool(null.any()):
        points[:, null] = 0  # slots never decoded
    dropped = ~keep & union
    if (prune is not None or mask is not None) and bool(dropped.any()):
        points[dropped] = 0
    trees = TreeBatch(points, parent.expand(B, N).contiguous(), s, keep.contiguous(), validate=False)
    if not with_measures:
        return trees
    return trees, _measures(found, axes, s, union)


def _measures(found: torch.Tensor, axes: torch.Tensor, s: torch.Tensor, union: torch.Tensor) -> dict[str, torch.Tensor]:
    """The dict of :func:`treegen.metrics.validity.branch_measures` from the decode's own: every branch is placed on its
    parent (gap 0) and every root's base centroid is the origin."""
    volume, low, reach = found.unbind(-1)
    finite = torch.isfinite(volume) & torch.isfinite(reach) & torch.isfinite(s) & union
    length = (axes[:, :, 1:] - axes[:, :, :-1]).norm(dim=-1).sum(-1)
    return {"volume": volume, "low": low, "reach": reach, "length": length, "gap": torch.zeros_like(volume),
            "finite": finite | ~union}
