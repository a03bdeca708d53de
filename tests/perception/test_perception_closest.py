"""The closest-point grid against a brute-force search over every triangle of the mesh."""

from __future__ import annotations

import numpy as np
import pytest
import trimesh
from perception_scenes import MESHES

from perception import closest
from perception.models import CLOSEST_PREFIX

MESH_FILES = ("blank_100x100x5.stl", "l_bracket_80x50x40.stl", "chamfered_plate_80x60x4.stl")


@pytest.fixture(scope="module", params=MESH_FILES)
def mesh_and_grid(request):
    mesh = trimesh.load(MESHES / request.param, force="mesh")
    return mesh, closest.build(mesh.vertices, mesh.faces)


def _brute_force(mesh: trimesh.Trimesh, points: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N,) distance to the mesh and (N, F) distance to each triangle, by trimesh's own routine."""
    tri = mesh.triangles
    q = np.repeat(points, len(tri), axis=0)
    on = trimesh.triangles.closest_point(np.tile(tri, (len(points), 1, 1)), q)
    per_triangle = np.linalg.norm(on - q, axis=1).reshape(len(points), len(tri))
    return per_triangle.min(axis=1), per_triangle


def _queries(mesh: trimesh.Trimesh, rng: np.random.Generator, n: int) -> np.ndarray:
    """Points scattered about the surface and about the vertices (edges and corners, where the
    closest face changes), out to 8 mm."""
    on_surface, _ = trimesh.sample.sample_surface(mesh, n // 2, seed=int(rng.integers(1 << 30)))
    corners = mesh.vertices[rng.integers(0, len(mesh.vertices), n - n // 2)]
    points = np.vstack([on_surface, corners])
    return points + rng.normal(0.0, 1.0, points.shape) * rng.choice([0.05, 0.5, 3.0], (len(points), 1))


@pytest.mark.parametrize("seed", [0, 1])
def test_closest_points_are_those_of_a_brute_force_search(mesh_and_grid, seed):
    mesh, grid = mesh_and_grid
    points = _queries(mesh, np.random.default_rng(seed), 300)
    where, normals, d = closest.closest_points(grid, points)
    d_true, per_triangle = _brute_force(mesh, points)
    near = d_true < grid.reach_mm
    assert near.sum() > 250
    np.testing.assert_allclose(d[near], d_true[near], atol=1e-9)
    np.testing.assert_allclose(np.linalg.norm(points - where, axis=1)[near], d_true[near], atol=1e-9)
    # the normal is that of a triangle the closest point lies on (one of them, on an edge)
    tied = per_triangle <= d_true[:, None] + 1e-9
    normal_of_a_tied_face = np.array(
        [np.max(mesh.face_normals[tied[i]] @ normals[i]) for i in np.flatnonzero(near)]
    )
    assert np.all(normal_of_a_tied_face > 1.0 - 1e-9)


def test_points_beyond_the_reach_have_no_closest_point(mesh_and_grid):
    mesh, grid = mesh_and_grid
    rng = np.random.default_rng(3)
    directions = rng.normal(size=(200, 3))
    directions /= np.linalg.norm(directions, axis=1, keepdims=True)
    half_diagonal = 0.5 * np.sqrt(3.0) * grid.voxel_mm
    far = mesh.bounding_box.centroid + directions * (0.5 * np.linalg.norm(mesh.extents) + grid.reach_mm + 2 * half_diagonal)
    where, normals, d = closest.closest_points(grid, np.vstack([far, [[np.nan, 0.0, 0.0]]]))
    assert np.all(np.isinf(d)) and np.all(np.isnan(where)) and np.all(np.isnan(normals))


def test_most_points_on_a_face_are_answered_by_the_plane_of_the_face(mesh_and_grid):
    """The speed of the grid: over a planar face a voxel lists the face's plane, not its slivers."""
    mesh, grid = mesh_and_grid
    points, _ = trimesh.sample.sample_surface(mesh, 2000, seed=5)
    keys = np.floor((points - grid.origin) / grid.voxel_mm).astype(np.int64)
    voxel = (keys[:, 0] * grid.shape[1] + keys[:, 1]) * grid.shape[2] + keys[:, 2]
    first_entry = grid.entries[grid.start[voxel]]
    assert np.mean(first_entry < 0) > 0.5


def test_the_grid_survives_the_model_cache_as_arrays(mesh_and_grid):
    _, grid = mesh_and_grid
    again = closest.ClosestPointGrid.from_arrays(grid.arrays(CLOSEST_PREFIX), CLOSEST_PREFIX)
    points = np.random.default_rng(4).uniform(grid.origin, grid.origin + grid.shape * grid.voxel_mm, (500, 3))
    for a, b in zip(closest.closest_points(grid, points), closest.closest_points(again, points), strict=True):
        np.testing.assert_array_equal(a, b)
