"""Batched geometric queries on triangle meshes: ring ray casting and closest points.

Both run on plain arrays with a ``scipy.spatial.cKDTree`` on triangle
centroids, so they need neither embree nor rtree. Triangles are grouped by
size (the distance from centroid to farthest vertex), one tree per group, so
a ball query stays exact (every triangle that meets the ball is returned)
without padding every query by the largest triangle of the mesh.

Ring ray casting exploits the grid: the ``W`` rays of ring ``i`` all start
at the ring's axis point and lie in the ring's plane, so each candidate
triangle is cut by that plane once (a segment), and each ray is tested
against the segment in 2-D. Segment ends on a shared edge are computed from
the edge in one canonical vertex order, so neighbouring triangles meet
exactly and no ray slips between them.
"""

from __future__ import annotations

import itertools
from dataclasses import dataclass

import numpy as np
from scipy.spatial import cKDTree

__all__ = ["TriangleIndex", "RingHits", "cast_rings", "cast_rays"]


class TriangleIndex:
    """Spatial index of a triangle mesh.

    Args:
        vertices: ``(V, 3) float`` vertex positions.
        faces: ``(F, 3) int`` vertex indices of each triangle.
        groups: most size groups (each has its own KD-tree); sizes halve from one to the next.
    """

    def __init__(self, vertices, faces, groups: int = 12) -> None:
        self.vertices = np.ascontiguousarray(vertices, dtype=np.float64)
        self.faces = np.ascontiguousarray(faces, dtype=np.int64)
        if self.faces.ndim != 2 or self.faces.shape[1] != 3 or len(self.faces) == 0:
            raise ValueError(f"faces must have shape (F, 3) with F >= 1, got {self.faces.shape}")
        self.triangles = self.vertices[self.faces]  # (F, 3, 3)
        self.centroid = self.triangles.mean(1)
        self.size = np.linalg.norm(self.triangles - self.centroid[:, None], axis=2).max(1)
        e1 = self.triangles[:, 1] - self.triangles[:, 0]
        e2 = self.triangles[:, 2] - self.triangles[:, 0]
        n = np.cross(e1, e2)
        self.area = 0.5 * np.linalg.norm(n, axis=1)
        self.normal = n / np.linalg.norm(n, axis=1, keepdims=True).clip(1e-300)
        # size groups on a doubling scale: within a group no triangle is more than twice
        # another's size, so padding a query by the group's largest size costs little
        top = float(self.size.max())
        level = np.floor(np.log2(top / np.maximum(self.size, top * 2.0**-40))).astype(np.int64)
        which = np.minimum(level, groups - 1)
        self._all = cKDTree(self.centroid)
        self._groups = []
        for g in np.unique(which):
            ids = np.nonzero(which == g)[0]
            self._groups.append((ids, cKDTree(self.centroid[ids]), float(self.size[ids].max())))

    def __len__(self) -> int:
        return len(self.faces)

    def ball(self, centers: np.ndarray, radius) -> tuple[np.ndarray, np.ndarray]:
        """Every triangle that may meet the ball of ``radius`` around each center.

        Args:
            centers: ``(Q, 3)`` ball centers.
            radius: ``(Q,)`` or scalar radii.

        Returns:
            ``(query (P,) int64, face (P,) int64)`` pairs; a superset of the
            triangles within ``radius`` (exact bound: centroid distance minus
            triangle size).
        """
        centers = np.asarray(centers, dtype=np.float64)
        radius = np.broadcast_to(np.asarray(radius, dtype=np.float64), (len(centers),))
        qs, fs = [], []
        for ids, tree, size in self._groups:
            res = tree.query_ball_point(centers, radius + size, return_sorted=False, workers=-1)
            lens = np.fromiter(map(len, res), np.int64, len(res))
            total = int(lens.sum())
            if total == 0:
                continue
            qs.append(np.repeat(np.arange(len(centers)), lens))
            fs.append(ids[np.fromiter(itertools.chain.from_iterable(res), np.int64, total)])
        if not qs:
            return np.zeros(0, np.int64), np.zeros(0, np.int64)
        return np.concatenate(qs), np.concatenate(fs)

    def closest(self, points: np.ndarray, chunk: int = 8192) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """Closest point on the mesh to each point (exact).

        A first bound comes from the few nearest centroids of all triangles.
        Then, per size group, only the points where a triangle of the group
        could still be closer (nearest centroid distance minus the group's
        triangle size below the bound) test the ``k`` nearest centroids of
        the group exactly, ``k`` doubling while it can still pay off.
        Memory stays ``O(chunk * k)``.

        Args:
            points: ``(Q, 3)`` query points.

        Returns:
            ``(distance (Q,), closest (Q, 3), face (Q,) int64)``.
        """
        points = np.asarray(points, dtype=np.float64)
        Q = len(points)
        dist = np.full(Q, np.inf)
        near = np.zeros((Q, 3))
        face = np.zeros(Q, np.int64)
        for a in range(0, Q, chunk):  # bounded memory
            p = points[a : a + chunk]
            best = np.full(len(p), np.inf)
            best_pt = np.zeros((len(p), 3))
            best_f = np.zeros(len(p), np.int64)
            k0 = min(4, len(self.faces))
            nb = np.asarray(self._all.query(p, k0)[1]).reshape(len(p), k0)
            self._improve(p, np.arange(len(p)), nb, best, best_pt, best_f)
            for ids, tree, size in self._groups:
                d1 = np.asarray(tree.query(p, 1)[0])
                todo = np.nonzero(d1 - size < best)[0]
                k, done_k = min(8, len(ids)), 0
                while len(todo):  # widen the search only where it can still pay off
                    still = []
                    step = max(1, 1_000_000 // k)  # bounded number of point-triangle pairs
                    for b in range(0, len(todo), step):
                        sub = todo[b : b + step]
                        dk, nb = tree.query(p[sub], k)
                        dk = np.asarray(dk).reshape(len(sub), k)
                        nb = ids[np.asarray(nb).reshape(len(sub), k)[:, done_k:]]
                        self._improve(p, sub, nb, best, best_pt, best_f)
                        still.append(sub[dk[:, -1] - size < best[sub]])
                    if k >= len(ids):
                        break
                    todo = np.concatenate(still)
                    done_k, k = k, min(2 * k, len(ids))
            dist[a : a + chunk] = best
            near[a : a + chunk] = best_pt
            face[a : a + chunk] = best_f
        return dist, near, face

    def _improve(self, p, sub, nb, best, best_pt, best_f) -> None:
        """Test faces ``nb (n, m)`` against points ``p[sub]``; update the bests in place."""
        from trimesh.triangles import closest_point

        m = nb.shape[1]
        if m == 0 or len(sub) == 0:
            return
        pp = np.repeat(p[sub], m, 0)
        cp = closest_point(self.triangles[nb.ravel()], pp)
        d = np.linalg.norm(cp - pp, axis=1).reshape(len(sub), m)
        j = d.argmin(1)
        r = np.arange(len(sub))
        better = d[r, j] < best[sub]
        upd = sub[better]
        best[upd] = d[r, j][better]
        best_pt[upd] = cp.reshape(len(sub), m, 3)[r, j][better]
        best_f[upd] = nb[r, j][better]


@dataclass
class RingHits:
    """Every intersection of the ring rays with the mesh, sorted by ``(ring, ray, t)``.

    Attributes:
        ring: ``(P,) int64`` ring index (into the ``centers`` given).
        ray: ``(P,) int64`` ray index ``j`` in ``[0, W)``.
        t: ``(P,) float64`` distance from the ring's axis point.
        face: ``(P,) int64`` hit triangle.
        exiting: ``(P,) bool`` the ray leaves the surface there (the face
            normal points along the ray).
    """

    ring: np.ndarray
    ray: np.ndarray
    t: np.ndarray
    face: np.ndarray
    exiting: np.ndarray


def _directions(W: int) -> tuple[np.ndarray, np.ndarray]:
    v = 2.0 * np.pi * np.arange(W) / W
    return np.cos(v), np.sin(v)


def cast_rings(
    index: TriangleIndex,
    centers: np.ndarray,
    T: np.ndarray,
    N1: np.ndarray,
    N2: np.ndarray,
    W: int,
    t_max,
    pair_budget: int = 3_000_000,
    progress=None,
) -> RingHits:
    """Cast the ``W`` rays of every ring and return all hits up to ``t_max``.

    Ray ``j`` of ring ``q`` starts at ``centers[q]`` with direction
    ``cos(v_j) N1[q] - sin(v_j) N2[q]``, ``v_j = 2 pi j / W`` (the
    convention of :func:`treegen.data.tubes.tube_surface`).

    Args:
        index: the mesh.
        centers, T, N1, N2: ``(Q, 3)`` ring axis points, plane normals and in-plane frame.
        W: rays per ring.
        t_max: ``(Q,)`` or scalar largest distance searched.
        pair_budget: bound on ring-triangle-ray tests held in memory at once.
        progress: a callable taking the number of rings done, or ``None``.

    Returns:
        :class:`RingHits`, sorted by ring, ray and distance.
    """
    centers = np.asarray(centers, dtype=np.float64)
    Q = len(centers)
    t_max = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (Q,))
    cos_v, sin_v = _directions(W)
    out = []
    # rings per chunk from a first guess of the candidates per ring, refined as we go
    per_ring = 64.0
    a = 0
    while a < Q:
        n = int(max(1, min(Q - a, pair_budget / max(per_ring * W, 1))))
        sl = slice(a, a + n)
        q, f = index.ball(centers[sl], t_max[sl])
        # cheap prune on centroids: the triangle must reach the ring plane
        qa = q + a
        near = np.abs(np.einsum("pc,pc->p", index.centroid[f] - centers[qa], T[qa])) <= index.size[f]
        q, f = q[near], f[near]
        per_ring = max(8.0, len(q) / n)
        out.append(_cast_chunk(index, centers[sl], T[sl], N1[sl], N2[sl], t_max[sl], q, f, cos_v, sin_v, a))
        a += n
        if progress is not None:
            progress(n)
    parts = [np.concatenate(x) for x in zip(*out)] if out else [np.zeros(0)] * 5
    ring, ray, t, face, exiting = parts
    # a ray through a shared edge or vertex meets each of its faces at exactly the same distance (cut
    # points are computed from edges in canonical vertex order): count such a point once per crossing
    # kind, and sort ties by kind, so that the order of the faces cannot change the result
    order = np.lexsort((exiting, t, ray, ring))
    ring, ray, t, face, exiting = (x[order] for x in (ring, ray, t, face, exiting))
    dup = np.zeros(len(t), bool)
    dup[1:] = (ring[1:] == ring[:-1]) & (ray[1:] == ray[:-1]) & (t[1:] == t[:-1]) & (exiting[1:] == exiting[:-1])
    keep = ~dup
    return RingHits(
        ring[keep].astype(np.int64), ray[keep].astype(np.int64), t[keep], face[keep].astype(np.int64), exiting[keep].astype(bool)
    )


