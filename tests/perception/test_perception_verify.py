"""Verification knows a wrong pose: it renders the model and compares with the depth image."""

from __future__ import annotations

import dataclasses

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
)

from perception.detect import detect, segment_scene
from perception.geometry import pose, rotation_about
from perception.types import Plane
from perception.verify import Limits, verify
from sim_drivers.sensor_model import PROFILES, render_frame

BELT = Plane(np.array([0.0, 0.0, 1.0]), 0.0)
TOL = DEMO_PARAMS.depth_tolerance_mm
# the outline limits of a fine sensor (perception.detect.frame_limits at low noise)
OUTLINE = Limits(tolerance_mm=TOL, max_silhouette_error_mm=DEMO_PARAMS.max_silhouette_error_mm,
                 min_silhouette_coverage=DEMO_PARAMS.min_silhouette_coverage)


def _check(models, part, sc, T):
    seg = segment_scene(sc.points_camera, sc.depth, CAMERA, T_BASE_CAMERA, DEMO_PARAMS, BELT).segments[0]
    return verify(models[part], T, T_BASE_CAMERA, sc.depth, CAMERA, seg.surface, OUTLINE, seg.edges)


def _about(T, axis, deg, origin=(0.0, 0.0, 0.0)):
    """T with the part turned by deg about a part-frame axis through `origin` (part frame)."""
    o = pose(t=origin)
    return T @ o @ rotation_about(axis, np.radians(deg)) @ np.linalg.inv(o)


def _shift(T, dx, dy):
    S = T.copy()
    S[:2, 3] += (dx, dy)
    return S


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_true_pose_passes_and_wrong_bracket_poses_are_rejected(models, seed):
    sc = demo_scene(BRACKET.name, seed, "structured_light")
    T = sc.T_base_part
    ok = _check(models, BRACKET.name, sc, T)
    assert ok.accepted, ok.reason
    assert ok.scores["inlier_ratio"] > 0.95 and ok.scores["free_space_violation"] < 0.01
    wrong = {
        "flipped about z": _about(T, (0, 0, 1), 180.0),
        "flipped about x, resting on the flange top": _about(T, (1, 0, 0), 180.0, (0, 0, 20.0)),
        "shifted 5 mm": _shift(T, 5.0, 0.0),
        "shifted 5 mm across": _shift(T, 0.0, 5.0),
        "turned 10 deg": _about(T, (0, 0, 1), 10.0),
        "tilted 10 deg": _about(T, (1, 0, 0), 10.0),
        # small errors: depth agreement alone would pass these, the outline does not
        "shifted 1 mm": _shift(T, 0.7, 0.7),
        "turned 3 deg": _about(T, (0, 0, 1), 3.0),
    }
    for what, Tw in wrong.items():
        verdict = _check(models, BRACKET.name, sc, Tw)
        assert not verdict.accepted, what
        assert any(k in verdict.reason for k in ("inlier ratio", "free-space", "fitness", "silhouette")), what


@pytest.mark.parametrize("seed", [3, 4])
def test_blank_symmetry_passes_and_wrong_poses_are_rejected(models, seed):
    sc = demo_scene(BLANK.name, seed, "structured_light")
    T = sc.T_base_part
    for deg in (0.0, 90.0, 180.0):
        assert _check(models, BLANK.name, sc, _about(T, (0, 0, 1), deg)).accepted
    assert _check(models, BLANK.name, sc, _about(T, (1, 0, 0), 180.0)).accepted  # upside down
    for what, Tw in {
        "shifted 5 mm": _shift(T, 5.0, 0.0),
        "shifted 5 mm diagonally": _shift(T, 3.5, 3.5),
        "turned 10 deg": _about(T, (0, 0, 1), 10.0),
        "turned 45 deg": _about(T, (0, 0, 1), 45.0),
        "lifted 5 mm": _shift(T, 0.0, 0.0) @ pose(t=(0.0, 0.0, 5.0)),
    }.items():
        verdict = _check(models, BLANK.name, sc, Tw)
        assert not verdict.accepted, what
        assert verdict.reason != "ok"


def test_reason_names_the_failed_threshold(models):
    sc = demo_scene(BRACKET.name, 5, "structured_light")
    verdict = _check(models, BRACKET.name, sc, _about(sc.T_base_part, (0, 0, 1), 180.0))
    assert "free-space violation" in verdict.reason and "> 0.030" in verdict.reason


