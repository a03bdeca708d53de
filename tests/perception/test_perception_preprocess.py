"""Preprocessing stages, each on a small synthetic input."""

from __future__ import annotations

import numpy as np
import pytest
from perception_scenes import (
    BRACKET,
    CAMERA,
    DEMO_PARAMS,
    T_BASE_CAMERA,
    demo_scene,
    part_object,
    resting_pose,
)
from scipy import ndimage
from scipy.spatial import cKDTree

from perception import preprocess
from perception.detect import segment_scene
from perception.fine import silhouette_edges
from perception.geometry import invert, transform_points
from perception.types import Plane

BELT = Plane(np.array([0.0, 0.0, 1.0]), 0.0)


def grid(x0, x1, y0, y1, z, step=1.0):
    x, y = np.meshgrid(np.arange(x0, x1, step), np.arange(y0, y1, step))
    return np.stack([x.ravel(), y.ravel(), np.full(x.size, z)], axis=1)


def test_crop_keeps_only_points_inside_the_roi_in_the_base_frame():
    base = np.array([[450.0, 0.0, 10.0], [700.0, 0.0, 10.0], [450.0, 0.0, 100.0], [260.0, -160.0, -4.0]])
    cam = transform_points(invert(T_BASE_CAMERA), base)
    pts, idx = preprocess.crop_to_roi(cam, T_BASE_CAMERA, DEMO_PARAMS.roi_min, DEMO_PARAMS.roi_max)
    assert list(idx) == [0, 3]
    assert np.allclose(pts, base[[0, 3]])


def test_voxel_grid_averages_and_traces_back():
    rng = np.random.default_rng(0)
    pts = rng.uniform(0, 10, size=(5000, 3))
    cent, inv = preprocess.voxel_grid(pts, 2.0)
    assert len(cent) <= 125 and inv.shape == (5000,)
    for k in (0, 17, len(cent) - 1):
        assert np.allclose(cent[k], pts[inv == k].mean(axis=0))


