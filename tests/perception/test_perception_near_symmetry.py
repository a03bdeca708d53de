"""Near-symmetric parts: a plate with one chamfered corner looks the same turned over but for the
corner. Its pose is accepted when the corners show which way round it lies; with all four hidden
(the chamfered one and the three the half turns take it to) it is rejected as ambiguous, never
accepted half-turned."""

from __future__ import annotations

import numpy as np
import pytest
from perception_scenes import CAMERA, INTRINSICS, REPO, T_BASE_CAMERA, belt_object

from cell.config_loader import load_recipe
from cell.vision import model_spec
from perception.detect import OVERSIZE_RATIO, detect, match_segment, segment_scene
from perception.geometry import pose, pose_error, project, rotation_about, transform_points
from perception.models import load_model, near_symmetries
from perception.types import DetectParams
from sim_drivers.sensor_model import PROFILES, SceneObject, render_frame

PARTS = REPO / "configs" / "parts"
PARAMS = DetectParams(roi_min=(250.0, -170.0, -5.0), roi_max=(650.0, 170.0, 80.0))


def _model(model_cache, recipe: str):
    return load_model(model_spec(load_recipe(PARTS / recipe)), model_cache)


@pytest.fixture(scope="module")
def plate(model_cache):
    return _model(model_cache, "extra/chamfered_plate_80x60x4.yaml")


def test_near_symmetries_are_found_only_where_the_part_has_them(model_cache, plate):
    assert len(near_symmetries(plate)) == 3  # the half turns about its three axes
    assert near_symmetries(_model(model_cache, "blank_100x100x5.yaml")) == ()  # declared symmetric
    assert near_symmetries(_model(model_cache, "l_bracket_80x50x40.yaml")) == ()  # nothing like itself


def _corners(plate) -> np.ndarray:
    """The four bounding-box corners on the top face (part frame): the chamfered one and where
    the half turns take it."""
    v = np.asarray(plate.vertices)
    lo, hi = v.min(axis=0), v.max(axis=0)
    return np.array([[x, y, hi[2]] for x in (lo[0], hi[0]) for y in (lo[1], hi[1])])


def _scene(plate, yaw: float, seed: int, hide_corners: bool):
    T = pose(rotation_about((0, 0, 1), yaw), (450.0, 0.0, -float(np.asarray(plate.vertices)[:, 2].min())))
    obj = SceneObject(np.asarray(plate.vertices), np.asarray(plate.triangles), T, 1)
    frame, _ = render_frame([belt_object(), obj], T_BASE_CAMERA, INTRINSICS, PROFILES["structured_light"],
                            np.random.default_rng(seed))
    depth = np.array(frame.depth)
    if hide_corners:
        # no returns around the corners (dark spots, reflections): what tells the twins apart
        vv, uu = np.mgrid[0 : depth.shape[0], 0 : depth.shape[1]]
        for u, v in project(transform_points(np.linalg.inv(T_BASE_CAMERA) @ T, _corners(plate)), CAMERA):
            depth[np.hypot(uu - u, vv - v) < 24] = np.nan  # ~13 mm around each: the chamfer's size
    ok = np.isfinite(depth)
    vv, uu = np.nonzero(ok)
    z = depth[ok]
    points = np.stack([(uu - CAMERA.cx) / CAMERA.fx * z, (vv - CAMERA.cy) / CAMERA.fy * z, z], axis=1)
    return T, points, depth


@pytest.mark.parametrize("yaw_deg", [10.0, 100.0, 200.0])
def test_a_seen_corner_tells_the_pose(plate, yaw_deg):
    T, points, depth = _scene(plate, np.radians(yaw_deg), seed=int(yaw_deg), hide_corners=False)
    result = detect(points, depth, CAMERA, T_BASE_CAMERA, [plate], PARAMS)
    assert len(result.detections) == 1, [r.reason for r in result.rejections]
    t_mm, r_deg = pose_error(result.detections[0].T_base_part, T)
    assert t_mm < 0.1 and r_deg < 0.1


def test_hidden_corners_are_rejected_as_ambiguous_never_turned(plate):
    """The corners without returns and bordering something else (as touching neighbours do in
    clutter, where the outline cannot show): nothing tells the plate from its turned twins."""
    outcomes = []
    for yaw_deg in (10.0, 100.0, 200.0, 290.0):
        T, points, depth = _scene(plate, np.radians(yaw_deg), seed=int(yaw_deg), hide_corners=True)
        seg = segment_scene(points, depth, CAMERA, T_BASE_CAMERA, PARAMS, None, OVERSIZE_RATIO * plate.diameter)
        assert len(seg.segments) == 1
        labels = np.zeros(depth.shape, dtype=np.int32)
        labels[~np.isfinite(depth)] = 7  # "another segment" where the returns are missing
        labels.ravel()[seg.segments[0].pixels] = 1
        best, cands, _ = match_segment(seg.segments[0], depth, CAMERA, T_BASE_CAMERA, [plate], PARAMS, seg.plane,
                                       seg.noise, labels)
        if best is not None:
            t_mm, r_deg = pose_error(best.T_base_part, T)
            assert t_mm < 1.0 and r_deg < 1.0, "a half-turned plate was accepted"
            outcomes.append("found")
        else:
            outcomes.append(next((c.verdict.reason for c in cands if c.verdict.reason.startswith("ambiguous")),
                                 "rejected otherwise"))
    assert any(o.startswith("ambiguous") for o in outcomes), outcomes


def test_a_twin_the_depth_explains_as_well_makes_the_pose_ambiguous_even_if_a_limit_rejects_it(model_cache, plate):
    """Time of flight smears the chamfer into the belt. In this cluttered bench scene the plate's
    flipped pose verified, and its true twin explained the depth as well (quality 0.94 against
    0.93) but missed the outline limit by a hundredth of a millimetre: that twin is a rival all
    the same, and the pose is rejected as ambiguous instead of accepted flipped."""
    from sim_drivers import perception_bench as pb

    holder = pb._Models((plate.spec,), model_cache)
    scene = pb.make_scene(5, "clutter", holder, "tof", 0)
    result = detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, pb.DETECT_PARAMS,
                    expected_plane=pb.BELT)
    outcomes = [o for _, o, _ in pb.score_scene(scene, [(d.part_name, d.T_base_part) for d in result.detections],
                                                   holder)["per_part"]]
    assert "accepted_wrong" not in outcomes, outcomes
    assert any(r.reason.startswith("ambiguous") for r in result.rejections)