def test_the_wrong_part_type_is_rejected(models):
    sc = demo_scene(BLANK.name, 6, "structured_light")
    # the bracket fits inside the blank's outline, but not its holes, flange or extent
    verdict = _check(models, BRACKET.name, sc, sc.T_base_part @ pose(t=(0.0, 0.0, -2.5)))
    assert not verdict.accepted


@pytest.mark.parametrize(
    "extents",
    [(70.0, 45.0, 25.0), (80.0, 50.0, 5.0), (60.0, 60.0, 40.0), (100.0, 100.0, 5.0), (125.0, 100.0, 5.0),
     (100.0, 60.0, 45.0)],
    # the last two are larger than a part it resembles, so a pose's silhouette would carve it
    ids=["box", "bracket-sized plate", "cube", "blank without holes", "longer than a blank",
         "bracket-sized block"],
)
def test_a_distractor_box_is_not_accepted_as_a_part(models, extents):
    T = pose(rotation_about((0, 0, 1), 0.4), (455.0, 5.0, extents[2] / 2))
    frame, _ = render_frame(
        [belt_object(), box_object(extents, T, 7)], T_BASE_CAMERA, INTRINSICS, PROFILES["structured_light"],
        np.random.default_rng(1),
    )
    res = detect(frame.points, frame.depth, CAMERA, T_BASE_CAMERA, list(models.values()), DEMO_PARAMS, expected_plane=BELT)
    assert res.detections == []
    assert len(res.rejections) == 1 and res.rejections[0].reason


@pytest.mark.parametrize("name", ["structured_light", "stereo", "tof"])
def test_depth_noise_is_estimated_from_the_frame(name):
    from perception.preprocess import estimate_depth_noise

    frame, _ = render_frame(
        [belt_object(), box_object((60.0, 40.0, 20.0), pose(t=(450.0, 0.0, 10.0)), 7)], T_BASE_CAMERA, INTRINSICS,
        PROFILES[name], np.random.default_rng(2),
    )
    assert estimate_depth_noise(frame.depth) == pytest.approx(PROFILES[name].depth_noise_mm, rel=0.1)


def test_stereo_bracket_on_its_side_passes_and_wrong_poses_still_fail(models, model_cache):
    """Bench scene: an L-bracket on its side in stereo. Its thin walls are mostly mixed pixels,
    which the frame's edge band excuses; poses that claim material where the belt shows do not."""
    from sim_drivers import perception_bench as pb

    holder = pb._Models((BLANK, BRACKET), model_cache)
    sc = pb.make_scene(9, "single", holder, "stereo", 0)
    (truth,) = sc.parts
    assert truth.name == BRACKET.name and abs(truth.T_base_object[2, 2]) < 0.5  # on its side
    seg = segment_scene(sc.points_camera, sc.depth, CAMERA, T_BASE_CAMERA, DEMO_PARAMS, BELT)
    assert seg.noise.edge_band_px >= 2 and seg.noise.depth_mm == pytest.approx(0.5, rel=0.1)
    segment = seg.segments[0]
    model = models[BRACKET.name]

    def check(T):
        from perception.detect import _verify

        return _verify(model, T, T_BASE_CAMERA, sc.depth, CAMERA, segment, DEMO_PARAMS, seg.plane, seg.noise)

    T = truth.T_base_object
    ok = check(T)
    assert ok.accepted, ok.reason
    for what, Tw in {
        "flipped about z": _about(T, (0, 0, 1), 180.0),
        "shifted 5 mm": _shift(T, 5.0, 0.0),
        "shifted 5 mm across": _shift(T, 0.0, 5.0),
        "turned 10 deg": _about(T, (0, 0, 1), 10.0),
        "shifted 1 mm": _shift(T, 0.7, 0.7),
        "turned 3 deg": _about(T, (0, 0, 1), 3.0),
    }.items():
        assert not check(Tw).accepted, what


