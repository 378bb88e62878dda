"""Tangent fields (paper eq. 8) and their inverse, exact for integrable fields.

``t_u = F_u / sqrt(|F_u|)`` lives on u-edges ``(..., H-1, W, 3)`` and
``t_v = F_v / sqrt(|F_v|)`` on v-edges ``(..., H, W, 3)``, with the forward
differences of :mod:`treegen.geometry.grid`. The inverse squares the fields
back (``F_u = t_u |t_u|``) and finds the surface whose differences are
closest to them in the weighted L2 norm of the tangent space. For the fields
of a real surface that surface is the original one (to rounding error); for
fields that are not integrable (means, samples, geodesic points) it is the
least-squares surface.

The least-squares problem is separable: the periodic difference operator in
``v`` is diagonal in the Fourier basis, so after one real FFT around every
ring, each frequency is an ``H x H`` linear system whose inverse is
precomputed once per grid. The whole inverse is one FFT, one batched matrix
product and one inverse FFT, for any number of branches.
"""

from __future__ import annotations

import math

import torch
import torch.nn.functional as F

from ._cache import tensor_cache
from ._chunks import blockwise, planes
from ._compiled import compiled_call
from .grid import check_grids, grid_steps, medial_axis
from .srnf import _sqrt_scaled_planes

__all__ = ["tangent", "surface_from_derivatives", "surface_from_tangent", "place_branches", "from_tangent"]


