"""In time-of-flight clutter a bracket on its side is two smeared strips, and the segmentation
splits them or mixes them with a neighbour, so no pose of the normal path starts near it.
perception.sweep finds starts in the smeared heights themselves: every rest face and turn of the
model, rendered at the segment and blurred, matched at every shift by FFT correlation."""

from __future__ import annotations

import numpy as np
import pytest
from perception_scenes import assert_every_part_found_and_nothing_else, bench_outcomes
from scipy import ndimage

from perception import detect as D
from perception import smear, sweep
from perception.geometry import pose_error
from sim_drivers import perception_bench as pb

BRACKET = "l_bracket_80x50x40"



def test_the_misfit_by_fft_is_the_misfit_summed_at_every_shift():
    rng = np.random.default_rng(0)
    sigma, n = 1.2, 15
    heights = np.zeros((2, n, n))
    heights[:, 5:10, 4:11] = rng.uniform(10.0, 50.0, size=(2, 5, 7))  # a border of 4 sigma stays empty
    # the footprint grown by one pixel, as the sweep's: the blur reaches beyond it, and the sum
    # is over the footprint alone (a tall neighbour just outside it is no match)
    footprints = ndimage.binary_dilation(heights > 0, structure=np.ones((1, 3, 3), dtype=bool)).astype(float)
    observed = rng.uniform(0.0, 40.0, size=(20, 17))
    segment = rng.random(observed.shape) < 0.3
    misfit, on_segment = sweep.height_misfit(heights, footprints, observed, segment, sigma)
    assert misfit.shape == on_segment.shape == (2, 20, 17)
    half = n // 2
    padded = np.zeros((20 + n, 17 + n))  # the belt (0) beyond the observation
    padded[half : half + 20, half : half + 17] = observed
    seg_padded = np.zeros(padded.shape)
    seg_padded[half : half + 20, half : half + 17] = segment
    for k in range(2):
        blurred = ndimage.gaussian_filter(heights[k], sigma, mode="constant", truncate=6.0)
        for a, b in [(0, 0), (7, 3), (19, 16), (10, 0), (0, 12)]:
            window = padded[a : a + n, b : b + n]  # the template centred on (a, b)
            w = footprints[k]
            assert misfit[k, a, b] == pytest.approx((w * (window - blurred) ** 2).sum() / w.sum(), rel=1e-3)
            assert on_segment[k, a, b] == pytest.approx((w * seg_padded[a : a + n, b : b + n]).sum() / w.sum(),
                                                        abs=1e-4)


def _split_bracket_on_its_side(holder, seed: int):
    """The first time-of-flight clutter scene of this seed where a bracket on its side is split:
    the segment holding most of its pixels holds less than half of them (and no other bracket)."""
    largest = max(m.diameter for m in holder.models)
    for index in range(30):
        scene = pb.make_scene(index, "clutter", holder, "tof", seed)
        seg = D.segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS,
                              pb.BELT, D.OVERSIZE_RATIO * largest, holder.models)
        ids = scene.object_ids.ravel()
        for truth in scene.parts:
            if truth.name != BRACKET or abs(truth.T_base_object[2, 1]) < 0.99:
                continue
            own = ids == truth.object_id
            segment = max(seg.segments, key=lambda s: int(own[s.pixels].sum()))
            others = set(ids[segment.pixels].tolist()) - {truth.object_id}
            if own[segment.pixels].sum() < 0.5 * own.sum() and not any(
                    p.object_id in others and p.name == BRACKET for p in scene.parts):
                return scene, seg, segment, truth
    raise AssertionError(f"no split bracket on its side in 30 clutter scenes of seed {seed}")


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_best_placement_of_a_split_bracket_is_near_its_pose(holder, seed):
    scene, seg, segment, truth = _split_bracket_on_its_side(holder, seed)
    placed = sweep.placements(holder.models, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, seg.plane, segment.pixels,
                              smear.first_sigma_px(seg.noise.edge_band_px))
    assert placed, "the segment stands tall enough to be swept"
    best = placed[0]
    assert best.model.name == BRACKET
    t_err, r_err = pose_error(best.T_base_part, truth.T_base_object, best.model.symmetry_group)
    # the smeared fit converges from 4 mm / 6 deg off (measured); a bin and half a turn step is
    # 0.8 mm and 5 deg, the seed 0 clutter's best placements were 0.2-1.5 mm and 0.4-4.6 deg off
    assert t_err < 3.0 and r_err < 6.0, (t_err, r_err)
    # every placement lies on a rest face: on the belt, not in it
    for p in placed:
        lowest = seg.plane.signed_distance((p.T_base_part[:3, :3] @ p.model.vertices.T).T + p.T_base_part[:3, 3]).min()
        assert abs(lowest) < 0.5


def test_the_split_bracket_is_found_in_its_clutter(holder):
    scene, _, _, truth = _split_bracket_on_its_side(holder, 0)
    result, scored, outcomes = bench_outcomes(scene, holder)
    assert outcomes[truth.object_id] == "success", [r.reason for r in result.rejections]
    assert "accepted_wrong" not in outcomes.values()
    assert scored["false_positives"] == 0
    assert result.timings_ms["sweep"] > 0.0, "found through the sweep"


