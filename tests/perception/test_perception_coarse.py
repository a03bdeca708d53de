"""The yaw search's height raster lookups."""

from __future__ import annotations

import numpy as np
import pytest

from perception.coarse import _HeightRaster


def _reference_hit_share(raster: _HeightRaster, points, thetas, centre_from, centre_to, gate_z) -> np.ndarray:
    """The lookup written as the definition: each point turned by theta about centre_from and moved
    onto centre_to lands in a cell; it hits if its height lies within gate_z of the cell's lowest
    and highest top (the raster dilated by a cell). Off the raster it misses."""
    to = np.broadcast_to(np.asarray(centre_to, dtype=np.float64).reshape(-1, 2), (len(thetas), 2))
    out = []
    for theta, (tx, ty) in zip(thetas, to, strict=True):
        c, s = np.cos(theta), np.sin(theta)
        x, y = points[:, 0] - centre_from[0], points[:, 1] - centre_from[1]
        i = np.floor(((c * x - s * y + tx) - raster.origin[0]) / raster.cell).astype(int)
        j = np.floor(((s * x + c * y + ty) - raster.origin[1]) / raster.cell).astype(int)
        on = (i >= 0) & (i < raster.top.shape[0]) & (j >= 0) & (j < raster.top.shape[1])
        hit = np.zeros(len(points), dtype=bool)
        top, low = raster.top[i[on], j[on]], raster.low[i[on], j[on]]
        z = points[on, 2]
        hit[on] = (z <= top + gate_z) & (z >= low - gate_z)
        out.append(hit.mean())
    return np.array(out)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hit_share_is_the_share_of_points_landing_on_the_surface(seed):
    rng = np.random.default_rng(seed)
    # a stepped part: a 60 x 40 plate 5 mm high with a 20 mm wall along one side
    xy = rng.uniform([0.0, 0.0], [60.0, 40.0], (3000, 2))
    z = np.where(xy[:, 0] > 50.0, 20.0, 5.0) + rng.normal(0.0, 0.2, len(xy))
    raster = _HeightRaster(np.column_stack([xy, z]), 1.5)
    # scene points: the part turned by -a about its centre, and as much clutter about it
    a, centre = rng.uniform(-np.pi, np.pi), np.array([30.0, 20.0])
    R = np.array([[np.cos(a), np.sin(a)], [-np.sin(a), np.cos(a)]])
    part = np.column_stack([(xy[:1000] - centre) @ R.T + centre, z[:1000]])
    clutter = np.column_stack([rng.uniform(-40.0, 100.0, (1000, 2)), rng.uniform(0.0, 25.0, 1000)])
    points = np.vstack([part, clutter])
    thetas = np.r_[a, rng.uniform(-np.pi, np.pi, 23)]
    for to in (centre, centre + rng.normal(0.0, 3.0, (len(thetas), 2))):  # one centre, one per yaw
        got = raster.hit_share(points, thetas, centre, to, 1.0)
        expected = _reference_hit_share(raster, points, thetas, centre, to, 1.0)
        np.testing.assert_array_equal(got, expected)
        assert got.min() < 0.4
    assert got[0] > 0.4 and raster.hit_share(points, thetas[:1], centre, centre, 1.0)[0] > 0.49