def tangent(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Tangent representation of surfaces.

    Args:
        points: ``(..., H, W, 3)`` branch surfaces.

    Returns:
        ``(t_u, t_v)`` with ``t_u: (..., H-1, W, 3)`` and ``t_v: (..., H, W, 3)``;
        zero (with finite gradients) where a difference vanishes, so on null branches.
    """
    check_grids(points)
    return blockwise(_tangent, points)


def _tangent(points: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    H, W = points.shape[-3], points.shape[-2]
    pc = planes(points)
    t_u = _sqrt_scaled_planes(pc[..., 1:, :] - pc[..., :-1, :], H - 1.0)
    t_v = _sqrt_scaled_planes(torch.roll(pc, -1, dims=-1) - pc, W / (2.0 * math.pi))
    return t_u, t_v


@tensor_cache(32)
def _solver(H: int, W: int, dtype: torch.dtype, device: torch.device) -> dict[str, torch.Tensor]:
    """Matrices of the separable least-squares solve on an ``H x W`` grid.

    Minimises ``sum |D_u F - A|^2 + sum_i c_i |D_v F - B|^2`` (``c`` the
    trapezoid weights in ``u``, as in the tangent-space norm). The normal
    equations ``(L_u x I + C x L_v) F = D_u^T A + C D_v^T B`` become separable
    with ``G = C^(1/2) F``: ``C^(-1/2) L_u C^(-1/2)`` (eigenvectors ``V``, values
    ``mu``) and the periodic ``L_v`` (eigenvectors ``U``, values ``lam``)
    diagonalise them. So ``F = P ((Q_u A U + Q_v B V_v) / (mu + lam)) U^T``
    with every grid operator folded into the small matrices below. The
    translation mode ``mu = lam = 0`` is set so that ring 0 is centred.
    """
    du, dv = grid_steps(H, W)
    Du = _forward_difference(H, du)
    Dv = _periodic_difference(W, dv)
    c = _trapezoid(H)
    c_isqrt = c.rsqrt()
    mu, V = torch.linalg.eigh(c_isqrt[:, None] * (Du.T @ Du) * c_isqrt[None, :])
    lam, U = _fourier_modes(W, dv)
    inv = 1.0 / (mu[:, None] + lam[None, :])
    inv[0, 0] = 0.0  # translations: set by the caller
    Q = V.T * c_isqrt[None, :]  # V^T C^(-1/2)
    mats = {
        "Qu": Q @ Du.T,  # (H, H-1): rows of A
        "Qv": Q * c[None, :],  # (H, H): rows of B, with the trapezoid weights
        "Uu": U,  # (W, W): columns of A
        "Uv": Dv @ U,  # (W, W): columns of B through D_v^T
        "inv": inv,  # (H, W)
        "P": c_isqrt[:, None] * V,  # (H, H): back to F
        "Ut": U.T.contiguous(),  # (W, W)
    }
    return {k: v.to(dtype=dtype, device=device) for k, v in mats.items()}


def _norm(x: torch.Tensor) -> torch.Tensor:
    """Pointwise length of plane-layout vectors ``(3, ...)`` -> ``(...)``.

    Under autograd the squared length is clamped to the dtype's smallest
    normal number first, so the gradient of ``t |t|`` is zero, not
    ``0 * inf``, where ``t = 0`` (null branches); the value differs from
    ``|t|`` only below ``sqrt(tiny)``, where ``t |t|`` is 0 to the dtype.
    """
    sq = (x * x).sum(0)
    if x.requires_grad and torch.is_grad_enabled():
        sq = sq.clamp(min=torch.finfo(x.dtype).tiny)
    return sq.sqrt()


def _surface_kernel(f_u: torch.Tensor, f_v: torch.Tensor, squared: bool) -> tuple[torch.Tensor, torch.Tensor]:
    """Surfaces ``(3, n, H, W)`` and medial axes ``(3, n, H)`` from fields ``(n, H-1, W, 3)``, ``(n, H, W, 3)``.

    With ``squared``, the fields are tangent fields and are first turned into
    differences ``t |t|``.
    """
    H, W = f_v.shape[-3], f_v.shape[-2]
    m = _solver(H, W, f_v.dtype, f_v.device)
    a, b = planes(f_u), planes(f_v)  # (3, n, H-1, W), (3, n, H, W)
    # Without autograd, reuse buffers: fewer fresh allocations, less memory traffic.
    inplace = not (torch.is_grad_enabled() and (f_u.requires_grad or f_v.requires_grad))
    if squared:  # in place only on copies: planes() returns the caller's storage when it is channels-first
        a = a.mul_(_norm(a)) if inplace and a.data_ptr() != f_u.data_ptr() else a * _norm(a)
        b = b.mul_(_norm(b)) if inplace and b.data_ptr() != f_v.data_ptr() else b * _norm(b)
    z = torch.matmul(m["Qu"], a @ m["Uu"])
    zv = torch.matmul(m["Qv"], b @ m["Uv"])
    z = z.add_(zv).mul_(m["inv"]) if inplace else (z + zv) * m["inv"]
    # The dropped translation mode: choose it so the base ring's centroid is 0
    # (only the constant mode around v moves ring centroids).
    z[..., 0, 0] = -(z[..., 1:, 0] @ m["P"][0, 1:]) / m["P"][0, 0]
    f = torch.matmul(m["P"], z) @ m["Ut"]
    axis = (z[..., :, 0] @ m["P"].T) * m["Ut"][0, 0]
    return f, axis


def surface_from_derivatives(f_u: torch.Tensor, f_v: torch.Tensor) -> torch.Tensor:
    """Least-squares surface with given differences, base ring centred at the origin.

    Args:
        f_u: ``(..., H-1, W, 3)`` target ``u``-differences.
        f_v: ``(..., H, W, 3)`` target ``v``-differences.

    Returns:
        ``(..., H, W, 3)`` surface ``F`` minimising the weighted misfit of
        ``(d_u F, d_v F)`` to ``(f_u, f_v)``, with ``mean_j F(0, v_j) = 0``.
        Exact inverse of :func:`~treegen.geometry.grid.d_u` /
        :func:`~treegen.geometry.grid.d_v` on integrable fields.
    """
    _check_pair(f_u, f_v)
    return blockwise(lambda a, b: _surface_kernel(a, b, False), f_u, f_v)[0]


def _check_pair(f_u: torch.Tensor, f_v: torch.Tensor) -> None:
    check_grids(f_v, "t_v")
    H, W = f_v.shape[-3], f_v.shape[-2]
    if not isinstance(f_u, torch.Tensor) or f_u.shape[-3:] != (H - 1, W, 3) or f_u.shape[:-3] != f_v.shape[:-3]:
        got = tuple(f_u.shape) if isinstance(f_u, torch.Tensor) else type(f_u).__name__
        raise ValueError(f"t_u must have shape (..., H-1, W, 3) = {(*f_v.shape[:-3], H - 1, W, 3)} to match t_v, got {got}")
    if f_u.dtype != f_v.dtype or f_u.device != f_v.device:
        raise ValueError(
            f"t_u and t_v must share a dtype and device, got {f_u.dtype} on {f_u.device} and {f_v.dtype} on {f_v.device}"
        )


def surface_from_tangent(t_u: torch.Tensor, t_v: torch.Tensor) -> torch.Tensor:
    """Invert tangent fields of single branches: ``(..., H-1, W, 3), (..., H, W, 3)`` -> ``(..., H, W, 3)``.

    Squares the fields back (``F_u = t_u |t_u|``) and solves the least-squares
    problem of :func:`surface_from_derivatives`. The base ring is centred at
    the origin (tangent fields do not see translations).
    """
    _check_pair(t_u, t_v)
    return blockwise(lambda a, b: _surface_kernel(a, b, True), t_u, t_v)[0]


def _placement_shift(
    axis: torch.Tensor,
    parent: torch.Tensor,
    s: torch.Tensor,
    mask: torch.Tensor | None,
    origin: torch.Tensor | None,
) -> torch.Tensor:
    """Translation of every branch that puts it in place: ``(..., N, 3)``, zero on null branches.

    ``axis (..., N, H, 3)`` are the medial axes of the unplaced branches. A
    child moves by its parent's shift plus (parent axis at ``s`` - own base),
    accumulated along the parent chains by pointer jumping: ``O(log depth)``
    batched gathers, no loop over branches.
    """
    H = axis.shape[-2]
    base = axis[..., 0, :]  # (..., N, 3)
    safe_parent = parent.clamp(min=0)
    s_pos = s.to(axis.dtype) * (H - 1)
    i0 = s_pos.detach().floor().clamp(0, H - 2).long()
    flat_axis = axis.flatten(-3, -2)  # (..., N*H, 3)
    idx = (safe_parent * H + i0)[..., None].expand(*i0.shape, 3)
    p0 = torch.gather(flat_axis, -2, idx)
    p1 = torch.gather(flat_axis, -2, idx + 1)
    attach = p0 + (s_pos - i0.to(axis.dtype))[..., None] * (p1 - p0)
    # where a child's base must go, relative to where its parent's base went
    parent_base = torch.gather(base, -2, safe_parent[..., None].expand(*parent.shape, 3))
    root_at = torch.zeros_like(base) if origin is None else origin[..., None, :].expand_as(base)
    total = torch.where((parent < 0)[..., None], root_at, attach - parent_base)
    ptr = parent
    while bool((ptr >= 0).any()):
        has = ptr >= 0
        safe = ptr.clamp(min=0)
        up = torch.gather(total, -2, safe[..., None].expand(*safe.shape, 3))
        total = total + torch.where(has[..., None], up, 0.0)
        ptr = torch.where(has, torch.gather(ptr, -1, safe), ptr)
    shift = total - base
    if mask is not None:
        shift = torch.where(mask[..., None], shift, 0.0)
    return shift


def _check_structure(lead: tuple, parent: torch.Tensor, s: torch.Tensor, mask: torch.Tensor | None, origin=None) -> None:
    """``parent``, ``s``, ``mask`` and ``origin`` of branches with leading shape ``lead = (..., N)``, or a ValueError."""
    if len(lead) == 0:
        raise ValueError(
            "the fields must have a branch dimension, (..., N, H-1, W, 3) and (..., N, H, W, 3), and parent (..., N); "
            f"got parent of shape {tuple(parent.shape)}"
        )
    for name, value, dtype in (("parent", parent, torch.int64), ("s", s, None), ("mask", mask, torch.bool)):
        if value is None:
            continue
        if not isinstance(value, torch.Tensor):
            raise TypeError(f"{name} must be a torch.Tensor of shape (..., N) = {tuple(lead)}, got {type(value).__name__}")
        if tuple(value.shape) != tuple(lead):
            raise ValueError(f"{name} must have the branches' leading shape (..., N) = {tuple(lead)}, got {tuple(value.shape)}")
        if dtype is not None and value.dtype != dtype:
            raise ValueError(f"{name} must have dtype {dtype}, got {value.dtype}")
    if not s.is_floating_point():
        raise ValueError(f"s must be a floating-point tensor, got dtype {s.dtype}")
    if origin is not None:
        trees = tuple(lead[:-1])
        fits = isinstance(origin, torch.Tensor) and origin.dim() >= 1 and origin.shape[-1] == 3
        try:
            fits = fits and torch.broadcast_shapes(tuple(origin.shape[:-1]), trees) == trees
        except RuntimeError:
            fits = False
        if not fits:
            got = tuple(origin.shape) if isinstance(origin, torch.Tensor) else type(origin).__name__
            raise ValueError(f"origin must be a tensor of shape (..., 3) = {(*trees, 3)} (or broadcastable to it), got {got}")
    outside = ~((s >= 0) & (s <= 1)) & (parent >= 0)  # NaN too; a root's s is not used
    if mask is not None:
        outside &= mask
    if bool(outside.any()):
        where = torch.nonzero(outside)[0].tolist()
        raise ValueError(f"s must lie in [0, 1] (the bifurcation point along the parent), got s{where} = {float(s[tuple(where)])}")
    slot = torch.arange(lead[-1], device=parent.device)
    bad = (parent < -1) | (parent >= slot)
    if bool(bad.any()):
        where = torch.nonzero(bad)[0].tolist()
        raise ValueError(
            f"parent{where} = {int(parent[tuple(where)])} is invalid: a parent must be -1 (root) "
            f"or a slot before its child, i.e. in [-1, {where[-1] - 1}]"
        )


def _apply_shift(local: torch.Tensor, shift: torch.Tensor, mask: torch.Tensor | None) -> torch.Tensor:
    if torch.is_grad_enabled() and (local.requires_grad or shift.requires_grad):
        placed = local + shift[..., None, None, :]
        return placed if mask is None else placed * mask[..., None, None, None].to(placed.dtype)
    # no autograd: move the freshly built surfaces in place, zero only the null slots
    local.add_(shift[..., None, None, :])
    if mask is not None and not bool(mask.all()):
        local[~mask] = 0
    return local


def place_branches(
    local: torch.Tensor,
    parent: torch.Tensor,
    s: torch.Tensor,
    mask: torch.Tensor | None = None,
    origin: torch.Tensor | None = None,
) -> torch.Tensor:
    """Translate branches so each child's base centroid sits on its parent's medial axis.

    Args:
        local: ``(..., N, H, W, 3)`` branch surfaces in any position.
        parent: ``(..., N) int64`` parent slots (``-1`` for the root), parents before children.
        s: ``(..., N)`` bifurcation parameters in ``[0, 1]``.
        mask: ``(..., N) bool`` real branches; null branches come out as zeros.
        origin: ``(..., 3)`` where the root's base centroid goes (default the origin).

    Returns:
        ``(..., N, H, W, 3)`` placed surfaces (a new tensor).
    """
    if local.dim() < 4 or local.shape[-1] != 3:
        raise ValueError(f"local must have shape (..., N, H, W, 3), got {tuple(local.shape)}")
    _check_structure(local.shape[:-3], parent, s, mask, origin)
    shift = _placement_shift(medial_axis(local), parent, s, mask, origin)
    return _apply_shift(local.clone(), shift, mask)


def from_tangent(
    t_u: torch.Tensor,
    t_v: torch.Tensor,
    parent: torch.Tensor,
    s: torch.Tensor,
    mask: torch.Tensor | None = None,
    origin: torch.Tensor | None = None,
) -> torch.Tensor:
    """Invert the tangent fields of trees and assemble them.

    Args:
        t_u: ``(..., N, H-1, W, 3)`` and ``t_v``: ``(..., N, H, W, 3)`` tangent fields.
        parent: ``(..., N) int64``, ``s``: ``(..., N)``, ``mask``: ``(..., N) bool``.
        origin: ``(..., 3)`` position of the root's base centroid (default 0).

    Returns:
        ``(..., N, H, W, 3)`` surfaces: each branch the least-squares surface of
        its fields, each child's base centroid on its parent's medial axis at
        ``s``; zeros on null branches.
    """
    _check_pair(t_u, t_v)
    _check_structure(t_v.shape[:-3], parent, s, mask, origin)
    local, axis = blockwise(lambda a, b: _surface_kernel(a, b, True), t_u, t_v)
    return _apply_shift(local, _placement_shift(axis, parent, s, mask, origin), mask)


# ---------------------------------------------------------------- ring-major layout
# The inverse once more, for callers that build the fields themselves (the
# PCA sampler decodes straight into this layout) and need no autograd: ring
# (or u-edge) index outermost, then coordinates, then branches, then the
# points around the ring with the last one repeated in front. There the
# right-hand side of the normal equations is two shifted differences, and
# the solve is three matrix products on contiguous operands: the real
# Fourier transform around the rings, one H x H inverse per frequency, and
# the transform back.


@tensor_cache(32)
def _ring_solver(H: int, W: int, dtype: torch.dtype, device: torch.device) -> dict[str, torch.Tensor]:
    """Matrices of :func:`ring_spectrum` / :func:`spectrum_to_surface`.

    With rows scaled to ``a = F_u / du`` and ``b = c_i F_v / dv``, the normal
    equations of :func:`_solver` read ``L_u F + C F L_v = r`` with
    ``r_i = a_(i-1) - a_i + b_i(j-1) - b_i(j)``; around the rings ``L_v`` is
    diagonal (eigenvectors ``U``, values ``lam``), leaving ``(L_u + lam_j C)``
    per frequency. The constant mode (``lam = 0``) is solved with ring 0
    pinned, which centres it.
    """
    du, dv = grid_steps(H, W)
    f64 = torch.float64
    Du = _forward_difference(H, du)
    lam, U = _fourier_modes(W, dv)
    c = _trapezoid(H)
    Lu = Du.T @ Du
    inv = torch.zeros(W, H, H, dtype=f64)
    inv[1:] = torch.linalg.inv(Lu[None] + lam[1:, None, None] * torch.diag(c))
    inv[0, 1:, 1:] = torch.linalg.inv(Lu[1:, 1:])
    u00 = U[0, 0]  # the constant mode's value at every point
    mats = {
        "Ut": U.T.contiguous(),  # (W, W): rows are the Fourier modes
        "invT": inv.transpose(1, 2).contiguous(),  # (W, H, H)
        "u00": u00,
        "shift": 1.0 / u00,
    }
    return {k: v.to(dtype=dtype, device=device) for k, v in mats.items()}


def _trapezoid(H: int) -> torch.Tensor:
    """``(H,) float64`` trapezoid weights in ``u`` (halved on the end rings), in units of ``du``."""
    c = torch.ones(H, dtype=torch.float64)
    c[0] = c[-1] = 0.5
    return c


def _forward_difference(H: int, du: float) -> torch.Tensor:
    """``(H-1, H)`` matrix of ``(D_u f)_i = (f_(i+1) - f_i) / du``."""
    Du = torch.zeros(H - 1, H, dtype=torch.float64)
    idx = torch.arange(H - 1)
    Du[idx, idx], Du[idx, idx + 1] = -1.0 / du, 1.0 / du
    return Du


def _periodic_difference(W: int, dv: float) -> torch.Tensor:
    """``(W, W)`` matrix of ``(D_v b)_j = (b_(j+1) - b_j) / dv``, periodic."""
    Dv = torch.zeros(W, W, dtype=torch.float64)
    jdx = torch.arange(W)
    Dv[jdx, jdx], Dv[jdx, (jdx + 1) % W] = -1.0 / dv, 1.0 / dv
    return Dv


def _fourier_modes(W: int, dv: float) -> tuple[torch.Tensor, torch.Tensor]:
    """Eigenvalues and orthonormal eigenvectors of the periodic ``D_v^T D_v``, the constant mode first and positive."""
    Dv = _periodic_difference(W, dv)
    lam, U = torch.linalg.eigh(Dv.T @ Dv)
    U[:, 0] = U[:, 0].abs()
    lam[0] = 0.0
    return lam, U


@tensor_cache(32)
def ring_row_scale(H: int, W: int) -> torch.Tensor:
    """``(2H-1,) float64``: the factor of each ring-major row of tangent fields.

    Rows ``sqrt(alpha_i) t`` square (:func:`square_rows_`) to the scaled
    differences ``alpha_i t |t|`` that :func:`ring_spectrum` takes:
    ``alpha = 1 / du`` on u-edges and ``c_i / dv`` on rings (``c`` the
    trapezoid weights in ``u``).
    """
    du, dv = grid_steps(H, W)
    c = _trapezoid(H)
    return torch.cat([torch.full((H - 1,), 1.0 / du, dtype=torch.float64), c / dv]).sqrt()


def square_rows_(rows: torch.Tensor) -> torch.Tensor:
    """Turn tangent fields ``(R, 3, n, W')`` into differences ``t |t|`` in place; returns ``|t| (R, n, W')``."""
    x, y, z = rows.unbind(1)
    norm = x * x
    norm.addcmul_(y, y).addcmul_(z, z).sqrt_()
    rows.mul_(norm[:, None])
    return norm


def _check_rows(rows: torch.Tensor) -> tuple[int, int]:
    """``(H, W)`` of ring-major rows ``(2H-1, 3, n, W+1)``, or a ValueError."""
    R, three, n, W1 = rows.shape if rows.dim() == 4 else (0, 0, 0, 0)
    H, W = (R + 1) // 2, W1 - 1
    if three != 3 or R != 2 * H - 1 or H < 2 or W < 1 or not rows.is_contiguous():
        layout = "" if rows.is_contiguous() else " (not contiguous)"
        raise ValueError(
            f"rows must be a contiguous (2H-1, 3, n, W+1) tensor with H >= 2 and W >= 1, got {tuple(rows.shape)}{layout}"
        )
    return H, W


def ring_rhs(rows: torch.Tensor) -> torch.Tensor:
    """Right-hand side ``(H, 3, n, W)`` of the normal equations from scaled differences ``(2H-1, 3, n, W+1)``.

    The rows are those of :func:`ring_spectrum`; the result is
    ``a_(i-1) - a_i + b_i(j-1) - b_i(j)`` (``a`` the u-rows, ``b`` the
    v-rows, zero outside), contiguous.
    """
    H, W = _check_rows(rows)
    a, b = rows[: H - 1, ..., 1:], rows[H - 1 :]
    rhs = torch.sub(b[..., :-1], b[..., 1:])  # b_(j-1) - b_j, (H, 3, n, W)
    rhs[1:].add_(a)
    rhs[:-1].sub_(a)
    return rhs


def _rhs_kernel_key(rows: torch.Tensor, with_energy: bool) -> tuple:
    """The compiled kernel of :func:`tangent_ring_rhs` that serves ``rows``: one per grid, dtype, device and variant."""
    R, _, _, W1 = rows.shape
    return ("tangent_ring_rhs", (R + 1) // 2, W1 - 1, rows.dtype, rows.device.type, with_energy)


def _tangent_rows_rhs(rows: torch.Tensor, energy_weight: torch.Tensor | None):
    """:func:`tangent_ring_rhs` written for ``torch.compile``: one kernel, each ``|t|`` shared by its three coordinates."""
    H = (rows.shape[0] + 1) // 2
    x, y, z = rows.unbind(1)
    sq_norm = x * x + y * y + z * z
    norm = sq_norm.sqrt()
    planes = []
    for p in (x, y, z):
        d = p * norm
        a, b = d[: H - 1, :, 1:], d[H - 1 :]
        planes.append(b[..., :-1] - b[..., 1:] + F.pad(a, (0, 0, 0, 0, 1, 0)) - F.pad(a, (0, 0, 0, 0, 0, 1)))
    rhs = torch.stack(planes, 1)
    energy = None if energy_weight is None else (sq_norm[..., 1:].sum(-1) * energy_weight[:, None]).sum(0)
    return rhs, energy


def tangent_ring_rhs(
    rows: torch.Tensor, energy_weight: torch.Tensor | None = None
) -> tuple[torch.Tensor, torch.Tensor | None]:
    """Right-hand side ``(H, 3, n, W)`` from tangent-field rows ``(2H-1, 3, n, W+1)`` (no autograd; ``rows`` may be overwritten).

    The rows are tangent fields times ``ring_row_scale``: squared
    (:func:`square_rows_`) they are the scaled differences of
    :func:`ring_spectrum`. With :func:`treegen.runtime.use_compiled_kernels`
    on, squaring and differences run as one compiled kernel; otherwise
    eagerly, squaring ``rows`` in place.

    Returns:
        ``(rhs, energy)``: ``energy (n,)`` is each branch's
        ``sum_rows energy_weight[row] * sum_points |row|^2`` over points
        ``1 .. W`` when ``energy_weight (2H-1,)`` is given, else ``None``.
    """
    H, W = _check_rows(rows)
    if torch.is_grad_enabled() and rows.requires_grad:
        raise ValueError("rows must not require grad: tangent_ring_rhs works without autograd (use surface_from_tangent)")
    if energy_weight is not None and (
        energy_weight.shape != (2 * H - 1,) or energy_weight.dtype != rows.dtype or energy_weight.device != rows.device
    ):
        raise ValueError(
            f"energy_weight must be a ({2 * H - 1},) tensor of the rows' dtype {rows.dtype} on {rows.device}, "
            f"got {tuple(energy_weight.shape)} {energy_weight.dtype} on {energy_weight.device}"
        )
    key = _rhs_kernel_key(rows, energy_weight is not None)
    out = compiled_call(_tangent_rows_rhs, key, (rows, energy_weight), dynamic=((0, 2),))  # n varies
    if out is not None:
        return out
    norm = square_rows_(rows)
    energy = None if energy_weight is None else (norm[..., 1:].square().sum(-1) * energy_weight[:, None]).sum(0)
    return ring_rhs(rows), energy


def rhs_spectrum(rhs: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Spectra and axes of branches from the right-hand side ``(H, 3, n, W)`` of :func:`ring_rhs`; see :func:`ring_spectrum`."""
    H, three, n, W = rhs.shape if rhs.dim() == 4 else (0, 0, 0, 0)
    if three != 3 or H < 2 or W < 1:
        raise ValueError(f"rhs must be an (H, 3, n, W) tensor with H >= 2 and W >= 1, got {tuple(rhs.shape)}")
    m = _ring_solver(H, W, rhs.dtype, rhs.device)
    freq = torch.mm(m["Ut"], rhs.reshape(-1, W).t())  # (W, H*3*n): one ring transform per row
    spec = torch.bmm(freq.view(W, H, 3 * n).transpose(1, 2), m["invT"])  # (W, 3*n, H)
    return spec, spec[0].view(3, n, H) * m["u00"]


def ring_spectrum(rows: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """Least-squares spectra of ``n`` branches from scaled differences in the ring-major layout (no autograd).

    Args:
        rows: ``(2H-1, 3, n, W+1)`` contiguous: rows ``0 .. H-2`` hold the
            u-differences ``F_u``, rows ``H-1 .. 2H-2`` the v-differences
            ``F_v``, each multiplied by ``ring_row_scale(H, W)[row] ** 2``;
            points ``1 .. W`` are the ring's, point 0 repeats point ``W``.
            :func:`square_rows_` makes them from tangent fields multiplied
            by ``ring_row_scale`` (:func:`tangent_ring_rhs` does both steps).

    Returns:
        ``(spectrum (W, 3*n, H), axis (3, n, H))``: each branch's surface
        with its base ring centred at the origin (move it with
        :func:`translate_spectrum`, make it with :func:`spectrum_to_surface`),
        and the ring centroids of those surfaces.
    """
    return rhs_spectrum(ring_rhs(rows))


def translate_spectrum(spectrum: torch.Tensor, shift: torch.Tensor) -> None:
    """Move the surfaces of spectra ``(W, 3*n, H)`` by ``shift (n, 3)``, in place."""
    W, H = spectrum.shape[0], spectrum.shape[-1]
    m = _ring_solver(H, W, spectrum.dtype, spectrum.device)
    spectrum[0].addcmul_(shift.t().reshape(-1, 1), m["shift"])


def spectrum_to_surface(spectrum: torch.Tensor, out: torch.Tensor | None = None) -> torch.Tensor:
    """Surfaces ``(n, H, W, 3)`` of spectra ``(W, 3*n, H)``, written into ``out`` when given.

    ``out`` may be any view of shape ``(n, H, W, 3)`` or ``(..., H, W, 3)``
    with ``n`` grids in all (e.g. some slots of a block of trees): one
    strided copy moves the coordinates innermost.
    """
    W, n3, H = spectrum.shape
    m = _ring_solver(H, W, spectrum.dtype, spectrum.device)
    f = torch.mm(spectrum.view(W, -1).t(), m["Ut"]).view(3, n3 // 3, H, W).permute(1, 2, 3, 0)
    if out is None:
        return f.contiguous()
    return out.copy_(f.reshape(out.shape))
