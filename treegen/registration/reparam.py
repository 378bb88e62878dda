"""Reparameterisations of the cylinder and their action on SRNFs.

A reparameterisation is ``gamma(u, v) = (u + du(u, v), v + 2 pi (shift / W + dv(u, v)))``
with smooth displacement fields from a small basis:

- ``du = sum a_mn sin(pi m u) f_n(v)``, ``m = 1..M``: zero on both end rings,
  so the end rings are kept as sets;
- ``dv = sum b_mn cos(pi m u) f_n(v)``, ``m = 0..M``: periodic around ``v``
  (``f_n`` in ``1, cos v, sin v, ..., cos Kv, sin Kv``), in units of turns.

It acts on an SRNF by ``(q o gamma) * sqrt(det D gamma)``. Coefficients are
optimised for many branch pairs at once, with one rotation per tree, by
Levenberg-Marquardt with a closed-form Jacobian; a step is cut back per pair
whenever it would fold the grid (``det D gamma <= det_min`` at any cell or
node), so every accepted ``gamma`` is orientation preserving on the grid.
Rings are resampled through their trigonometric interpolant (exact for
band-limited rings, so sub-cell shifts lose nothing).
"""

from __future__ import annotations

import math
from dataclasses import dataclass

import torch
import torch.nn.functional as F

from ..geometry._cache import tensor_cache
from ..runtime import torch_threads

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
    fv, dfv = _v_functions(v, K)  # (P, n_v)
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


