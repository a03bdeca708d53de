"""Model library: sampling, symmetry, stable poses, and the on-disk cache."""

from __future__ import annotations

import shutil
from dataclasses import replace

import numpy as np
import open3d as o3d
import pytest
import trimesh
from perception_scenes import BLANK, BRACKET

from perception import closest
from perception.geometry import rotation_angle
from perception.models import closest_grid, load_model, mesh_scene

ARRAYS = ("points", "normals", "coarse_points", "coarse_fpfh", "edge_points", "vertices")


def test_second_load_hits_the_cache_with_the_same_arrays(tmp_path):
    first = load_model(BLANK, tmp_path)
    second = load_model(BLANK, tmp_path)
    assert first.source == "built" and second.source == "cache"
    assert len(list(tmp_path.glob("*.npz"))) == 1
    for name in ARRAYS:
        assert np.array_equal(getattr(first, name), getattr(second, name))
    assert first.mesh_hash == second.mesh_hash
    assert len(second.symmetry_group) == 8
    assert all(np.allclose(a, b) for a, b in zip(first.stable_poses, second.stable_poses, strict=True))
    assert not second.points.flags.writeable  # shared models cannot be changed by accident


def test_changed_mesh_or_parameters_invalidate_the_cache(tmp_path):
    mesh_path = tmp_path / "part.stl"
    shutil.copy(BRACKET.mesh_path, mesh_path)
    spec = replace(BRACKET, mesh_path=mesh_path)
    cache = tmp_path / "cache"
    a = load_model(spec, cache)
    mesh = trimesh.load(mesh_path, force="mesh")
    mesh.apply_scale(1.01)
    mesh.export(mesh_path)
    b = load_model(spec, cache)
    assert b.source == "built" and b.mesh_hash != a.mesh_hash
    assert b.diameter == pytest.approx(1.01 * a.diameter, rel=1e-5)
    c = load_model(replace(spec, coarse_voxel_mm=4.0), cache)
    assert c.source == "built" and c.mesh_hash != b.mesh_hash
    assert load_model(spec, cache).source == "cache"
    assert len(list(cache.glob("*.npz"))) == 3


def test_a_closest_point_grid_of_another_reach_is_not_read_from_the_cache(tmp_path, monkeypatch):
    first = load_model(BRACKET, tmp_path)
    monkeypatch.setattr(closest, "GRID_REACH_MM", closest.GRID_REACH_MM + 2.0)
    wider = load_model(BRACKET, tmp_path)
    assert wider.source == "built" and wider.mesh_hash != first.mesh_hash
    assert closest_grid(wider).reach_mm == closest_grid(first).reach_mm + 2.0


def test_unreadable_cache_is_rebuilt(tmp_path):
    load_model(BRACKET, tmp_path)
    (path,) = tmp_path.glob("*.npz")
    path.write_bytes(b"not an npz")
    again = load_model(BRACKET, tmp_path)
    assert again.source == "built"
    assert load_model(BRACKET, tmp_path).source == "cache"


def test_samples_lie_on_the_mesh_with_its_normals(models):
    for model in models.values():
        d = mesh_scene(model).compute_distance(o3d.core.Tensor(model.points.astype(np.float32))).numpy()
        assert np.max(d) < 5e-3  # float32 raycasting scene
        assert np.allclose(np.linalg.norm(model.normals, axis=1), 1.0)
        # fine samples about fine_voxel_mm apart, coarse ones about coarse_voxel_mm
        assert len(model.points) > 3 * len(model.coarse_points)
        assert model.coarse_fpfh.shape == (len(model.coarse_points), 33)
        assert len(model.edge_points) > 1000


def test_symmetry_and_stable_poses(models):
    blank, bracket = models[BLANK.name], models[BRACKET.name]
    assert len(blank.symmetry_group) == 8 and len(bracket.symmetry_group) == 1
    assert blank.diameter == pytest.approx(np.sqrt(2 * 100.0**2 + 5.0**2))
    # the bracket's most probable resting pose is on its base: no rotation, the base at z = 0
    T = bracket.stable_poses[0]
    assert rotation_angle(T[:3, :3]) < 1e-9 and abs(T[2, 3]) < 1e-9
    # the blank rests on either face, one pose under its symmetry
    assert len(blank.stable_poses) == 1
    assert abs(abs(blank.stable_poses[0][2, 2]) - 1.0) < 1e-9 and abs(blank.stable_poses[0][2, 3] - 2.5) < 1e-9
