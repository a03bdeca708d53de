"""A noisy sensor (the benchmark's time-of-flight profile: 1.5 mm depth noise, 2 mm edge smear):
the outline is taken from smoothed heights, scattered belt returns are dropped before clustering,
and what cannot be told is rejected, never accepted wrong."""

from __future__ import annotations

import numpy as np
import pytest
from perception_scenes import REPO

from cell.config_loader import load_recipe
from cell.vision import model_spec
from perception import detect as D
from sim_drivers import perception_bench as pb


@pytest.fixture(scope="module")
def holder(model_cache):
    specs = [model_spec(load_recipe(p)) for p in sorted((REPO / "configs" / "parts").glob("*.yaml"))]
    return pb._Models(specs, model_cache)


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
