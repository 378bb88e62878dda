"""Reparameterisations of the cylinder and their action on SRNFs.

A reparameterisation is ``gamma(u, v) = (u + du(u, v), v + 2 pi (shift / W + dv(u, v)))``
with smooth displacement fields from a small basis:

- ``du = sum a_mn sin(pi m u) f_n(v)``, ``m = 1..M``: zero on both end rings,
  so the end rings are kept as sets;
- ``dv = sum b_mn cos(pi m u) f_n(v)``, ``m = 0..M``: periodic around ``v``
  (``f_n`` in ``1, cos v, sin v, ..., cos Kv, sin Kv``), in units of turns.

It acts on an SRNF by ``(q o gamma) * sqrt(det D gamma)``. Coefficients are
optimised for many branch pairs at once by gradient descent with autograd,
with a per-pair step that backs off whenever a step would not lower that
pair's energy or would fold the grid (``det D gamma <= det_min`` at any cell
or node), so every accepted ``gamma`` is orientation preserving on the grid.
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..geometry._cache import tensor_cache

__all__ = ["ReparamBasis", "warp_srnf", "sample_surface", "optimize_reparam", "jacobian_det"]


@dataclass(frozen=True)
class ReparamBasis:
    """Sizes of the basis: ``u_modes`` (M) and ``v_harmonics`` (K).

    ``(4, 2)`` by default: with ``(3, 2)`` the inverse of a warp of that same
    basis is not representable, and rotated, permuted, warped copies
    registered back with a cycle-consistency error of about 1.3% at
    eps = 0.01 (about 0.7% with ``(4, 2)``, for 2-3% more time).
    """

    u_modes: int = 4
    v_harmonics: int = 2

    @property
    def n_v(self) -> int:
        return 2 * self.v_harmonics + 1

    @property
    def num_coefficients(self) -> int:
        """``M * (2K+1)`` for ``du`` plus ``(M+1) * (2K+1)`` for ``dv``."""
        return (2 * self.u_modes + 1) * self.n_v


def _share_harmonic_pairs(x: torch.Tensor, basis: ReparamBasis) -> torch.Tensor:
    """``x (P, C)`` with the ``cos k v`` and ``sin k v`` entries of each mode replaced by their mean.

    Turning ``v`` rotates each such pair of coefficients into each other, so
    a per-coefficient scale built this way does not depend on the ``v`` origin.
    """
    y = x.reshape(x.shape[0], -1, basis.n_v).clone()
    pair = 0.5 * (y[..., 1::2] + y[..., 2::2])
    y[..., 1::2] = pair
    y[..., 2::2] = pair
    return y.reshape(x.shape)


def basis_at(basis: ReparamBasis, u: torch.Tensor, v: torch.Tensor) -> dict[str, torch.Tensor]:
    """Basis values and derivatives at per-point ``(u, v)`` ``(P,)``: each ``(P, C_part)``."""
    M, K = basis.u_modes, basis.v_harmonics
    fv, dfv = [torch.ones_like(v)], [torch.zeros_like(v)]
    for k in range(1, K + 1):
        fv += [torch.cos(k * v), torch.sin(k * v)]
        dfv += [-k * torch.sin(k * v), k * torch.cos(k * v)]
    fv, dfv = torch.stack(fv, -1), torch.stack(dfv, -1)  # (P, n_v)
    m_u = torch.arange(1, M + 1, dtype=u.dtype, device=u.device)
    m_v = torch.arange(0, M + 1, dtype=u.dtype, device=u.device)
    su = torch.sin(math.pi * m_u * u[:, None])
    dsu = math.pi * m_u * torch.cos(math.pi * m_u * u[:, None])
    cv = torch.cos(math.pi * m_v * u[:, None])
    dcv = -math.pi * m_v * torch.sin(math.pi * m_v * u[:, None])

    def outer(a, b):
        return (a[:, :, None] * b[:, None, :]).flatten(1)

    two_pi = 2.0 * math.pi
    return {
        "du": outer(su, fv), "du_u": outer(dsu, fv), "du_v": outer(su, dfv),
        "dv": outer(cv, fv), "dv_u": two_pi * outer(dcv, fv), "dv_v": two_pi * outer(cv, dfv),
    }


@tensor_cache(64)
def _grid_tables(basis: ReparamBasis, kind: str, H: int, W: int, dtype: torch.dtype, device: torch.device):
    """``(u (P,), v (P,), tables)`` at the cells or nodes of an ``H x W`` grid.

    ``tables["du"] (C_du, 3 P)`` holds the ``du``, ``du_u`` and ``du_v`` tables side
    by side, ``tables["dv"] (C_dv, 3 P)`` the ``dv``, ``dv_u`` and ``dv_v`` ones;
    ``"du'"`` and ``"dv'"`` (``2 P`` columns) the derivatives alone, for the fold check.
    """
    if kind == "cell":
        u = (torch.arange(H - 1, dtype=torch.float64) + 0.5) / (H - 1)
        v = (torch.arange(W, dtype=torch.float64) + 0.5) * (2 * math.pi / W)
    else:
        u = torch.arange(H, dtype=torch.float64) / (H - 1)
        v = torch.arange(W, dtype=torch.float64) * (2 * math.pi / W)
    uu, vv = (x.flatten() for x in torch.meshgrid(u, v, indexing="ij"))
    t = basis_at(basis, uu, vv)
    tables = {}
    for part in ("du", "dv"):
        tables[part] = torch.cat([t[part + d].T for d in ("", "_u", "_v")], 1).contiguous().to(dtype=dtype, device=device)
        tables[part + "'"] = torch.cat([t[part + d].T for d in ("_u", "_v")], 1).contiguous().to(dtype=dtype, device=device)
    return uu.to(dtype=dtype, device=device), vv.to(dtype=dtype, device=device), tables


def _fields(coef: torch.Tensor, basis: ReparamBasis, tables: dict, values: bool = True) -> tuple[torch.Tensor, ...]:
    """``(du, du_u, du_v, dv, dv_u, dv_v)`` at the tables' points, each ``(P, points)`` (without ``du`` and ``dv``
    when not ``values``).

    One product per pair: a matrix product of all pairs at once picks its
    kernel (and so its rounding) by the number of rows, so a pair's result,
    and the optimiser's steps taken on it, would depend on the other pairs in
    the batch; the products of a batched product are each computed alike.
    """
    P = coef.shape[0]
    out = []
    names = ("du", "dv") if values else ("du'", "dv'")
    for x, table in zip(_split(coef, basis), (tables[names[0]], tables[names[1]])):
        out += torch.bmm(x[:, None, :], table.expand(P, *table.shape))[:, 0].chunk(3 if values else 2, 1)
    return tuple(out)


def invert_gamma(coef: torch.Tensor, shift: torch.Tensor, basis: ReparamBasis, W: int, u: torch.Tensor, v: torch.Tensor, steps: int = 12):
    """Points ``x`` with ``gamma(x) = (u, v)``, one ``gamma`` per point: ``coef (P, C)``, ``shift, u, v (P,)``.

    Newton's method from ``(u, v - shift)``; ``u`` clamped to ``[0, 1]``, ``v`` in ``[0, 2 pi)``.
    """
    a, b = _split(coef, basis)
    x_u = u.clone()
    x_v = v - 2.0 * math.pi * shift.to(u.dtype) / W
    for _ in range(steps):
        t = basis_at(basis, x_u, x_v)
        ru = x_u + (a * t["du"]).sum(1) - u
        rv = x_v + 2.0 * math.pi * (shift.to(u.dtype) / W + (b * t["dv"]).sum(1)) - v
        rv = torch.remainder(rv + math.pi, 2.0 * math.pi) - math.pi
        j11 = 1.0 + (a * t["du_u"]).sum(1)
        j12 = (a * t["du_v"]).sum(1)
        j21 = (b * t["dv_u"]).sum(1)
        j22 = 1.0 + (b * t["dv_v"]).sum(1)
        det = j11 * j22 - j12 * j21
        x_u = (x_u - (j22 * ru - j12 * rv) / det).clamp(0.0, 1.0)
        x_v = x_v - (-j21 * ru + j11 * rv) / det
    return x_u, torch.remainder(x_v, 2.0 * math.pi)


def mean_u_map(coef: torch.Tensor, basis: ReparamBasis, samples: int = 257) -> tuple[torch.Tensor, torch.Tensor]:
    """Ring-averaged ``u``-component of ``gamma``: grid ``u (S,)`` and ``mean_v gamma_u (P, S)``, increasing."""
    u = torch.linspace(0.0, 1.0, samples, dtype=coef.dtype, device=coef.device)
    a, _ = _split(coef, basis)
    m_u = torch.arange(1, basis.u_modes + 1, dtype=coef.dtype, device=coef.device)
    # the mean over v keeps only the constant v-function (index 0 of each u-mode block)
    a0 = a[:, :: basis.n_v]  # (P, M)
    return u, u + a0 @ torch.sin(math.pi * m_u[:, None] * u[None, :])


def _split(coef: torch.Tensor, basis: ReparamBasis) -> tuple[torch.Tensor, torch.Tensor]:
    n_u = basis.u_modes * basis.n_v
    return coef[:, :n_u], coef[:, n_u:]


def gamma_at(coef: torch.Tensor, shift: torch.Tensor, basis: ReparamBasis, kind: str, H: int, W: int):
    """``gamma`` at cells or nodes: ``(gu (P, R, W), gv (P, R, W))`` with ``v`` in radians, plus ``det (P, R, W)``.

    Args:
        coef: ``(P, C)`` coefficients; shift: ``(P,)`` global shift in grid steps around ``v``.
    """
    u, v, tables = _grid_tables(basis, kind, H, W, coef.dtype, coef.device)
    du, du_u, du_v, dv, dv_u, dv_v = _fields(coef, basis, tables)
    gu = u + du
    gv = v + 2.0 * math.pi * (shift.to(coef.dtype)[:, None] / W + dv)
    det = (1.0 + du_u) * (1.0 + dv_v) - du_v * dv_u
    shape = (coef.shape[0], H - 1 if kind == "cell" else H, W)
    return gu.reshape(shape), gv.reshape(shape), det.reshape(shape)


def _node_det_min(coef: torch.Tensor, basis: ReparamBasis, H: int, W: int) -> torch.Tensor:
    _, _, tables = _grid_tables(basis, "node", H, W, coef.dtype, coef.device)
    du_u, du_v, dv_u, dv_v = _fields(coef, basis, tables, values=False)
    return ((1.0 + du_u) * (1.0 + dv_v) - du_v * dv_u).amin(1)


def jacobian_det(coef: torch.Tensor, basis: ReparamBasis, H: int, W: int) -> torch.Tensor:
    """Smallest ``det D gamma`` over the cells and nodes of an ``H x W`` grid: ``(P,)``."""
    zero = torch.zeros(coef.shape[0], dtype=coef.dtype, device=coef.device)
    cells = gamma_at(coef, zero, basis, "cell", H, W)[2].flatten(1).amin(1)
    return torch.minimum(cells, _node_det_min(coef, basis, H, W))


def _sample(field: torch.Tensor, gu: torch.Tensor, gv: torch.Tensor, on_cells: bool, mode: str = "bilinear") -> torch.Tensor:
    """Samples of ``field (P, R, W, 3)`` at ``(gu, gv) (P, r, w)``, periodic in ``v``, clamped in ``u``.

    ``mode``: ``grid_sample``'s, ``"bilinear"`` or ``"bicubic"``.
    """
    P, R, W, _ = field.shape
    H = R + 1 if on_cells else R
    x = field.permute(0, 3, 1, 2)
    x = torch.cat([x[..., -2:], x, x[..., :2]], dim=-1)  # wrap two columns each side (four taps for bicubic)
    turns = torch.remainder(gv / (2.0 * math.pi), 1.0)
    col = turns * W - (0.5 if on_cells else 0.0) + 2.0  # index into the padded columns
    row = gu * (H - 1) - (0.5 if on_cells else 0.0)
    grid = torch.stack([2.0 * col / (W + 3) - 1.0, 2.0 * row / max(R - 1, 1) - 1.0], dim=-1)
    out = F.grid_sample(x, grid, mode=mode, padding_mode="border", align_corners=True)
    return out.permute(0, 2, 3, 1)


def _roll(field: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """``field (P, R, W, 3)`` with point ``j`` of pair ``p`` taken from point ``j + shift[p]`` (mod ``W``).

    The integer shift is applied by index, not added to the sampling
    coordinates: at ``gamma = id`` every sample then sits exactly on a grid
    point whatever the shift, so the (one-sided) bilinear gradient there, and
    with it the whole optimisation, does not depend on where a ring starts.
    """
    P, R, W, C = field.shape
    cols = torch.remainder(torch.arange(W, device=field.device) + shift.to(field.device, torch.int64)[:, None], W)
    return torch.gather(field, 2, cols[:, None, :, None].expand(P, R, W, C))


def warp_srnf(q: torch.Tensor, coef: torch.Tensor, shift: torch.Tensor, basis: ReparamBasis) -> torch.Tensor:
    """``(q o gamma) * sqrt(det D gamma)`` on the cells: ``q (P, H-1, W, 3)`` -> ``(P, H-1, W, 3)``."""
    H, W = q.shape[1] + 1, q.shape[2]
    gu, gv, det = gamma_at(coef, torch.zeros_like(shift), basis, "cell", H, W)
    return _sample(_roll(q, shift), gu, gv, on_cells=True) * det.clamp(min=0).sqrt()[..., None]


def sample_surface(points: torch.Tensor, coef: torch.Tensor, shift: torch.Tensor, basis: ReparamBasis) -> torch.Tensor:
    """Surfaces ``F o gamma`` on the nodes: ``points (P, H, W, 3)`` -> ``(P, H, W, 3)``."""
    H, W = points.shape[1], points.shape[2]
    gu, gv, _ = gamma_at(coef, torch.zeros_like(shift), basis, "node", H, W)
    return _sample(_roll(points, shift), gu, gv, on_cells=False)


def optimize_reparam(q_target: torch.Tensor, q_source: torch.Tensor, shift: torch.Tensor, basis: "ReparamBasis" = None,
                     *, chunk: int = 4096, **kw) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local reparameterisations of ``q_source`` onto ``q_target`` for ``P`` pairs at once.

    Pairs are independent, so they are optimised in chunks of ``chunk`` pairs
    (bounded memory, same result); see :func:`_optimize_block` for the arguments.
    """
    basis = ReparamBasis() if basis is None else basis
    init = kw.pop("init", None)
    P = q_target.shape[0]
    if P <= chunk:
        return _optimize_block(q_target, q_source, shift, basis, init=init, **kw)
    parts = [
        _optimize_block(q_target[i : i + chunk], q_source[i : i + chunk], shift[i : i + chunk], basis,
                        init=None if init is None else init[i : i + chunk], **kw)
        for i in range(0, P, chunk)
    ]
    return tuple(torch.cat(x) for x in zip(*parts))


