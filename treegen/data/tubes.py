"""Branch surfaces from an axis curve and a cross-section profile.

Rings sit in planes normal to the axis, with rotation-minimising frames (the
double-reflection method), and go round clockwise seen from the branch tip
so that ``n = F_u x F_v`` points out of the branch.
"""

from __future__ import annotations

import numpy as np

__all__ = ["rotation_minimizing_frames", "tube_surface"]


def rotation_minimizing_frames(axis: np.ndarray, first_normal: np.ndarray | None = None) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """Tangents and two normals along a polyline.

    Args:
        axis: ``(H, 3)`` points along the curve.
        first_normal: ``(3,)`` vector to orthogonalise into the first normal.

    Returns:
        ``(T, N1, N2)``, each ``(H, 3)``, right-handed (``T x N1 = N2``).
    """
    axis = np.asarray(axis, dtype=np.float64)
    H = axis.shape[0]
    seg = np.diff(axis, axis=0)
    seg /= np.linalg.norm(seg, axis=1, keepdims=True).clip(1e-12)
    T = np.empty((H, 3))
    T[0], T[-1] = seg[0], seg[-1]
    if H > 2:
        mid = seg[:-1] + seg[1:]
        T[1:-1] = mid / np.linalg.norm(mid, axis=1, keepdims=True).clip(1e-12)
    if first_normal is None:
        first_normal = np.array([1.0, 0.0, 0.0]) if abs(T[0, 0]) < 0.9 else np.array([0.0, 1.0, 0.0])
    n = first_normal - T[0] * (first_normal @ T[0])
    n /= np.linalg.norm(n)
    N1 = np.empty((H, 3))
    N1[0] = n
    for i in range(H - 1):  # per ring along one branch: the frame is a recurrence
        v1 = axis[i + 1] - axis[i]
        c1 = v1 @ v1
        r_l = N1[i] - (2.0 / c1) * (v1 @ N1[i]) * v1
        t_l = T[i] - (2.0 / c1) * (v1 @ T[i]) * v1
        v2 = T[i + 1] - t_l
        c2 = v2 @ v2
        N1[i + 1] = r_l - (2.0 / c2) * (v2 @ r_l) * v2 if c2 > 1e-24 else r_l
    N2 = np.cross(T, N1)
    return T, N1, N2


def tube_surface(axis: np.ndarray, radius: np.ndarray, first_normal: np.ndarray | None = None) -> np.ndarray:
    """A branch surface around an axis.

    Args:
        axis: ``(H, 3)`` axis points (ring ``i`` at ``u_i = i / (H - 1)``).
        radius: ``(H, W)`` distance from the axis of each ring point, ``v_j = 2 pi j / W``.
        first_normal: direction of ``v = 0`` at the base.

    Returns:
        ``(H, W, 3)`` surface with outward normals ``F_u x F_v``.
    """
    H, W = radius.shape
    _, N1, N2 = rotation_minimizing_frames(axis, first_normal)
    v = 2.0 * np.pi * np.arange(W) / W
    direction = np.cos(v)[None, :, None] * N1[:, None, :] - np.sin(v)[None, :, None] * N2[:, None, :]
    return axis[:, None, :] + radius[:, :, None] * direction
