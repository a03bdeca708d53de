"""Detection on rendered demo-cell frames with ground truth: type, pose accuracy, rejections."""

from __future__ import annotations

import numpy as np
import pytest
from perception_scenes import (
    BLANK,
    BRACKET,
    CAMERA,
    DEMO_PARAMS,
    INTRINSICS,
    T_BASE_CAMERA,
    belt_object,
    box_object,
    demo_scene,
    part_object,
    resting_pose,
)

from perception import coarse
from perception.detect import detect, segment_scene
from perception.geometry import invert, pose, pose_error, rotation_about
from perception.types import Plane
from sim_drivers.sensor_model import PROFILES, render_frame

BELT = Plane(np.array([0.0, 0.0, 1.0]), 0.0)
SEEDS = range(20, 25)
PARTS = (BLANK.name, BRACKET.name)


def run(models, points, depth, params=DEMO_PARAMS):
    return detect(points, depth, CAMERA, T_BASE_CAMERA, list(models.values()), params, expected_plane=BELT)


@pytest.mark.parametrize(
    "profile, max_mm, max_deg", [("structured_light", 0.1, 0.1), ("stereo", 0.5, 0.5)]
)
@pytest.mark.parametrize("part", PARTS)
def test_every_part_is_found_accurately(models, part, profile, max_mm, max_deg):
    errors = []
    for seed in SEEDS:
        sc = demo_scene(part, seed, profile)
        res = run(models, sc.points_camera, sc.depth)
        assert len(res.detections) == 1, [r.reason for r in res.rejections]
        d = res.detections[0]
        assert d.part_name == part
        t_err, r_err = pose_error(d.T_base_part, sc.T_base_part, models[part].symmetry_group)
        errors.append((t_err, r_err))
        assert t_err < max_mm and r_err < max_deg, (seed, t_err, r_err)
        assert np.allclose(d.T_camera_part, invert(T_BASE_CAMERA) @ d.T_base_part)
        assert d.scores["inlier_ratio"] >= models[part].spec.min_inlier_ratio
        assert d.scores["free_space_violation"] <= models[part].spec.max_free_space_violation
        assert set(res.timings_ms) >= {"crop", "outliers", "voxel", "plane", "cluster", "coarse", "fine", "verify", "total"}
    if profile == "structured_light":
        # the target is far better than the requirement: ~0.01 mm
        assert np.median([e[0] for e in errors]) < 0.03
        assert np.median([e[1] for e in errors]) < 0.03


def test_detection_is_repeatable(models):
    # the same frame twice gives the same answer; not bit for bit, since open3d's threaded
    # searches may sum in another order on a loaded machine
    sc = demo_scene(BRACKET.name, 31, "stereo")
    a = run(models, sc.points_camera, sc.depth)
    b = run(models, sc.points_camera, sc.depth)
    assert a.detections[0].part_name == b.detections[0].part_name
    assert np.allclose(a.detections[0].T_base_part, b.detections[0].T_base_part, atol=1e-3)
    for key, value in a.detections[0].scores.items():
        assert b.detections[0].scores[key] == pytest.approx(value, rel=1e-3, abs=1e-3), key


def test_symmetric_output_is_canonical(models):
    # the blank's pose comes out as the symmetric equivalent closest to the base frame's axes
    sc = demo_scene(BLANK.name, 32, "structured_light")
    d = run(models, sc.points_camera, sc.depth).detections[0]
    R = d.T_base_part[:3, :3]
    assert R[2, 2] > 0.99  # face up
    assert abs(np.degrees(np.arctan2(R[1, 0], R[0, 0]))) <= 45.0 + 1e-6


@pytest.mark.parametrize("seed", [40, 41])
def test_a_part_cut_by_the_image_border_is_never_accepted_wrongly(models, seed):
    rng = np.random.default_rng(seed)
    station = resting_pose(BLANK.name, 450.0 + rng.uniform(-20, 20), rng.uniform(-10, 10), rng.uniform(0, 6.3))
    edge = resting_pose(BRACKET.name, 450.0 + rng.uniform(-20, 20), 150.0, rng.uniform(0, 6.3))
    objects = [belt_object(), part_object(BLANK.name, station, 1), part_object(BRACKET.name, edge, 2)]
    frame, _ = render_frame(objects, T_BASE_CAMERA, INTRINSICS, PROFILES["structured_light"], rng)
    res = run(models, frame.points, frame.depth)
    truth = {BLANK.name: station, BRACKET.name: edge}
    assert res.detections and res.detections[0].part_name == BLANK.name  # fully seen: picked first
    for d in res.detections:
        t_err, r_err = pose_error(d.T_base_part, truth[d.part_name], models[d.part_name].symmetry_group)
        assert t_err < 0.1 and r_err < 0.1
    assert len(res.detections) + len(res.rejections) == 2


def test_empty_belt_gives_nothing(models):
    frame, _ = render_frame([belt_object()], T_BASE_CAMERA, INTRINSICS, PROFILES["stereo"], np.random.default_rng(0))
    res = run(models, frame.points, frame.depth)
    assert res.detections == [] and res.rejections == []
    assert res.timings_ms["total"] > 0


