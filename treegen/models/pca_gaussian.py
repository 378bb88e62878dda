"""The PCA-Gaussian generator (paper section 5): a Gaussian in PCA coordinates of tangent space.

Trees of one common layout become feature vectors (tangent fields scaled by
the square roots of their quadrature weights, and ``sqrt(lambda_p) * s``;
see :mod:`treegen.stats.features`). PCA keeps ``k`` principal directions
``e_i`` with variances ``lambda_i``; the model is ``z ~ N(0, diag(lambda))``,
decoded as ``x = mean + z @ components`` and inverted to surfaces with the
least-squares inverse of the tangent fields.

Branch presence (``presence="sampled"``, the default): a tree of a bounded
template (:mod:`treegen.template`) has a branch in some slots only. The
PCA sees each absent slot filled with the slot's mean shape over the trees
that have it (so absence does not pull the shapes towards zero); which
slots a sample has is drawn jointly with its shape: a presence score per
slot and a branch count, both linear in the PCA coordinates plus the
training trees' residuals, and the sample keeps the ``count``
highest-scoring slots whose parents it keeps. An absent slot is exactly
null, and so is its subtree. ``presence="continuous"`` is the paper's
model: every slot of the union mask, shrunk towards null by the fields
(and dropped by ``min_branch_fraction``).

Likelihood: :meth:`PCAGaussian.log_likelihood` is the log-density of the
PCA coordinates ``z = encode(trees)`` under ``N(0, diag(lambda))``, i.e. of
the orthogonal projection onto the ``k``-dimensional principal subspace
(measured in orthonormal coordinates of that subspace). The residual
outside the subspace is **ignored**; it is available separately as
:meth:`PCAGaussian.residual` (squared tangent-space distance to the
subspace), so callers who want a full-space score can add their own
isotropic term. Truncation only changes sampling, not the likelihood.
"""

from __future__ import annotations

import math
import numbers
import weakref

import numpy as np
import torch

from ..geometry import grid_steps
from ..stats.features import (
    Layout,
    check_common_layout,
    check_feature_matrix,
    feature_dim,
    features_to_tangent,
    layout_of,
    slot_energy,
    tree_features,
    _check_lambda_p,
)
from ..stats.decoding import decode_trees, pack_runs
from ..stats.pca import TangentPCA, _check_n_components, _features_to_trees
from ..structures import TreeBatch, branch_depth
from .._checks import check_int
from .base import NotFittedError, TreeGenerator

__all__ = ["PCAGaussian", "PRESENCE", "truncated_normal"]

PRESENCE = ("sampled", "continuous")

_REDRAWS = 20  # times sample() draws again a tree that has no valid root
# Decode and invert at most this many feature elements at once: bounded memory, same result.
_DECODE_ELEMENTS = 1 << 26


def truncated_normal(
    shape, bound: float, generator: torch.Generator | None = None, dtype=torch.float32, device=None
) -> torch.Tensor:
    """Standard normal draws conditioned on ``|x| <= bound``, by exact inverse-CDF sampling.

    One uniform ``v`` in ``(-1, 1)`` per value: ``|v|`` picks the quantile in
    the lower half ``[Phi(-bound), 1/2]`` (where ``ndtri`` is accurate even for
    large bounds) and the sign of ``v`` the side. Vectorised, no rejection.

    Returns:
        ``shape`` tensor of ``dtype`` with every value in ``[-bound, bound]``.
    """
    b = float(bound)
    if not b > 0:
        raise ValueError(f"truncation bound must be > 0 (in standard deviations), got {bound!r}")
    v = torch.rand(shape, generator=generator, dtype=torch.float64, device=device) * 2.0 - 1.0
    lo = torch.special.ndtr(torch.tensor(-b, dtype=torch.float64))
    y = torch.special.ndtri(lo + v.abs() * (0.5 - lo))  # in [-b, 0]
    x = torch.where(v < 0, y, -y).clamp(-b, b)
    return x.to(dtype)


def _slot_blocks(x: torch.Tensor, N: int, H: int, W: int) -> tuple[torch.Tensor, torch.Tensor]:
    """Views of the ``t_u`` and ``t_v`` features of every slot: ``(B, N, (H-1) W 3)``, ``(B, N, H W 3)``."""
    nu, nv = N * (H - 1) * W * 3, N * H * W * 3
    return x[:, :nu].view(x.shape[0], N, -1), x[:, nu : nu + nv].view(x.shape[0], N, -1)


def _present_means(x: torch.Tensor, mask: torch.Tensor, N: int, H: int, W: int) -> torch.Tensor:
    """``(D,)``: each slot's fields averaged over the trees that have it (zeros where none does), ``s`` over all."""
    out = x.mean(0).clone()
    w = mask.to(x.dtype)
    w = w / w.sum(0).clamp(min=1)
    for block, out_block in zip(_slot_blocks(x, N, H, W), _slot_blocks(out[None], N, H, W)):
        out_block[0] = torch.einsum("bn,bnf->nf", w, block)
    return out


def _borrow_absent(x: torch.Tensor, mask: torch.Tensor, s: torch.Tensor, parent: torch.Tensor, N: int, H: int,
                   W: int) -> torch.Tensor:
    """Features ``x (B, D)`` with each absent slot's fields taken from the nearest tree that has the slot.

    Nearest by the tangent distance with absent slots at their mean shape.
    Filling with the mean alone would give a slot that few trees have a
    fraction of its variance, and samples of it branches shrunk towards
    the mean; a donor's branch keeps the slot's spread (a nearest-neighbour
    hot deck, as for missing data in surveys). The borrowed branch is
    turned by the rotation that takes the donor's parent axis at the
    branch's ``s`` to the tree's own (its fields rotate with it), so it
    leaves its new parent as it left its own: a twig borrowed as it stood
    on another stem would stick out of this one.

    Args:
        s: ``(B, N)`` the trees' bifurcation parameters; parent: ``(N,)`` the layout's parents.
    """
    from ..structures import branch_depth

    filled = _fill_absent(x, mask, _present_means(x, mask, N, H, W), N, H, W).to(torch.float64)
    gram = filled @ filled.T
    sq = gram.diagonal()
    dist = sq[:, None] + sq[None, :] - 2.0 * gram  # (B, B)
    cost = torch.where(mask[None, :, :], dist[:, :, None], math.inf)  # (B, B, N): donors must have the slot
    donor = cost.argmin(1)  # (B, N)
    B = x.shape[0]
    out = x.clone()
    t_u, t_v = _slot_blocks(x, N, H, W)
    o_u, o_v = _slot_blocks(out, N, H, W)
    depth = branch_depth(parent)
    for d in range(int(depth.max()) + 1 if N else 0):  # parents are filled before their children
        rows, slots = torch.nonzero(~mask & (depth == d)[None, :], as_tuple=True)
        if not len(rows):
            continue
        dj = donor[rows, slots]
        bu, bv = t_u[dj, slots].view(-1, H - 1, W, 3), t_v[dj, slots].view(-1, H, W, 3)
        p = parent[slots]
        has = p >= 0
        if bool(has.any()):
            rot = torch.eye(3, dtype=x.dtype, device=x.device).repeat(len(rows), 1, 1)
            pp = p[has].clamp(min=0)
            own = _axis_direction(o_u[rows[has], pp].view(-1, H - 1, W, 3), s[rows[has], slots[has]])
            theirs = _axis_direction(t_u[dj[has], pp].view(-1, H - 1, W, 3), s[dj[has], slots[has]])
            rot[has] = _rotation_between(theirs, own)
            bu, bv = bu @ rot[:, None].transpose(-1, -2), bv @ rot[:, None].transpose(-1, -2)
        o_u[rows, slots] = bu.reshape(len(rows), -1)
        o_v[rows, slots] = bv.reshape(len(rows), -1)
    return out