def _v_functions(v: torch.Tensor, K: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The basis's functions of ``v`` (``1, cos v, sin v, ..., cos Kv, sin Kv``) and their derivatives: ``(..., 2K+1)`` each."""
    fv, dfv = [torch.ones_like(v)], [torch.zeros_like(v)]
    for k in range(1, K + 1):
        fv += [torch.cos(k * v), torch.sin(k * v)]
        dfv += [-k * torch.sin(k * v), k * torch.cos(k * v)]
    return torch.stack(fv, -1), torch.stack(dfv, -1)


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


def _gamma_points(a: torch.Tensor, b: torch.Tensor, turns: torch.Tensor, basis: ReparamBasis, u: torch.Tensor,
                  v: torch.Tensor):
    """``gamma(u, v)`` (``u`` unclamped, ``v`` unwrapped) and its Jacobian ``(j11, j12, j21, j22)``, one ``gamma`` per point.

    ``a (C_du, P)`` and ``b (C_dv, P)``: the coefficients of each point's
    ``gamma``, one column per point (each coefficient's row read contiguously).
    The basis is a product of ``u``- and ``v``-functions, so each ``u``-mode's
    ring sum is formed first (no per-point table of the whole basis), in a
    fixed order of elementwise operations: a point's result does not depend
    on the other points.
    """
    M, K, n_v = basis.u_modes, basis.v_harmonics, basis.n_v
    fv, dfv = [torch.ones_like(v)], [torch.zeros_like(v)]
    for k, (c, s) in enumerate(_multiples(v, K), start=1):
        fv += [c, s]
        dfv += [-k * s, k * c]

    def ring(x, mode, f):  # sum_j x[mode, j] f_j
        out = x[mode * n_v] * f[0]
        for j in range(1, n_v):
            out = out + x[mode * n_v + j] * f[j]
        return out

    gu, j11, j12 = u, torch.ones_like(u), torch.zeros_like(u)
    dv, dv_u, dv_v = torch.zeros_like(u), torch.zeros_like(u), torch.zeros_like(u)
    ones = torch.ones_like(u)
    for m, (c, s) in enumerate([(ones, torch.zeros_like(u)), *_multiples(math.pi * u, M)]):
        if m:  # du = sum_m sin(pi m u) (ring sum of a's mode m)
            ring_a = ring(a, m - 1, fv)
            gu = gu + s * ring_a
            j11 = j11 + (math.pi * m) * c * ring_a
            j12 = j12 + s * ring(a, m - 1, dfv)
        ring_b = ring(b, m, fv)  # dv = sum_m cos(pi m u) (ring sum of b's mode m), in turns
        dv = dv + c * ring_b
        dv_u = dv_u - (math.pi * m) * s * ring_b
        dv_v = dv_v + c * ring(b, m, dfv)
    two_pi = 2.0 * math.pi
    return gu, v + two_pi * (turns + dv), (j11, j12, two_pi * dv_u, 1.0 + two_pi * dv_v)


def _multiples(angle: torch.Tensor, n: int) -> list[tuple[torch.Tensor, torch.Tensor]]:
    """``(cos k x, sin k x)`` for ``k = 1 .. n``, by angle addition from one ``cos`` and ``sin`` (elementwise)."""
    c1, s1 = torch.cos(angle), torch.sin(angle)
    out = [(c1, s1)]
    for _ in range(n - 1):
        c, s = out[-1]
        out.append((c * c1 - s * s1, s * c1 + c * s1))
    return out


def invert_gamma(coef: torch.Tensor, shift: torch.Tensor, basis: ReparamBasis, W: int, u: torch.Tensor, v: torch.Tensor, steps: int = 40):
    """Points ``x`` with ``gamma(x) = (u, v)``, one ``gamma`` per point: ``coef (P, C)``, ``shift, u, v (P,)``.

    Damped Newton's method from the first-order inverse: a point's step is halved
    while it would not shrink that point's residual (plain Newton's method
    can cycle on strong warps near the fold limit), and grows back after.
    ``u`` clamped to ``[0, 1]``, ``v`` in ``[0, 2 pi)``.
    """
    a, b = (x.T.contiguous() for x in _split(coef, basis))
    turns = shift.to(u.dtype) / W

    def residual(x_u, x_v):
        gu, gv, jac = _gamma_points(a, b, turns, basis, x_u, x_v)
        return gu - u, torch.remainder(gv - v + math.pi, 2.0 * math.pi) - math.pi, jac

    # start from the first-order inverse, x = y - d(y), which Newton's method then refines
    y_v = v - 2.0 * math.pi * turns
    gu, gv, _ = _gamma_points(a, b, turns, basis, u, y_v)
    x_u, x_v = (2.0 * u - gu).clamp(0.0, 1.0), 2.0 * y_v - gv + 2.0 * math.pi * turns
    ru, rv, jac = residual(x_u, x_v)
    norm = ru.square() + rv.square()
    alpha = torch.ones_like(u)
    floor = (8.0 * torch.finfo(u.dtype).eps) ** 2
    out_u, out_v = x_u.clone(), x_v.clone()
    live = torch.arange(u.shape[0], device=u.device)  # the points still iterating: each stops on its own
    for _ in range(steps):
        # done where converged to rounding, or where the step has shrunk to nothing (at the rounding floor)
        going = (norm >= floor) & (alpha >= 1e-4)
        if not bool(going.all()):
            out_u[live], out_v[live] = x_u, x_v
            live = live[going]
            if not live.numel():
                break
            x_u, x_v, ru, rv, norm, alpha = (x[going] for x in (x_u, x_v, ru, rv, norm, alpha))
            jac = tuple(x[going] for x in jac)
            a, b, turns, u, v = a[:, going], b[:, going], turns[going], u[going], v[going]
        j11, j12, j21, j22 = jac
        det = j11 * j22 - j12 * j21
        t_u = (x_u - alpha * (j22 * ru - j12 * rv) / det).clamp(0.0, 1.0)
        t_v = x_v - alpha * (-j21 * ru + j11 * rv) / det
        tu_r, tv_r, t_jac = residual(t_u, t_v)
        t_norm = tu_r.square() + tv_r.square()
        better = t_norm < norm
        x_u, x_v = torch.where(better, t_u, x_u), torch.where(better, t_v, x_v)
        ru, rv, norm = torch.where(better, tu_r, ru), torch.where(better, tv_r, rv), torch.where(better, t_norm, norm)
        jac = tuple(torch.where(better, new, old) for new, old in zip(t_jac, jac))
        alpha = torch.where(better, (2.0 * alpha).clamp(max=1.0), 0.5 * alpha)
    else:
        out_u[live], out_v[live] = x_u, x_v
    return out_u, torch.remainder(out_v, 2.0 * math.pi)


def apply_gamma(coef: torch.Tensor, shift: torch.Tensor, basis: ReparamBasis, W: int, u: torch.Tensor, v: torch.Tensor):
    """``gamma(u, v)``, one ``gamma`` per point: ``coef (P, C)``, ``shift, u, v (P,)``; ``u`` clamped, ``v`` in ``[0, 2 pi)``."""
    a, b = (x.T.contiguous() for x in _split(coef, basis))
    gu, gv, _ = _gamma_points(a, b, shift.to(u.dtype) / W, basis, u, v)
    return gu.clamp(0.0, 1.0), torch.remainder(gv, 2.0 * math.pi)


def sample_surface_inverse(points: torch.Tensor, coef: torch.Tensor, shift: torch.Tensor, basis: ReparamBasis,
                           chunk: int = 512) -> torch.Tensor:
    """Surfaces ``F o gamma^-1`` on the nodes: ``points (P, H, W, 3)`` -> ``(P, H, W, 3)``.

    ``gamma`` (with its shift) inverted by Newton's method at every node,
    ``chunk`` pairs at a time (bounded memory).
    """
    P, H, W = points.shape[:3]
    u = (torch.arange(H, dtype=points.dtype, device=points.device) / (H - 1)).repeat_interleave(W)
    v = (torch.arange(W, dtype=points.dtype, device=points.device) * (2.0 * math.pi / W)).repeat(H)
    out = []
    for i in range(0, P, chunk):
        c, k = coef[i : i + chunk], shift[i : i + chunk]
        n = c.shape[0]
        xu, xv = invert_gamma(c.repeat_interleave(H * W, 0), k.repeat_interleave(H * W), basis, W, u.repeat(n), v.repeat(n))
        out.append(_sample(points[i : i + chunk], xu.reshape(n, H, W), xv.reshape(n, H, W), on_cells=False))
    return torch.cat(out) if out else points.clone()


def mean_u_at(coef: torch.Tensor, basis: ReparamBasis, u: torch.Tensor) -> torch.Tensor:
    """Ring-averaged ``u``-component of ``gamma`` at ``u``: ``coef (P, C)``, ``u (P, S)`` or ``(P,)`` -> like ``u``."""
    a, _ = _split(coef, basis)
    m_u = torch.arange(1, basis.u_modes + 1, dtype=coef.dtype, device=coef.device)
    # the mean over v keeps only the constant v-function (index 0 of each u-mode block)
    a0 = a[:, :: basis.n_v]  # (P, M)
    uu = u if u.dim() == 2 else u[:, None]
    out = uu + (a0[:, None, :] * torch.sin(math.pi * m_u * uu[..., None])).sum(-1)
    return out if u.dim() == 2 else out[:, 0]


def mean_u_map(coef: torch.Tensor, basis: ReparamBasis, samples: int = 257) -> tuple[torch.Tensor, torch.Tensor]:
    """Ring-averaged ``u``-component of ``gamma``: grid ``u (S,)`` and ``mean_v gamma_u (P, S)``, increasing."""
    u = torch.linspace(0.0, 1.0, samples, dtype=coef.dtype, device=coef.device)
    return u, mean_u_at(coef, basis, u.expand(coef.shape[0], samples))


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


def _det_min(coef: torch.Tensor, basis: ReparamBasis, kind: str, H: int, W: int) -> torch.Tensor:
    _, _, tables = _grid_tables(basis, kind, H, W, coef.dtype, coef.device)
    du_u, du_v, dv_u, dv_v = _fields(coef, basis, tables, values=False)
    return ((1.0 + du_u) * (1.0 + dv_v) - du_v * dv_u).amin(1)


def jacobian_det(coef: torch.Tensor, basis: ReparamBasis, H: int, W: int) -> torch.Tensor:
    """Smallest ``det D gamma`` over the cells and nodes of an ``H x W`` grid: ``(P,)``."""
    return torch.minimum(_det_min(coef, basis, "cell", H, W), _det_min(coef, basis, "node", H, W))


V_UPSAMPLING = 4  # columns of the fine ring per grid column (trigonometric interpolation)
_PAD = 2  # wrapped columns each side of the fine ring


def _fine_spectrum(rings: torch.Tensor, factor: int = V_UPSAMPLING) -> torch.Tensor:
    """The spectra of ``rings (..., W)``, zero-padded for ``factor W`` samples (``irfft`` then samples them finer).

    Fine sample ``factor j`` is ring point ``j``. Exact for rings of fewer
    than ``W / 2`` harmonics (the Nyquist term split evenly between ``+-W/2``),
    so a shift by a fraction of a column loses nothing that the grid held.
    """
    W = rings.shape[-1]
    spectrum = torch.fft.rfft(rings, dim=-1)
    fine = spectrum.new_zeros(*spectrum.shape[:-1], factor * W // 2 + 1)
    torch.mul(spectrum, factor, out=fine[..., : W // 2 + 1])
    if W % 2 == 0:
        fine[..., W // 2] *= 0.5
    return fine


def prepare_field(field: torch.Tensor, on_cells: bool, derivatives: bool = False) -> torch.Tensor:
    """``field (P, R, W, C)`` made ready for :func:`sample_prepared`: ``(P, C', R, V_UPSAMPLING W + 2 _PAD)``.

    With ``derivatives``, ``C' = 3 C``: the values, ``d/du`` (central
    differences along the rows, spacing ``1 / (H - 1)``, one-sided at the
    ends) and ``d/dv`` (per radian, exact for the interpolant). The fine
    rings wrap by ``_PAD`` columns each side.
    """
    P, R, W, C = field.shape
    H = R + 1 if on_cells else R
    Wf = V_UPSAMPLING * W
    out = field.new_empty(P, 3 * C if derivatives else C, R, Wf + 2 * _PAD)
    body = out[..., _PAD : _PAD + Wf]
    # on one thread: the transforms' rounding would depend on how threads split them
    with torch_threads(1):
        fine = _fine_spectrum(field.permute(0, 3, 1, 2).contiguous())  # (P, C, R, F): rings along the last axis
        body[:, :C] = torch.fft.irfft(fine, n=Wf, dim=-1)
        if derivatives:
            k = torch.arange(fine.shape[-1], device=field.device, dtype=field.dtype)
            body[:, 2 * C :] = torch.fft.irfft(fine * (1j * k), n=Wf, dim=-1)
    if derivatives:  # d/du commutes with the ring interpolation: taken on the fine rings
        values, du = body[:, :C], body[:, C : 2 * C]
        if R > 1:
            torch.sub(values[:, :, 2:], values[:, :, :-2], out=du[:, :, 1:-1]).mul_(0.5 * (H - 1))
            torch.sub(values[:, :, 1], values[:, :, 0], out=du[:, :, 0]).mul_(H - 1)
            torch.sub(values[:, :, -1], values[:, :, -2], out=du[:, :, -1]).mul_(H - 1)
        else:
            du.zero_()
    out[..., :_PAD] = out[..., Wf : Wf + _PAD]
    out[..., Wf + _PAD :] = out[..., _PAD : 2 * _PAD]
    return out


def sample_prepared(prepared: torch.Tensor, gu: torch.Tensor, gv: torch.Tensor, on_cells: bool, H: int, W: int) -> torch.Tensor:
    """Samples ``(P, r, w, C')`` of a :func:`prepare_field` result at ``(gu, gv) (P, r, w)``.

    Periodic in ``v`` (trigonometric interpolation, then linear between fine
    columns), linear along ``u`` and clamped at the end rings.
    """
    R, padded = prepared.shape[2], prepared.shape[3]
    off = 0.5 if on_cells else 0.0
    turns = torch.remainder(gv / (2.0 * math.pi), 1.0)
    col = (turns * W - off) * V_UPSAMPLING + _PAD
    row = gu * (H - 1) - off
    grid = torch.stack([2.0 * col / (padded - 1) - 1.0, 2.0 * row / max(R - 1, 1) - 1.0], dim=-1)
    out = F.grid_sample(prepared, grid, mode="bilinear", padding_mode="border", align_corners=True)
    return out.permute(0, 2, 3, 1)


def _sample(field: torch.Tensor, gu: torch.Tensor, gv: torch.Tensor, on_cells: bool) -> torch.Tensor:
    """Samples of ``field (P, R, W, 3)`` at ``(gu, gv) (P, r, w)``; see :func:`sample_prepared`."""
    H = field.shape[1] + 1 if on_cells else field.shape[1]
    return sample_prepared(prepare_field(field, on_cells), gu, gv, on_cells, H, field.shape[2])


def _roll(field: torch.Tensor, shift: torch.Tensor) -> torch.Tensor:
    """``field (P, R, W, 3)`` with point ``j`` of pair ``p`` taken from point ``j + shift[p]`` (mod ``W``).

    The integer shift is applied by index, not added to the sampling
    coordinates: at ``gamma = id`` every sample then sits exactly on a grid
    point whatever the shift, so the samples, their derivatives and with them
    the whole optimisation do not depend on where a ring starts.
    """
    P, R, W, C = field.shape
    cols = torch.remainder(torch.arange(W, device=field.device) + shift.to(field.device, torch.int64)[:, None], W)
    return torch.gather(field, 2, cols[:, None, :, None].expand(P, R, W, C))


def warp_srnf(q: torch.Tensor, coef: torch.Tensor, shift: torch.Tensor, basis: ReparamBasis) -> torch.Tensor:
    """``(q o gamma) * sqrt(det D gamma)`` on the cells: ``q (P, H-1, W, 3)`` -> ``(P, H-1, W, 3)``."""
    H, W = q.shape[1] + 1, q.shape[2]
    out = _roll(q, shift)
    moving = _moving(coef)
    if moving is not None:  # the identity leaves the grid values as they are
        gu, gv, det = gamma_at(coef[moving], torch.zeros_like(shift[moving]), basis, "cell", H, W)
        out[moving] = _sample(out[moving], gu, gv, on_cells=True) * det.clamp(min=0).sqrt()[..., None]
    return out


def sample_surface(points: torch.Tensor, coef: torch.Tensor, shift: torch.Tensor, basis: ReparamBasis) -> torch.Tensor:
    """Surfaces ``F o gamma`` on the nodes: ``points (P, H, W, 3)`` -> ``(P, H, W, 3)``."""
    H, W = points.shape[1], points.shape[2]
    # every pair resampled, the identity too: the layouts whose distances _finish compares are made alike
    gu, gv, _ = gamma_at(coef, torch.zeros_like(shift), basis, "node", H, W)
    return _sample(_roll(points, shift), gu, gv, on_cells=False)


def _moving(coef: torch.Tensor) -> torch.Tensor | None:
    """Indices of the pairs whose ``gamma`` is not the identity (``None`` when there are none)."""
    moving = torch.nonzero(coef.detach().ne(0).any(1)).flatten()
    return moving if moving.numel() else None


ROTATION_DIMS = {None: 0, "upright": 1, "so3": 3}


def optimize_reparam(q_target: torch.Tensor, q_source: torch.Tensor, shift: torch.Tensor, basis: "ReparamBasis" = None,
                     **kw) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local reparameterisations of ``q_source`` onto ``q_target`` for ``P`` independent pairs.

    :func:`optimize_registration` with no rotation and every pair on its own:
    returns ``coef (P, C)``, ``energy (P,)`` and ``energy_start (P,)``.
    """
    coef, energy, start, _ = optimize_registration(q_target, q_source, shift, basis, **kw)
    return coef, energy, start


@tensor_cache(64)
def _jacobian_tables(basis: ReparamBasis, H: int, W: int, stride: int, dtype: torch.dtype, device: torch.device):
    """Basis tables at every ``stride``-th cell along ``u`` and ``v``: ``(u, v (Q,), {name: (C_part, Q)})``.

    Names as :func:`basis_at`'s; ``dv`` is in radians here (``2 pi`` times the turns).
    """
    u = (torch.arange(H - 1, dtype=torch.float64)[::stride] + 0.5) / (H - 1)
    v = (torch.arange(W, dtype=torch.float64)[::stride] + 0.5) * (2 * math.pi / W)
    uu, vv = (x.flatten() for x in torch.meshgrid(u, v, indexing="ij"))
    t = basis_at(basis, uu, vv)
    t["dv"] = 2.0 * math.pi * t["dv"]
    tables = {k: x.T.contiguous().to(dtype=dtype, device=device) for k, x in t.items()}
    return uu.to(dtype=dtype, device=device), vv.to(dtype=dtype, device=device), tables



# The Jacobian's column of coefficient (mu, mv) of part du or dv is, at every point, a sum of three terms
# vector(point) * scalar(point) * f(u) g(v): a u-function times a v-function of the basis (its value or a
# derivative). Its normal matrix is then a sum of two-sided contractions of the point-wise dot products with
# those 1-D tables, without the Jacobian itself ((P, 3 Q, C) floats, the cost of an evaluation before).
# Terms, in the order of _separable_tables' U and V: (du: value, d/du, d/dv), (dv: value, d/dv, d/du).
_TERM_PART = (0, 0, 0, 1, 1, 1)
_TERM_PAIRS = tuple((f, g) for f in range(6) for g in range(f, 6))


@tensor_cache(64)
def _separable_tables(basis: ReparamBasis, H: int, W: int, stride: int, dtype: torch.dtype,
                      device: torch.device) -> dict:
    """1-D basis tables at every ``stride``-th cell along ``u`` and ``v`` for :func:`_normal_equations`.

    ``U (6, Hs, M+1)`` and ``V (6, Ws, n_v)``: each term's u- and v-function (the
    ``du`` part's ``M`` u-modes padded with a zero mode); ``UU (T, (M+1)^2, Hs)`` and
    ``VV (T, Ws, n_v^2)``: their products for every pair of terms ``f <= g``
    (``_TERM_PAIRS``), each padded with zeros (:func:`_aligned`); ``real (C,)``: the
    coefficients' places among the padded ones; ``sizes``: ``(M+1, n_v)``; ``points``: ``(Hs, Ws)``.
    """
    M, K, n_v = basis.u_modes, basis.v_harmonics, basis.n_v
    u = (torch.arange(H - 1, dtype=torch.float64)[::stride] + 0.5) / (H - 1)
    v = (torch.arange(W, dtype=torch.float64)[::stride] + 0.5) * (2 * math.pi / W)
    fv, dfv = _v_functions(v, K)  # (Ws, n_v)
    m = torch.arange(0, M + 1, dtype=torch.float64)
    pad = torch.cat([torch.ones(M, dtype=torch.float64), torch.zeros(1, dtype=torch.float64)])
    su = torch.sin(math.pi * (m + 1) * u[:, None]) * pad  # du's modes 1..M, padded
    dsu = math.pi * (m + 1) * torch.cos(math.pi * (m + 1) * u[:, None]) * pad
    cv = 2 * math.pi * torch.cos(math.pi * m * u[:, None])  # dv in radians: 2 pi times the turns
    dcv = -2 * math.pi * math.pi * m * torch.sin(math.pi * m * u[:, None])
    U = torch.stack([su, dsu, su, cv, cv, dcv])
    V = torch.stack([fv, fv, dfv, fv, dfv, fv])
    f, g = (list(x) for x in zip(*_TERM_PAIRS))
    UU = (U[f][:, :, :, None] * U[g][:, :, None, :]).flatten(2).transpose(1, 2)  # (T, (M+1)^2, Hs)
    VV = (V[f][:, :, :, None] * V[g][:, :, None, :]).flatten(2)  # (T, Ws, n_v^2)
    n_pad = (M + 1) * n_v
    real = torch.cat([torch.arange(M * n_v), n_pad + torch.arange(n_pad)])
    out = {"U": _aligned(U.transpose(1, 2), (-1,)), "V": _aligned(V, (-2, -1)), "UU": _aligned(UU, (-1,)),
           "VV": _aligned(VV, (-2, -1))}
    out = {name: x.to(dtype=dtype, device=device).contiguous() for name, x in out.items()}
    out["real"] = real.to(device)
    out["sizes"] = (M + 1, n_v)
    out["points"] = (len(u), len(v))
    return out


def _aligned(x: torch.Tensor, dims: tuple) -> torch.Tensor:
    """``x`` padded with zeros to a multiple of 16 along ``dims``.

    The matrix kernels round by the alignment of each matrix in memory; with
    every row a multiple of 64 bytes, each pair's product is the same
    wherever the pair sits in its batch.
    """
    pad = []
    for d in range(-1, -x.dim() - 1, -1):
        pad += [0, (-x.shape[d]) % 16 if d in dims else 0]
    return F.pad(x, pad)


def _normal_equations(terms: torch.Tensor, vectors: list, which: tuple, free: list,
                      tables: dict) -> tuple[torch.Tensor, torch.Tensor]:
    """``J^T J (n, C+k, C+k)`` and ``J^T r (n, C+k)`` (float64) of a Jacobian given term by term, points last.

    ``terms (n, 6, Q)``: each basis term's scalar at the points; ``vectors``: ``(n, 3, Q)``
    each, and ``which``: the one each term multiplies (its index); ``free``: the ``k``
    columns ``(n, 3, Q)`` that are not basis terms (the rotation's), then the residual
    ``r``; ``tables``: :func:`_separable_tables`' at the points. Products in the terms' dtype, as a
    Jacobian in that dtype would give, each pair's alike wherever it sits in the batch.
    """
    n = terms.shape[0]
    Hs, Ws = tables["points"]
    k = len(free) - 1
    M1, n_v = tables["sizes"]
    columns = list(vectors) + list(free)
    dots = {}

    def dot(i, j):
        i, j = min(i, j), max(i, j)
        if (i, j) not in dots:
            x, y = columns[i], columns[j]
            dots[i, j] = x[:, 0] * y[:, 0] + x[:, 1] * y[:, 1] + x[:, 2] * y[:, 2]
        return dots[i, j]

    Hp, Wp = tables["UU"].shape[2], tables["VV"].shape[1]

    def padded(*shape):  # zeros where the points are padded (see _aligned)
        out = terms.new_empty(*shape, Hp, Wp)
        out[..., Hs:, :] = 0.0
        out[..., :Hs, Ws:] = 0.0
        return out

    def points(x):  # (n, Q) -> (n, Hs, Ws)
        return x.view(n, Hs, Ws)

    # basis x basis: the sum over the points of term_f term_g <vector_f, vector_g> u_f u_g v_f v_g
    gram = padded(n, len(_TERM_PAIRS))
    for t, (f, g) in enumerate(_TERM_PAIRS):  # written in place: memory traffic is most of the cost here
        out = gram[:, t, :Hs, :Ws]
        torch.mul(points(terms[:, f]), points(terms[:, g]), out=out)
        out.mul_(points(dot(which[f], which[g])))
    Z = torch.matmul(tables["UU"], torch.matmul(gram, tables["VV"]))[..., : n_v * n_v]
    Z = Z.reshape(n, -1, M1, M1, n_v, n_v)
    blocks = Z.new_zeros(n, 2, 2, M1, M1, n_v, n_v)
    for t, (f, g) in enumerate(_TERM_PAIRS):  # in a fixed order
        pf, pg = _TERM_PART[f], _TERM_PART[g]
        blocks[:, pf, pg] += Z[:, t]
        if f != g:
            blocks[:, pg, pf] += Z[:, t].permute(0, 2, 1, 4, 3)
    basis_part = blocks.permute(0, 1, 3, 5, 2, 4, 6).reshape(n, 2 * M1 * n_v, 2 * M1 * n_v)
    # basis x free: the sum over the points of term_f <vector_f, free_j> u_f v_f
    nv = len(vectors)
    cross = padded(n, 6, k + 1)
    for f in range(6):
        for j in range(k + 1):
            torch.mul(points(terms[:, f]), points(dot(which[f], nv + j)), out=cross[:, f, j, :Hs, :Ws])
    Y = torch.matmul(tables["U"][:, None], torch.matmul(cross, tables["V"][:, None]))
    Y = Y[..., :n_v]
    side = torch.stack([Y[:, 0] + Y[:, 1] + Y[:, 2], Y[:, 3] + Y[:, 4] + Y[:, 5]], 1)  # (n, 2, k+1, M+1, n_v)
    side = side.reshape(n, 2, k + 1, M1 * n_v).permute(0, 1, 3, 2).reshape(n, 2 * M1 * n_v, k + 1)
    real = tables["real"]
    C = real.shape[0]
    normal = Z.new_empty(n, C + k, C + k)  # in the terms' dtype, as the products, until the end
    normal[:, :C, :C] = basis_part[:, real][:, :, real]
    normal[:, :C, C:] = side[:, real, :k]
    normal[:, C:, :C] = side[:, real, :k].transpose(1, 2)
    rhs = Z.new_empty(n, C + k)
    rhs[:, :C] = side[:, real, k]
    if k:  # free x free: the turn's block and its right side, summed over the points
        sums = torch.stack([dot(nv + i, nv + j) for i in range(k) for j in range(k + 1)], 1).sum(2)
        sums = sums.reshape(n, k, k + 1)
        normal[:, C:, C:] = sums[..., :k]
        rhs[:, C:] = sums[..., k]
    return normal.double(), rhs.double()


def _per_pair(x: torch.Tensor, table: torch.Tensor) -> torch.Tensor:
    """``x (P, C) @ table (C, Q)`` as one product per pair (see :func:`_fields`): ``(P, Q)``."""
    return torch.bmm(x[:, None, :], table.expand(x.shape[0], *table.shape))[:, 0]


def small_product(x: torch.Tensor, y: torch.Tensor) -> torch.Tensor:
    """``x @ y`` for small matrices ``(..., m, n) @ (..., n, p)``, as an elementwise sum.

    A batched ``@`` of small or sliced matrices picks its kernel, and so its
    rounding, by the batch size; this rounds alike for every batch (the
    inner dimension is small: 3, or the basis size).
    """
    out = x[..., :, :1] * y[..., :1, :]
    for j in range(1, x.shape[-1]):  # in a fixed order (a reduction's order can follow the shape)
        out = out + x[..., :, j : j + 1] * y[..., j : j + 1, :]
    return out


def _solve(A: torch.Tensor, B: torch.Tensor) -> torch.Tensor:
    """``A^-1 B`` for a batch of square ``A (P, n, n)`` and ``B (P, n, m)`` or ``(P, n)``, each alike wherever it sits.

    The systems are padded with an identity block to a multiple of 8 rows:
    LAPACK's kernels round by the alignment of each matrix in memory, which
    would otherwise follow its position in the batch.
    """
    P, n = A.shape[0], A.shape[-1]
    size = -(-n // 8) * 8
    vector = B.dim() == 2
    B = B[..., None] if vector else B
    padded = torch.eye(size, dtype=A.dtype, device=A.device).repeat(P, 1, 1)
    padded[:, :n, :n] = A
    rhs = B.new_zeros(P, size, B.shape[-1])
    rhs[:, :n] = B
    out = torch.linalg.solve(padded, rhs)[:, :n]
    return out[..., 0] if vector else out


def _skew(w: torch.Tensor) -> torch.Tensor:
    """``[w]_x (..., 3, 3)`` of ``w (..., 3)``: ``[w]_x x = w x x``."""
    z = torch.zeros_like(w[..., 0])
    x, y, t = w.unbind(-1)
    return torch.stack([z, -t, y, t, z, -x, -y, x, z], -1).reshape(*w.shape, 3)


def _turn(step: torch.Tensor, rotate: str) -> torch.Tensor:
    """Rotations ``(G, 3, 3)`` (float64) of steps ``(G, k)``: ``exp([w]_x)``, or about ``z`` for ``"upright"``."""
    if rotate == "upright":
        w = torch.zeros(step.shape[0], 3, dtype=step.dtype, device=step.device)
        w[:, 2] = step[:, 0]
        step = w
    # Rodrigues' formula, matrix by matrix (matrix_exp picks its expansion by the whole batch's norms)
    angle = torch.linalg.vector_norm(step, dim=-1)[:, None, None]
    small = angle < 1e-4
    safe = torch.where(small, torch.ones_like(angle), angle)
    a = torch.where(small, 1.0 - angle**2 / 6.0, torch.sin(safe) / safe)
    b = torch.where(small, 0.5 - angle**2 / 24.0, (1.0 - torch.cos(safe)) / safe**2)
    K = _skew(step)
    return torch.eye(3, dtype=step.dtype, device=step.device) + a * K + b * small_product(K, K)


def optimize_registration(
    q_target: torch.Tensor,
    q_source: torch.Tensor,
    shift: torch.Tensor,
    basis: ReparamBasis | None = None,
    *,
    group: torch.Tensor | None = None,
    rotate: str | None = None,
    weights: torch.Tensor | None = None,
    iterations: int = 10,
    det_min: float = 0.05,
    tol: float = 1e-4,
    init: torch.Tensor | None = None,
    stride: int = 1,
    chunk: int | None = None,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """Local reparameterisations of ``P`` branch pairs, and one rotation per group of pairs, jointly.

    Minimises ``sum_p weights_p ||q_t,p - O_g(p) (q_s,p o gamma_p) sqrt(det D gamma_p)||^2``
    by Levenberg-Marquardt with the Jacobian in closed form (the interpolant's
    derivatives sampled like its values). A group (the matched pairs of one
    tree) shares its rotation ``O_g``; its normal equations are solved
    through the Schur complement of the rotation, so the cost is that of the
    pairs alone. Each step is cut back, pair by pair, until it folds no grid
    (``det D gamma > det_min`` on every cell and node), and is kept for a
    group when it lowers the group's energy. Every decision is taken per
    group in float64, so a group's result does not depend on the other
    groups in the batch.

    Args:
        q_target, q_source: ``(P, H-1, W, 3)`` SRNFs (the source already rotated).
        shift: ``(P,)`` best cyclic shifts around ``v`` (grid steps), kept fixed.
        group: ``(P,) int64`` group of each pair (default: each pair its own).
        rotate: ``None`` (no rotation), ``"upright"`` (about ``z``) or ``"so3"``.
        weights: ``(P,)`` weights of the pairs in their group's energy (default 1).
        iterations: at most this many steps.
        det_min: smallest accepted ``det D gamma`` on cells and nodes.
        tol: a group stops when a kept step lowers its energy by less than
            ``tol`` of its starting energy.
        init: ``(P, C)`` starting coefficients (a warm start; must be fold-free).
        stride: evaluate the energy on every ``stride``-th cell along ``u`` and ``v``
            (a coarser quadrature, for very large trees); the fold check always
            uses every cell and node.
        chunk: pairs evaluated at a time (bounded memory, same result; by
            default as many as keep a chunk's work arrays, about 96 values per
            point and pair, near 2**23 values).

    Returns:
        ``coef (P, C)``, ``energy (P,)`` (the weighted ``||q_t - O (q_s, gamma)||^2``),
        ``energy_start (P,)`` at ``init`` (shift only by default), and ``rotation
        (G, 3, 3)``: the turn of each group's source, applied after the given
        one. Every group's energy is at most its starting energy.
    """
    basis = ReparamBasis() if basis is None else basis
    if rotate not in ROTATION_DIMS:
        raise ValueError(f"rotate must be one of {list(ROTATION_DIMS)}, got {rotate!r}")
    P, R, W, _ = q_target.shape
    H = R + 1
    dtype, device = q_target.dtype, q_target.device
    C = basis.num_coefficients
    k = ROTATION_DIMS[rotate]
    if group is None or k == 0:
        group = torch.arange(P, device=device)
    group = torch.as_tensor(group, dtype=torch.int64, device=device)
    G = int(group.max()) + 1 if P else 0
    eye3 = torch.eye(3, dtype=torch.float64, device=device)
    if P == 0:
        empty = torch.zeros(0, dtype=dtype, device=device)
        return torch.zeros(0, C, dtype=dtype, device=device), empty, empty, eye3.to(dtype).expand(0, 3, 3)
    cell = (1.0 / (H - 1)) * (2.0 * math.pi / W) * stride**2
    pair_weight = cell * (torch.ones(P, dtype=torch.float64, device=device) if weights is None
                          else weights.detach().to(device=device, dtype=torch.float64))
    qt_all = q_target.detach()[:, ::stride, ::stride].reshape(P, -1, 3).transpose(1, 2).contiguous()  # (P, 3, Q)
    source = _roll(q_source.detach(), shift)
    u, v, tables = _jacobian_tables(basis, H, W, stride, dtype, device)
    separable = _separable_tables(basis, H, W, stride, dtype, device)
    n_u = basis.u_modes * basis.n_v
    Q = u.shape[0]
    if chunk is None:
        chunk = max(16, 2**23 // (96 * Q))
    blocks = [slice(i, min(P, i + chunk)) for i in range(0, P, chunk)]
    fields = {} if P * 9 * R * (V_UPSAMPLING * W + 2 * _PAD) <= 2**26 else None  # keep the fine fields when small

    def prepared(i, block):
        if fields is None:
            return prepare_field(source[block], on_cells=True, derivatives=True)
        if i not in fields:
            fields[i] = prepare_field(source[block], on_cells=True, derivatives=True)
        return fields[i]

    def evaluate(c, rot):
        """Energy ``(P,)``, normal matrix ``(P, C+k, C+k)`` and right side ``(P, C+k)``, float64."""
        energy = torch.empty(P, dtype=torch.float64, device=device)
        normal = torch.empty(P, C + k, C + k, dtype=torch.float64, device=device)
        rhs = torch.empty(P, C + k, dtype=torch.float64, device=device)
        for i, blk in enumerate(blocks):
            a, b = c[blk, :n_u], c[blk, n_u:]
            n = a.shape[0]
            du, du_u, du_v = (_per_pair(a, tables[name]) for name in ("du", "du_u", "du_v"))
            dv, dv_u, dv_v = (_per_pair(b, tables[name]) for name in ("dv", "dv_u", "dv_v"))
            det = (1.0 + du_u) * (1.0 + dv_v) - du_v * dv_u
            sampled = sample_prepared(prepared(i, blk), (u + du)[:, :, None], (v + dv)[:, :, None], True, H, W)[:, :, 0]
            # points last from here on (n, ..., Q): every product below reads whole rows
            S, S_u, S_v = sampled.reshape(n, Q, 9).transpose(1, 2).reshape(n, 3, 3, Q).unbind(1)  # value, d/du, d/dv
            root = det.clamp(min=1e-12).sqrt()
            warped = S * root[:, None]
            qt = qt_all[blk]
            free = []  # the turn's columns (none without a rotation)
            if k:
                # in the source's frame: ||q_t - O w|| = ||O^T q_t - w||, and d(exp([x]) O w)/dx = O (-[w] O^T),
                # whose column j is -w x (row j of O)
                O = rot[group[blk]].to(dtype)[..., None]  # (n, 3, 3, 1)
                qt = torch.stack([qt[:, 0] * O[:, 0, i] + qt[:, 1] * O[:, 1, i] + qt[:, 2] * O[:, 2, i]
                                  for i in range(3)], 1)
                w0, w1, w2 = warped.unbind(1)
                for j in ((2,) if k == 1 else range(3)):  # (not torch.linalg.cross: its kernel may fuse the products)
                    o0, o1, o2 = O[:, j].unbind(1)
                    free.append(torch.stack([w2 * o1 - w1 * o2, w0 * o2 - w2 * o0, w1 * o0 - w0 * o1], 1))
            residual = qt - warped
            wt = pair_weight[blk]
            energy[blk] = wt * residual.reshape(n, 3 * Q).double().square().sum(1)
            # the Jacobian's columns: root S_u d(du) + S / (2 root) d(det)/d(du) (and the same for dv), then the turn
            half = 0.5 / root
            terms = torch.stack([root, half * (1.0 + dv_v), -half * dv_u, root, half * (1.0 + du_u), -half * du_v], 1)
            nrm, side = _normal_equations(terms, [S_u, S_v, S], (0, 2, 2, 1, 2, 2), free + [residual], separable)
            normal[blk] = wt[:, None, None] * nrm
            rhs[blk] = wt[:, None] * side
        return energy, normal, rhs

    def per_group(x):
        return torch.zeros(G, *x.shape[1:], dtype=x.dtype, device=device).index_add_(0, group, x)

    coef = torch.zeros(P, C, dtype=dtype, device=device) if init is None else init.detach().clone()
    rot = eye3.expand(G, 3, 3).clone()
    e_pair, normal, rhs = evaluate(coef, rot)
    e_start = e_pair.clone()
    E = per_group(e_pair)
    E0 = E.clone()
    damping = torch.full((G,), 1e-3, dtype=torch.float64, device=device)
    done = torch.zeros(G, dtype=torch.bool, device=device)
    for _ in range(iterations):
        mu = damping[group]
        A, B = normal[:, :C, :C], normal[:, :C, C:]
        # Marquardt scaling, one value per cos/sin pair, so that where the rings start changes nothing
        scale = _share_harmonic_pairs(torch.diagonal(A, dim1=1, dim2=2), basis)
        scale = scale + 1e-9 * scale.mean(1, keepdim=True) + 1e-30  # null directions (sliding along a cylinder) damped too
        X = _solve(A + torch.diag_embed(mu[:, None] * scale), torch.cat([B, rhs[:, :C, None]], -1))
        step_c = X[..., -1]
        if k:
            D = per_group(normal[:, C:, C:])
            D = D + torch.diag_embed(damping[:, None] * (torch.diagonal(D, dim1=1, dim2=2) + 1e-30))
            schur = D - per_group(small_product(B.transpose(1, 2), X[..., :k]))
            side = per_group(rhs[:, C:] - small_product(B.transpose(1, 2), X[..., -1:])[..., 0])
            step_r = _solve(schur, side)
            step_c = step_c - small_product(X[..., :k], step_r[group][..., None])[..., 0]
            trial_rot = small_product(_turn(step_r, rotate), rot)
        else:
            trial_rot = rot
        step_c = step_c.to(dtype)
        folding = torch.arange(P, device=device)  # the pairs whose step is still checked
        for _ in range(8):  # halve the steps that fold a grid
            folds = jacobian_det(coef[folding] + step_c[folding], basis, H, W) <= det_min
            folding = folding[folds]
            if not folding.numel():
                break
            step_c[folding] *= 0.5
        else:
            folds = jacobian_det(coef[folding] + step_c[folding], basis, H, W) <= det_min
            step_c[folding[folds]] = 0.0
        trial = coef + step_c
        e_trial, n_trial, r_trial = evaluate(trial, trial_rot)
        E_trial = per_group(e_trial)
        keep = (E_trial < E) & ~done
        gain = torch.where(keep, (E - E_trial) / E0.clamp(min=1e-300), torch.zeros_like(E))
        kp = keep[group]
        coef = torch.where(kp[:, None], trial, coef)
        rot = torch.where(keep[:, None, None], trial_rot, rot)
        e_pair = torch.where(kp, e_trial, e_pair)
        normal = torch.where(kp[:, None, None], n_trial, normal)
        rhs = torch.where(kp[:, None], r_trial, rhs)
        E = torch.where(keep, E_trial, E)
        damping = torch.where(keep, (damping * 0.3).clamp(min=1e-7), damping * 10.0)
        done = done | (keep & (gain <= tol)) | (damping > 1e6)
        if bool(done.all()):
            break
    return coef, e_pair.to(dtype), e_start.to(dtype), rot.to(dtype)