def _optimize_block(
    q_target: torch.Tensor,
    q_source: torch.Tensor,
    shift: torch.Tensor,
    basis: ReparamBasis = ReparamBasis(),
    iterations: int = 60,
    step: float = 0.02,
    det_min: float = 0.05,
    tol: float = 1e-4,
    init: torch.Tensor | None = None,
    stride: int = 1,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local reparameterisations of ``q_source`` onto ``q_target`` for ``P`` pairs at once.

    Args:
        q_target, q_source: ``(P, H-1, W, 3)`` SRNFs (the source already rotated).
        shift: ``(P,)`` best cyclic shifts around ``v`` (grid steps), kept fixed.
        iterations: gradient steps; ``step``: initial step length in coefficient space.
        det_min: smallest accepted ``det D gamma`` on cells and nodes.
        tol: stop when no pair lowered its energy by more than ``tol`` (relative) in a step.
        init: ``(P, C)`` starting coefficients (a warm start; must be fold-free).
        stride: evaluate the energy on every ``stride``-th cell along ``u`` and ``v``
            (a coarser quadrature, for very large trees); the fold check always
            uses every cell and node.

    Returns:
        ``coef (P, C)``, ``energy (P,)`` (the weighted ``||q_t - (q_s, gamma)||^2``),
        ``energy_start (P,)`` at ``init`` (shift only by default). Every pair's
        energy is at most its starting energy, and ``det D gamma > det_min``
        on the grid.
    """
    P, R, W, _ = q_target.shape
    H = R + 1
    weight = (1.0 / (H - 1)) * (2.0 * math.pi / W)
    dtype, device = q_target.dtype, q_target.device
    if P == 0:
        empty = torch.zeros(0, dtype=dtype, device=device)
        return torch.zeros(0, basis.num_coefficients, dtype=dtype, device=device), empty, empty
    qt, qs = q_target.detach(), _roll(q_source.detach(), shift)
    no_shift = torch.zeros_like(shift)
    qt_eval = qt[:, ::stride, ::stride]

    def energy(c, mode):
        """Energy ``(P,)`` (on every ``stride``-th cell) and the smallest ``det D gamma`` over all cells and nodes ``(P,)``."""
        gu, gv, det = gamma_at(c, no_shift, basis, "cell", H, W)
        low = torch.minimum(det.detach().flatten(1).amin(1), _node_det_min(c.detach(), basis, H, W))
        gu, gv, det = gu[:, ::stride, ::stride], gv[:, ::stride, ::stride], det[:, ::stride, ::stride]
        warped = _sample(qs, gu, gv, on_cells=True, mode=mode) * det.clamp(min=0).sqrt()[..., None]
        return weight * stride**2 * (qt_eval - warped).square().sum((1, 2, 3)), low

    def descend(coef, mode, iterations):
        """Preconditioned descent with per-pair step control: ``(coef, energy, start energy)``."""
        with torch.enable_grad():
            c = coef.clone().requires_grad_(True)
            e, _ = energy(c, mode)
            (g,) = torch.autograd.grad(e.sum(), c)
        e0 = e.detach()
        e_cur, g_cur = e0.clone(), g
        # per-coefficient RMS of past gradients: weakly determined modes (sliding
        # along a near-cylinder) get steps as long as the strongly determined ones;
        # one value per cos/sin pair, so that where the rings start changes nothing
        rms = _share_harmonic_pairs(g.square(), basis)
        lr = torch.full((P,), step, dtype=dtype, device=device)
        done = torch.zeros(P, dtype=torch.bool, device=device)
        for _ in range(iterations):
            scaled = g_cur / (rms.sqrt() + 1e-12 * rms.sqrt().amax(1, keepdim=True) + 1e-30)
            direction = scaled / scaled.norm(dim=1, keepdim=True).clamp(min=1e-30)
            trial = coef - lr[:, None] * direction
            with torch.enable_grad():
                c = trial.clone().requires_grad_(True)
                e, low = energy(c, mode)
                (g,) = torch.autograd.grad(e.sum(), c)
            e = e.detach()
            accept = (low > det_min) & (e < e_cur) & ~done
            gain = torch.where(accept, (e_cur - e) / e0.clamp(min=1e-30), torch.zeros_like(e))
            coef = torch.where(accept[:, None], trial, coef)
            e_cur = torch.where(accept, e, e_cur)
            g_cur = torch.where(accept[:, None], g, g_cur)
            rms = torch.where(accept[:, None], 0.9 * rms + 0.1 * _share_harmonic_pairs(g.square(), basis), rms)
            lr = torch.where(accept, lr * 1.3, lr * 0.5)
            # a pair that stopped improving and whose step has shrunk is frozen, so
            # each pair's result does not depend on the others in the batch
            done = done | ((gain <= tol) & (lr <= step * 1e-2))
            if bool(done.all()):
                break
        return coef, e_cur, e0

    coef = torch.zeros(P, basis.num_coefficients, dtype=dtype, device=device) if init is None else init.detach().clone()
    # At gamma = id every sample sits on a grid point, where the bilinear interpolant has a kink:
    # its energy can be a local minimum in every direction there, so a pair could stall at the start
    # registered one way and not the other. A third of the steps descend a bicubic (smooth) energy
    # first; the rest the bilinear one (torch's bicubic kernel is only first-order accurate), from
    # wherever the first phase got to, if that is better in the bilinear energy.
    e0 = energy(coef, "bilinear")[0]
    first = iterations // 3
    if first:
        moved = descend(coef, "bicubic", first)[0]
        better = energy(moved, "bilinear")[0] < e0
        coef = torch.where(better[:, None], moved, coef)
    coef, e_cur, _ = descend(coef, "bilinear", iterations - first)
    return coef, e_cur, e0
