"""Transforms, symmetry groups and the symmetry-aware pose error."""

from __future__ import annotations

import numpy as np
import pytest
from perception_scenes import BLANK
from scipy.spatial import ConvexHull

from perception.geometry import (
    canonical_pose,
    hull_candidates,
    invert,
    pose,
    pose_error,
    rotation_about,
    se3_exp,
    symmetry_group,
)

BLANK_GROUP = symmetry_group(BLANK.symmetry)


def random_pose(rng):
    axis = rng.normal(size=3)
    return pose(rotation_about(axis, rng.uniform(0, np.pi)), rng.uniform(-500, 500, 3))


def test_invert_and_exp():
    rng = np.random.default_rng(0)
    T = random_pose(rng)
    assert np.allclose(invert(T) @ T, np.eye(4))
    xi = np.array([0.01, -0.02, 0.03, 1.0, 2.0, 3.0])
    E = se3_exp(xi)
    assert np.allclose(E[:3, :3] @ E[:3, :3].T, np.eye(3))
    assert np.allclose(E[:3, 3], xi[3:])


def test_group_closure():
    assert len(BLANK_GROUP) == 8
    assert len(symmetry_group(())) == 1
    assert len(symmetry_group((((0, 0, 1), 6),))) == 6
    for a in BLANK_GROUP:
        for b in BLANK_GROUP:
            assert any(np.allclose(a @ b, c) for c in BLANK_GROUP)


@pytest.mark.parametrize("seed", range(3))
def test_pose_error_is_symmetry_aware(seed):
    rng = np.random.default_rng(seed)
    T = random_pose(rng)
    quarter = T @ rotation_about((0, 0, 1), np.pi / 2)
    flipped = T @ rotation_about((1, 0, 0), np.pi)
    assert pose_error(quarter, T, BLANK_GROUP) == pytest.approx((0.0, 0.0), abs=1e-6)
    assert pose_error(flipped, T, BLANK_GROUP) == pytest.approx((0.0, 0.0), abs=1e-6)
    # without the symmetry the same poses are 90 and 180 degrees off
    assert pose_error(quarter, T)[1] == pytest.approx(90.0, abs=1e-6)
    assert pose_error(flipped, T)[1] == pytest.approx(180.0, abs=1e-4)
    # an eighth turn is not a symmetry of a square plate
    assert pose_error(T @ rotation_about((0, 0, 1), np.pi / 4), T, BLANK_GROUP)[1] == pytest.approx(45.0)
    shifted = T.copy()
    shifted[:3, 3] += [0.3, -0.4, 0.0]
    assert pose_error(shifted @ rotation_about((0, 0, 1), np.pi), T, BLANK_GROUP) == pytest.approx((0.5, 0.0))


def test_canonical_pose_is_an_equivalent_pose():
    T = pose(rotation_about((0, 0, 1), np.radians(100.0)), (1.0, 2.0, 3.0))
    C = canonical_pose(T, BLANK_GROUP, np.eye(4))
    assert pose_error(C, T, BLANK_GROUP) == pytest.approx((0.0, 0.0), abs=1e-9)
    assert pose_error(C, np.eye(4))[1] == pytest.approx(10.0)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_hull_candidates_keep_every_vertex_of_the_convex_hull_and_little_inside_it(seed):
    """Random clouds (spread, flat, on a grid with ties and duplicates): every hull vertex qhull
    finds is kept, the hull of what is kept is the same polygon, and the interior is dropped."""
    rng = np.random.default_rng(seed)
    kept_share = []
    for trial in range(300):
        p = rng.normal(size=(int(rng.integers(3, 3000)), 2)) * rng.uniform(0.01, 100.0, 2)
        if trial % 3 == 0:
            p = np.round(p, 0)  # points on a grid: ties among the extremes, duplicates
        if trial % 5 == 0:
            p = p @ np.array([[np.cos(0.7), np.sin(0.7)], [-np.sin(0.7), np.cos(0.7)]])
        keep = hull_candidates(p)
        try:
            vertices = ConvexHull(p).vertices
        except Exception:  # collinear: nothing is dropped
            assert keep.all()
            continue
        assert keep[vertices].all(), trial
        hull_all = {tuple(v) for v in p[vertices]}
        hull_kept = {tuple(v) for v in p[keep][ConvexHull(p[keep]).vertices]}
        assert hull_kept == hull_all, trial
        kept_share.append(keep.mean())
    assert np.median(kept_share) < 0.2, "precondition: most interior points dropped"
