import numpy as np
import pytest
import torch
import trimesh
from trimesh.triangles import closest_point

import treegen
from treegen.io.mesh import tree_to_mesh
from treegen.io.raycast import TriangleIndex, cast_rays, cast_rings
from treegen.metrics import representation_error, surface_distance


def square(z: float, size: float = 1.0) -> trimesh.Trimesh:
    v = np.array([[0, 0, z], [size, 0, z], [size, size, z], [0, size, z]], float)
    return trimesh.Trimesh(v, [[0, 1, 2], [0, 2, 3]], process=False)


def test_parallel_squares_are_their_offset_apart():
    d = surface_distance(square(0.0), square(0.3), samples=2000)
    for key in ("mean", "max", "mean_a_to_b", "mean_b_to_a", "max_a_to_b", "max_b_to_a", "rms"):
        assert d[key] == pytest.approx(0.3, abs=1e-12)


def test_a_mesh_is_at_zero_distance_from_itself_and_distances_are_rigid_invariant():
    mesh = trimesh.creation.icosphere(2)
    assert surface_distance(mesh, mesh, samples=3000)["max"] < 1e-12
    other = trimesh.creation.box(extents=(1.5, 1.2, 1.0))
    d0 = surface_distance(mesh, other, samples=3000)
    move = trimesh.transformations.rotation_matrix(0.7, [1, 2, 3])
    move[:3, 3] = [5.0, -2.0, 1.0]
    d1 = surface_distance(mesh.copy().apply_transform(move), other.copy().apply_transform(move), samples=3000)
    for key in d0:
        assert d1[key] == pytest.approx(d0[key], rel=1e-9, abs=1e-12)


def test_concentric_spheres_directed_distances():
    inner = trimesh.creation.icosphere(4, radius=1.0)
    outer = trimesh.creation.icosphere(4, radius=1.2)
    d = surface_distance(inner, outer, samples=4000)
    # flat facets sit slightly inside their sphere: the gap is 0.2 up to the facet sag
    sag = 1.2 * (1 - np.cos(np.deg2rad(2.0)))
    assert 0.2 - sag < d["mean"] < 0.2 + sag


def test_representation_error_is_relative_to_the_mesh_size():
    tree = treegen.example_tree(depth=2, grid=(12, 12), dtype=torch.float64)
    mesh = tree_to_mesh(tree)
    e = representation_error(mesh, tree, samples=2000)
    assert e["max"] < 1e-9  # a tree represents its own mesh exactly
    bumped = tree.with_points(tree.points * 1.0)
    bumped.points[0, 0] += torch.tensor([0.01, 0.0, 0.0], dtype=torch.float64)
    e1 = representation_error(mesh, bumped, samples=2000)
    big = tree.with_points(tree.points * 3.0)
    big.points[0, 0] += torch.tensor([0.03, 0.0, 0.0], dtype=torch.float64)
    e3 = representation_error(tree_to_mesh(tree.with_points(tree.points * 3.0)), big, samples=2000)
    assert e1["diagonal"] * 3 == pytest.approx(e3["diagonal"])
    assert e3["mean"] == pytest.approx(e1["mean"], rel=1e-6)
    assert e1["max"] <= 0.01 / e1["diagonal"] * (1 + 1e-9)


def test_metric_errors():
    with pytest.raises(ValueError, match="samples must be >= 1, got 0"):
        surface_distance(square(0), square(1), samples=0)
    with pytest.raises(TypeError, match="tree must be a TreeBatch, got Trimesh"):
        representation_error(square(0), square(1))


def brute_first_hits(tri, o, d, t_max):
    e1, e2 = tri[:, 1] - tri[:, 0], tri[:, 2] - tri[:, 0]
    p = np.cross(d, e2)
    det = (e1 * p).sum(1)
    s = o - tri[:, 0]
    u = (s * p).sum(1) / det
    q = np.cross(s, e1)
    v = (d * q).sum(1) / det
    t = (e2 * q).sum(1) / det
    ok = (u >= 0) & (v >= 0) & (u + v <= 1) & (t > 0) & (t <= t_max)
    return np.sort(t[ok])


def test_ring_and_single_ray_casting_match_a_brute_force_test():
    mesh = trimesh.util.concatenate([trimesh.creation.icosphere(3), trimesh.creation.box().apply_translation([0.4, 0.2, 0.0])])
    index = TriangleIndex(mesh.vertices, mesh.faces)
    rng = np.random.default_rng(0)
    Q, W = 40, 12
    C = rng.normal(size=(Q, 3)) * 0.4
    T = rng.normal(size=(Q, 3))
    T /= np.linalg.norm(T, axis=1, keepdims=True)
    N1 = np.cross(T, [0.3, 0.5, 0.8])
    N1 /= np.linalg.norm(N1, axis=1, keepdims=True)
    N2 = np.cross(T, N1)
    hits = cast_rings(index, C, T, N1, N2, W, 3.0)
    v = 2 * np.pi * np.arange(W) / W
    for q in range(Q):
        for j in range(W):
            d = np.cos(v[j]) * N1[q] - np.sin(v[j]) * N2[q]
            mine = hits.t[(hits.ring == q) & (hits.ray == j)]
            np.testing.assert_allclose(mine, brute_first_hits(mesh.triangles, C[q], d, 3.0), atol=1e-12)
    dirs = rng.normal(size=(Q, 3))
    dirs /= np.linalg.norm(dirs, axis=1, keepdims=True)
    ray, t, _, _ = cast_rays(index, C, dirs, 3.0)
    for q in range(Q):
        np.testing.assert_allclose(t[ray == q], brute_first_hits(mesh.triangles, C[q], dirs[q], 3.0), atol=1e-12)


def test_closest_points_are_exact():
    mesh = trimesh.util.concatenate(
        [trimesh.creation.icosphere(2), trimesh.creation.box(extents=(30, 0.2, 30)).apply_translation([0, 3, 0])]
    )
    index = TriangleIndex(mesh.vertices, mesh.faces)
    P = np.random.default_rng(1).normal(size=(300, 3)) * 4
    dist, near, face = index.closest(P)
    tri = mesh.triangles
    brute = np.array([np.linalg.norm(closest_point(tri, np.repeat(p[None], len(tri), 0)) - p, axis=1).min() for p in P])
    np.testing.assert_allclose(dist, brute, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(near - P, axis=1), dist, atol=1e-12)
    np.testing.assert_allclose(np.linalg.norm(closest_point(tri[face], P) - P, axis=1), dist, atol=1e-12)
