"""A noisy sensor (the benchmark's time-of-flight profile: 1.5 mm depth noise, 2 mm edge smear):
the outline is taken from smoothed heights, scattered belt returns are dropped before clustering,
and what cannot be told is rejected, never accepted wrong."""

from __future__ import annotations

import numpy as np
import pytest

from perception import detect as D
from perception.geometry import transform_points
from sim_drivers import perception_bench as pb


def _truth_silhouette_error(scene, holder, smooth: bool) -> tuple[float, float]:
    """Silhouette error of the true pose against the part's segment, and the frame's noise."""
    largest = max(m.diameter for m in holder.models)
    seg = D.segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, None,
                          D.OVERSIZE_RATIO * largest)
    truth = scene.parts[0]
    pixels = max((s.pixels for s in seg.segments), key=lambda p: (scene.object_ids.ravel()[p] == truth.object_id).sum())
    noise_mm = seg.noise.depth_mm if smooth else 0.0
    segment, _ = D.build_segment(0, pixels, None, len(pixels), np.asarray(scene.depth, float), pb.CAMERA,
                                 pb.T_BASE_CAMERA, seg.plane, pb.DETECT_PARAMS, noise_mm)
    v = D._verify(holder.by_name[truth.name], truth.T_base_object, pb.T_BASE_CAMERA, scene.depth, pb.CAMERA,
                  segment, pb.DETECT_PARAMS, seg.plane, seg.noise)
    return v.scores["silhouette_error_mm"], seg.noise.depth_mm


@pytest.mark.parametrize("index", [0, 1, 2, 3])
def test_a_noisy_outline_stays_on_the_true_silhouette(holder, index):
    scene = pb.make_scene(index, "single", holder, "tof", seed=2)
    smoothed, noise = _truth_silhouette_error(scene, holder, smooth=True)
    raw, _ = _truth_silhouette_error(scene, holder, smooth=False)
    assert noise > D.NOISY_SENSOR_MM
    # measured 0.54-0.85 mm smoothed against 1.04-1.61 mm from the raw pixels
    assert smoothed < 0.9
    assert raw > smoothed


@pytest.mark.parametrize("seed", [2, 3, 4])
def test_time_of_flight_blanks_are_found_and_nothing_is_accepted_wrong(holder, seed):
    """Blanks at 1.5 mm noise are found within 1 mm / 1 deg; a bracket may be rejected (on its
    side its narrow faces are mostly smeared edge) but never accepted wrong."""
    outcomes = {}
    for index in range(4):
        scene = pb.make_scene(index, "single", holder, "tof", seed=seed)
        result = D.detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models,
                          pb.DETECT_PARAMS)
        dets = [(d.part_name, d.T_base_part) for d in result.detections]
        for name, outcome, *_ in pb.score_scene(scene, dets, holder)["per_part"]:
            outcomes.setdefault(name, []).append(outcome)
    assert "accepted_wrong" not in sum(outcomes.values(), []), outcomes
    assert outcomes["blank_100x100x5"] == ["success"] * len(outcomes["blank_100x100x5"]), outcomes
    assert len(outcomes["blank_100x100x5"]) >= 1


def _belt_error(plane) -> tuple[float, float]:
    """Tilt (deg) of a fitted belt against the true one, and its height error (mm) at the station."""
    tilt = float(np.degrees(np.arccos(min(1.0, abs(plane.normal @ pb.BELT.normal)))))
    return tilt, float(-plane.signed_distance(pb.STATION[None])[0])


def test_the_belt_is_refitted_level_where_ransac_left_it_tilted(holder):
    """Under 1.5 mm of noise RANSAC's plane, refitted on the inliers of its own hypothesis (one
    sigma), stays tilted with it; the frame's belt is refitted on two sigma of its own band,
    away from the parts, and comes out level (a part lying on it inherits every bit of tilt)."""
    ransac, refitted = [], []
    for index in range(4):
        scene = pb.make_scene(index, "single", holder, "tof", seed=0)
        seg = D.segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS,
                              pb.BELT)
        refitted.append(_belt_error(seg.plane))
        pts = transform_points(pb.T_BASE_CAMERA, scene.points_camera[::20])
        inside = np.all((pts >= pb.ROI_MIN) & (pts <= pb.ROI_MAX), axis=1)
        ransac.append(_belt_error(D.preprocess.fit_plane(pts[inside], pb.DETECT_PARAMS.plane_distance_mm, 0,
                                                         expected=pb.BELT)))
    assert np.median([t for t, _ in ransac]) > 0.04  # the precondition: RANSAC's tilt
    assert max(t for t, _ in refitted) < 0.025
    assert max(abs(h) for _, h in refitted) < 0.04


def test_the_belt_refit_leaves_out_the_parts_and_the_smear_beside_them(holder):
    """In clutter the parts' lowest returns and the smear at their edges lie on one side of the
    belt, inside the refit's band: refitted on every return, the belt rises (the precondition);
    on the returns away from the parts, it does not."""
    def heights():
        out = []
        for index in range(6):
            scene = pb.make_scene(index, "clutter", holder, "tof", seed=0)
            seg = D.segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA,
                                  pb.DETECT_PARAMS, pb.BELT)
            out.append(_belt_error(seg.plane)[1])
        return np.array(out)

    masked = heights()
    refitted = D._refined_belt
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(D, "_refined_belt", lambda plane, sample, sample_camera, part_pixels, *rest:
                   refitted(plane, sample, sample_camera, part_pixels[:0], *rest))
        unmasked = heights()
    assert unmasked.mean() > 0.05  # lifted
    assert abs(masked.mean()) < 0.015 and np.abs(masked).max() < 0.025
