"""Principal component analysis of trees in tangent space (paper section 5).

The trees of a dataset in one common layout become feature vectors
(:mod:`treegen.stats.features`), whose Euclidean geometry is the
tangent-space geometry; PCA is then the SVD of the centred data matrix.
Principal directions map back to trees through the least-squares inverse
of the tangent fields (:func:`treegen.geometry.from_tangent`).

Modes of variation are ``mu + tau * sqrt(lambda_i) * e_i`` (eigenvalue
``lambda_i``, unit eigenvector ``e_i``); the paper's ``sqrt(e_i) delta_i`` is
a known slip.
"""

from __future__ import annotations

import numbers

import torch

from ..structures import TreeBatch
from .features import (
    Layout,
    as_tree_batch,
    check_common_layout,
    check_feature_matrix,
    features_to_tangent,
    layout_of,
    tree_features,
    _check_lambda_p,
)

__all__ = ["TangentPCA", "pca_svd", "select_n_components"]

# Gram-trick singular values below this fraction of the largest are rounding
# noise (their squares are below eps * S_0^2): no variance, directions undetermined.
_GRAM_RTOL = 1e-7
_BLOCK_ELEMENTS = 1 << 22  # float64 elements per column block of the Gram products


def _check_n_components(n_components, allow_none: bool = True) -> None:
    none = ", or None" if allow_none else ""
    if n_components is None and allow_none:
        return
    if isinstance(n_components, bool) or not isinstance(n_components, numbers.Real):
        raise ValueError(f"n_components must be an int >= 1 or a float in (0, 1]{none}, got {n_components!r}")
    if isinstance(n_components, numbers.Integral):
        if int(n_components) < 1:
            raise ValueError(f"n_components={n_components} must be >= 1 (or a float in (0, 1]{none})")
    elif not (0.0 < float(n_components) <= 1.0):
        raise ValueError(
            f"n_components={n_components} as a float is a fraction of the variance and must be in (0, 1]"
        )


def select_n_components(n_components, explained_variance_ratio: torch.Tensor, n_samples: int, n_features: int) -> int:
    """Number of components ``k`` for a hyper-parameter value.

    Args:
        n_components: ``None`` (all, ``min(n_samples, n_features)``), an int, or a
            float in ``(0, 1]``: the smallest ``k`` whose cumulative explained
            variance ratio reaches it.
        explained_variance_ratio: ``(m,) float`` ratios of all computed components, descending.
    """
    _check_n_components(n_components)
    limit = min(n_samples, n_features)
    if n_components is None:
        return limit
    if isinstance(n_components, numbers.Integral):
        k = int(n_components)
        if not 1 <= k <= limit:
            raise ValueError(
                f"n_components={k} must be between 1 and min(n_samples, n_features)={limit} "
                f"(n_samples={n_samples}, n_features={n_features})"
            )
        return k
    cum = torch.cumsum(explained_variance_ratio.to(torch.float64), 0)
    # a small tolerance, so that a fraction equal to a cumulative ratio up to rounding picks that k
    k = int((cum < float(n_components) - 1e-12).sum()) + 1
    return min(k, limit)


