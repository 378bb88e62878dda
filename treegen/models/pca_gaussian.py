"""The PCA-Gaussian generator (paper section 5): a Gaussian in PCA coordinates of tangent space.

Trees of one common layout become feature vectors (tangent fields scaled by
the square roots of their quadrature weights, and ``sqrt(lambda_p) * s``;
see :mod:`treegen.stats.features`). PCA keeps ``k`` principal directions
``e_i`` with variances ``lambda_i``; the model is ``z ~ N(0, diag(lambda))``,
decoded as ``x = mean + z @ components`` and inverted to surfaces with the
least-squares inverse of the tangent fields.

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

import numpy as np
import torch

from ..geometry import grid_steps
from ..stats.features import (
    Layout,
    check_common_layout,
    check_feature_matrix,
    feature_dim,
    layout_of,
    slot_energy,
    tree_features,
    _check_lambda_p,
)
from ..stats.decoding import decode_trees
from ..stats.pca import TangentPCA, _check_n_components, _features_to_trees
from ..structures import TreeBatch
from .base import TreeGenerator

__all__ = ["PCAGaussian", "truncated_normal"]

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
            slot is real is dropped (with its descendants); ``0`` keeps every
            slot of the union mask.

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
    )

    def __init__(
        self,
        n_components=0.95,
        lambda_p: float = 1.0,
        truncation: float | None = None,
        min_branch_fraction: float = 0.0,
    ) -> None:
        super().__init__()
        _check_n_components(n_components, allow_none=False)
        _check_lambda_p(lambda_p)
        _check_truncation(truncation)
        if isinstance(min_branch_fraction, bool) or not isinstance(min_branch_fraction, numbers.Real) or not (
            0.0 <= float(min_branch_fraction) < math.inf
        ):
            raise ValueError(f"min_branch_fraction must be a number >= 0, got {min_branch_fraction!r}")
        self.n_components = n_components
        self.lambda_p = lambda_p
        self.truncation = truncation
        self.min_branch_fraction = min_branch_fraction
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
    def fit(self, X) -> "PCAGaussian":
        """Fit to trees in one common layout (a ``TreeBatch`` or a Dataset of ``TreeBatch`` items).

        Raises ``ValueError`` if they are not in a common layout (register them
        first, e.g. with ``treegen.karcher_mean``) or if a kept component has
        no variance (ask for fewer components).
        """
        trees = self._as_batch(X).detach()
        check_common_layout(trees)
        if trees.batch_size < 2:
            raise ValueError(f"a Gaussian needs at least 2 training trees, got {trees.batch_size}")
        x = tree_features(trees, self.lambda_p)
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
        N = trees.num_slots
        H, W = trees.grid_size
        energy = slot_energy(x, N, H, W)  # (B, N)
        real = trees.mask.to(x.dtype)
        counts = real.sum(0)
        self.mean_ = pca.mean_
        self.components_ = pca.components_
        self.explained_variance_ = pca.explained_variance_
        self.explained_variance_ratio_ = pca.explained_variance_ratio_
        self.parent_ = pca.layout_.parent.clone()
        self.mask_ = pca.layout_.mask.clone()
        self.grid_ = torch.tensor([H, W], dtype=torch.int64, device=x.device)
        self.slot_energy_ = (energy * real).sum(0) / counts.clamp(min=1)
        self.n_samples_ = torch.tensor(trees.batch_size, dtype=torch.int64, device=x.device)
        self.lambda_p_ = torch.tensor(float(self.lambda_p), dtype=torch.float64, device=x.device)
        return self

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

    def _as_features(self, trees) -> torch.Tensor:
        if isinstance(trees, torch.Tensor):
            self._check_fitted()
            return check_feature_matrix(trees, self.mean_)
        return self.features(trees)

    def encode(self, trees) -> torch.Tensor:
        """PCA coordinates ``(B, k)`` of a ``TreeBatch`` in the model's layout (or of features ``(B, D)``)."""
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
        """``n`` sampled trees: ``decode(sample_latent(n, generator, truncation))``.

        Args:
            n: number of trees.
            generator: a ``torch.Generator`` on the model's device, for reproducible draws.
            truncation: bound in standard deviations for this call (default: the
                model's ``truncation``; ``math.inf``: no bound).

        Returns:
            ``TreeBatch (n, N, H, W, 3)`` of surfaces in the model's layout, masks
            from the union mask (pruned by ``min_branch_fraction``).
        """
        return self.decode(self.sample_latent(n, generator, truncation))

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
        """Feature vectors ``mean_ + z @ components_``: ``(B, k)`` -> ``(B, D)``."""
        z = self._latent(z)
        return torch.addmm(self.mean_[None], z, self.components_)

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
        s = torch.addmm(mean[None, nu + nv :], z, comp[:, nu + nv :])
        if float(self.min_branch_fraction) > 0:
            # tangent norm^2 = (weighted features)^2 = (c * features)^2 / c^2, before the end rings change
            energy = (t_u.square().sum((2, 3, 4)) + t_v.square().sum((2, 3, 4))) / (c * c)
            mask = self._prune(energy)
        else:
            mask = self.mask_.expand(B, N)
        t_v[:, :, 0].mul_(math.sqrt(2.0))  # end rings: half weight (trapezoid in u)
        t_v[:, :, H - 1].mul_(math.sqrt(2.0))
        s = s.mul_(1.0 / math.sqrt(self._fitted_lambda_p)).clamp_(0.0, 1.0).masked_fill_(self.parent_ < 0, 0.0)
        return t_u, t_v, s, mask.contiguous()

    def _decode_block(self, z: torch.Tensor) -> TreeBatch:
        t_u, t_v, s, mask = self.decode_fields(z)
        parent = self.parent_.expand(*mask.shape).contiguous()
        return TreeBatch.from_tangent(t_u, t_v, parent, s, mask)

    def decode(self, z: torch.Tensor) -> TreeBatch:
        """Trees of PCA coordinates ``z (B, k)``: decoded, inverted and placed.

        The same as ``features_to_trees(decode_features(z))`` (to rounding).
        Without autograd it runs :func:`treegen.stats.decoding.decode_trees`,
        which decodes a few slots for a block of trees at a time and inverts
        them while they are in cache; with autograd (``z`` or the model requiring gradients) it
        decodes all fields and inverts them in blocks of trees.
        """
        z = self._latent(z)
        needs_grad = torch.is_grad_enabled() and any(t.requires_grad for t in (z, self.mean_, self.components_))
        if not needs_grad:
            prune = self._prune if float(self.min_branch_fraction) > 0 else None
            with torch.no_grad():
                return decode_trees(z, self.mean_, self.components_, self.layout_, self._fitted_lambda_p, prune)
        B = z.shape[0]
        D = self.mean_.shape[0]
        block = max(1, _DECODE_ELEMENTS // D)
        if B <= block:
            return self._decode_block(z)
        return TreeBatch.cat([self._decode_block(z[start : start + block]) for start in range(0, B, block)])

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

    def __setstate__(self, state: dict) -> None:
        # a whole module pickled by a version before lambda_p_ (torch.save(model)) stays fitted
        super().__setstate__(state)
        buffers = self.__dict__.get("_buffers", {})
        if "lambda_p_" not in buffers and buffers.get("mean_") is not None:
            buffers["lambda_p_"] = torch.tensor(float(self.lambda_p), dtype=torch.float64, device=buffers["mean_"].device)

    @classmethod
    def _check_state(cls, arrays: dict[str, np.ndarray], params: dict) -> None:
        kinds = {
            "mean_": "f", "components_": "f", "explained_variance_": "f", "explained_variance_ratio_": "f",
            "slot_energy_": "f", "parent_": "i", "grid_": "i", "n_samples_": "i", "mask_": "b",
        }
        ndims = {
            "mean_": 1, "components_": 2, "explained_variance_": 1, "explained_variance_ratio_": 1,
            "slot_energy_": 1, "parent_": 1, "grid_": 1, "n_samples_": 0, "mask_": 1,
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
        if int(arrays["n_samples_"]) < 2:
            raise ValueError(f"n_samples_ must be at least 2 (a fitted model), got {int(arrays['n_samples_'])}")
        if arrays["grid_"].shape != (2,) or (arrays["grid_"] < 3).any():
            raise ValueError(f"grid_ must be (H, W) with H, W >= 3, got {arrays['grid_'].tolist()}")
        H, W = (int(v) for v in arrays["grid_"])
        N = arrays["parent_"].shape[0]
        D = feature_dim(N, H, W)
        k = arrays["components_"].shape[0]
        expected = {
            "mean_": (D,), "components_": (k, D), "explained_variance_": (k,), "explained_variance_ratio_": (k,),
            "slot_energy_": (N,), "parent_": (N,), "mask_": (N,),
        }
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