def test_statistical_outliers_are_removed():
    rng = np.random.default_rng(1)
    plate = grid(0, 50, 0, 50, 0.0) + rng.normal(0, 0.05, size=(2500, 3))
    stray = np.array([[25.0, 25.0, 20.0], [-30.0, 10.0, 5.0]])
    keep = preprocess.statistical_inliers(np.vstack([plate, stray]))
    assert 2500 not in keep and 2501 not in keep
    assert len(keep) > 0.97 * 2500


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_plane_removal_removes_the_belt(seed):
    rng = np.random.default_rng(seed)
    belt = grid(250, 650, -170, 170, 0.0, 2.0) + rng.normal(0, 0.3, size=(1, 1)) * 0
    belt[:, 2] += rng.normal(0, 0.1, len(belt))
    part = grid(430, 530, -50, 50, 5.0)
    pts = np.vstack([belt, part])
    plane = preprocess.fit_plane(pts, 1.5, seed)
    assert abs(plane.normal[2]) > 0.9999 and abs(plane.d) < 0.05
    left = preprocess.remove_plane(pts, plane, 1.5)
    assert len(left) == len(part)
    assert np.all(left[:, 2] > 4.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_scattered_belt_returns_are_dropped_and_a_solid_part_kept_whole(seed):
    """1.5 mm noise against the 1.5 mm belt cut: a sixth of the belt survives, scattered."""
    rng = np.random.default_rng(seed)
    h, w = 300, 400
    scatter = np.flatnonzero(rng.random(h * w) < 0.16)
    vv, uu = np.mgrid[100:160, 150:230]  # a solid part, 60 x 80 px, corners included
    part = (vv * w + uu).ravel()
    pixels = np.unique(np.concatenate([scatter, part, [-1]]))
    keep = preprocess.dense_returns(pixels, (h, w))
    kept = set(pixels[keep].tolist())
    assert set(part.tolist()) <= kept  # every part pixel, the corners too
    far = np.setdiff1d(scatter, part)
    v, u = np.divmod(far, w)
    away = far[(np.abs(v - 130) > 40) | (np.abs(u - 190) > 50)]  # belt returns well clear of the part
    survivors = away[np.isin(away, pixels[keep])]
    assert len(survivors) < 0.005 * len(away)  # of the 16 % that passed the belt cut
    # ... and those are specks, far below a cluster's minimum size
    speck = np.zeros(h * w, dtype=bool)
    speck[survivors] = True
    labels, n = ndimage.label(speck.reshape(h, w), np.ones((3, 3)))
    assert n == 0 or np.bincount(labels.ravel())[1:].max() < 30
    assert not keep[pixels == -1].any()


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_flying_pixels_are_dropped_and_a_one_pixel_edge_line_kept(seed):
    """A part top (0.5 mm noise), a one-pixel line, a one-pixel wall seen at a grazing angle, and 2 %
    of the returns thrown anywhere within +-15 % along their rays (the sensor model's flying pixels)."""
    rng = np.random.default_rng(seed)
    h, w = 120, 160
    depth = np.full((h, w), np.nan)
    depth[30:90, 40:120] = 600.0 + rng.normal(0, 0.5, (60, 80))
    depth[15, 40:120] = 600.0 + rng.normal(0, 0.5, 80)  # a line apart: neighbours only along it
    # a wall seen at a grazing angle, one pixel high: 6 mm deeper each pixel, steadily
    depth[105, 40:60] = 600.0 + 6.0 * np.arange(20) + rng.normal(0, 0.5, 20)
    returns = np.flatnonzero(np.isfinite(depth))
    flying = rng.choice(returns, int(0.02 * len(returns)), replace=False)
    depth.ravel()[flying] *= rng.choice([-1, 1], len(flying)) * rng.uniform(0.02, 0.15, len(flying)) + 1.0
    keep = preprocess.supported_returns(np.r_[returns, -1], depth, 3.0)
    assert not keep[-1]  # no pixel, no return
    kept = set(returns[keep[:-1]].tolist())
    assert len(kept & set(flying.tolist())) <= 0.05 * len(flying)
    surface = np.setdiff1d(returns, flying)
    assert len(kept & set(surface.tolist())) >= 0.995 * len(surface)
    line = np.arange(15 * w + 41, 15 * w + 119)  # its two ends have one neighbour
    intact = line[~np.isin(line, flying) & ~np.isin(line - 1, flying) & ~np.isin(line + 1, flying)]
    assert len(intact) > 60 and set(intact.tolist()) <= kept
    wall = np.arange(105 * w + 41, 105 * w + 59)
    wall = wall[~np.isin(wall, flying) & ~np.isin(wall - 1, flying) & ~np.isin(wall + 1, flying)]
    assert len(wall) > 10 and set(wall.tolist()) <= kept


def test_expected_plane_guards_against_a_large_part_top():
    # the largest plane in view is a part's top, 20 mm above the belt: RANSAC finds it
    top = grid(300, 600, -150, 150, 20.0)
    belt = grid(250, 650, -170, 170, 0.0, 4.0)
    pts = np.vstack([top, belt])
    free = preprocess.fit_plane(pts, 1.0, 0)
    assert abs(free.d + 20.0) < 0.1
    guarded = preprocess.fit_plane(pts, 1.0, 0, expected=BELT)
    assert guarded.d == pytest.approx(0.0, abs=0.1)


def test_clustering_separates_two_parts_30_mm_apart():
    a = grid(400, 500, -50, 50, 5.0)
    b = grid(530, 610, -25, 25, 5.0)  # 30 mm gap in x
    labels = preprocess.cluster(np.vstack([a, b]), 3.0, 200, BELT)
    assert len(labels) == 2
    assert sorted(len(c) for c in labels) == sorted([len(a), len(b)])
    assert set(labels[0]) == set(range(len(a)))  # the larger one first


def test_clustering_in_the_belt_plane_keeps_a_flange_with_its_base():
    # seen from above the flange top (z = 40) and the base top (z = 5) touch only in the footprint
    base = grid(0, 74, 0, 50, 5.0)
    flange = grid(74.5, 80, 0, 50, 40.0, 0.5)
    pts = np.vstack([base, flange])
    assert len(preprocess.cluster(pts, 3.0, 100)) == 2  # 3D: two clusters
    assert len(preprocess.cluster(pts, 3.0, 100, BELT)) == 1  # footprint: one part


def test_segment_image_outline_matches_the_truth(models):
    sc = demo_scene(BRACKET.name, 11, "structured_light", neighbours=False)
    seg = segment_scene(sc.points_camera, sc.depth, CAMERA, T_BASE_CAMERA, DEMO_PARAMS, BELT)
    assert len(seg.segments) == 1
    s = seg.segments[0]
    truth = np.flatnonzero(sc.object_id.ravel() == 1)
    fg = set(s.pixels.tolist())
    inter = len(fg.intersection(truth.tolist()))
    iou = inter / (len(fg) + len(truth) - inter)
    assert iou > 0.9  # the truth includes steep walls the sensor does not return
    # the core (surface returns) lies on the part's top faces
    obj = part_object(BRACKET.name, sc.T_base_part, 1)
    q = transform_points(invert(obj.T_world_object), s.points)
    assert np.all((np.abs(q[:, 2] - 5.0) < 0.5) | (np.abs(q[:, 2] - 40.0) < 0.5))
    # silhouette observations lie halfway between pixel centres: within half a pixel (0.27 mm at
    # 600 mm) of the model's true silhouette, measured across the edge
    camera_in_part = transform_points(invert(sc.T_base_part), T_BASE_CAMERA[:3, 3][None])[0]
    e, m, _ = silhouette_edges(models[BRACKET.name], camera_in_part)
    b = transform_points(invert(sc.T_base_part), s.edges.points)
    d, j = cKDTree(e).query(b, distance_upper_bound=2.0)
    ok = np.isfinite(d)
    assert len(b) > 500 and ok.mean() > 0.9
    across = np.abs(np.einsum("ij,ij->i", m[j[ok]], b[ok] - e[j[ok]]))
    assert np.percentile(across, 95) < 0.3
    assert abs(np.mean(np.einsum("ij,ij->i", m[j[ok]], b[ok] - e[j[ok]]))) < 0.02  # unbiased


def test_resting_pose_helper_puts_parts_on_the_belt():
    T = resting_pose(BRACKET.name, 450.0, 0.0, 0.3)
    assert T[2, 3] == 0.0


@pytest.mark.parametrize("ties", [False, True])
@pytest.mark.parametrize("size", [3, 5, 7])
@pytest.mark.parametrize("shape", [(60, 90), (5, 7), (2, 3)])
def test_median_filter_is_scipys(size, shape, ties):
    from scipy import ndimage

    from perception.preprocess import median_filter

    image = np.random.default_rng(size).normal(size=shape)
    if ties:  # many equal values in a window (a flat face, the zeros around a segment)
        image = np.round(image)
    image[0, :2] = np.inf  # no return counts as far away
    assert np.array_equal(median_filter(image, size), ndimage.median_filter(image, size=size))
    where = np.random.default_rng(size + 1).random(shape) < 0.3  # only these pixels, the rest filled
    expected = np.where(where, ndimage.median_filter(image, size=size), -1.0)
    assert np.array_equal(median_filter(image, size, where, fill=-1.0), expected)


@pytest.mark.parametrize("wires", [4, 8, 16])
def test_the_median_filters_network_sorts_every_input_of_zeros_and_ones(wires):
    """Batcher's network, of which the median filter keeps what its median depends on, sorts
    every 0-1 input, so it sorts every input (the 0-1 principle)."""
    from perception.preprocess import _batcher_pairs

    bits = (np.arange(1 << wires)[:, None] >> np.arange(wires)[None]) & 1
    for i, j in _batcher_pairs(wires):
        lo, hi = np.minimum(bits[:, i], bits[:, j]), np.maximum(bits[:, i], bits[:, j])
        bits[:, i], bits[:, j] = lo, hi
    assert np.all(np.diff(bits, axis=1) >= 0)


@pytest.mark.parametrize("shape, r", [((60, 80), 1), ((60, 80), 2), ((23, 31), 5), ((7, 3), 4), ((1, 9), 2), ((12, 12), 0)])
def test_grown_is_the_square_maximum_filter(shape, r):
    """The separable OR of shifts gives the same pixels as scipy's (2r+1)-square maximum filter,
    at the image border too (nothing beyond it) and for r as large as the image."""
    rng = np.random.default_rng(r)
    mask = rng.random(shape) < 0.05
    mask[0, 0] = mask[-1, -1] = True
    expected = ndimage.maximum_filter(mask, size=2 * r + 1, mode="constant", cval=False)
    assert np.array_equal(preprocess.grown(mask, r), expected)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_plane_refit_on_two_sigma_of_its_band_levels_a_tilted_start(seed):
    """A start tilted 0.15 deg and 0.3 mm high over a belt with 1.5 mm of noise: two passes of
    least squares on the returns within two sigma of the plane bring it within 0.02 deg and
    0.05 mm. On the inliers of the start alone (one sigma, RANSAC's refit) it stays tilted."""
    from perception.types import Plane

    rng = np.random.default_rng(seed)
    belt = grid(250, 650, -170, 170, 0.0, 1.0)
    belt[:, 2] += rng.normal(0.0, 1.5, len(belt))
    tilt = np.radians(0.15)
    n = np.array([np.sin(tilt), 0.0, np.cos(tilt)])
    start = Plane(n, float(-n @ np.array([450.0, 0.0, 0.3])))

    def error(p):  # tilt, and height at the belt's centre
        return np.degrees(np.arccos(min(1.0, p.normal[2]))), abs(p.signed_distance(np.array([[450.0, 0.0, 0.0]]))[0])

    tilt_deg, height = error(preprocess.refine_plane(belt, start, 1.5))
    assert tilt_deg < 0.02 and height < 0.05
    held, _ = error(preprocess.refine_plane(belt, start, 1.5, band_sigmas=1.0, passes=1))
    assert held > 0.05
