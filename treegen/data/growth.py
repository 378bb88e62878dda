"""Vectorised growth engine behind the procedural species (:mod:`treegen.data.species`).

A tree grows one *generation* (all branches of one level) at a time. Each
generation is a set of per-branch numpy arrays; every step below works on
all branches of the generation at once and loops only over rings:

1. radius profiles ``alpha, beta: (n, H)`` (taper, basal flare, swelling at
   the child's base; leaf width and thickness for leaves);
2. axes ``(n, H, 3)``: the direction is integrated ring by ring with bending
   towards ``-z`` (gravity), towards the light (phototropism) and a smooth
   random wiggle, each step's turn clipped so that ``radius * curvature``
   stays below ``SpeciesParams.curvature_limit`` (no self-intersection);
   segments all have length ``L / (H - 1)``, so rings are uniform in arc length;
3. rotation-minimising frames ``(n, H, 3)`` by parallel transport;
4. the children of the generation are drawn (counts, nodes along the parent,
   phyllotaxis, lengths, angles, radii) and the parents swell around each
   child's ``s``;
5. surfaces ``(n, H, W, 3)`` in blocks of branches: a polar cross-section
   ``rho(u, v) = 1 + sum_k a_k(u) cos(k v + phi_k(u))`` (ellipse, lobes, bark
   ridges, buttresses; frequencies ``k >= 2`` only, so the ring centroid stays
   on the axis) scaled by ``alpha, beta`` in the frame ``(N1, -N2)``, built as
   one batched matrix product per block (coefficients in ``u`` times a basis
   in ``v``); each branch is translated so its base-ring centroid is exactly
   its attachment point;
6. the children are attached to the parents' ring centroids at ``s`` (linear
   interpolation in ``u``, as :func:`treegen.geometry.interpolate_axis`).

Orientation: a ring point is ``axis + X N1 - Y N2`` with ``N2 = T x N1`` and
``(X, Y) = rho (alpha cos v, beta sin v)``, the convention of
:func:`treegen.data.tubes.tube_surface`, so ``n = F_u x F_v`` points out.
"""

from __future__ import annotations

import math

import numpy as np
import torch

__all__ = ["grow"]

_Z = np.array([0.0, 0.0, 1.0])
_X = np.array([1.0, 0.0, 0.0])
_SWELL_MAX = 0.35  # cap of the summed parent swelling (relative radius increase)
_BLOCK_POINTS = 1 << 16  # grid points per block of the surface sweep (512 KB per float64 plane)


# ----------------------------------------------------------------- helpers
def _unit(x: np.ndarray) -> np.ndarray:
    """Normalise ``(..., 3)`` vectors (zero vectors stay zero)."""
    n = np.sqrt((x * x).sum(-1, keepdims=True))
    return x / np.maximum(n, 1e-300)


def _uniform(rng, rng_range, n) -> np.ndarray:
    lo, hi = rng_range
    return rng.uniform(lo, hi, n) if hi > lo else np.full(n, float(lo))


def _integers(rng, rng_range, n) -> np.ndarray:
    lo, hi = rng_range
    return rng.integers(int(lo), int(hi) + 1, n)