def test_a_pose_must_rest_on_the_belt(models):
    sc = demo_scene(BRACKET.name, 7, "structured_light")
    T = sc.T_base_part
    seg = segment_scene(sc.points_camera, sc.depth, CAMERA, T_BASE_CAMERA, DEMO_PARAMS, BELT).segments[0]

    def check(Tc):
        limits = dataclasses.replace(OUTLINE, max_support_gap_mm=DEMO_PARAMS.max_support_gap_mm)
        return verify(models[BRACKET.name], Tc, T_BASE_CAMERA, sc.depth, CAMERA, seg.surface, limits, seg.edges,
                      plane=BELT)

    ok = check(T)
    assert ok.accepted, ok.reason
    assert abs(ok.scores["support_gap_mm"]) < 0.1
    # upside down about the base: the base stays where it was, the flange goes under the belt,
    # where the camera cannot see it missing
    upside_down = check(_about(T, (0, 1, 0), 180.0, (0.0, 0.0, 2.5)))
    assert not upside_down.accepted
    assert "model below the belt by 35.0 mm" in upside_down.reason
    lifted = check(T @ pose(t=(0.0, 0.0, 3.0)))
    assert "model above the belt by 3.0 mm" in lifted.reason


def test_a_pose_must_lie_flat_on_a_face(models):
    from perception.verify import rest_tilt

    sc = demo_scene(BRACKET.name, 7, "structured_light")
    T = sc.T_base_part
    model = models[BRACKET.name]
    assert rest_tilt(model, T, BELT) < 0.01
    assert rest_tilt(model, _about(T, (0, 0, 1), 30.0), BELT) < 0.01  # turning on the belt keeps it flat
    assert rest_tilt(model, _about(T, (1, 0, 0), 1.2), BELT) == pytest.approx(1.2, abs=0.01)
    on_its_side = _about(T, (1, 0, 0), 90.0, (0.0, 25.0, 0.0))
    assert rest_tilt(model, on_its_side, BELT) < 0.01
    seg = segment_scene(sc.points_camera, sc.depth, CAMERA, T_BASE_CAMERA, DEMO_PARAMS, BELT).segments[0]
    rolled = verify(model, _about(T, (1, 0, 0), 1.2), T_BASE_CAMERA, sc.depth, CAMERA, seg.surface,
                    Limits(tolerance_mm=TOL, max_rest_tilt_deg=DEMO_PARAMS.max_rest_tilt_deg), plane=BELT)
    assert "lies on no face: tilted 1.20 deg > 0.50 deg" in rolled.reason


def test_a_pose_the_data_holds_loosely_is_rejected_by_name():
    from perception.types import ModelSpec
    from perception.verify import judge

    scores = {"visible_pixels": 5000.0, "inlier_ratio": 0.98, "free_space_violation": 0.0, "rmse_mm": 0.1,
              "fitness": 0.99, "truncation": 0.0, "hidden_behind_ratio": 0.0}
    spec = ModelSpec(name="p", mesh_path=BRACKET.mesh_path)
    held = Limits(max_rotation_sigma_deg=0.15)
    assert judge({**scores, "rotation_sigma_deg": 0.05}, spec, held).accepted
    loose = judge({**scores, "rotation_sigma_deg": 0.22}, spec, held)
    assert not loose.accepted
    assert loose.reason == "pose weakly held by the data: rotation sigma 0.22 deg > 0.15 deg"
    behind = judge({**scores, "hidden_behind_ratio": 0.06}, spec)
    assert behind.reason == "model behind the observed surface 0.060 > 0.030"


def test_own_surface_in_front_of_the_model_counts_as_hidden_behind_and_a_neighbour_does_not():
    from perception.types import Camera
    from perception.verify import Rendering, compare_depth

    camera = Camera(20, 20, 100.0, 100.0, 10.0, 10.0)
    rendering = Rendering(0, 0, np.full((20, 20), 100.0), np.ones((20, 20)))
    observed = np.full((20, 20), 100.0)
    observed[:10] = 95.0  # the top half seen 5 mm in front of the model
    neighbour = np.zeros((20, 20), dtype=bool)
    neighbour[:5] = True  # ... a quarter of it is another segment
    scores = compare_depth(rendering, observed, camera, 1.5, blocked=neighbour)
    assert scores["occluded_ratio"] == pytest.approx(0.5)
    assert scores["hidden_behind_ratio"] == pytest.approx(0.25)
    assert compare_depth(rendering, observed, camera, 1.5)["hidden_behind_ratio"] == pytest.approx(0.5)


