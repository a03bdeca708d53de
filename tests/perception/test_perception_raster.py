"""The rasteriser against ray casting through every pixel centre, and on shapes whose depth is known."""

from __future__ import annotations

import numpy as np
import open3d as o3d
import pytest
import trimesh
from perception_scenes import CAMERA, MESHES

from perception import raster
from perception.geometry import se3_exp, transform_points

MESH_FILES = ("blank_100x100x5.stl", "l_bracket_80x50x40.stl", "chamfered_plate_80x60x4.stl")
# open3d casts in float32: at 350-800 mm its depths are good to ~1e-4 mm, more at grazing incidence
RAY_CAST_TOL_MM = 5e-3


@pytest.fixture(scope="module", params=MESH_FILES)
def mesh(request):
    return trimesh.load(MESHES / request.param, force="mesh")


def _window(vertices_camera: np.ndarray, margin: int = 3) -> tuple[int, int, tuple[int, int]]:
    u = CAMERA.fx * vertices_camera[:, 0] / vertices_camera[:, 2] + CAMERA.cx
    v = CAMERA.fy * vertices_camera[:, 1] / vertices_camera[:, 2] + CAMERA.cy
    u0, v0 = int(np.floor(u.min())) - margin, int(np.floor(v.min())) - margin
    return u0, v0, (int(np.ceil(v.max())) - v0 + margin + 1, int(np.ceil(u.max())) - u0 + margin + 1)


def _ray_cast(mesh: trimesh.Trimesh, vertices_camera: np.ndarray, u0: int, v0: int, shape) -> tuple[np.ndarray, np.ndarray]:
    """Depth and unit normal (camera frame) seen through every pixel centre of the window."""
    scene = o3d.t.geometry.RaycastingScene()
    scene.add_triangles(o3d.core.Tensor(vertices_camera.astype(np.float32)),
                        o3d.core.Tensor(np.asarray(mesh.faces, dtype=np.uint32)))
    h, w = shape
    vv, uu = np.mgrid[v0 : v0 + h, u0 : u0 + w]
    rays = np.zeros((h * w, 6), dtype=np.float32)
    rays[:, 3] = (uu.ravel() - CAMERA.cx) / CAMERA.fx
    rays[:, 4] = (vv.ravel() - CAMERA.cy) / CAMERA.fy
    rays[:, 5] = 1.0
    hit = scene.cast_rays(o3d.core.Tensor(rays))
    return hit["t_hit"].numpy().reshape(h, w).astype(np.float64), hit["primitive_normals"].numpy().reshape(h, w, 3)


def _random_view(rng: np.random.Generator) -> np.ndarray:
    T = se3_exp(np.r_[rng.normal(size=3) * 1.5, 0.0, 0.0, 0.0])
    T[:3, 3] = [rng.uniform(-250, 250), rng.uniform(-200, 200), rng.uniform(350, 800)]
    return T


def _beside_a_depth_step(depth: np.ndarray, where: np.ndarray, step_mm: float = 1.0) -> np.ndarray:
    """Which of the `where` pixels have a 4-neighbour more than step_mm nearer or farther (or missed)."""
    d = np.pad(np.where(np.isfinite(depth), depth, 1e9), 1, mode="edge")
    centre = d[1:-1, 1:-1]
    jumps = [np.abs(d[1 + dv : d.shape[0] - 1 + dv, 1 + du : d.shape[1] - 1 + du] - centre) > step_mm
             for dv, du in ((-1, 0), (1, 0), (0, -1), (0, 1))]
    return where & np.logical_or.reduce(jumps)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rasterised_depth_is_the_ray_cast_depth(mesh, seed):
    """Over random views (turned every way, partly out of the image) the rasteriser hits the pixels
    ray casting hits, at its depth. Where they differ at all it is a pixel centre on an outline,
    within float32's reach of the edge, where either answer is right."""
    rng = np.random.default_rng(seed)
    hits = differing = 0
    for _ in range(12):
        T = _random_view(rng)
        vc = transform_points(T, mesh.vertices)
        u0, v0, shape = _window(vc)
        depth, seen = raster.rasterize(vc, mesh.faces, CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy, u0, v0, shape)
        ref, _ = _ray_cast(mesh, vc, u0, v0, shape)
        assert np.array_equal(np.isfinite(depth), seen >= 0)
        both = np.isfinite(depth) & np.isfinite(ref)
        off = (np.isfinite(depth) != np.isfinite(ref)) | (both & (np.abs(depth - np.where(both, ref, 0.0)) > RAY_CAST_TOL_MM))
        assert np.all((_beside_a_depth_step(ref, off) | _beside_a_depth_step(depth, off))[off])
        hits += int(np.isfinite(ref).sum())
        differing += int(off.sum())
    assert hits > 20000
    assert differing <= 1e-4 * hits