def _side_axes(t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Two unit vectors ``(e1, e2)`` orthogonal to unit tangents ``t (n, 3)``.

    ``e1 = t x z`` is horizontal (so azimuth 0 points sideways, the way leaves
    and flat sprays lie); for vertical tangents it falls back to ``t x x``.
    """
    e1 = np.cross(t, _Z)
    small = (e1 * e1).sum(-1) < 1e-12
    if small.any():
        e1[small] = np.cross(t[small], _X)
    e1 = _unit(e1)
    return e1, np.cross(t, e1)


def _profile(kind: str, t: np.ndarray) -> np.ndarray:
    """Relative child length along the parent's branching zone, ``t in [0, 1]``."""
    if kind == "conical":  # shorter towards the parent's tip (excurrent crowns)
        return 1.0 - 0.8 * t
    if kind == "ellipsoid":  # longest in the middle (spreading crowns)
        return 0.4 + 0.6 * np.sin(np.pi * t)
    if kind == "tapered":
        return 1.0 - 0.45 * t
    return np.ones_like(t)


def _round_to(values: np.ndarray, dtype: torch.dtype) -> np.ndarray:
    """Round float64 ``values`` to ``dtype`` and back, so attachments use the stored ``s``."""
    return torch.from_numpy(np.ascontiguousarray(values)).to(dtype).to(torch.float64).numpy()


def _concat(parts: list[dict]) -> dict | None:
    parts = [p for p in parts if p is not None and len(p["length"])]
    if not parts:
        return None
    if len(parts) == 1:
        return parts[0]
    return {k: np.concatenate([p[k] for p in parts]) for k in parts[0]}


def _take(gen: dict, index: np.ndarray) -> dict:
    return {k: v[index] for k, v in gen.items()}


# ------------------------------------------------- per-branch random fields
def _new_generation(rng, params, W, level, parent_local, s, phi, theta, length, r0, taper,
                    gravity, photo, wiggle, is_leaf, dtype, leaf=None) -> dict:
    """Per-branch arrays of one generation (section details drawn here)."""
    n = len(length)
    sec = params.section
    kmax = max(2, W // 2 - 1)  # no aliasing, and no frequency that would move the ring centroid
    wood = (~is_leaf).astype(float)
    decay = sec.ridge_decay ** level
    lobe_on = (rng.random(n) < sec.lobe_probability).astype(float)
    root = (level == 0).astype(float)
    g = {
        "level": level.astype(np.int64),
        "is_leaf": is_leaf,
        "parent_local": parent_local.astype(np.int64),
        "s": _round_to(s, dtype),
        "phi": phi,
        "theta": theta,
        "length": length,
        "r0": r0,
        "taper": taper,
        "gravity": gravity,
        "photo": photo,
        "wiggle": wiggle,
        "wig_a": rng.normal(0.0, 1.0 / math.sqrt(2.0), (n, 2, 3)),
        "wig_p": rng.uniform(0.0, 2 * np.pi, (n, 2)),
        # cross-section: ellipse (k = 2) with a slow twist of its axes along the branch
        "ell": wood * _uniform(rng, sec.ellipticity, n),
        "ell_phase": rng.uniform(0.0, np.pi, n),
        "ell_twist": rng.uniform(-0.6, 0.6, n),
        # lobes (fluted stems), constant along the branch
        "lobe_k": np.minimum(_integers(rng, sec.lobes, n), kmax),
        "lobe_amp": wood * lobe_on * _uniform(rng, sec.lobe_amplitude, n),
        "lobe_phase": rng.uniform(0.0, 2 * np.pi, n),
        # bark ridges: high frequency in v, twisting and fading in and out along u
        "ridge_k": np.minimum(_integers(rng, sec.ridges, n), kmax),
        "ridge_amp": wood * decay * _uniform(rng, sec.ridge_amplitude, n),
        "ridge_phase": rng.uniform(0.0, 2 * np.pi, n),
        "ridge_twist": _uniform(rng, sec.ridge_twist, n) * rng.choice([-1.0, 1.0], n),
        "ridge_mod_k": rng.integers(1, 4, n).astype(float),
        "ridge_mod_phase": rng.uniform(0.0, 2 * np.pi, n),
        # basal flare with buttress lobes (root only)
        "flare": root * _uniform(rng, sec.flare, n),
        "flare_u": np.maximum(_uniform(rng, sec.flare_height, n) * r0 / length, 1.0 / 64),
        "butt_k": np.minimum(_integers(rng, sec.buttresses, n), kmax),
        "butt_amp": root * _uniform(rng, sec.buttress_amplitude, n),
        "butt_phase": rng.uniform(0.0, 2 * np.pi, n),
        # swelling at the child's own base (collar)
        "swell": wood * (1.0 - root) * _uniform(rng, sec.swelling, n),
        "swell_u": np.maximum(2.0 * r0 / length, 1.0 / 64),
    }
    zeros = np.zeros(n)
    leaf = leaf or {}
    for key in ("petiole", "width", "flat", "r_pet"):
        g[key] = leaf.get(key, zeros)
    return g


# -------------------------------------------------------------- step 1: radii
def _radii(g: dict, u: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Half-extents ``alpha, beta: (n, H)`` along ``N1`` and ``N2``, and ``rext: (n, H)`` a bound of the ring radius."""
    U = u[None, :]
    r = g["r0"][:, None] * (1.0 - (1.0 - g["taper"][:, None]) * U)
    r = r * (1.0 + g["flare"][:, None] * np.exp(-U / g["flare_u"][:, None]))
    r = r * (1.0 + g["swell"][:, None] * np.exp(-U / g["swell_u"][:, None]))
    alpha = r.copy()
    beta = r
    leaf = g["is_leaf"]
    if leaf.any():
        pet = g["petiole"][leaf][:, None]
        t = np.clip((U - pet) / (1.0 - pet), 0.0, 1.0)
        shape = np.sin(np.pi * t**0.85) ** 0.9  # 0 at petiole and tip, widest a little before mid-blade
        rp = g["r_pet"][leaf][:, None]
        wmax = (g["width"][leaf] * g["length"][leaf])[:, None]
        alpha[leaf] = rp + (wmax - rp) * shape
        beta[leaf] = rp * (1.0 - shape) + g["flat"][leaf][:, None] * wmax * shape
    bound = 1.0 + g["ell"] + g["lobe_amp"] + 2.0 * g["ridge_amp"] + g["butt_amp"]
    rext = np.maximum(alpha, beta) * bound[:, None] * (1.0 + _SWELL_MAX)
    return alpha, beta, rext


# -------------------------------------------------------------- step 2: axes
# Steps 2 and 3 work coordinates first, ``(H, 3, n)``: each ring step is a few
# operations on contiguous rows of length n (the number of branches).
def _axes(g: dict, u: np.ndarray, rext: np.ndarray, params) -> tuple[np.ndarray, np.ndarray]:
    """Axis polylines ``(n, H, 3)`` and unit segment directions ``(H-1, 3, n)``.

    Segments all have length ``L / (H - 1)``. At every ring the direction
    turns by the component, orthogonal to it, of the bending "force"
    (gravity, light, wiggle; radians over the branch, so ``/ (H - 1)`` per
    step), with the turn clipped to ``curvature_limit * ds / rext``; near the
    ground a descending branch is also pushed outward.
    """
    n, H = rext.shape
    steps = H - 1
    ds = g["length"] / steps
    # smooth random bending field, two sine modes per branch: (H, 3, n)
    k = np.arange(1, 3)[None, :, None]
    modes = np.sin(np.pi * k * u[None, None, :] + g["wig_p"][:, :, None])  # (n, 2, H)
    force = np.einsum("nkh,nkc->hcn", modes, g["wig_a"] * g["wiggle"][:, None, None])
    # the light comes from above, tilted away from the trunk (outward from the branch's middle)
    mid = g["start"] + 0.5 * g["length"][:, None] * g["d0"]
    out = np.zeros_like(mid)
    out[:, :2] = mid[:, :2]
    spread = np.where(g["level"] > 0, params.light_spread, 0.0)[:, None]
    light = _unit(_Z + spread * _unit(out))
    force += (g["photo"][:, None] * light - g["gravity"][:, None] * _Z).T
    force /= steps
    limit = (params.curvature_limit * ds[:, None] / rext).T  # largest turn per step: (H, n)
    # the ground: a descending branch below ground_clearance is pushed outward, so it trails above z = 0
    clearance = params.ground_clearance
    reach = (g["start"][:, 2] - g["length"]).min()  # lowest point any branch of the generation could reach
    push = (6.0 * (1.0 + g["gravity"]) / steps) * _unit(out).T if clearance > 0 and reach < clearance else None
    p = g["start"].T.copy()
    dirs = np.empty((steps, 3, n))
    d = _unit(g["d0"]).T
    for i in range(steps):  # the direction is a recurrence along the branch
        dirs[i] = d
        if i + 1 == steps:
            break
        f = force[i + 1]
        if push is not None:
            p += ds * d
            f = f + (np.clip(1.0 - p[2] / clearance, 0.0, 1.0) * np.clip(-5.0 * d[2], 0.0, 1.0)) * push
        delta = f - (f * d).sum(0) * d
        mag = np.sqrt((delta * delta).sum(0))
        d = d + np.minimum(1.0, limit[i + 1] / np.maximum(mag, 1e-300)) * delta
        d /= np.sqrt((d * d).sum(0))
    axis = np.empty((n, H, 3))
    axis[:, 0] = g["start"]
    axis[:, 1:] = np.cumsum(dirs * ds, axis=0).transpose(2, 0, 1) + g["start"][:, None, :]
    return axis, dirs


# ------------------------------------------------------------ step 3: frames
def _planar_unit(x: np.ndarray) -> np.ndarray:
    return x / np.maximum(np.sqrt((x * x).sum(-2, keepdims=True)), 1e-300)


def _frames(dirs: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Rotation-minimising normals ``N1, N2 = T x N1``, each ``(n, H, 3)``, from segment directions ``(H-1, 3, n)``.

    Ring tangents ``T`` are the normalised sums of the adjacent segment
    directions. ``N1`` starts horizontal (``T x z``) and is carried along by
    the rotation that takes each tangent to the next (parallel transport):
    ``N1' = N1 - (N1 . T') / (1 + T . T') (T + T')``.
    """
    steps, _, n = dirs.shape
    T = np.empty((steps + 1, 3, n))
    T[0], T[-1] = dirs[0], dirs[-1]
    T[1:-1] = _planar_unit(dirs[:-1] + dirs[1:])
    S = T[:-1] + T[1:]
    inv_c = 1.0 / np.maximum(1.0 + (T[:-1] * T[1:]).sum(1), 1e-12)  # (H-1, n)
    N1 = np.empty_like(T)
    v = N1[0] = _side_axes(T[0].T)[0].T
    for i in range(steps):  # a recurrence along the branch
        v = N1[i + 1] = v - (v * T[i + 1]).sum(0) * inv_c[i] * S[i]
    N1 = _planar_unit(N1 - (N1 * T).sum(1, keepdims=True) * T)  # remove rounding drift
    N2 = np.stack([T[:, 1] * N1[:, 2] - T[:, 2] * N1[:, 1],
                   T[:, 2] * N1[:, 0] - T[:, 0] * N1[:, 2],
                   T[:, 0] * N1[:, 1] - T[:, 1] * N1[:, 0]], axis=1)
    return np.ascontiguousarray(N1.transpose(2, 0, 1)), np.ascontiguousarray(N2.transpose(2, 0, 1))


# ----------------------------------------------- step 4: children of a level
def _nodes(rng, counts, whorl, s_range, div_range, planar, jitter=0.12):
    """Place ``counts[p]`` children on parent ``p`` in nodes of ``whorl[p]``.

    Returns per child: parent (local), relative position ``t`` in the
    branching zone, ``s`` and azimuth ``phi``; children grouped by parent,
    in order along it.
    """
    P = len(counts)
    nodes = np.where(counts > 0, np.maximum(1, np.rint(counts / whorl)), 0).astype(np.int64)
    M = int(nodes.sum())
    node_parent = np.repeat(np.arange(P), nodes)
    j = np.arange(M) - np.repeat(np.cumsum(nodes) - nodes, nodes)
    t = (j + rng.uniform(0.15, 0.85, M)) / np.maximum(nodes[node_parent], 1)
    div = np.radians(_uniform(rng, div_range, P))
    phi0 = np.zeros(P) if planar else rng.uniform(0.0, 2 * np.pi, P)
    node_phi = phi0[node_parent] + j * div[node_parent]
    w_node = whorl[node_parent]
    C = int(w_node.sum())
    child_node = np.repeat(np.arange(M), w_node)
    q = np.arange(C) - np.repeat(np.cumsum(w_node) - w_node, w_node)
    phi = node_phi[child_node] + 2 * np.pi * q / w_node[child_node] + rng.normal(0.0, jitter, C)
    tc = t[child_node]
    s = s_range[0] + (s_range[1] - s_range[0]) * tc
    return node_parent[child_node], tc, s, phi


def _parent_radius_at(g: dict, parent, s) -> np.ndarray:
    return g["r0"][parent] * (1.0 - (1.0 - g["taper"][parent]) * s)


def _sample_branches(rng, params, g, lp, level, dtype, W) -> dict | None:
    wood = np.nonzero(~g["is_leaf"])[0]
    if not len(wood):
        return None
    Lp = g["length"][wood]
    rel = Lp / Lp.max()
    counts = np.rint(_uniform(rng, lp.children, len(wood)) * (0.35 + 0.65 * rel)).astype(np.int64)
    whorl = _integers(rng, lp.whorl, len(wood))
    local, t, s, phi = _nodes(rng, counts, whorl, lp.s, lp.divergence, lp.planar)
    if not len(local):
        return None
    C = len(local)
    parent = wood[local]
    length = g["length"][parent] * _uniform(rng, lp.length, C) * _profile(lp.length_profile, t)
    rp = _parent_radius_at(g, parent, s)
    r0 = np.minimum(rp * _uniform(rng, lp.radius, C), np.minimum(0.85 * rp, length / 8.0))
    return _new_generation(
        rng, params, W,
        level=np.full(C, level),
        parent_local=parent, s=s, phi=phi,
        theta=np.radians(_uniform(rng, lp.angle, C)),
        length=length, r0=r0,
        taper=_uniform(rng, lp.taper, C),
        gravity=_uniform(rng, lp.gravity, C),
        photo=_uniform(rng, lp.phototropism, C),
        wiggle=_uniform(rng, lp.wiggle, C),
        is_leaf=np.zeros(C, bool), dtype=dtype,
    )


def _sample_leaves(rng, params, g, level, trunk_length, dtype, W) -> dict | None:
    lf = params.leaves
    wood = np.nonzero(~g["is_leaf"])[0]
    if not len(wood):
        return None
    rel = g["length"][wood] / trunk_length
    counts = np.rint(_uniform(rng, lf.count, len(wood)) * np.sqrt(np.minimum(rel, 1.0))).astype(np.int64)
    whorl = _integers(rng, lf.whorl, len(wood))
    local, t, s, phi = _nodes(rng, counts, whorl, lf.s, lf.divergence, False)
    if not len(local):
        return None
    C = len(local)
    parent = wood[local]
    length = trunk_length * _uniform(rng, lf.length, C) * _profile(lf.length_profile, t)
    r_pet = length * _uniform(rng, lf.petiole_radius, C)
    leaf = {
        "petiole": _uniform(rng, lf.petiole, C),
        "width": _uniform(rng, lf.width, C),
        "flat": _uniform(rng, lf.flatness, C),
        "r_pet": r_pet,
    }
    return _new_generation(
        rng, params, W,
        level=np.full(C, level),
        parent_local=parent, s=s, phi=phi,
        theta=np.radians(_uniform(rng, lf.angle, C)),
        length=length, r0=r_pet, taper=np.ones(C),
        gravity=_uniform(rng, lf.gravity, C),
        photo=_uniform(rng, lf.phototropism, C),
        wiggle=_uniform(rng, lf.wiggle, C),
        is_leaf=np.ones(C, bool), dtype=dtype, leaf=leaf,
    )


def _prune(kids: dict, budget: int) -> dict | None:
    """Keep the ``budget`` longest children (in their original order)."""
    n = len(kids["length"])
    if n <= budget:
        return kids
    if budget <= 0:
        return None
    keep = np.sort(np.argsort(-kids["length"], kind="stable")[:budget])
    return _take(kids, keep)


def _parent_swelling(g: dict, kids: dict, u: np.ndarray) -> np.ndarray:
    """Relative radius increase ``(n, H)`` of each parent around its wooden children's ``s``."""
    n, H = len(g["length"]), len(u)
    sw = np.zeros((n, H))
    wood = ~kids["is_leaf"]
    if not wood.any():
        return sw
    par = kids["parent_local"][wood]
    Lp = g["length"][par]
    width = np.maximum(1.5 * kids["r0"][wood], Lp / (H - 1))
    z = (u[None, :] - kids["s"][wood][:, None]) * (Lp / width)[:, None]
    bumps = kids["swell"][wood][:, None] * np.exp(-z * z)
    order = np.argsort(par, kind="stable")
    par, bumps = par[order], bumps[order]
    first = np.flatnonzero(np.r_[True, par[1:] != par[:-1]])
    sw[par[first]] = np.add.reduceat(bumps, first, axis=0)
    return _SWELL_MAX * np.tanh(sw / _SWELL_MAX)


# ---------------------------------------------------------- step 5: surfaces
def _surfaces(g, axis, N1, N2, alpha, beta, u, v, out: np.ndarray) -> np.ndarray:
    """Write the surfaces into ``out: (n, H, W, 3)`` (float32 or float64); return ring centroids ``(n, H, 3)`` float64.

    The polar section is a short sum of separable terms,
    ``rho(u, v) = sum_j C_j(u) b_j(v)`` (``b_0 = 1 + lobes``, ``cos 2v``,
    ``sin 2v``, ridge ``cos kv``, ``sin kv``, buttresses), so a branch is

        F(u, v) = axis(u) + sum_j C_j alpha N1 (b_j cos v) - sum_j C_j beta N2 (b_j sin v),

    coefficients ``A: (H, K, 3)`` in ``u`` times a basis ``(K, W)`` in ``v``.
    Each block of branches is then one batched matrix product that writes
    the ``(H, W, 3)`` grids in place (the basis is expanded by the 3x3
    identity, so the product lands in point-major layout without a transpose).
    Ring centroids come from the basis means, and the axis term carries the
    translation that puts each base-ring centroid on ``g["start"]``.
    """
    n, H = alpha.shape
    W = len(v)
    out_dtype = out.dtype
    cen = np.empty((n, H, 3))
    cos_v, sin_v = np.cos(v), np.sin(v)
    block = max(1, _BLOCK_POINTS // (H * W))
    for a in range(0, n, block):
        sl = slice(a, min(n, a + block))
        m = sl.stop - sl.start

        def col(key):
            return g[key][sl][:, None]

        J = 6 if g["butt_amp"][sl].any() else 5
        K = 2 * J + 1
        basis = np.empty((m, J, W))  # b_j(v)
        basis[:, 0] = 1.0 + col("lobe_amp") * np.cos(col("lobe_k") * (v - col("lobe_phase")))
        basis[:, 1], basis[:, 2] = np.cos(2 * v), np.sin(2 * v)
        kv = col("ridge_k") * v
        basis[:, 3], basis[:, 4] = np.cos(kv), np.sin(kv)
        coef = np.empty((m, H, J))  # C_j(u)
        coef[..., 0] = 1.0
        ph = -2.0 * (col("ell_phase") + col("ell_twist") * u)
        coef[..., 1], coef[..., 2] = col("ell") * np.cos(ph), -col("ell") * np.sin(ph)
        amp = col("ridge_amp") * (0.65 + 0.35 * np.sin(2 * np.pi * col("ridge_mod_k") * u + col("ridge_mod_phase")))
        ph = col("ridge_phase") + col("ridge_twist") * u
        coef[..., 3], coef[..., 4] = amp * np.cos(ph), -amp * np.sin(ph)
        if J == 6:
            basis[:, 5] = np.cos(col("butt_k") * (v - col("butt_phase")))
            coef[..., 5] = col("butt_amp") * np.exp(-u / col("flare_u"))
        B = np.empty((m, K, W))
        B[:, :J], B[:, J : 2 * J], B[:, 2 * J] = basis * cos_v, basis * sin_v, 1.0
        ca = coef * alpha[sl][..., None]
        cb = coef * -beta[sl][..., None]
        # ring means of the offsets, from the basis means: (m, H, 3)
        mean = B[:, : 2 * J].mean(-1)
        offset = (np.matmul(ca, mean[:, :J, None]) * N1[sl] + np.matmul(cb, mean[:, J:, None]) * N2[sl])
        c = axis[sl] + offset
        shift = g["start"][sl] - c[:, 0]
        cen[sl] = c + shift[:, None, :]
        A = np.empty((m, H, K, 3), dtype=out_dtype)
        A[:, :, :J] = ca[..., None] * N1[sl][:, :, None, :]
        A[:, :, J : 2 * J] = cb[..., None] * N2[sl][:, :, None, :]
        A[:, :, 2 * J] = axis[sl] + shift[:, None, :]
        # out[m, h, (w, c)] = sum_(k, c') A[m, h, (k, c')] B[m, k, w] delta(c', c)
        B3 = np.zeros((m, K, 3, W, 3), dtype=out_dtype)
        for k in range(3):
            B3[:, :, k, :, k] = B
        np.matmul(A.reshape(m, H, 3 * K), B3.reshape(m, 3 * K, 3 * W), out=out[sl].reshape(m, H, 3 * W))
    return cen


# ------------------------------------------------------------ step 6: attach
def _attach(kids: dict, cen: np.ndarray) -> None:
    """Set ``start`` (parent's ring centroid at ``s``) and ``d0`` of every child."""
    H = cen.shape[1]
    par = kids["parent_local"]
    x = kids["s"] * (H - 1)
    i0 = np.clip(np.floor(x), 0, H - 2).astype(np.int64)
    t = (x - i0)[:, None]
    p0, p1 = cen[par, i0], cen[par, i0 + 1]
    kids["start"] = p0 + t * (p1 - p0)
    tan = _unit(p1 - p0)
    e1, e2 = _side_axes(tan)
    phi, theta = kids["phi"][:, None], kids["theta"][:, None]
    side = np.cos(phi) * e1 + np.sin(phi) * e2
    kids["d0"] = np.cos(theta) * tan + np.sin(theta) * side


# -------------------------------------------------------------------- driver
def grow(params, rng: np.random.Generator, grid: tuple[int, int], dtype: torch.dtype, cap: int):
    """Grow one tree of species ``params``.

    Returns ``(points (N, H, W, 3), parent (N,) int64, s (N,) float64)`` with
    ``points`` as numpy float64 when ``dtype`` is float64, float32 otherwise;
    slots are in generation order, so a parent always precedes its children.
    """
    H, W = grid
    out_dtype = np.float64 if dtype == torch.float64 else np.float32
    u = np.linspace(0.0, 1.0, H)
    v = 2.0 * np.pi * np.arange(W) / W
    levels = int(_integers(rng, params.levels, 1)[0])
    L = float(_uniform(rng, params.trunk_length, 1)[0])
    lean = math.radians(float(_uniform(rng, params.trunk_lean, 1)[0]))
    az = rng.uniform(0.0, 2 * np.pi)
    one = np.ones(1)
    gen = _new_generation(
        rng, params, W,
        level=np.zeros(1, np.int64), parent_local=np.full(1, -1), s=np.zeros(1),
        phi=np.zeros(1), theta=np.zeros(1),
        length=L * one, r0=L * _uniform(rng, params.trunk_radius, 1),
        taper=_uniform(rng, params.trunk_taper, 1),
        gravity=np.zeros(1), photo=_uniform(rng, params.trunk_phototropism, 1),
        wiggle=_uniform(rng, params.trunk_wiggle, 1),
        is_leaf=np.zeros(1, bool), dtype=dtype,
    )
    gen["start"] = np.zeros((1, 3))
    gen["parent_global"] = np.full(1, -1, np.int64)
    gen["d0"] = np.array([[math.sin(lean) * math.cos(az), math.sin(lean) * math.sin(az), math.cos(lean)]])
    # topology first (no random draws depend on geometry), so the output is allocated once
    gens = [gen]
    total = 1
    while total < cap:
        level = int(gen["level"][0])  # all branches of a generation share one level
        parts = []
        if level + 1 < levels and params.branches:
            lp = params.branches[min(level, len(params.branches) - 1)]
            parts.append(_sample_branches(rng, params, gen, lp, level + 1, dtype, W))
        if params.leaves is not None and level in params.leaves.on_levels:
            parts.append(_sample_leaves(rng, params, gen, level + 1, L, dtype, W))
        kids = _concat(parts)
        if kids is None:
            break
        kids = _prune(kids, cap - total)
        kids["parent_global"] = kids["parent_local"] + (total - len(gen["length"]))
        total += len(kids["length"])
        gens.append(kids)
        gen = kids
    # then geometry, generation by generation, into one output array
    points = np.empty((total, H, W, 3), dtype=out_dtype)
    offset = 0
    for i, gen in enumerate(gens):
        kids = gens[i + 1] if i + 1 < len(gens) else None
        n = len(gen["length"])
        alpha, beta, rext = _radii(gen, u)
        axis, dirs = _axes(gen, u, rext, params)
        N1, N2 = _frames(dirs)
        if kids is not None:
            swell = 1.0 + _parent_swelling(gen, kids, u)
            alpha, beta = alpha * swell, beta * swell
        cen = _surfaces(gen, axis, N1, N2, alpha, beta, u, v, points[offset : offset + n])
        if kids is not None:
            _attach(kids, cen)
        offset += n
    parent = np.concatenate([g["parent_global"] for g in gens]).astype(np.int64)
    return points, parent, np.concatenate([g["s"] for g in gens])