def _col_blocks(D: int, n: int):
    step = max(1, _BLOCK_ELEMENTS // max(n, 1))
    for start in range(0, D, step):
        yield slice(start, min(D, start + step))


def pca_svd(xc: torch.Tensor, k, mean: torch.Tensor | None = None) -> tuple[torch.Tensor, torch.Tensor]:
    """Leading right singular vectors of a centred data matrix.

    Args:
        xc: ``(n, D) float`` centred data, or the data itself with ``mean``.
        k: number of components, ``1 <= k <= min(n, D)``, or a function of the
            singular values ``(m,)`` returning it (so that only the needed
            directions are computed).
        mean: ``(D,)`` to subtract from ``xc``, block by block in float64.
            Centring float32 data in float32 leaves rounding of the size of
            the mean in every row, which the spectrum shows as one more
            direction with variance; in float64 it stays at rounding level.

    Returns:
        ``(S (m,), V (k, D))``: all ``m = min(n, D)`` singular values (descending,
        float64) and the first ``k`` right singular vectors (orthonormal rows,
        ``xc``'s dtype), each signed so its largest-magnitude entry is positive.

    With ``D >> n`` this uses the Gram trick in float64 (``xc xc^T``, an
    ``n x n`` eigenproblem, then ``V = S^-1 U^T xc``), several times faster
    than a thin SVD. Its directions lose accuracy like ``eps (S_0 / S_i)^2``,
    so when a requested direction has ``S_i < 1e-3 S_0`` the rows are
    re-orthonormalised (Cholesky) and rotated to the principal axes of the
    data within their span (Rayleigh-Ritz); directions with
    ``S_i < 1e-7 S_0`` (numerically no variance: the centring direction,
    duplicated trees) are completed orthonormally. Otherwise it is
    ``torch.linalg.svd(full_matrices=False)``.
    """
    n, D = xc.shape
    f64 = torch.float64
    shift = (lambda b, cols: b) if mean is None else (lambda b, cols: b - mean[cols].to(f64))
    if D < 4 * n:
        _, S, Vh = torch.linalg.svd(shift(xc.to(f64), slice(None)), full_matrices=False)
        V = Vh[: k(S) if callable(k) else k]
    else:
        G = xc.new_zeros((n, n), dtype=f64)
        for cols in _col_blocks(D, n):
            b = shift(xc[:, cols].to(f64), cols)
            G += b @ b.T
        lam, U = torch.linalg.eigh(G)
        lam, U = lam.flip(0), U.flip(1)
        S = lam.clamp(min=0).sqrt()
        null = S <= _GRAM_RTOL * S[0]
        S = torch.where(null, 0.0, S)  # below rounding: no variance
        if callable(k):
            k = k(S)
        good = int((~null[:k]).sum())
        V = torch.empty((k, D), dtype=f64, device=xc.device)
        A = U[:, :good].T / S[:good, None]
        for cols in _col_blocks(D, n):
            V[:good, cols] = A @ shift(xc[:, cols].to(f64), cols)
        if good < k:
            V[good:] = _complete_basis(V[:good], k - good)
        if good and bool(S[good - 1] < 1e-3 * S[0]):
            V = _rayleigh_ritz(xc, V, shift)
    # deterministic signs: the largest-magnitude entry of every component positive
    idx = V.abs().argmax(1)
    sign = torch.sign(V.gather(1, idx[:, None]))
    sign[sign == 0] = 1
    return S, (V * sign).to(xc.dtype)


def _rayleigh_ritz(xc: torch.Tensor, V: torch.Tensor, shift) -> torch.Tensor:
    """Orthonormalise the rows of ``V (k, D)`` and rotate them to the principal axes of ``xc`` in their span.

    ``shift(block, cols)`` centres a float64 column block of ``xc``.
    """
    n, D = xc.shape
    M = V.new_zeros((V.shape[0], V.shape[0]))
    for cols in _col_blocks(D, V.shape[0]):
        M += V[:, cols] @ V[:, cols].T
    L = torch.linalg.cholesky(M)
    V = torch.linalg.solve_triangular(L, V, upper=False)
    Z = V.new_zeros((n, V.shape[0]))
    for cols in _col_blocks(D, n):
        Z += shift(xc[:, cols].to(V.dtype), cols) @ V[:, cols].T
    _, _, Wh = torch.linalg.svd(Z, full_matrices=False)
    return Wh @ V


def _complete_basis(V: torch.Tensor, m: int) -> torch.Tensor:
    """``m`` orthonormal rows orthogonal to the orthonormal rows of ``V (r, D)``: ``(m, D)`` float64."""
    D = V.shape[1]
    g = torch.Generator(device="cpu").manual_seed(0)
    R = torch.randn(m, D, generator=g, dtype=torch.float64).to(V.device)
    for _ in range(2):  # twice is enough for orthogonality to rounding error
        R = R - (R @ V.T) @ V
        Q, _ = torch.linalg.qr(R.T)
        R = Q.T
    return R


class TangentPCA:
    """PCA of trees in one common layout, on their tangent fields and ``s``.

    Follows the scikit-learn estimator contract: hyper-parameters in
    ``__init__``, ``fit(trees) -> self``, learned state in attributes ending
    in ``_``.

    Args:
        n_components: ``None`` (keep ``min(n_samples, n_features)``), an int
            ``k``, or a float in ``(0, 1]``: keep the smallest ``k`` whose
            cumulative explained variance ratio reaches it.
        lambda_p: weight of the bifurcation parameters ``s`` against the
            tangent fields (features hold ``sqrt(lambda_p) * s``); ``> 0``.

    Attributes (after ``fit``; ``D`` features, ``k`` components, ``m = min(n, D)``):
        mean_: ``(D,) float`` mean feature vector (the tangent-space mean).
        components_: ``(k, D) float`` principal directions ``e_i``, orthonormal rows.
        explained_variance_: ``(k,) float`` eigenvalues ``lambda_i`` of the
            covariance ``X_c^T X_c / (n - 1)``, descending.
        explained_variance_ratio_: ``(k,) float`` ``lambda_i`` over the total variance.
        singular_values_: ``(k,) float`` singular values of the centred data matrix.
        total_variance_: ``float`` trace of the covariance (sum over all ``m`` eigenvalues).
        n_components_: ``int`` ``k``.
        n_samples_, n_features_in_: ``int`` ``n`` and ``D``.
        layout_: :class:`~treegen.stats.features.Layout` (``parent (N,)``,
            union ``mask (N,)``, ``grid (H, W)``).
        lambda_p_: ``float`` the ``lambda_p`` of the fit, used by the transforms.
    """

    def __init__(self, n_components=None, lambda_p: float = 1.0) -> None:
        self.n_components = n_components
        self.lambda_p = lambda_p

    def __repr__(self) -> str:
        return f"TangentPCA(n_components={self.n_components!r}, lambda_p={self.lambda_p!r})"

    # ----------------------------------------------------------------- fitting
    def fit(self, trees) -> "TangentPCA":
        """Fit on a ``TreeBatch`` (or a Dataset of ``TreeBatch`` items) in one common layout.

        Raises ``ValueError`` if the trees are not in a common layout (register
        them first, e.g. with ``treegen.karcher_mean``) or if there are fewer than 2.
        """
        _check_n_components(self.n_components)
        lp = _check_lambda_p(self.lambda_p)
        trees = as_tree_batch(trees, "trees")
        check_common_layout(trees)
        if trees.batch_size < 2:
            raise ValueError(f"PCA needs at least 2 trees, got n_samples={trees.batch_size}")
        return self._fit_features(tree_features(trees.detach(), lp), layout_of(trees))

    def _fit_features(self, x: torch.Tensor, layout: Layout) -> "TangentPCA":
        """Fit on feature vectors ``x (n, D)`` of trees already checked to be in ``layout``."""
        n, D = x.shape
        mean = x.to(torch.float64).mean(0)
        total = [0.0]

        def choose(S: torch.Tensor) -> int:  # from the spectrum, before any direction is computed
            sq = S.square()
            total[0] = float(sq.sum()) / (n - 1)  # trace of the covariance
            ratio = sq / sq.sum() if total[0] > 0 else torch.zeros_like(S)
            return select_n_components(self.n_components, ratio, n, D)

        S, V = pca_svd(x, choose, mean=mean)
        total = total[0]
        k = V.shape[0]
        ev = S[:k].square() / (n - 1)
        dt = x.dtype
        self.mean_ = mean.to(dt)
        self.components_ = V.contiguous()
        self.explained_variance_ = ev.to(dt)
        self.explained_variance_ratio_ = (ev / total if total > 0 else torch.zeros_like(ev)).to(dt)
        self.singular_values_ = S[:k].to(dt)
        self.total_variance_ = total
        self.n_components_ = k
        self.n_samples_ = n
        self.n_features_in_ = D
        self.layout_ = layout
        self.lambda_p_ = float(self.lambda_p)  # what features and inverse use; a later lambda_p is for the next fit
        return self

    def _check_fitted(self) -> None:
        if not hasattr(self, "components_"):
            raise ValueError("this TangentPCA is not fitted yet: call fit(trees) first")

    # ------------------------------------------------------------- transforms
    def features(self, trees: TreeBatch) -> torch.Tensor:
        """Feature vectors ``(B, D)`` of trees in the fitted layout (checked)."""
        self._check_fitted()
        check_common_layout(trees, self.layout_)
        return tree_features(trees.to(self.mean_.device), self.lambda_p_).to(self.mean_.dtype)

    def transform(self, trees) -> torch.Tensor:
        """PCA coordinates: ``TreeBatch`` (fitted layout) or features ``(B, D)`` -> ``(B, k) float``."""
        self._check_fitted()
        x = check_feature_matrix(trees, self.mean_) if isinstance(trees, torch.Tensor) else self.features(trees)
        return (x - self.mean_) @ self.components_.T

    def inverse_features(self, z: torch.Tensor) -> torch.Tensor:
        """Feature vectors of PCA coordinates: ``(B, k)`` -> ``(B, D)`` (``mean_ + z @ components_``)."""
        self._check_fitted()
        z = torch.as_tensor(z, dtype=self.mean_.dtype, device=self.mean_.device)
        if z.dim() != 2 or z.shape[1] != self.n_components_:
            raise ValueError(f"z must have shape (B, k) with k = n_components_ = {self.n_components_}, got {tuple(z.shape)}")
        return torch.addmm(self.mean_[None], z, self.components_)

    def inverse_transform(self, z: torch.Tensor, mask: torch.Tensor | None = None) -> TreeBatch:
        """Trees of PCA coordinates ``z (B, k)``.

        The feature vectors ``mean_ + z @ components_`` are split into tangent
        fields and ``s`` (clamped to ``[0, 1]``) and inverted with
        :func:`treegen.geometry.from_tangent` (the least-squares surfaces).

        Args:
            z: ``(B, k) float`` coordinates.
            mask: ``(B, N)`` or ``(N,) bool`` real slots; default the union mask
                of the training trees. A real slot must have a real parent.

        Returns:
            ``TreeBatch`` of ``B`` trees in the fitted layout, null slots zero.
        """
        x = self.inverse_features(z)
        return _features_to_trees(x, self.layout_, self.lambda_p_, mask)

    def mean_tree(self) -> TreeBatch:
        """The mean tree (``z = 0``, union mask): a ``TreeBatch`` of one tree."""
        self._check_fitted()
        return self.inverse_transform(self.mean_.new_zeros(1, self.n_components_))

    def mode(self, i: int, taus) -> TreeBatch:
        """Trees along mode ``i``: ``mu + tau * sqrt(lambda_i) * e_i`` for each ``tau``.

        Args:
            i: component index in ``[0, n_components_)``.
            taus: sequence or ``(T,)`` tensor of multiples of the standard deviation.

        Returns:
            ``TreeBatch`` of ``T`` trees (union mask).
        """
        self._check_fitted()
        if isinstance(i, bool) or not isinstance(i, numbers.Integral) or not 0 <= int(i) < self.n_components_:
            raise ValueError(f"i={i!r} must be a component index in [0, {self.n_components_})")
        try:
            taus = torch.as_tensor(taus, dtype=self.mean_.dtype, device=self.mean_.device).reshape(-1)
        except (TypeError, ValueError, RuntimeError):
            raise ValueError(f"taus must be a sequence of numbers (standard deviations), got {taus!r}") from None
        z = self.mean_.new_zeros(taus.shape[0], self.n_components_)
        z[:, int(i)] = taus * self.explained_variance_[int(i)].sqrt()
        return self.inverse_transform(z)

    def description_length(self) -> torch.Tensor:
        """Cumulative energy curve ``(k,) float``: cumulative explained variance ratio.

        Entry ``j`` is the fraction of the total variance described by the
        first ``j + 1`` components; the paper's description length at energy
        ``x`` is the number of entries below ``x``, plus one.
        """
        self._check_fitted()
        return torch.cumsum(self.explained_variance_ratio_, 0)


def _features_to_trees(x: torch.Tensor, layout: Layout, lambda_p: float, mask=None) -> TreeBatch:
    """Invert feature vectors ``(B, D)`` in ``layout`` to a ``TreeBatch`` (``s`` clamped to ``[0, 1]``)."""
    N = layout.num_slots
    H, W = layout.grid
    B = x.shape[0]
    t_u, t_v, s = features_to_tangent(x, N, H, W, lambda_p)
    parent = layout.parent.to(x.device).expand(B, N)
    if mask is None:
        mask = layout.mask.to(x.device).expand(B, N)
    else:
        mask = torch.as_tensor(mask, dtype=torch.bool, device=x.device)
        if mask.shape == (N,):
            mask = mask.expand(B, N)
        if mask.shape != (B, N):
            raise ValueError(f"mask must have shape (N,) = ({N},) or (B, N) = {(B, N)}, got {tuple(mask.shape)}")
        orphan = mask & (parent >= 0) & ~torch.gather(mask, 1, parent.clamp(min=0))
        if bool(orphan.any()):
            b, k = torch.nonzero(orphan)[0].tolist()
            raise ValueError(f"mask makes slot {k} of tree {b} real under a null parent {int(parent[b, k])}")
    s = s.clamp(0.0, 1.0).masked_fill(parent < 0, 0.0)  # roots: s = 0, not rounding noise
    return TreeBatch.from_tangent(t_u, t_v, parent.contiguous(), s.contiguous(), mask.contiguous())