def _cast_chunk(index, C, T, N1, N2, t_max, q, f, cos_v, sin_v, offset):
    empty = (np.zeros(0, np.int64), np.zeros(0, np.int64), np.zeros(0), np.zeros(0, np.int64), np.zeros(0, bool))
    if len(q) == 0:
        return empty
    vid = index.faces[f]  # (P, 3)
    rel = index.vertices[vid] - C[q][:, None, :]  # (P, 3, 3)
    sd = np.einsum("pkc,pc->pk", rel, T[q])  # signed distance of each vertex to the ring plane
    side = sd >= 0
    cut = side.any(1) & ~side.all(1)
    if not cut.any():
        return empty
    q, f, vid, rel, sd, side = q[cut], f[cut], vid[cut], rel[cut], sd[cut], side[cut]
    P = len(q)
    # the two edges the plane cuts; each cut point from the edge in canonical (low, high) vertex order
    pts = np.empty((P, 2, 3))
    slot = np.zeros(P, np.int64)
    for a, b in ((0, 1), (1, 2), (2, 0)):
        crosses = side[:, a] != side[:, b]
        lo = np.where(vid[:, a] < vid[:, b], a, b)
        hi = np.where(vid[:, a] < vid[:, b], b, a)
        r = np.arange(P)
        s_lo, s_hi = sd[r, lo], sd[r, hi]
        w = s_lo / np.where(crosses, s_lo - s_hi, 1.0)
        x = rel[r, lo] + w[:, None] * (rel[r, hi] - rel[r, lo])
        idx = np.nonzero(crosses)[0]
        pts[idx, slot[idx].clip(0, 1)] = x[idx]
        slot[idx] += 1
    # 2-D ring coordinates: (X . N1, -X . N2), where ray j points along (cos v_j, sin v_j)
    px = np.einsum("pkc,pc->pk", pts, N1[q])
    py = -np.einsum("pkc,pc->pk", pts, N2[q])
    # rays within the angle the segment subtends (less than pi unless it passes the origin)
    W = len(cos_v)
    ang = np.arctan2(py, px)
    delta = (ang[:, 1] - ang[:, 0] + np.pi) % (2 * np.pi) - np.pi
    lo = np.where(delta >= 0, ang[:, 0], ang[:, 1])
    scale = W / (2 * np.pi)
    j0 = np.ceil(lo * scale - 1e-7).astype(np.int64)
    j1 = np.floor((lo + np.abs(delta)) * scale + 1e-7).astype(np.int64)
    count = (j1 - j0 + 1).clip(0, W)
    pi = np.repeat(np.arange(P), count)
    j = (np.repeat(j0, count) + np.arange(count.sum()) - np.repeat(np.cumsum(count) - count, count)) % W
    p_x, p_y = px[pi, 0], py[pi, 0]
    d_x, d_y = px[pi, 1] - p_x, py[pi, 1] - p_y
    ex, ey = cos_v[j], sin_v[j]
    den = ex * d_y - ey * d_x  # cr(e, d)
    safe = np.where(np.abs(den) > 1e-300, den, np.inf)
    tt = (p_x * d_y - p_y * d_x) / safe  # cr(p, d) / cr(e, d)
    lam = (p_x * ey - p_y * ex) / safe  # cr(p, e) / cr(e, d)
    eps = 1e-9
    ok = (lam >= -eps) & (lam <= 1 + eps) & (tt > 0) & (tt <= t_max[q[pi]]) & np.isfinite(safe)
    pi, j, tt = pi[ok], j[ok], tt[ok]
    dirs = cos_v[j, None] * N1[q[pi]] - sin_v[j, None] * N2[q[pi]]
    exiting = (dirs * index.normal[f[pi]]).sum(1) > 0
    return (q[pi] + offset, j, tt, f[pi], exiting)