def test_low_segments_and_plates_are_not_swept(holder):
    blank = holder.by_name["blank_100x100x5"]
    scene = pb.make_scene(0, "single", holder, "tof", 0)
    assert scene.parts[0].name == blank.name
    largest = max(m.diameter for m in holder.models)
    seg = D.segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, pb.BELT,
                          D.OVERSIZE_RATIO * largest, holder.models)
    (segment,) = seg.segments
    # a 5 mm plate has no rest face tall enough, and a 5 mm segment is no bracket's top
    assert sweep.placements([blank], scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, seg.plane, segment.pixels, 3.0) == []
    assert sweep.placements(holder.models, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, seg.plane, segment.pixels,
                            3.0) == []


def test_two_touching_brackets_in_one_segment_are_each_swept_and_found(holder):
    """Time-of-flight clutter, seed 2, scene 30: brackets 3 and 4 each lie tilted on the hull face
    across their flanges, touching, and one segment holds both (about 15 000 pixels each). The
    yaw search centres its placements on the pair and the smeared fit counts the other's returns
    against either; the sweep places one on each, and from there the normal fit and verification
    find them. (Summed over all of the blurred template instead of its footprint, the misfit was
    lowest between the two, where neither was.)"""
    scene = pb.make_scene(30, "clutter", holder, "tof", 2)
    pair = [t for t in scene.parts if t.object_id in (3, 4)]
    assert len(pair) == 2 and all(t.name == BRACKET for t in pair)
    largest = max(m.diameter for m in holder.models)
    seg = D.segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, pb.BELT,
                          D.OVERSIZE_RATIO * largest, holder.models)
    ids = scene.object_ids.ravel()
    segment = max(seg.segments, key=lambda s: int((ids[s.pixels] == 3).sum()))
    assert all((ids[segment.pixels] == t.object_id).sum() > 0.9 * (ids == t.object_id).sum() for t in pair), \
        "precondition: one segment holds both"
    placed = sweep.placements(holder.models, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, seg.plane, segment.pixels,
                              smear.first_sigma_px(seg.noise.edge_band_px))
    for truth in pair:
        errors = [pose_error(p.T_base_part, truth.T_base_object, p.model.symmetry_group) for p in placed[:2]]
        assert any(t < 3.0 and r < 6.0 for t, r in errors), (truth.object_id, errors)
    result, scored, outcomes = bench_outcomes(scene, holder, seed=2)
    assert outcomes[3] == outcomes[4] == "success", [r.reason for r in result.rejections]
    assert "accepted_wrong" not in outcomes.values()
    assert scored["false_positives"] == 0 and scored["distractors_accepted"] == 0
    assert result.timings_ms["sweep"] > 0.0
    sharp = [d for d in result.detections if d.part_name == BRACKET and "smear_sigma_px" not in d.scores]
    assert len(sharp) >= 2, "judged by the normal verification, not through the smear"


def _placed(*mse):
    return [sweep.Placement(None, np.eye(4), m) for m in mse]


def test_only_the_best_of_placements_that_fit_alike_is_fitted():
    flat = _placed(60.0, 61.0, 62.0, 75.0)
    assert sweep.worth_fitting(flat) == flat[:1]
    standing_out = _placed(94.8, 137.4, 153.1, 184.6)  # a bracket found so (time of flight, seed 1)
    assert sweep.worth_fitting(standing_out) == standing_out
    two = _placed(50.0, 51.0)
    assert sweep.worth_fitting(two) == two  # too few to tell
    assert sweep.worth_fitting([]) == []


def test_a_distractors_flat_placements_cost_fewer_fits_and_change_no_outcome(holder, monkeypatch):
    """Time-of-flight clutter, seed 1, scene 8: five parts, and two distractors' segments whose
    sweeps place every turn alike (third-best misfit within 1.1x of the best). Fitted from their
    best placement alone, the frame's outcome is the one fitting from every placement gave."""
    scene = pb.make_scene(8, "clutter", holder, "tof", 1)
    fits, real_fit = [], smear.fit
    monkeypatch.setattr(smear, "fit", lambda *a, **k: fits.append(1) or real_fit(*a, **k))
    with monkeypatch.context() as m:
        m.setattr(sweep, "worth_fitting", lambda placed: placed)
        every, scored_every, outcomes_every = bench_outcomes(scene, holder, seed=1)
    fits_every, fits[:] = len(fits), []
    result, scored, outcomes = bench_outcomes(scene, holder, seed=1)
    assert_every_part_found_and_nothing_else(scored_every, outcomes_every)  # precondition
    assert outcomes == outcomes_every
    assert_every_part_found_and_nothing_else(scored, outcomes)
    for a, b in zip(every.detections, result.detections, strict=True):
        assert a.part_name == b.part_name
        np.testing.assert_allclose(a.T_base_part, b.T_base_part, atol=1e-9)
    assert len(fits) < fits_every, (len(fits), fits_every)