def test_incidence_normals_are_those_of_the_triangle_hit(mesh):
    rng = np.random.default_rng(5)
    T = _random_view(rng)
    vc = transform_points(T, mesh.vertices)
    u0, v0, shape = _window(vc)
    depth, seen = raster.rasterize(vc, mesh.faces, CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy, u0, v0, shape)
    ref, ref_normals = _ray_cast(mesh, vc, u0, v0, shape)
    same = np.isfinite(depth) & np.isfinite(ref) & (np.abs(depth - np.where(np.isfinite(ref), ref, 0.0)) < RAY_CAST_TOL_MM)
    same &= ~_beside_a_depth_step(ref, same)  # (an edge shared by two faces: either normal)
    assert same.sum() > 500
    normals = (mesh.face_normals @ T[:3, :3].T)[seen[same]]  # (camera frame)
    np.testing.assert_allclose(np.abs(np.einsum("ij,ij->i", normals, ref_normals[same])), 1.0, atol=1e-4)


def _square(z_of, half_mm: float = 20.0, centre=(0.0, 0.0)) -> tuple[np.ndarray, np.ndarray]:
    """Two triangles of a square (camera frame), corner heights z_of(x, y)."""
    cx, cy = centre
    xy = np.array([[cx - half_mm, cy - half_mm], [cx + half_mm, cy - half_mm],
                   [cx + half_mm, cy + half_mm], [cx - half_mm, cy + half_mm]])
    vertices = np.array([[x, y, z_of(x, y)] for x, y in xy])
    return vertices, np.array([[0, 1, 2], [0, 2, 3]])


def test_a_tilted_plane_is_rendered_at_the_depth_of_each_pixels_ray():
    """z = 500 + 0.3 x - 0.2 y: a ray (x', y', 1) t meets it at t = 500 / (1 - 0.3 x' + 0.2 y')."""
    vertices, tris = _square(lambda x, y: 500.0 + 0.3 * x - 0.2 * y)
    u0, v0, shape = _window(vertices)
    depth, _ = raster.rasterize(vertices, tris, CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy, u0, v0, shape)
    vv, uu = np.nonzero(np.isfinite(depth))
    assert len(vv) > 1000
    x = (uu + u0 - CAMERA.cx) / CAMERA.fx
    y = (vv + v0 - CAMERA.cy) / CAMERA.fy
    np.testing.assert_allclose(depth[vv, uu], 500.0 / (1.0 - 0.3 * x + 0.2 * y), rtol=1e-12)


def test_pixel_centres_on_the_edge_two_triangles_share_are_hit():
    """A square whose diagonal runs through pixel centres (at z = 550 mm, a pixel is 0.5 mm): no
    crack along the diagonal, every centre inside the square is hit, none outside."""
    z = 550.0
    vertices, tris = _square(lambda x, y: z, half_mm=10.0)
    u0, v0, shape = _window(vertices)
    depth, _ = raster.rasterize(vertices, tris, CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy, u0, v0, shape)
    vv, uu = np.mgrid[v0 : v0 + shape[0], u0 : u0 + shape[1]]
    x = (uu - CAMERA.cx) / CAMERA.fx * z
    y = (vv - CAMERA.cy) / CAMERA.fy * z
    inside = (np.abs(x) < 10.0 - 1e-6) & (np.abs(y) < 10.0 - 1e-6)
    outside = (np.abs(x) > 10.0 + 1e-6) | (np.abs(y) > 10.0 + 1e-6)
    on_diagonal = inside & (np.abs(x - y) < 1e-9)
    assert on_diagonal.sum() >= 30
    assert np.all(np.isfinite(depth[inside]))
    assert not np.any(np.isfinite(depth[outside]))


def test_the_nearer_of_two_overlapping_surfaces_is_seen():
    """A square at 500 mm in front of a larger one at 520, in either order of the triangles."""
    near, tris = _square(lambda x, y: 500.0, half_mm=10.1)  # (no pixel centre on its outline)
    far, _ = _square(lambda x, y: 520.0, half_mm=15.0, centre=(5.0, 0.0))
    vertices = np.vstack([far, near])
    u0, v0, shape = _window(vertices)
    vv, uu = np.mgrid[v0 : v0 + shape[0], u0 : u0 + shape[1]]
    xn, yn = (uu - CAMERA.cx) / CAMERA.fx, (vv - CAMERA.cy) / CAMERA.fy
    in_near = (np.abs(xn * 500.0) < 10.1) & (np.abs(yn * 500.0) < 10.1)
    in_far = (np.abs(xn * 520.0 - 5.0) < 15.0 - 1e-6) & (np.abs(yn * 520.0) < 15.0 - 1e-6)
    assert in_near.sum() > 1000 and (in_far & ~in_near).sum() > 500
    for order in (np.vstack([tris, tris + 4]), np.vstack([tris + 4, tris])):
        depth, _ = raster.rasterize(vertices, order, CAMERA.fx, CAMERA.fy, CAMERA.cx, CAMERA.cy, u0, v0, shape)
        np.testing.assert_allclose(depth[in_near], 500.0, rtol=1e-12)
        np.testing.assert_allclose(depth[in_far & ~in_near], 520.0, rtol=1e-12)