def _axis_direction(t_u: torch.Tensor, s: torch.Tensor) -> torch.Tensor:
    """Unit direction ``(P, 3)`` of branches' medial axes at ``s (P,)``, from their ``t_u (P, H-1, W, 3)`` fields."""
    ring = (s.to(t_u.dtype) * t_u.shape[1]).long().clamp(0, t_u.shape[1] - 1)
    t = t_u[torch.arange(len(ring), device=t_u.device), ring]  # (P, W, 3)
    step = (t * t.norm(dim=-1, keepdim=True)).mean(1)  # the squared fields' ring mean: the axis step
    return step / step.norm(dim=-1, keepdim=True).clamp(min=torch.finfo(t.dtype).tiny)


def _rotation_between(a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """The smallest rotations ``(P, 3, 3)`` taking unit vectors ``a (P, 3)`` to ``b (P, 3)`` (identity when either is 0)."""
    v = torch.linalg.cross(a, b)
    c = (a * b).sum(-1)
    zero = torch.zeros_like(c)
    k = torch.stack([zero, -v[:, 2], v[:, 1], v[:, 2], zero, -v[:, 0], -v[:, 1], v[:, 0], zero], -1).view(-1, 3, 3)
    eye = torch.eye(3, dtype=a.dtype, device=a.device).expand_as(k)
    rot = eye + k + (k @ k) / (1.0 + c).clamp(min=1e-6)[:, None, None]
    opposite = c < -1 + 1e-6  # no smallest rotation: leave it
    degenerate = (a.norm(dim=-1) < 0.5) | (b.norm(dim=-1) < 0.5) | opposite
    return torch.where(degenerate[:, None, None], eye, rot)


def _with_sizes(x: torch.Tensor, N: int, H: int, W: int) -> torch.Tensor:
    """Tangent features ``(B, D)`` -> the sized model's ``(B, D + N)``: each slot's fields over their norm, then the norms' logs.

    A null slot (norm 0) keeps zero fields and gets a log size of 0; callers fill absent slots first.
    """
    u, v = _slot_blocks(x, N, H, W)
    norm = (u.square().sum(-1) + v.square().sum(-1)).sqrt()  # (B, N): each slot's tangent norm
    out = x.clone()
    ou, ov = _slot_blocks(out, N, H, W)
    safe = norm.clamp(min=torch.finfo(x.dtype).tiny)[..., None]
    ou.div_(safe)
    ov.div_(safe)
    return torch.cat([out, torch.where(norm > 0, torch.log(norm), 0.0)], 1)


def _from_sizes(y: torch.Tensor, N: int, H: int, W: int) -> torch.Tensor:
    """Inverse of :func:`_with_sizes` for any ``y (B, D + N)``: each slot's fields rescaled to the norm ``exp`` of its log size."""
    x = y[:, :-N].clone()
    u, v = _slot_blocks(x, N, H, W)
    norm = (u.square().sum(-1) + v.square().sum(-1)).sqrt().clamp(min=torch.finfo(y.dtype).tiny)
    scale = (torch.exp(y[:, -N:]) / norm)[..., None]
    u.mul_(scale)
    v.mul_(scale)
    return x


def _fill_absent(x: torch.Tensor, mask: torch.Tensor, fill: torch.Tensor, N: int, H: int, W: int) -> torch.Tensor:
    """Features ``x (B, D)`` with each absent slot's fields replaced by ``fill``'s (``(D,)``); ``s`` kept."""
    x = x.clone()
    absent = ~mask[:, :, None]
    for block, fill_block in zip(_slot_blocks(x, N, H, W), _slot_blocks(fill[None], N, H, W)):
        block.copy_(torch.where(absent, fill_block, block))
    return x


def _check_template(template, trees: TreeBatch) -> TreeBatch:
    """The template of a fit: given (``B = 1``, the layout's first slots), or the conditional mean of ``trees``."""
    if template is None:
        from ..karcher import _mean_of

        return _mean_of(trees, conditional=True)
    if not isinstance(template, TreeBatch) or template.batch_size != 1:
        got = f"a TreeBatch of {template.batch_size} trees" if isinstance(template, TreeBatch) else type(template).__name__
        raise ValueError(f"template must be the tree (a TreeBatch of B = 1) the trees were registered onto, got {got}")
    M, N = template.num_slots, trees.num_slots
    if template.grid_size != trees.grid_size or M > N or not torch.equal(template.parent[0].cpu(), trees.parent[0, :M].cpu()):
        raise ValueError(
            f"template must have the trees' grid {trees.grid_size} and the parents of the first slots of their "
            f"layout ({N} slots), got {M} slots on a {template.grid_size} grid that do not match"
        )
    return template.detach()


def _ground_bound(trees: TreeBatch) -> float:
    """The deepest any training tree reaches below its root base, per tree size, and at least ``DEFAULT_GROUND``."""
    from ..metrics.validity import DEFAULT_GROUND

    pts = trees.points.detach().to(torch.float64)
    real = trees.mask[:, :, None, None]
    root = (trees.mask & (trees.parent < 0)).to(torch.float64)
    base = torch.einsum("bn,bnwc->bc", root, pts[:, :, 0]) / pts.shape[3]
    rel = pts - base[:, None, None, None]
    size = torch.where(real, rel.norm(dim=-1), 0.0).flatten(1).amax(1).clamp(min=1e-300)
    depth = -torch.where(real, rel[..., 2], math.inf).flatten(1).amin(1) / size
    return max(DEFAULT_GROUND, float(depth.max()))


def _check_truncation(truncation) -> float | None:
    if truncation is None:
        return None
    if isinstance(truncation, bool) or not isinstance(truncation, numbers.Real) or not float(truncation) > 0:
        raise ValueError(f"truncation must be None or a number of standard deviations > 0, got {truncation!r}")
    return float(truncation)


class PCAGaussian(TreeGenerator):
    """Generator of trees: a Gaussian in the PCA coordinates of their tangent fields.

    Args:
        n_components: components kept: an int ``k``, or a float in ``(0, 1]``
            (smallest ``k`` reaching that fraction of the variance). Every kept
            component must have positive variance.
        lambda_p: weight of the bifurcation parameters ``s`` against the
            tangent fields in the PCA (``> 0``).
        truncation: default bound ``k`` for :meth:`sample`: each standardized
            coordinate ``z_i / sqrt(lambda_i)`` drawn from the normal truncated to
            ``[-k, k]``; ``None`` for no truncation.
        min_branch_fraction: a sampled branch whose tangent norm^2 is below this
            fraction of the slot's mean norm^2 over the training trees where the
            slot is real is dropped (with its descendants); ``0`` drops none.
        presence: ``"sampled"`` (which slots a tree has is drawn with its
            shape; see the module docstring) or ``"continuous"`` (the paper's:
            every slot of the union mask, shrunk by the fields).

    Buffers after :meth:`fit` (``N`` slots, ``H x W`` grid, ``D`` features, ``k`` components):
        mean_: ``(D,) float``; components_: ``(k, D) float`` (orthonormal rows);
        explained_variance_: ``(k,) float`` (``lambda_i``);
        explained_variance_ratio_: ``(k,) float``;
        parent_: ``(N,) int64``; mask_: ``(N,) bool`` (union of the training masks);
        grid_: ``(2,) int64`` ``(H, W)``; slot_energy_: ``(N,) float`` (mean tangent
        norm^2 of each slot over the training trees where it is real, 0 where never real);
        n_samples_: ``() int64``; lambda_p_: ``() float64``, the ``lambda_p`` the
        features were fitted with, which encode and decode use (a ``lambda_p``
        set with ``set_params`` takes effect at the next ``fit``).
        presence_mean_: ``(N,) float`` share of the training trees with each slot;
        presence_coef_: ``(k, N) float``, the presence scores' regression on the PCA coordinates;
        presence_residual_: ``(n, N) float``, the training trees' residuals of it over ``sqrt(n - 1)``;
        count_coef_: ``(k + 1,) float``, the branch count's regression (intercept first);
        count_residual_: ``(n,) float``, its residuals; count_range_: ``(2,) int64``,
        the smallest and largest training branch count; ground_: ``() float64``, how far
        below its root base (a share of the tree's size) a sampled branch may reach: the
        training trees' deepest, and at least :data:`~treegen.metrics.validity.DEFAULT_GROUND`.
        template_points_: ``(M, H, W, 3) float``, template_s_: ``(M,) float``,
        template_mask_: ``(M,) bool``: the tree the training trees were registered onto
        (its parents are ``parent_[:M]``, ``M <= N``), which :meth:`transform` registers
        new trees onto; ``M = 0`` in files written before templates were kept.
    """

    _buffer_names = (
        "mean_",
        "components_",
        "explained_variance_",
        "explained_variance_ratio_",
        "parent_",
        "mask_",
        "grid_",
        "slot_energy_",
        "n_samples_",
        "lambda_p_",
        "presence_mean_",
        "presence_coef_",
        "presence_residual_",
        "count_coef_",
        "count_residual_",
        "count_range_",
        "ground_",
        "template_points_",
        "template_s_",
        "template_mask_",
    )

    def __init__(
        self,
        n_components=0.95,
        lambda_p: float = 1.0,
        truncation: float | None = None,
        min_branch_fraction: float = 0.0,
        presence: str = "sampled",
    ) -> None:
        super().__init__()
        _check_n_components(n_components, allow_none=False)
        _check_lambda_p(lambda_p)
        _check_truncation(truncation)
        if isinstance(min_branch_fraction, bool) or not isinstance(min_branch_fraction, numbers.Real) or not (
            0.0 <= float(min_branch_fraction) < math.inf
        ):
            raise ValueError(f"min_branch_fraction must be a number >= 0, got {min_branch_fraction!r}")
        if presence not in PRESENCE:
            raise ValueError(f"presence must be one of {PRESENCE}, got {presence!r}")
        self.n_components = n_components
        self.lambda_p = lambda_p
        self.truncation = truncation
        self.min_branch_fraction = min_branch_fraction
        self.presence = presence
        self._declare_buffers()

    # ------------------------------------------------------------- properties
    @property
    def n_components_(self) -> int:
        self._check_fitted()
        return int(self.components_.shape[0])

    @property
    def _fitted_lambda_p(self) -> float:
        return float(self.lambda_p_)

    @property
    def layout_(self) -> Layout:
        self._check_fitted()
        H, W = (int(v) for v in self.grid_.tolist())
        return Layout(self.parent_, self.mask_, (H, W))

    # ----------------------------------------------------------------- fitting
    def fit(self, X, branch_counts=None, template: TreeBatch | None = None) -> "PCAGaussian":
        """Fit to trees in one common layout (a ``TreeBatch`` or a Dataset of ``TreeBatch`` items).

        Args:
            X: the trees, e.g. ``treegen.karcher_mean(...).registered``; or the
                :class:`~treegen.KarcherResult` itself, which gives the trees, their
                branch counts and the template.
            branch_counts: ``(n,)`` each tree's branch count before it was put
                into the layout (``KarcherResult.template.branches``): the
                counts samples are drawn to have. Default: the real slots of ``X``.
            template: the tree (``B = 1``) that ``X`` was registered onto, in the
                first slots of its layout (``KarcherResult.mean``): kept for
                :meth:`transform`. Default: the mean of ``X`` in tangent space
                (each slot over the trees that have it).

        Raises ``ValueError`` if they are not in a common layout (register them
        first, e.g. with ``treegen.karcher_mean``) or if a kept component has
        no variance (ask for fewer components).
        """
        from ..karcher import KarcherResult

        if isinstance(X, KarcherResult):
            if X.template is not None and branch_counts is None:
                branch_counts = X.template.branches
            template = X.mean if template is None else template
            X = X.registered
        trees = self._as_batch(X).detach()
        check_common_layout(trees)
        if trees.batch_size < 2:
            raise ValueError(f"a Gaussian needs at least 2 training trees, got {trees.batch_size}")
        counts = self._check_counts(branch_counts, trees)
        template = _check_template(template, trees)
        x = tree_features(trees, self.lambda_p)
        N = trees.num_slots
        H, W = trees.grid_size
        energy = slot_energy(x, N, H, W)  # (B, N)
        if self.presence == "sampled":
            x = _with_sizes(_borrow_absent(x, trees.mask, trees.s, trees.parent[0], N, H, W), N, H, W)
        pca = TangentPCA(self.n_components, self.lambda_p)._fit_features(x, layout_of(trees))
        ev = pca.explained_variance_
        # variance at the level of rounding the features: identical trees
        rounding = 100 * torch.finfo(x.dtype).eps ** 2 * float(pca.mean_.square().sum())
        if float(pca.total_variance_) <= rounding:
            raise ValueError(
                f"the {trees.batch_size} training trees are identical (in tangent space): no direction has "
                "variance, so there is no Gaussian to fit"
            )
        zero = ev <= 1e-12 * pca.total_variance_
        if bool(zero.any()):
            r = int((~zero).sum())
            raise ValueError(
                f"n_components={self.n_components!r} keeps {int(zero.sum())} component(s) with no variance "
                f"(the centred training trees span only {r} direction(s)); a Gaussian needs positive "
                f"variances: use n_components <= {r} or a fraction < 1"
            )
        real = trees.mask.to(x.dtype)
        self.mean_ = pca.mean_
        self.components_ = pca.components_
        self.explained_variance_ = pca.explained_variance_
        self.explained_variance_ratio_ = pca.explained_variance_ratio_
        self.parent_ = pca.layout_.parent.clone()
        self.mask_ = pca.layout_.mask.clone()
        self.grid_ = torch.tensor([H, W], dtype=torch.int64, device=x.device)
        self.slot_energy_ = (energy * real).sum(0) / real.sum(0).clamp(min=1)
        self.n_samples_ = torch.tensor(trees.batch_size, dtype=torch.int64, device=x.device)
        self.lambda_p_ = torch.tensor(float(self.lambda_p), dtype=torch.float64, device=x.device)
        self._fit_presence((x - self.mean_) @ self.components_.T, trees.mask, counts)
        self.ground_ = torch.tensor(_ground_bound(trees), dtype=torch.float64, device=x.device)
        self.template_points_ = template.points[0].to(x)
        self.template_s_ = template.s[0].to(x)
        self.template_mask_ = template.mask[0].to(x.device, copy=True)
        return self

    def fit_transform(self, X, branch_counts=None, template: TreeBatch | None = None) -> torch.Tensor:
        """:meth:`fit`, then the PCA coordinates ``(n, k)`` of the training trees (they are in the layout already)."""
        from ..karcher import KarcherResult

        self.fit(X, branch_counts, template)
        return self.encode(X.registered if isinstance(X, KarcherResult) else self._as_batch(X).detach())

    def template(self) -> TreeBatch:
        """The tree the training trees were registered onto (``B = 1``, ``M`` slots: see ``template_points_``)."""
        self._check_fitted()
        M = self.template_points_.shape[0]
        if M == 0:
            raise NotFittedError(
                f"this {type(self).__name__} was saved before models kept their template (model file version < 4): "
                "fit it again to register new trees onto it"
            )
        return TreeBatch(self.template_points_[None], self.parent_[None, :M], self.template_s_[None],
                         self.template_mask_[None])

    def transform(self, trees, return_coverage: bool = False, batch_size: int = 32, progress: bool = False,
                  backend=None, **registration) -> torch.Tensor | tuple[torch.Tensor, torch.Tensor]:
        """PCA coordinates ``(B, k)`` of new trees: each registered onto the template and put into the model's slots.

        Args:
            trees: a ``TreeBatch`` (any layout, any branch count) or a list of them.
            return_coverage: also return each tree's coverage ``(B,) float64``: the
                share of its surface area in the template's slots (a branch that no
                slot matches is left out of the code; see :mod:`treegen.template`).
            batch_size: trees registered in one batched call (or handed to the backend at once).
            progress: a progress bar over the batches.
            backend: a :mod:`treegen.parallel` backend (e.g. ``ProcessBackend(2)``):
                the trees are registered in its workers instead (the same results).
            **registration: options of :func:`treegen.registration.register_pairs`
                (``rotation``, ``reparam``, the weights ...): use those the
                training trees were registered with (a config's ``registration``).

        Trees already in the model's layout need no registration: :meth:`encode` them.
        """
        from tqdm.auto import tqdm

        from ..karcher import _register_all
        from ..structures import tree_items
        from ..template import project

        template = self.template()
        items = tree_items(trees)
        check_int("batch_size", batch_size, 1)
        H, W = self.layout_.grid
        for i, item in enumerate(items):
            if item.grid_size != (H, W):
                raise ValueError(f"trees[{i}] has a {item.grid_size[0]}x{item.grid_size[1]} grid; the model's is {H}x{W}")
        items = [item.to(device=template.device, dtype=template.dtype) for item in items]
        options = {"lambda_p": float(self.lambda_p_), **registration}  # the fit's weight of s, unless given
        results = []
        for start in tqdm(range(0, len(items), int(batch_size)), desc="transform", unit="batch", disable=not progress):
            results += _register_all(template, items[start : start + int(batch_size)], backend, options)
        layout = project(template, results, self.parent_, self._borrowed_s())
        codes = self.encode(layout.trees)
        return (codes, layout.coverage) if return_coverage else codes

    def _borrowed_s(self) -> torch.Tensor:
        """``(N,)``: the ``s`` of each slot at ``z = 0``, which a tree without a branch there takes."""
        H, W = self.layout_.grid
        N = self.parent_.shape[0]
        at_zero = self.decode_features(self.mean_.new_zeros(1, self.n_components_))
        return features_to_tangent(at_zero, N, H, W, self._fitted_lambda_p)[2][0].clamp(0, 1)

    @staticmethod
    def _check_counts(branch_counts, trees: TreeBatch) -> torch.Tensor:
        real = trees.num_branches_per_tree()
        if branch_counts is None:
            return real
        c = torch.as_tensor(branch_counts).to(real.device)
        if c.shape != real.shape or c.dtype.is_floating_point or c.dtype == torch.bool:
            raise ValueError(f"branch_counts must be ({trees.batch_size},) integers (one per tree), got "
                             f"{tuple(c.shape)} of {c.dtype}")
        if bool((c < real).any()):
            i = int(torch.nonzero(c < real)[0])
            raise ValueError(f"branch_counts[{i}] = {int(c[i])} is below the {int(real[i])} branches tree {i} "
                             "has in the layout")
        return c.to(torch.int64)

    def _fit_presence(self, z: torch.Tensor, mask: torch.Tensor, counts: torch.Tensor) -> None:
        """The presence scores' and branch count's regressions on the PCA coordinates ``z (n, k)``."""
        f64, dt = torch.float64, self.mean_.dtype
        z = z.to(f64)
        n = z.shape[0]
        present = mask.to(f64)
        c = counts.to(f64)
        design = torch.cat([z.new_ones(n, 1), z], 1)
        coef = torch.linalg.lstsq(design, torch.cat([present, c[:, None]], 1)).solution  # (1 + k, N + 1)
        residual = torch.cat([present, c[:, None]], 1) - design @ coef
        self.presence_mean_ = coef[0, :-1].to(dt)
        self.presence_coef_ = coef[1:, :-1].contiguous().to(dt)
        self.presence_residual_ = (residual[:, :-1] / math.sqrt(max(n - 1, 1))).contiguous().to(dt)
        self.count_coef_ = coef[:, -1].contiguous().to(dt)
        self.count_residual_ = residual[:, -1].contiguous().to(dt)
        self.count_range_ = torch.stack([counts.min(), counts.max()]).to(torch.int64)

    # ------------------------------------------------------------- features
    def features(self, trees: TreeBatch) -> torch.Tensor:
        """Tangent-space feature vectors ``(B, D)`` of trees in the model's layout (checked).

        Euclidean distances between them are tangent-space distances, so they
        are a ready input for downstream models; :meth:`encode` gives the
        ``k`` PCA coordinates instead.
        """
        self._check_fitted()
        check_common_layout(trees, self.layout_)
        return tree_features(trees.to(self.mean_.device), self._fitted_lambda_p).to(self.mean_.dtype)

    @property
    def _sized(self) -> bool:
        """Whether the model's space holds each slot's shape and log size apart (``presence="sampled"``)."""
        return self.presence == "sampled"

    def model_features(self, trees: TreeBatch) -> torch.Tensor:
        """Vectors ``(B, D_model)`` of the model's space, where the Gaussian lives, of trees in its layout.

        The tangent features (:meth:`features`); with ``presence="sampled"``
        each slot's fields over their tangent norm, then the norms' logs
        (``D_model = D + N``), and a tree's absent slots at the model's mean
        (as the fit filled them, they move no coordinate).
        """
        x = self.features(trees)
        if not self._sized:
            return x
        N = self.parent_.shape[0]
        H, W = self.layout_.grid
        mask = trees.mask.to(x.device)
        y = _with_sizes(_fill_absent(x, mask, x.new_ones(x.shape[1]), N, H, W), N, H, W)
        y = _fill_absent(y, mask, self.mean_, N, H, W)
        y[:, -N:] = torch.where(mask, y[:, -N:], self.mean_[-N:])
        return y

    def _as_features(self, trees) -> torch.Tensor:
        if isinstance(trees, torch.Tensor):
            self._check_fitted()
            return check_feature_matrix(trees, self.mean_)
        return self.model_features(trees)

    def encode(self, trees) -> torch.Tensor:
        """PCA coordinates ``(B, k)`` of a ``TreeBatch`` in the model's layout (or of vectors of :meth:`model_features`)."""
        x = self._as_features(trees)
        return (x - self.mean_) @ self.components_.T

    def residual(self, trees) -> torch.Tensor:
        """Squared tangent-space distance ``(B,)`` of each tree to the principal subspace through the mean."""
        x = self._as_features(trees) - self.mean_
        r = x - (x @ self.components_.T) @ self.components_  # explicit, no cancellation
        return r.square().sum(1)

    def log_likelihood(self, trees) -> torch.Tensor:
        """Log-density ``(B,)`` of the PCA coordinates under ``N(0, diag(lambda))``.

        ``-1/2 sum_i (z_i^2 / lambda_i + log(2 pi lambda_i))`` with ``z = encode(trees)``;
        the residual outside the subspace is ignored (see :meth:`residual`),
        and truncation is not applied. Accepts a ``TreeBatch`` or features ``(B, D)``.
        """
        z = self.encode(trees)
        lam = self.explained_variance_
        return -0.5 * ((z.square() / lam).sum(1) + torch.log(2.0 * math.pi * lam).sum())

    # ------------------------------------------------------------- sampling
    def sample_latent(
        self, n: int, generator: torch.Generator | None = None, truncation: float | None = None
    ) -> torch.Tensor:
        """PCA coordinates ``z (n, k)`` of ``n`` samples: ``z_i ~ N(0, lambda_i)``.

        With a truncation bound ``c`` (argument, else the model's
        ``truncation``), each ``z_i / sqrt(lambda_i)`` is drawn from the standard
        normal truncated to ``[-c, c]`` by inverse-CDF sampling; ``math.inf``
        samples without a bound (also on a model with one). :meth:`sample`
        with the same ``generator`` state decodes exactly these coordinates.
        """
        self._check_fitted()
        if isinstance(n, bool) or not isinstance(n, numbers.Integral) or n < 0:
            raise ValueError(f"n must be a number of trees >= 0, got {n!r}")
        if generator is not None and not isinstance(generator, torch.Generator):
            raise TypeError(f"generator must be a torch.Generator or None, got {type(generator).__name__} "
                            f"(a seed? pass torch.Generator().manual_seed(seed))")
        c = _check_truncation(self.truncation if truncation is None else truncation)
        k = self.n_components_
        dev, dt = self.mean_.device, self.mean_.dtype
        if c is None or math.isinf(c):
            eps = torch.randn((int(n), k), generator=generator, dtype=dt, device=dev)
        else:
            eps = truncated_normal((int(n), k), c, generator=generator, dtype=dt, device=dev)
        return eps * self.explained_variance_.sqrt()

    def sample(
        self, n: int, generator: torch.Generator | None = None, truncation: float | None = None
    ) -> TreeBatch:
        """``n`` sampled trees: ``decode(z, presence)`` of ``z = sample_latent(n, generator, truncation)``.

        Args:
            n: number of trees.
            generator: a ``torch.Generator`` on the model's device, for reproducible draws.
            truncation: bound in standard deviations for this call (default: the
                model's ``truncation``; ``math.inf``: no bound).

        Returns:
            ``TreeBatch (n, N, H, W, 3)`` of surfaces in the model's layout; with
            ``presence="sampled"`` each tree's slots drawn with its shape
            (:meth:`sample_presence`), else the union mask (pruned by ``min_branch_fraction``).
        """
        z = self.sample_latent(n, generator, truncation)
        if self.presence != "sampled":
            return self.decode(z)
        trees, bad = self._decode_valid(z, *self.presence_noise(z.shape[0], generator))
        for _ in range(_REDRAWS):  # a tree whose root is no valid branch: drawn again
            if not bool(bad.any()):
                break
            rows = torch.nonzero(bad).flatten()
            z2 = self.sample_latent(len(rows), generator, truncation)
            again, bad2 = self._decode_valid(z2, *self.presence_noise(len(rows), generator))
            trees.points[rows], trees.s[rows], trees.mask[rows] = again.points, again.s, again.mask
            bad[rows] = bad2
        return trees

    def presence_noise(self, n: int, generator: torch.Generator | None = None) -> tuple[torch.Tensor, torch.Tensor]:
        """A draw of the presence model's residuals for ``n`` trees: score noise ``(n, N)`` and count noise ``(n,)``.

        A Gaussian of the training trees' residual covariance for the slots'
        scores, one training tree's residual for the count (so the counts keep
        the data's distribution, a fixed count included).
        """
        self._check_fitted()
        m = self.presence_residual_.shape[0]
        dev, dt = self.mean_.device, self.mean_.dtype
        eps = torch.randn((int(n), m), generator=generator, dtype=dt, device=dev)
        pick = torch.randint(m, (int(n),), generator=generator, device=dev)
        return eps @ self.presence_residual_, self.count_residual_[pick]

    def sample_presence(self, z: torch.Tensor, generator: torch.Generator | None = None) -> torch.Tensor:
        """Slots ``(B, N) bool`` of trees with PCA coordinates ``z (B, k)``, with the residuals drawn.

        :meth:`presence_mask` with :meth:`presence_noise`; :meth:`sample` also
        leaves out slots whose sampled branch would not be valid.
        """
        z = self._latent(z)
        return self.presence_mask(z, *self.presence_noise(z.shape[0], generator))

    def _decode_valid(self, z: torch.Tensor, score_noise=None, count_noise=None) -> tuple[TreeBatch, torch.Tensor]:
        """Trees of ``z`` whose slots are drawn among the valid branches only, and which of them are still invalid.

        Every slot is decoded; a branch that would be inside out, a stub, below
        the ground (``ground_``) or not finite is never chosen (nor its
        subtree), and the count is filled from the next best slots, so the
        trees are valid (:func:`treegen.metrics.tree_validity`) unless their
        root is not: those are flagged ``(B,) bool`` (:meth:`sample` draws them again).
        """
        from ..metrics.validity import branch_measures, faults_of

        every = self.mask_.expand(z.shape[0], -1)
        if self._needs_grad(z):
            full = self.decode(z, every)
            measures = branch_measures(full, full.dtype)  # in float32 too: faults_of leaves room for its rounding
        else:
            full, measures = self._decode_fused(z, every, with_measures=True)
        ground = float(self.ground_)
        excluded = ~full.mask
        for _ in range(4):  # a tree with fewer branches is smaller: its stubs and ground are checked again
            mask = self.presence_mask(z, score_noise, count_noise, exclude=excluded)
            bad = torch.zeros_like(mask)
            for flags in faults_of(measures, mask, ground=ground, margin=full.dtype != torch.float64).values():
                bad |= flags
            if not bool(bad.any()):
                break
            excluded = excluded | bad
        points = full.points
        dropped = full.mask & ~mask
        if bool(dropped.any()):  # in place, branch by branch: the surfaces are most of the memory
            points[dropped] = 0
        return TreeBatch(points, full.parent, full.s, mask, validate=False), bad.any(1)

    def presence_mask(self, z: torch.Tensor, score_noise=None, count_noise=None, exclude=None) -> torch.Tensor:
        """Slots ``(B, N) bool`` of PCA coordinates ``z (B, k)``: the ``count`` best-scoring slots, closed under parents.

        A slot's score is ``presence_mean_ + z @ presence_coef_ (+ score_noise)``
        capped by its parent's, the count ``count_coef_ @ (1, z) (+ count_noise)``
        rounded into ``count_range_``; ties go to the shallower slot, so a
        slot is never kept without its parent. The root is always kept;
        ``exclude`` ``(B, N) bool`` slots never are (nor their subtrees).
        """
        z = self._latent(z)
        score = torch.addmm(self.presence_mean_[None], z, self.presence_coef_)
        if score_noise is not None:
            score = score + score_noise
        count = torch.addmv(self.count_coef_[0].expand(z.shape[0]), z, self.count_coef_[1:])
        if count_noise is not None:
            count = count + count_noise
        lo, hi = (int(v) for v in self.count_range_.tolist())
        count = count.round().clamp(lo, min(hi, int(self.mask_.sum())))
        parent = self.parent_
        depth = branch_depth(parent)
        allowed = self.mask_ if exclude is None else self.mask_ & ~exclude
        score = torch.where(allowed, score, -math.inf)
        score = torch.where(parent < 0, math.inf, score)
        for d in range(1, int(depth.max()) + 1 if len(depth) else 0):  # one pass per level: capped by the parent
            level = torch.nonzero(depth == d).flatten()
            score[:, level] = torch.minimum(score[:, level], score[:, parent[level]])
        by_depth = torch.argsort(depth, stable=True)
        order = torch.argsort(score[:, by_depth], dim=1, descending=True, stable=True)
        rank = torch.empty_like(order).scatter_(1, order, torch.arange(order.shape[1], device=order.device).expand_as(order))
        keep = torch.empty_like(rank, dtype=torch.bool)
        keep[:, by_depth] = rank < count[:, None]
        return keep & (score > -math.inf)

    def _latent(self, z) -> torch.Tensor:
        """``z`` as a finite ``(B, k)`` tensor of the model's dtype and device, or a ValueError."""
        self._check_fitted()
        z = torch.as_tensor(z).to(self.mean_)
        k = self.n_components_
        if z.dim() != 2 or z.shape[1] != k:
            raise ValueError(f"z must have shape (B, k) with k = n_components_ = {k}, got {tuple(z.shape)}")
        bad = ~torch.isfinite(z)
        if bool(bad.any()):
            row, col = torch.nonzero(bad)[0].tolist()
            raise ValueError(f"z must be finite, got z[{row}, {col}] = {float(z[row, col])}")
        return z

    def decode_features(self, z: torch.Tensor) -> torch.Tensor:
        """Tangent feature vectors of PCA coordinates: ``(B, k)`` -> ``(B, D)``.

        ``mean_ + z @ components_``; with ``presence="sampled"`` each slot's
        fields of that are then rescaled to the norm its log size says.
        """
        z = self._latent(z)
        y = torch.addmm(self.mean_[None], z, self.components_)
        if not self._sized:
            return y
        H, W = self.layout_.grid
        return _from_sizes(y, self.parent_.shape[0], H, W)

    def sample_mask(self, x: torch.Tensor) -> torch.Tensor:
        """Masks ``(B, N) bool`` of decoded feature vectors ``x (B, D)``.

        The union mask, minus slots whose tangent norm^2 is below
        ``min_branch_fraction * slot_energy_`` and their descendants (the root is always kept).
        """
        self._check_fitted()
        if float(self.min_branch_fraction) <= 0:
            return self.mask_.expand(x.shape[0], -1)
        H, W = self.layout_.grid
        return self._prune(slot_energy(x, self.parent_.shape[0], H, W))

    def _prune(self, energy: torch.Tensor) -> torch.Tensor:
        """The sample masks ``(B, N) bool`` from the slots' tangent norm^2 ``energy (B, N)``."""
        keep = (energy >= float(self.min_branch_fraction) * self.slot_energy_) | (self.parent_ < 0)
        mask = self.mask_ & keep
        parent = self.parent_.clamp(min=0)
        has_parent = self.parent_ >= 0
        while True:  # one pass per tree level: a slot survives only if its parent did
            new = mask & (~has_parent | mask[:, parent])
            if bool((new == mask).all()):
                return new
            mask = new

    def features_to_trees(self, x: torch.Tensor) -> TreeBatch:
        """Invert feature vectors ``x (B, D)`` to trees: one batched :func:`~treegen.geometry.from_tangent`.

        ``s`` is clamped to ``[0, 1]``; masks come from :meth:`sample_mask`.
        """
        self._check_fitted()
        return _features_to_trees(x, self.layout_, self._fitted_lambda_p, self.sample_mask(x))

    def decode_fields(self, z: torch.Tensor):
        """Tangent fields, ``s`` and masks of PCA coordinates ``z (B, k)``, without passes over the features.

        Returns:
            ``(t_u (B, N, H-1, W, 3), t_v (B, N, H, W, 3), s (B, N), mask (B, N) bool)``,
            contiguous, ``s`` clamped to ``[0, 1]``, masks as :meth:`sample_mask`:
            the fields of ``decode_features(z)``, to rounding.

        The quadrature weights are constant on u-edges and on the inner rings
        of v-edges, so their inverse square root ``c`` folds into the matrix
        product (``alpha = beta = c``); only the two end rings of ``t_v`` and
        ``s`` are rescaled. Column blocks of the one product land in
        contiguous tensors that the inversion uses without a copy.
        """
        z = self._latent(z)
        N = self.parent_.shape[0]
        H, W = self.layout_.grid
        B = z.shape[0]
        nu, nv = N * (H - 1) * W * 3, N * H * W * 3
        du, dv = grid_steps(H, W)
        c = 1.0 / math.sqrt(du * dv)
        mean, comp = self.mean_, self.components_
        t_u = torch.addmm(mean[None, :nu], z, comp[:, :nu], beta=c, alpha=c).view(B, N, H - 1, W, 3)
        t_v = torch.addmm(mean[None, nu : nu + nv], z, comp[:, nu : nu + nv], beta=c, alpha=c).view(B, N, H, W, 3)
        s = torch.addmm(mean[None, nu + nv : nu + nv + N], z, comp[:, nu + nv : nu + nv + N])
        if self._sized or float(self.min_branch_fraction) > 0:
            # tangent norm^2 = (weighted features)^2 = (c * features)^2 / c^2, before the end rings change
            energy = (t_u.square().sum((2, 3, 4)) + t_v.square().sum((2, 3, 4))) / (c * c)
        if self._sized:  # each slot's fields rescaled to its decoded size
            size = torch.addmm(mean[None, nu + nv + N :], z, comp[:, nu + nv + N :])
            scale = torch.exp(size) / energy.clamp(min=torch.finfo(energy.dtype).tiny).sqrt()
            t_u = t_u * scale[:, :, None, None, None]
            t_v = t_v * scale[:, :, None, None, None]
            energy = torch.exp(2.0 * size)
        if float(self.min_branch_fraction) > 0:
            mask = self._prune(energy)
        else:
            mask = self.mask_.expand(B, N)
        t_v[:, :, 0].mul_(math.sqrt(2.0))  # end rings: half weight (trapezoid in u)
        t_v[:, :, H - 1].mul_(math.sqrt(2.0))
        s = s.mul_(1.0 / math.sqrt(self._fitted_lambda_p)).clamp_(0.0, 1.0).masked_fill_(self.parent_ < 0, 0.0)
        return t_u, t_v, s, mask.contiguous()

    def _decode_block(self, z: torch.Tensor, keep: torch.Tensor | None = None) -> TreeBatch:
        t_u, t_v, s, mask = self.decode_fields(z)
        if keep is not None:
            mask = mask & keep
        parent = self.parent_.expand(*mask.shape).contiguous()
        return TreeBatch.from_tangent(t_u, t_v, parent, s, mask)

    def decode(self, z: torch.Tensor, mask: torch.Tensor | None = None) -> TreeBatch:
        """Trees of PCA coordinates ``z (B, k)``: decoded, inverted and placed.

        ``mask``: ``(B, N) bool`` slots to keep (e.g. :meth:`sample_presence`);
        default: with ``presence="sampled"`` :meth:`presence_mask` of ``z``
        (no residual drawn), else the union mask. Slots whose fields fall below
        ``min_branch_fraction`` are dropped in either case.

        The same as ``features_to_trees(decode_features(z))`` (to rounding).
        Without autograd it runs :func:`treegen.stats.decoding.decode_trees`,
        which decodes a few slots for a block of trees at a time and inverts
        them while they are in cache; with autograd (``z`` or the model requiring gradients) it
        decodes all fields and inverts them in blocks of trees.
        """
        z = self._latent(z)
        if mask is None and self.presence == "sampled":
            return self._decode_valid(z)[0]
        if mask is not None:
            mask = torch.as_tensor(mask, device=z.device)
            if mask.shape != (z.shape[0], self.parent_.shape[0]) or mask.dtype != torch.bool:
                raise ValueError(f"mask must be ({z.shape[0]}, {self.parent_.shape[0]}) bool, got "
                                 f"{tuple(mask.shape)} of {mask.dtype}")
        if not self._needs_grad(z):
            return self._decode_fused(z, mask)
        B = z.shape[0]
        D = self.mean_.shape[0]
        block = max(1, _DECODE_ELEMENTS // D)
        blocks = [(z[i : i + block], None if mask is None else mask[i : i + block]) for i in range(0, B, block)]
        out = [self._decode_block(zb, mb) for zb, mb in blocks]
        return out[0] if len(out) == 1 else TreeBatch.cat(out)

    def _needs_grad(self, z: torch.Tensor) -> bool:
        """Whether a decode of ``z`` must keep the graph (``z`` or the model requires gradients)."""
        return torch.is_grad_enabled() and any(t.requires_grad for t in (z, self.mean_, self.components_))

    def _decode_fused(self, z: torch.Tensor, mask, with_measures: bool = False):
        """:func:`~treegen.stats.decoding.decode_trees` of ``z`` (no autograd), with the sized model's log sizes."""
        prune = self._prune if float(self.min_branch_fraction) > 0 else None
        mean, comp, sizes = self.mean_, self.components_, None
        with torch.no_grad():
            if self._sized:  # the tangent part, and each slot's log size
                N = self.parent_.shape[0]
                sizes = torch.addmm(mean[None, -N:], z, comp[:, -N:])
                mean, comp = mean[:-N], comp[:, :-N]
            return decode_trees(z, mean, comp, self.layout_, self._fitted_lambda_p, prune, mask, sizes, with_measures,
                                lambda size: self._packed_runs(mean, comp, size))

    def _packed_runs(self, mean: torch.Tensor, comp: torch.Tensor, size: int) -> dict:
        """:func:`~treegen.stats.decoding.pack_runs` of the fitted state, kept while the buffers are unchanged.

        For the last two run sizes asked for (large batches and one small size, typically): each is a copy of the
        components.
        """
        buffers = (self.mean_, self.components_)
        versions = tuple(t._version for t in buffers)
        cached = self.__dict__.get("_packed")  # (weak references to the buffers, their versions, runs by size)
        if cached is None or any(ref() is not t for ref, t in zip(cached[0], buffers)) or cached[1] != versions:
            cached = (tuple(weakref.ref(t) for t in buffers), versions, {})
            self.__dict__["_packed"] = cached
        runs = cached[2]
        if size not in runs:
            if len(runs) >= 2:
                runs.pop(next(iter(runs)))
            runs[size] = pack_runs(mean, comp, self.layout_, size)
        return runs[size]

    def mean_tree(self) -> TreeBatch:
        """The mean tree (``z = 0``): a ``TreeBatch`` of one tree."""
        self._check_fitted()
        return self.decode(self.mean_.new_zeros(1, self.n_components_))

    def mode(self, i: int, taus) -> TreeBatch:
        """Trees ``mu + tau * sqrt(lambda_i) * e_i`` for each ``tau``: a ``TreeBatch`` of ``len(taus)`` trees."""
        self._check_fitted()
        k = self.n_components_
        if isinstance(i, bool) or not isinstance(i, numbers.Integral) or not 0 <= int(i) < k:
            raise ValueError(f"i={i!r} must be a component index in [0, {k})")
        try:
            taus = torch.as_tensor(taus, dtype=self.mean_.dtype).to(self.mean_.device).reshape(-1)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"taus must be a sequence of numbers (standard deviations), got {taus!r}") from None
        z = self.mean_.new_zeros(taus.shape[0], k)
        z[:, int(i)] = taus * self.explained_variance_[int(i)].sqrt()
        return self.decode(z)

    # --------------------------------------------------------------- files
    @classmethod
    def _complete_state(cls, arrays: dict, params: dict) -> None:
        # Files of version 1 were fitted with the lambda_p they name. A state dict of that time names
        # none: the receiving model's lambda_p is taken (as it was then), so give it the fit's.
        if "lambda_p_" not in arrays and "lambda_p" in params:
            arrays["lambda_p_"] = np.array(float(params["lambda_p"]), dtype=np.float64)
        # Files before version 3 hold the paper's model: every slot of the union mask in every sample.
        if "presence_mean_" not in arrays and "mask_" in arrays and "components_" in arrays and "n_samples_" in arrays:
            mask, comp = np.asarray(arrays["mask_"]), np.asarray(arrays["components_"])
            k, N, n, dt = comp.shape[0], mask.shape[0], max(int(arrays["n_samples_"]), 1), comp.dtype
            arrays["presence_mean_"] = mask.astype(dt)
            arrays["presence_coef_"] = np.zeros((k, N), dt)
            arrays["presence_residual_"] = np.zeros((n, N), dt)
            arrays["count_coef_"] = np.concatenate([[mask.sum()], np.zeros(k)]).astype(dt)
            arrays["count_residual_"] = np.zeros(n, dt)
            arrays["count_range_"] = np.array([mask.sum(), mask.sum()], dtype=np.int64)
            params.setdefault("presence", "continuous")
        if "ground_" not in arrays:
            arrays["ground_"] = np.array(np.inf, dtype=np.float64)  # not learned then: no bound
        # Files before version 4 kept no template: an empty one (transform asks for a new fit)
        if "template_points_" not in arrays and "grid_" in arrays and "mean_" in arrays:
            H, W = (int(v) for v in np.asarray(arrays["grid_"]).reshape(-1)[:2])
            dt = np.asarray(arrays["mean_"]).dtype
            arrays["template_points_"] = np.zeros((0, H, W, 3), dt)
            arrays["template_s_"] = np.zeros(0, dt)
            arrays["template_mask_"] = np.zeros(0, bool)

    def __setstate__(self, state: dict) -> None:
        # a whole module pickled by a version before lambda_p_ (torch.save(model)) stays fitted
        super().__setstate__(state)
        buffers = self.__dict__.get("_buffers", {})
        mean = buffers.get("mean_")
        if "lambda_p_" not in buffers and mean is not None:
            buffers["lambda_p_"] = torch.tensor(float(self.lambda_p), dtype=torch.float64, device=mean.device)
        if "template_points_" not in buffers and mean is not None and buffers.get("grid_") is not None:
            H, W = (int(v) for v in buffers["grid_"].tolist())  # pickled before models kept a template: an empty one
            buffers["template_points_"] = mean.new_zeros(0, H, W, 3)
            buffers["template_s_"] = mean.new_zeros(0)
            buffers["template_mask_"] = torch.zeros(0, dtype=torch.bool, device=mean.device)

    def __getstate__(self) -> dict:
        state = self.__dict__.copy()
        state.pop("_packed", None)  # a cache, rebuilt on the next decode
        return state

    @classmethod
    def _check_state(cls, arrays: dict[str, np.ndarray], params: dict) -> None:
        kinds = {
            "mean_": "f", "components_": "f", "explained_variance_": "f", "explained_variance_ratio_": "f",
            "slot_energy_": "f", "parent_": "i", "grid_": "i", "n_samples_": "i", "mask_": "b",
            "presence_mean_": "f", "presence_coef_": "f", "presence_residual_": "f", "count_coef_": "f",
            "count_residual_": "f", "count_range_": "i", "template_points_": "f", "template_s_": "f",
            "template_mask_": "b",
        }
        ndims = {
            "mean_": 1, "components_": 2, "explained_variance_": 1, "explained_variance_ratio_": 1,
            "slot_energy_": 1, "parent_": 1, "grid_": 1, "n_samples_": 0, "mask_": 1,
            "presence_mean_": 1, "presence_coef_": 2, "presence_residual_": 2, "count_coef_": 1,
            "count_residual_": 1, "count_range_": 1, "template_points_": 4, "template_s_": 1, "template_mask_": 1,
        }
        for key, kind in kinds.items():
            a = arrays[key]
            if a.dtype.kind != kind:
                raise ValueError(f"{key} must have a {dict(f='floating-point', i='integer', b='bool')[kind]} dtype, got {a.dtype}")
            if a.ndim != ndims[key]:
                raise ValueError(f"{key} must have {ndims[key]} dimension(s), got shape {a.shape}")
            if kind == "f" and not np.isfinite(a).all():
                raise ValueError(f"{key} has non-finite values")
            if kind == "i" and a.dtype != np.int64:
                raise ValueError(f"{key} must be int64, got {a.dtype}")
        floats = {key: str(arrays[key].dtype) for key, kind in kinds.items() if kind == "f"}
        if len(set(floats.values())) != 1 or arrays["mean_"].dtype not in (np.float32, np.float64):
            raise ValueError(f"the float buffers must all be float32 or all float64, got {floats}")
        lp = arrays["lambda_p_"]
        if lp.dtype.kind != "f" or lp.shape != () or not (np.isfinite(lp) and lp > 0):
            raise ValueError(f"lambda_p_ must be a floating-point scalar > 0, got {lp!r}")
        ground = arrays["ground_"]
        if ground.dtype.kind != "f" or ground.shape != () or not ground > 0:
            raise ValueError(f"ground_ must be a floating-point scalar > 0, got {ground!r}")
        if int(arrays["n_samples_"]) < 2:
            raise ValueError(f"n_samples_ must be at least 2 (a fitted model), got {int(arrays['n_samples_'])}")
        if arrays["grid_"].shape != (2,) or (arrays["grid_"] < 3).any():
            raise ValueError(f"grid_ must be (H, W) with H, W >= 3, got {arrays['grid_'].tolist()}")
        H, W = (int(v) for v in arrays["grid_"])
        N = arrays["parent_"].shape[0]
        D = feature_dim(N, H, W) + (N if params.get("presence", "sampled") == "sampled" else 0)
        k = arrays["components_"].shape[0]
        m = int(arrays["n_samples_"])
        expected = {
            "mean_": (D,), "components_": (k, D), "explained_variance_": (k,), "explained_variance_ratio_": (k,),
            "slot_energy_": (N,), "parent_": (N,), "mask_": (N,), "presence_mean_": (N,),
            "presence_coef_": (k, N), "presence_residual_": (m, N), "count_coef_": (k + 1,),
            "count_residual_": (m,), "count_range_": (2,),
        }
        other = {"sampled": "continuous", "continuous": "sampled"}[params.get("presence", "sampled")]
        if arrays["mean_"].shape[0] == feature_dim(N, H, W) + (N if other == "sampled" else 0) != D:
            raise ValueError(f"mean_ has the {arrays['mean_'].shape[0]} features of a presence={other!r} model's state; "
                             f"this model's presence is {params.get('presence', 'sampled')!r} (make it with the "
                             "saved model's get_params())")
        for key, shape in expected.items():
            if arrays[key].shape != shape:
                raise ValueError(
                    f"{key} has shape {arrays[key].shape}, expected {shape} for N={N} slots on a {H}x{W} grid "
                    f"(D={D} features) and k={k} components"
                )
        if k < 1:
            raise ValueError("components_ holds no components (k = 0)")
        variance, ratio = arrays["explained_variance_"], arrays["explained_variance_ratio_"]
        if not (variance > 0).all() or (np.diff(variance) > 1e-6 * variance[0]).any():
            raise ValueError(f"explained_variance_ must be > 0 and non-increasing, got {variance[:8].tolist()}...")
        if (ratio < 0).any() or ratio.sum() > 1 + 1e-6:
            raise ValueError(f"explained_variance_ratio_ must be >= 0 with a sum of at most 1, got sum {ratio.sum():.6g}")
        comp = arrays["components_"].astype(np.float64)
        gram_error = float(np.abs(comp @ comp.T - np.eye(k)).max())
        if gram_error > 1e-3:
            raise ValueError(f"components_ rows must be orthonormal, |C C^T - I| reaches {gram_error:.3g}")
        parent, mask = arrays["parent_"], arrays["mask_"]
        slot = np.arange(N)
        if ((parent < -1) | (parent >= slot)).any():
            k_bad = int(np.nonzero((parent < -1) | (parent >= slot))[0][0])
            raise ValueError(f"parent_[{k_bad}] = {int(parent[k_bad])} is not -1 or an earlier slot")
        if int((mask & (parent == -1)).sum()) != 1:
            raise ValueError("mask_ must have exactly one real root slot")
        if (mask & (parent >= 0) & ~mask[parent.clip(min=0)]).any():
            raise ValueError("mask_ has a real slot under a null parent")
        M = arrays["template_points_"].shape[0]
        if M > N or arrays["template_points_"].shape[1:] != (H, W, 3) or arrays["template_s_"].shape != (M,) \
                or arrays["template_mask_"].shape != (M,):
            raise ValueError(f"template_points_, template_s_ and template_mask_ must have shapes (M, {H}, {W}, 3), (M,) "
                             f"and (M,) with M <= N = {N}, got {arrays['template_points_'].shape}, "
                             f"{arrays['template_s_'].shape} and {arrays['template_mask_'].shape}")
        if M:
            t_mask, t_parent = arrays["template_mask_"], parent[:M]
            roots = int((t_mask & (t_parent == -1)).sum())
            orphans = np.nonzero(t_mask & (t_parent >= 0) & ~t_mask[t_parent.clip(min=0)])[0]
            if roots != 1 or len(orphans):
                raise ValueError(f"template_mask_ must have one real root and no real slot under a null parent, got "
                                 f"{roots} real root(s)" + (f" and real slot {int(orphans[0])} under null slot "
                                                           f"{int(t_parent[orphans[0]])}" if len(orphans) else ""))
            t_s = arrays["template_s_"]
            if ((t_s < 0) | (t_s > 1)).any():
                raise ValueError(f"template_s_ must lie in [0, 1], got values in [{float(t_s.min()):g}, {float(t_s.max()):g}]")
        lo, hi = (int(v) for v in arrays["count_range_"])
        if not 1 <= lo <= hi:
            raise ValueError(f"count_range_ must be (low, high) branch counts with 1 <= low <= high, got {[lo, hi]}")
