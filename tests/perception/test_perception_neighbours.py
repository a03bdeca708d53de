"""The radius grid's nearest neighbours against scipy's cKDTree, on random clouds (with duplicate
points and queries far outside) and on the silhouettes the fine fit matches outlines to."""

from __future__ import annotations

import numpy as np
import pytest
from scipy.spatial import cKDTree

from perception import neighbours
from perception.fine import silhouette_edges


def _assert_as_kdtree(points, queries, radius, grid_radius):
    dist, index = neighbours.nearest_within(neighbours.radius_grid(points, grid_radius), queries, radius)
    d0, j0 = cKDTree(points).query(queries, distance_upper_bound=radius)
    found = np.isfinite(d0)
    assert np.array_equal(np.isfinite(dist), found)
    np.testing.assert_allclose(dist[found], d0[found], rtol=0, atol=1e-12)
    assert np.all(index[~found] == len(points))
    # of points equally near either may be returned: the distances agree, and where the indices
    # differ the two points are the same distance away
    differ = found & (index != j0)
    np.testing.assert_allclose(np.linalg.norm(points[index[differ]] - queries[differ], axis=1), d0[differ],
                               rtol=0, atol=1e-12)
    return found.mean()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_nearest_within_a_radius_is_the_kd_trees(seed):
    rng = np.random.default_rng(seed)
    shares = []
    for trial in range(40):
        n = int(rng.integers(1, 3000))
        points = rng.uniform(-60.0, 60.0, (n, 3)) * rng.uniform(0.05, 1.0, 3)  # flat boxes too
        if trial % 3 == 0:
            points = np.repeat(points[: n // 2 + 1], 2, axis=0)  # every point twice: ties
        queries = points[rng.integers(0, len(points), 2000)] + rng.normal(0.0, 2.0, (2000, 3))
        queries[:50] += 500.0  # far outside the grid
        radius = float(rng.uniform(0.5, 8.0))
        shares.append(_assert_as_kdtree(points, queries, radius, radius * rng.uniform(1.0, 2.0)))
    assert 0.2 < np.mean(shares) < 0.99, "precondition: queries both within and beyond the radius"


def test_a_grid_too_fine_for_its_table_widens_its_cells_and_still_answers_exactly():
    rng = np.random.default_rng(3)
    points = rng.uniform(0.0, 2000.0, (500, 3))  # 0.1 mm cells over 2 m would be 8e12 of them
    grid = neighbours.radius_grid(points, 0.1)
    assert grid.cell_mm > 0.1 and int(np.prod(grid.shape)) <= neighbours.MAX_CELLS
    queries = points + rng.normal(0.0, 0.06, points.shape)
    _assert_as_kdtree(points, queries, 0.1, 0.1)


def test_an_empty_grid_finds_nothing_and_a_radius_beyond_its_cells_is_refused():
    dist, index = neighbours.nearest_within(neighbours.radius_grid(np.zeros((0, 3)), 2.0), np.ones((4, 3)), 2.0)
    assert np.all(np.isinf(dist)) and np.all(index == 0)
    grid = neighbours.radius_grid(np.zeros((3, 3)), 2.0)
    with pytest.raises(ValueError, match="beyond the grid"):
        neighbours.nearest_within(grid, np.zeros((1, 3)), 4.0)


@pytest.mark.parametrize("seed", [0, 1])
def test_outline_points_find_the_silhouette_samples_the_kd_tree_finds(models, seed):
    rng = np.random.default_rng(seed)
    for model in models.values():
        for _ in range(10):
            cam = np.r_[rng.normal(0.0, 80.0, 2), 600.0]
            e, _, _ = silhouette_edges(model, cam)
            queries = e[rng.integers(0, len(e), 1500)] + rng.normal(0.0, 1.5, (1500, 3))
            for gate in (4.0, 2.0, 1.0):
                _assert_as_kdtree(e, queries, gate, 4.0)
