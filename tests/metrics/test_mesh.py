"""The Delaunay + visibility mesher on shapes with a known surface."""
from __future__ import annotations

import numpy as np
import pytest

from drivepose_metrics.mesh import boundary_edge_fraction, build_mesh, point_to_mesh_distance


def box_surface(rng, n: int, lo=(-5.0, -4.0, 0.0), hi=(5.0, 4.0, 3.0)) -> np.ndarray:
    """Points uniformly on the six faces of an axis-aligned box."""
    lo, hi = np.asarray(lo), np.asarray(hi)
    p = rng.uniform(lo, hi, (n, 3))
    axis = rng.integers(0, 3, n)
    side = rng.integers(0, 2, n)
    p[np.arange(n), axis] = np.where(side == 1, hi[axis], lo[axis])
    return p


def observations(rng, points: np.ndarray, cameras: np.ndarray, per_point: int = 3):
    obs_point = np.repeat(np.arange(len(points)), per_point)
    obs_camera = rng.integers(0, len(cameras), len(obs_point))
    return obs_point, cameras[obs_camera]


@pytest.mark.parametrize("labelling", ["graphcut", "carving"])
def test_a_room_seen_from_inside_meshes_its_walls(labelling):
    """Cameras inside a box see its walls: every wall lies on the convex hull (the road under a car is like that),
    so the surface is the boundary between the free inside and the infinite cells."""
    rng = np.random.default_rng(0)
    walls = box_surface(rng, 1500)
    cameras = rng.uniform([-2, -1, 1], [2, 1, 2], (6, 3))
    mesh = build_mesh(walls, *observations(rng, walls, cameras), labelling=labelling)
    assert boundary_edge_fraction(mesh.triangles) == 0.0  # closed
    d = point_to_mesh_distance(mesh, box_surface(rng, 2000))
    assert np.median(d) < 0.01
    # graph cut: the hull of the samples (chamfered edges); carving leaves tetrahedra no line crossed occupied
    assert np.percentile(d, 90) < (0.01 if labelling == "graphcut" else 0.15)
    # no surface inside the room: the cameras are at least 1 m from every wall, floor and ceiling
    assert point_to_mesh_distance(mesh, cameras).min() > 0.95


def test_an_object_seen_from_outside_is_a_closed_surface():
    """Cameras around a noisy sphere: the inside is never crossed, the mesh is the sphere."""
    rng = np.random.default_rng(1)
    v = rng.normal(size=(1200, 3))
    sphere = 2.0 * v / np.linalg.norm(v, axis=1, keepdims=True)
    ring = np.linspace(0, 2 * np.pi, 12, endpoint=False)
    cameras = np.stack([8 * np.cos(ring), 8 * np.sin(ring), 3 * np.sin(3 * ring)], axis=1)
    cameras = np.r_[cameras, [[0.0, 0.0, 8.0], [0.0, 0.0, -8.0]]]  # every part of the sphere is seen
    obs_point, obs_centre = [], []
    for i, p in enumerate(sphere):  # each point seen by the cameras in front of it
        facing = np.flatnonzero((cameras - p) @ p > 0)
        obs_point += [i] * len(facing)
        obs_centre += list(cameras[facing])
    mesh = build_mesh(sphere, np.array(obs_point), np.array(obs_centre))
    assert boundary_edge_fraction(mesh.triangles) == 0.0
    r = np.linalg.norm(mesh.vertices, axis=1)
    assert np.allclose(r, 2.0)
    probe = rng.normal(size=(500, 3))
    d = point_to_mesh_distance(mesh, 2.0 * probe / np.linalg.norm(probe, axis=1, keepdims=True))
    assert np.median(d) < 0.05
    # nothing inside: a point at the centre is about a radius away from the surface
    assert point_to_mesh_distance(mesh, np.zeros((1, 3)))[0] > 1.8


def test_too_few_points_is_a_value_error():
    with pytest.raises(ValueError, match="need 5"):
        build_mesh(np.zeros((3, 3)), np.array([0]), np.ones((1, 3)))
    flat = np.c_[np.random.default_rng(0).uniform(size=(20, 2)), np.zeros(20)]
    with pytest.raises(ValueError, match="Delaunay"):
        build_mesh(flat, np.arange(20), np.tile([0.0, 0.0, 1.0], (20, 1)))