def cast_rays(index: TriangleIndex, origins: np.ndarray, directions: np.ndarray, t_max, chunk: int = 4096):
    """All hits of single rays up to ``t_max`` (Moller-Trumbore on the triangles near each ray).

    Args:
        origins: ``(Q, 3)``; directions: ``(Q, 3)`` unit vectors; t_max: ``(Q,)`` or scalar.

    Returns:
        ``(ray (P,) int64, t (P,), face (P,) int64, exiting (P,) bool)`` sorted by ray, then ``t``.
    """
    origins = np.asarray(origins, dtype=np.float64)
    directions = np.asarray(directions, dtype=np.float64)
    Q = len(origins)
    t_max = np.broadcast_to(np.asarray(t_max, dtype=np.float64), (Q,))
    out = []
    for a in range(0, Q, chunk):  # bounded memory
        o, d, tm = origins[a : a + chunk], directions[a : a + chunk], t_max[a : a + chunk]
        q, f = index.ball(o + 0.5 * tm[:, None] * d, 0.5 * tm)
        tri = index.triangles[f]
        e1 = tri[:, 1] - tri[:, 0]
        e2 = tri[:, 2] - tri[:, 0]
        pv = np.cross(d[q], e2)
        det = (e1 * pv).sum(1)
        inv = 1.0 / np.where(np.abs(det) > 1e-300, det, np.inf)
        s = o[q] - tri[:, 0]
        u = (s * pv).sum(1) * inv
        qv = np.cross(s, e1)
        v = (d[q] * qv).sum(1) * inv
        t = (e2 * qv).sum(1) * inv
        eps = 1e-9
        ok = (u >= -eps) & (v >= -eps) & (u + v <= 1 + eps) & (t > 0) & (t <= tm[q]) & (det != 0)
        q, f, t = q[ok], f[ok], t[ok]
        out.append((q + a, t, f, (d[q] * index.normal[f]).sum(1) > 0))
    ray, t, face, exiting = (np.concatenate(x) for x in zip(*out)) if out else (np.zeros(0),) * 4
    order = np.lexsort((t, ray))
    return ray[order].astype(np.int64), t[order], face[order].astype(np.int64), exiting[order].astype(bool)