def test_ransac_hypotheses_are_seeded(models):
    sc = demo_scene(BRACKET.name, 33, "structured_light")
    seg = segment_scene(sc.points_camera, sc.depth, CAMERA, T_BASE_CAMERA, DEMO_PARAMS, BELT).segments[0]
    feats = coarse.scene_features(seg.points, T_BASE_CAMERA[:3, 3], 3.0)
    a = coarse.ransac_hypotheses(feats, models[BRACKET.name], 3, 20000, seed=5)
    b = coarse.ransac_hypotheses(feats, models[BRACKET.name], 3, 20000, seed=5)
    assert len(a) == 3
    assert all(np.array_equal(x.T_base_part, y.T_base_part) for x, y in zip(a, b, strict=True))


@pytest.mark.parametrize("seed", [0, 4])
def test_a_part_off_its_stable_faces_is_found_or_rejected_never_wrong(models, seed):
    # held 30 mm above the belt, tilted 25 deg: the yaw search cannot explain it, RANSAC may
    rng = np.random.default_rng(seed)
    T = pose(rotation_about((0, 0, 1), rng.uniform(0, 6.28)), (450 + rng.uniform(-20, 20), rng.uniform(-20, 20), 30.0))
    T = T @ rotation_about(rng.normal(size=3), np.radians(25.0))
    frame, _ = render_frame(
        [belt_object(), part_object(BRACKET.name, T, 1)], T_BASE_CAMERA, INTRINSICS, PROFILES["structured_light"], rng
    )
    res = run(models, frame.points, frame.depth)
    for d in res.detections:
        assert d.part_name == BRACKET.name
        t_err, r_err = pose_error(d.T_base_part, T, models[BRACKET.name].symmetry_group)
        assert t_err < 0.1 and r_err < 0.1
    assert len(res.detections) + len(res.rejections) == 1


@pytest.mark.parametrize("yaw_deg", [0.0, 0.2, 26.565, 45.0])
@pytest.mark.parametrize("part", PARTS)
def test_edges_along_the_pixel_grid_stay_accurate(models, part, yaw_deg):
    # at these yaws the outline runs along pixel rows, columns or diagonals, where every pixel
    # sees the edge at the same sub-pixel phase (the worst case for a silhouette fit)
    T = resting_pose(part, 460.0, 7.0, np.radians(yaw_deg))
    frame, _ = render_frame(
        [belt_object(), part_object(part, T, 1)], T_BASE_CAMERA, INTRINSICS, PROFILES["structured_light"],
        np.random.default_rng(1),
    )
    (d,) = run(models, frame.points, frame.depth).detections
    t_err, r_err = pose_error(d.T_base_part, T, models[part].symmetry_group)
    assert d.part_name == part and t_err < 0.1 and r_err < 0.1


def test_a_segment_no_model_explains_is_rejected_without_the_ransac_fallback(models):
    # a small block: every model's top view explains its footprint badly (yaw F1 < 0.25)
    frame, _ = render_frame(
        [belt_object(), box_object((20.0, 20.0, 30.0), pose(rotation_about((0, 0, 1), 0.3), (450.0, 0.0, 15.0)), 7)],
        T_BASE_CAMERA, INTRINSICS, PROFILES["structured_light"], np.random.default_rng(3),
    )
    res = run(models, frame.points, frame.depth)
    assert res.detections == [] and len(res.rejections) == 1
    assert res.timings_ms["features"] == 0.0  # FPFH (RANSAC only) never computed


@pytest.mark.parametrize("yaw_deg", [10.0, 75.0, 200.0])
def test_a_part_seen_in_part_is_placed_on_it_when_recentred(models, yaw_deg):
    """A bracket flat on the belt with its last 20 mm cut off the segment (in clutter that end goes
    to a neighbour's segment): aligned by centroids, the yaw search's right-turned placement lies
    11 mm along the part; moved to its best footprint overlap (recentre), within 1 mm of it."""
    model = models[BRACKET.name]
    T = resting_pose(BRACKET.name, 455.0, -6.0, np.radians(yaw_deg))
    frame, _ = render_frame(
        [belt_object(), part_object(BRACKET.name, T, 1)], T_BASE_CAMERA, INTRINSICS, PROFILES["structured_light"],
        np.random.default_rng(2),
    )
    points = segment_scene(frame.points, frame.depth, CAMERA, T_BASE_CAMERA, DEMO_PARAMS, BELT).segments[0].points
    in_part = (points - T[:3, 3]) @ T[:3, :3]
    seen = points[in_part[:, 0] < in_part[:, 0].max() - 20.0]

    def nearest_right_turned(hypotheses) -> float:
        errors = [pose_error(h.T_base_part, T, model.symmetry_group) for h in hypotheses]
        return min(t for t, r in errors if r < 5.0)

    centred = coarse.yaw_hypotheses(seen, model, BELT, 5.0, 4)
    recentred = coarse.yaw_hypotheses(seen, model, BELT, 5.0, 4, recentre=True)
    assert nearest_right_turned(centred) > 8.0, "precondition: the centroids lie apart"
    assert nearest_right_turned(recentred) < 2.0