def _plane_depth(camera, normal_deg: float, size: int) -> np.ndarray:
    """Depth image of a plane through (0, 0, 100) mm turned by normal_deg about the camera's y axis."""
    vv, uu = np.mgrid[0:size, 0:size].astype(np.float64)
    xr, yr = (uu - camera.cx) / camera.fx, (vv - camera.cy) / camera.fy
    n = np.array([np.sin(np.radians(normal_deg)), 0.0, -np.cos(np.radians(normal_deg))])
    # n . (z (xr, yr, 1) - (0, 0, 100)) = 0
    return (n[2] * 100.0) / (n[0] * xr + n[1] * yr + n[2])


@pytest.mark.parametrize("tilt", [0.0, 20.0, 45.0])
def test_normals_from_depth_are_the_plane_normal(tilt):
    from perception.types import Camera
    from perception.verify import depth_normals

    camera = Camera(40, 40, 100.0, 100.0, 20.0, 20.0)
    depth = _plane_depth(camera, tilt, 40)
    mask = np.zeros((40, 40), dtype=bool)
    mask[10:30, 10:30] = True
    n = depth_normals(depth, mask, 0, 0, camera)
    expected = np.array([np.sin(np.radians(tilt)), 0.0, -np.cos(np.radians(tilt))])
    assert np.all(np.isfinite(n))
    # (depth along a plane is not linear in the pixels: the box mean bends it by ~0.03 deg at 45 deg)
    assert np.degrees(np.arccos(np.clip(n @ expected, -1, 1))).max() < 0.05
    depth[20, 20] = np.nan  # a missing return: no normal where the operator would use it
    assert np.isnan(depth_normals(depth, mask, 0, 0, camera)[:, 0]).sum() > 0


def test_a_face_turned_within_the_depth_tolerance_fails_the_normal_check():
    """6 deg over +-15 mm moves the surface by at most 1.6 mm: depth calls nearly all of it an
    inlier; the normals do not."""
    from perception.types import Camera, ModelSpec
    from perception.verify import Rendering, compare_depth, judge

    camera = Camera(30, 30, 100.0, 100.0, 15.0, 15.0)
    rendering = Rendering(0, 0, _plane_depth(camera, 0.0, 30), np.ones((30, 30)))
    same = compare_depth(rendering, _plane_depth(camera, 0.0, 30), camera, 1.5, normal_limit_deg=5.0)
    turned = compare_depth(rendering, _plane_depth(camera, 6.0, 30), camera, 1.5, normal_limit_deg=5.0)
    assert same["normal_agreement"] == 1.0 and same["normal_pixels"] >= 30
    assert turned["inlier_ratio"] > 0.9
    assert turned["normal_agreement"] == 0.0
    assert turned["normal_error_deg"] == pytest.approx(6.0, abs=0.05)
    scores = {**turned, "rmse_mm": 0.1, "fitness": 1.0, "visible_pixels": 500.0}
    verdict = judge(scores, ModelSpec(name="p", mesh_path=BRACKET.mesh_path))
    assert "normal agreement 0.00 < 0.90" in verdict.reason


def test_outline_coverage_weighs_an_edges_depth_less_than_its_place_in_the_image(models):
    """An observed edge point takes the depth of the surface a few pixels inward, which on a
    sloped face is ~1 mm off the outline's depth; its place in the image is within half a pixel."""
    from perception.fine import silhouette_edges
    from perception.geometry import invert, transform_points
    from perception.types import EdgeObservations
    from perception.verify import silhouette_agreement

    model = models[BRACKET.name]
    T = pose(rotation_about((0, 0, 1), 0.5), (450.0, 10.0, 0.0)) @ rotation_about((1, 0, 0), np.radians(25.0))
    cam = transform_points(invert(T), T_BASE_CAMERA[:3, 3][None])[0]
    e, m, _ = silhouette_edges(model, cam)
    ray = (e - cam) / np.linalg.norm(e - cam, axis=1, keepdims=True)

    def coverage(points_part):
        edges = EdgeObservations(transform_points(T, points_part))
        return silhouette_agreement(model, T, T_BASE_CAMERA, edges)["silhouette_coverage"]

    assert coverage(e) == pytest.approx(1.0)
    assert coverage(e + 1.2 * ray) == pytest.approx(1.0)  # 1.2 mm deeper along the ray: the same edge
    assert coverage(e + 1.5 * m) < 0.1  # 1.5 mm across it in the image: not the outline


