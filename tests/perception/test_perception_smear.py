"""Time of flight smears a bracket lying on its side into mixed pixels: the camera sees two 5-6 mm
strips 50 mm above the belt, and 2 mm of edge smear leaves no clean return on them. The normal
verification rejects even the true pose; perception.smear predicts the smear and judges by that.
What it must never do is accept a wrong pose, a wrong part or a distractor."""

from __future__ import annotations

import collections
import dataclasses

import numpy as np
import pytest
from perception_scenes import (
    assert_every_part_found_and_nothing_else,
    bench_outcomes,
    box_object,
    demo_scene,
)

from perception import detect as D
from perception import smear, sweep
from perception.geometry import pose, pose_error, rotation_about, transform_points
from sim_drivers import perception_bench as pb
from sim_drivers.sensor_model import PROFILES, SceneObject, render_frame

BRACKET = "l_bracket_80x50x40"
BLANK = "blank_100x100x5"



def _on_its_side(holder, seed: int):
    """The first single-part time-of-flight bench scene of this seed with a bracket on its side
    (its 50 mm width upright)."""
    for index in range(1, 80, 2):  # odd scenes hold the bracket
        scene = pb.make_scene(index, "single", holder, "tof", seed)
        (truth,) = scene.parts
        if truth.name == BRACKET and abs(truth.T_base_object[2, 1]) > 0.99:
            return scene
    raise AssertionError(f"no bracket on its side in 80 scenes of seed {seed}")


def _segment_of(points_camera, depth, object_ids, object_id, holder):
    """The frame's segmentation, the segment holding most of the object, and the other segments' pixels."""
    largest = max(m.diameter for m in holder.models)
    seg = D.segment_scene(points_camera, depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, pb.BELT,
                          D.OVERSIZE_RATIO * largest, holder.models)
    ids = object_ids.ravel()
    segment = max(seg.segments, key=lambda s: int((ids[s.pixels] == object_id).sum()))
    blocked = D._others(D._foreground_labels(seg.segments, depth.shape), segment)
    return seg, segment, blocked


def _segmented(scene, holder):
    (truth,) = scene.parts
    return _segment_of(scene.points_camera, scene.depth, scene.object_ids, truth.object_id, holder)


def _judge(holder, scene, T, model_name=BRACKET, blocked=None):
    seg, segment, own_blocked = _segmented(scene, holder)
    frame = smear.Frame(np.asarray(scene.depth, float), pb.CAMERA, pb.T_BASE_CAMERA, seg.plane, seg.noise.depth_mm,
                        seg.noise.edge_band_px)
    return smear.known_pose(holder.by_name[model_name], T, frame, own_blocked if blocked is None else blocked,
                            segment.pixels)


def _turned(T, deg, about_part_axis=None):
    """T turned by deg about the belt normal through the part's origin, or about a part axis."""
    out = T.copy()
    if about_part_axis is None:
        out[:3, :3] = rotation_about((0, 0, 1), np.radians(deg))[:3, :3] @ T[:3, :3]
    else:
        out[:3, :3] = T[:3, :3] @ rotation_about(about_part_axis, np.radians(deg))[:3, :3]
    return out


def _shifted(T, dx, dy):
    out = T.copy()
    out[:2, 3] += (dx, dy)
    return out


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_bracket_on_its_side_is_found_through_the_smear(holder, seed):
    scene = _on_its_side(holder, seed)
    (truth,) = scene.parts
    seg, segment, blocked = _segmented(scene, holder)
    plain = D._verify(holder.by_name[BRACKET], truth.T_base_object, pb.T_BASE_CAMERA, np.asarray(scene.depth, float),
                      pb.CAMERA, segment, pb.DETECT_PARAMS, seg.plane, seg.noise, blocked)
    assert not plain.accepted, "precondition: the normal verification rejects even the true pose"
    result = D.detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, pb.DETECT_PARAMS)
    (found,) = result.detections
    assert found.part_name == BRACKET and "smear_sigma_px" in found.scores
    (scored,) = pb.score_scene(scene, [(found.part_name, found.T_base_part)], holder)["per_part"]
    name, outcome, errors = scored
    assert outcome == "success"
    # measured 0.02-0.23 mm and 0.01-0.10 deg over 66 such brackets (seeds 0 and 1)
    assert errors["t_err_mm"] < 0.5 and errors["r_err_deg"] < 0.5, errors
    # the blur width is fitted: the sensor's 2 mm of smear at the belt's depth
    depth = np.asarray(scene.depth, float)
    expected_px = PROFILES["tof"].edge_smear_mm * pb.CAMERA.fx / float(np.nanmedian(depth))
    assert found.scores["smear_sigma_px"] == pytest.approx(expected_px, rel=0.1)


def test_the_true_pose_passes_and_poses_off_by_a_millimetre_or_a_degree_fail(holder):
    scene = _on_its_side(holder, 0)
    T = scene.parts[0].T_base_object
    truth = _judge(holder, scene, T)
    assert truth is not None and truth.accepted, truth and truth.reason
    wrong = {
        "shifted 1 mm along x": _shifted(T, 1.0, 0.0),
        "shifted 1 mm along y": _shifted(T, 0.0, 1.0),
        "turned 2 deg": _turned(T, 2.0),
        "half a turn about the belt normal": _turned(T, 180.0),
        "on its other side": _turned(T, 180.0, about_part_axis=(1, 0, 0)),
    }
    for what, Tw in wrong.items():
        verdict = _judge(holder, scene, Tw)
        assert verdict is not None and not verdict.accepted, what
    # nor is another part in its place (the blank, on its edge there, stands 100 mm tall)
    other = _judge(holder, scene, T, BLANK)
    assert other is not None and not other.accepted


def test_a_neighbours_pixels_do_not_hide_a_wrong_pose(holder):
    """Pixels of other segments are left out of the fit, but not out of the judgement where the
    model claims material: a pose turned by a half turn, with every pixel around the true part
    said to be another segment's, still shows the belt where it puts its flange."""
    scene = _on_its_side(holder, 1)
    T = scene.parts[0].T_base_object
    _, segment, _ = _segmented(scene, holder)
    blocked = np.ones(scene.depth.shape, dtype=bool)
    blocked.ravel()[segment.pixels] = False
    verdict = _judge(holder, scene, _turned(T, 180.0), blocked=blocked)
    assert verdict is not None and not verdict.accepted
    assert "see-through" in verdict.reason


def test_fine_sensors_and_low_parts_are_left_to_the_normal_verification(holder):
    assert not smear.applies(edge_band_px=6, noisy=False)  # stereo and structured light
    assert not smear.applies(edge_band_px=2, noisy=True)
    assert smear.applies(edge_band_px=5, noisy=True)
    blank_scene = pb.make_scene(0, "single", holder, "tof", 0)
    (truth,) = blank_scene.parts
    assert truth.name == BLANK
    assert _judge(holder, blank_scene, truth.T_base_object, BLANK) is None


@pytest.mark.parametrize(
    "extents",
    [(80.0, 5.0, 50.0), (6.0, 40.0, 50.0), (80.0, 6.0, 40.0), (100.0, 60.0, 45.0), (60.0, 60.0, 40.0)],
    # walls like the strips a bracket on its side shows (its base, its flange), and tall blocks
    ids=["base-like wall", "flange-like wall", "lower wall", "block", "cube"],
)
def test_a_tall_distractor_is_not_accepted_through_the_smear(holder, extents):
    T = pose(rotation_about((0, 0, 1), 0.4), (455.0, 5.0, extents[2] / 2))
    belt = box_object((2000.0, 2000.0, 10.0), pose(t=(450.0, 0.0, -5.0)), pb.BELT_ID)
    frame, _ = render_frame([belt, box_object(extents, T, 7)], pb.T_BASE_CAMERA, pb.INTRINSICS, PROFILES["tof"],
                            np.random.default_rng(3))
    result = D.detect(frame.points, frame.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, pb.DETECT_PARAMS)
    assert result.detections == []
    assert result.rejections and all(r.reason for r in result.rejections)
    assert result.timings_ms["smear"] > 0.0, "the smear path judged it too"
    assert result.timings_ms["sweep"] > 0.0, "from the sweep's placements too"


def test_two_brackets_side_by_side_are_both_found(holder):
    """Clutter: two brackets on their sides, 70 mm apart. Each one's smear reaches the other's
    segment; each is fitted without the other's pixels and judged where its model lies."""
    objects = [box_object((2000.0, 2000.0, 10.0), pose(t=(450.0, 0.0, -5.0)), pb.BELT_ID)]
    model = holder.by_name[BRACKET]
    v, f = holder.meshes[BRACKET]
    on_side = rotation_about((1, 0, 0), np.pi / 2)
    lowest = transform_points(on_side, v)[:, 2].min()
    poses = [pose(rotation_about((0, 0, 1), 0.3), (430.0, -35.0, 0.0)) @ pose(t=(0, 0, -lowest)) @ on_side,
             pose(rotation_about((0, 0, 1), -0.5), (470.0, 35.0, 0.0)) @ pose(t=(0, 0, -lowest)) @ on_side]
    objects += [SceneObject(v, f, T, k + 1) for k, T in enumerate(poses)]
    frame, _ = render_frame(objects, pb.T_BASE_CAMERA, pb.INTRINSICS, PROFILES["tof"], np.random.default_rng(5))
    result = D.detect(frame.points, frame.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, pb.DETECT_PARAMS)
    assert len(result.detections) == 2, [r.reason for r in result.rejections]
    for T in poses:
        d = min(result.detections, key=lambda d: np.linalg.norm(d.T_base_part[:3, 3] - T[:3, 3]))
        assert d.part_name == model.name and "smear_sigma_px" in d.scores
        assert np.linalg.norm(d.T_base_part[:3, 3] - T[:3, 3]) < 0.5


def test_a_bracket_hidden_in_part_by_its_neighbour_is_judged_by_what_shows(holder):
    """Off the optical axis a bracket's 50 mm strip stands in front of the next bracket's in the
    image (time-of-flight clutter, seed 0, scene 40: brackets 5 and 6 on their sides, touching).
    Where the neighbour is seen in front of the prediction it hides the part: that is no evidence
    against the pose (counted, the true poses explained 0.83-0.87 of their returns). Poses a
    millimetre or two degrees off still fail."""
    scene = pb.make_scene(40, "clutter", holder, "tof", 0)
    largest = max(m.diameter for m in holder.models)
    seg = D.segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, pb.BELT,
                          D.OVERSIZE_RATIO * largest, holder.models)
    frame = smear.Frame(np.asarray(scene.depth, float), pb.CAMERA, pb.T_BASE_CAMERA, seg.plane, seg.noise.depth_mm,
                        seg.noise.edge_band_px)
    labels = D._foreground_labels(seg.segments, scene.depth.shape)
    ids = scene.object_ids.ravel()
    model = holder.by_name[BRACKET]
    for object_id in (5, 6):
        (truth,) = [t for t in scene.parts if t.object_id == object_id]
        assert truth.name == BRACKET and abs(truth.T_base_object[2, 1]) > 0.99, "precondition: on its side"
        segment = max(seg.segments, key=lambda s: int((ids[s.pixels] == object_id).sum()))
        blocked = D._others(labels, segment)

        def judged(T, segment=segment, blocked=blocked):
            return smear.known_pose(model, T, frame, blocked, segment.pixels)

        T = truth.T_base_object
        verdict = judged(T)
        assert verdict is not None and verdict.accepted, verdict and verdict.reason
        for what, Tw in {"1 mm along x": _shifted(T, 1.0, 0.0), "1 mm along y": _shifted(T, 0.0, 1.0),
                         "turned 2 deg": _turned(T, 2.0)}.items():
            wrong = judged(Tw)
            assert wrong is not None and not wrong.accepted, (object_id, what)


def test_a_bracket_segmented_with_a_distractor_is_carved_out_at_its_smeared_fit(holder):
    """Time-of-flight clutter, seed 0, scene 25: bracket 2 lies on its side against a distractor,
    and one segment holds both its strips and the distractor's top (more of the distractor's
    pixels than the bracket's). The smeared fit from the sweep's placements sees through nowhere
    but leaves the distractor unexplained, so it fails. Carved at that fit's silhouette, the
    bracket is accepted on its own pixels, and the distractor, left as a segment of its own, is
    not. The frame as a whole finds it so too: from the normal path's starts the smeared fit sees
    through the distractor (0.32 explained), and of two fits that fail, the one that explains more
    is the one carved at."""
    scene = pb.make_scene(25, "clutter", holder, "tof", 0)
    (truth,) = [t for t in scene.parts if t.object_id == 2]
    assert truth.name == BRACKET and abs(truth.T_base_object[2, 1]) > 0.99, "precondition: on its side"
    largest = max(m.diameter for m in holder.models)
    seg = D.segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, pb.BELT,
                          D.OVERSIZE_RATIO * largest, holder.models)
    matcher = D._FrameMatcher(seg, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, pb.DETECT_PARAMS,
                              collections.defaultdict(float))
    ids = scene.object_ids.ravel()
    segment = max(seg.segments, key=lambda s: int((ids[s.pixels] == truth.object_id).sum()))
    distractors = [t.object_id for t in scene.truth if t.kind == "distractor"]
    on_distractor = np.isin(ids[segment.pixels], distractors)
    assert on_distractor.sum() > (ids[segment.pixels] == truth.object_id).sum(), "precondition: with a distractor"
    frame = D._smear_frame(matcher.depth, pb.CAMERA, pb.T_BASE_CAMERA, seg)
    placed = sweep.placements(holder.models, matcher.depth, pb.CAMERA, pb.T_BASE_CAMERA, seg.plane, segment.pixels,
                              smear.first_sigma_px(frame.edge_band_px))
    swept = smear.match([(p.model, p.T_base_part) for p in placed], frame, D._others(matcher.labels, segment),
                        segment.pixels)
    assert not swept.verdict.accepted and swept.verdict.scores["smear_see_through"] <= smear.MAX_SEE_THROUGH, \
        "precondition: the fit fails on the distractor it leaves unexplained, and sees through nowhere"

    rest = matcher._carve_by_smeared(segment, D.Candidate(swept.model, swept.T_base_part, swept.verdict,
                                                          smear.SOURCE), {})
    assert rest is not None and len(matcher.accepted) == 1
    _, found, _ = matcher.accepted[0]
    t_err, r_err = pose_error(found.T_base_part, truth.T_base_object, holder.by_name[BRACKET].symmetry_group)
    assert found.model.name == BRACKET and t_err < 0.5 and r_err < 0.5
    assert rest, "the distractor is left as a segment of its own"
    queue = list(rest)
    while queue:  # matched as the frame would match it: nothing more is accepted
        queue[0:0] = matcher._match(queue.pop(0))
    assert len(matcher.accepted) == 1

    result, scored, outcomes = bench_outcomes(scene, holder)
    assert outcomes[truth.object_id] == "success", [r.reason for r in result.rejections]
    assert "accepted_wrong" not in outcomes.values()
    assert scored["false_positives"] == 0 and scored["distractors_accepted"] == 0


def test_a_fit_carved_out_on_a_distractor_must_explain_its_piece(holder):
    """Time-of-flight clutter, seed 0, scene 38: a segment that is a distractor's top (and 25 of a
    blank's pixels) fails the smeared fit (0.67 explained), and carved at that fit, the piece is
    nearly all distractor. Judged through the smear alone, a bracket there passes (0.94 of the returns
    explained, the carve's own silhouette) while explaining 0.18 of the piece's pixels: without
    the fitness of the piece it is accepted where there is no part (the precondition). With it,
    no bracket is accepted there and every part is found. (The segment is now trimmed of a part
    found since before it gets that far, so the trim is left out to reach the carve. The smeared
    judgement now asks for 0.85 of a segment explained itself, which rejects it too: the
    precondition leaves both guards out.)"""
    scene = pb.make_scene(38, "clutter", holder, "tof", 0)
    with pytest.MonkeyPatch.context() as untrimmed:
        untrimmed.setattr(D._FrameMatcher, "_trimmed", lambda self, work: None)
        with pytest.MonkeyPatch.context() as unguarded_mp:
            unguarded_mp.setattr(D, "_explains_its_piece", lambda found: True)
            unguarded_mp.setattr(D.smear, "MIN_FITNESS", 0.0)  # the smeared judgement's own guard
            _, unguarded, _ = bench_outcomes(scene, holder)
        result, guarded, outcomes = bench_outcomes(scene, holder)
    assert unguarded["false_positives"] >= 1, "precondition: a phantom bracket without the guard"
    assert guarded["false_positives"] == 0 and guarded["distractors_accepted"] == 0
    assert set(outcomes.values()) == {"success"}, [r.reason for r in result.rejections]
    _, scored, outcomes = bench_outcomes(scene, holder)
    assert scored["false_positives"] == 0 and set(outcomes.values()) == {"success"}


def test_a_part_already_found_is_not_carved_out_again(holder):
    """Time-of-flight clutter, seed 2, scene 7: bracket 3 is accepted, and a later segment holds
    bracket 4's pixels and some of bracket 3's. Carved at a smeared fit on bracket 3,
    the piece lies inside bracket 3's claimed silhouette: without the check it is accepted a
    second time, 2.6 mm off (the precondition). With it, bracket 3 is found once. (The later
    segment is now trimmed of bracket 3's pixels first, so the trim is left out to reach the
    carve.)"""
    scene = pb.make_scene(7, "clutter", holder, "tof", 2)
    carve, found_already = D._FrameMatcher._carve_by_smeared, D._found_already

    def carve_unchecked(self, *args):  # the check left out of the carve alone
        D._found_already = lambda pixels, claimed: False
        try:
            return carve(self, *args)
        finally:
            D._found_already = found_already

    with pytest.MonkeyPatch.context() as untrimmed:
        untrimmed.setattr(D._FrameMatcher, "_trimmed", lambda self, work: None)
        with pytest.MonkeyPatch.context() as unchecked:
            unchecked.setattr(D._FrameMatcher, "_carve_by_smeared", carve_unchecked)
            unchecked.setattr(D.smear, "MIN_FITNESS", 0.0)  # the smeared judgement's own guard (below)
            _, unguarded, _ = bench_outcomes(scene, holder, seed=2)
        _, guarded, outcomes = bench_outcomes(scene, holder, seed=2)
    assert unguarded["false_positives"] >= 1, "precondition: a part found twice without the check"
    assert guarded["false_positives"] == 0 and guarded["distractors_accepted"] == 0
    assert "accepted_wrong" not in outcomes.values()
    _, scored, outcomes = bench_outcomes(scene, holder, seed=2)
    assert scored["false_positives"] == 0 and scored["distractors_accepted"] == 0
    assert "accepted_wrong" not in outcomes.values()


def test_a_standing_bracket_in_two_fragments_is_found_joined(holder):
    """Time-of-flight clutter, seed 2, scene 1: bracket 2 stands on its flange, 80 mm tall, in one
    segment with a blank. Once the blank claims its part, the bracket is left in two fragments,
    its top apart from its base; neither is a part alone, and joined they fail the normal path.
    Joined and fitted through the smear, from the sweep's placement over both, it is found."""
    scene = pb.make_scene(1, "clutter", holder, "tof", 2)
    (truth,) = [t for t in scene.parts if t.object_id == 2]
    model = holder.by_name[BRACKET]
    assert truth.name == BRACKET and transform_points(truth.T_base_object, model.vertices)[:, 2].max() > 75.0, \
        "precondition: standing"
    largest = max(m.diameter for m in holder.models)
    seg = D.segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, pb.BELT,
                          D.OVERSIZE_RATIO * largest, holder.models)
    ids = scene.object_ids.ravel()
    segment = max(seg.segments, key=lambda s: int((ids[s.pixels] == truth.object_id).sum()))
    blank = [t.object_id for t in scene.parts if t.name != BRACKET]
    assert max((ids[segment.pixels] == b).sum() for b in blank) > (ids[segment.pixels] == truth.object_id).sum(), \
        "precondition: segmented with a blank"
    result, scored, outcomes = bench_outcomes(scene, holder, seed=2)
    assert outcomes[truth.object_id] == "success", [r.reason for r in result.rejections]
    assert "accepted_wrong" not in outcomes.values()
    assert scored["false_positives"] == 0 and scored["distractors_accepted"] == 0


def _lying_bracket(holder, seed: int):
    """A time-of-flight frame of a bracket lying on its base at the station, alone, segmented."""
    scene = demo_scene(BRACKET, seed, "tof", neighbours=False)
    seg, _, blocked = _segment_of(scene.points_camera, scene.depth, scene.object_id, 1, holder)
    return scene, D._smear_frame(np.asarray(scene.depth, float), pb.CAMERA, pb.T_BASE_CAMERA, seg), blocked


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_polish_brings_a_lying_brackets_pose_in_through_the_smear(holder, seed):
    """smear.polish from a pose 1.2 deg and 1.1 mm off (beyond what the normal fit's worst
    time-of-flight brackets were off) ends within 0.2 mm / 0.2 deg of the truth, as it does from
    the truth, and the prediction there explains the part."""
    scene, frame, blocked = _lying_bracket(holder, seed)
    model = holder.by_name[BRACKET]
    T = scene.T_base_part
    centre = transform_points(T, model.points.mean(axis=0)[None])[0]
    start = T.copy()
    R = rotation_about((0, 0, 1), np.radians(-1.2))[:3, :3]
    start[:3, :3] = R @ T[:3, :3]
    start[:3, 3] = R @ (T[:3, 3] - centre) + centre + np.array([-1.0, 0.5, 0.0])
    assert pose_error(start, T, model.symmetry_group)[1] > 1.1, "precondition: the start is off"
    off = smear.polish(model, start, frame, blocked)
    on = smear.polish(model, T, frame, blocked)
    assert smear.judge(off.scores, frame.noise_mm) == []
    t_err, r_err = pose_error(off.T_base_part, T, model.symmetry_group)
    assert t_err < 0.2 and r_err < 0.2
    # the minimum itself lies there, not only where this start ends (the cost is flat to ~0.05 deg
    # in the turn, so the two ends differ by that much)
    assert all(e < 0.2 for e in pose_error(on.T_base_part, T, model.symmetry_group))


@pytest.mark.parametrize("seed, index, calibrated_belt", [(0, 32, False), (2, 17, True)])
def test_a_brackets_pose_the_outline_fit_gets_wrong_is_polished(holder, monkeypatch, seed, index, calibrated_belt):
    """Time-of-flight clutter. Seed 0, scene 32: the normal fit turns a bracket lying on its base
    0.86 deg about the vertical (the outline of its 5 mm base frays by the noise, and the fit
    follows it). Seed 2, scene 17: a bracket standing among blanks, held almost only by its outline;
    with the belt exactly where calibration puts it (instead of the frame's RANSAC plane, 0.2 deg
    off there), the normal fit accepts it 1.04 deg off, a wrong pose. Polished through the smear,
    each comes within 0.3 mm / 0.3 deg, and every part is found."""
    scene = pb.make_scene(index, "clutter", holder, "tof", seed)
    if calibrated_belt:
        fitted = D.segment_scene
        monkeypatch.setattr(D, "segment_scene", lambda *a, **k: dataclasses.replace(fitted(*a, **k), plane=pb.BELT))
    (truth,) = [t for t in scene.parts if t.name == BRACKET]

    def bracket(result):
        (found,) = [d for d in result.detections if d.part_name == BRACKET]
        return found, pose_error(found.T_base_part, truth.T_base_object, holder.by_name[BRACKET].symmetry_group)

    # at the fine sensor's rotation-sigma limit: the noisy sensor's (0.12 deg) rejects seed 2's pose
    # outright, and the smear then fits the bracket from its starts instead of polishing it
    monkeypatch.setattr(D, "NOISY_ROTATION_SIGMA_DEG", pb.DETECT_PARAMS.max_rotation_sigma_deg)
    with monkeypatch.context() as m:
        m.setattr(D._FrameMatcher, "_polish_accepted", lambda self: None)
        before, _, _ = bench_outcomes(scene, holder, seed)
    assert bracket(before)[1][1] > 0.8, "precondition: the outline fit is off"
    result, scored, outcomes = bench_outcomes(scene, holder, seed)
    found, (t_err, r_err) = bracket(result)
    assert "polish_shift_mm" in found.scores
    assert r_err < 0.3 and t_err < 0.3
    assert set(outcomes.values()) == {"success"}
    assert scored["false_positives"] == 0 and scored["distractors_accepted"] == 0


def test_a_polish_that_moves_the_part_far_rejects_it(holder, monkeypatch):
    """Where the fit through the smear ends farther from the normal fit than POLISH_AGREE, the two
    disagree about where the part is: rejected with that reason, never reported at either pose."""
    scene = demo_scene(BRACKET, 0, "tof", neighbours=False)
    params = pb.DETECT_PARAMS
    found = D.detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, params,
                     expected_plane=pb.BELT)
    assert [d.part_name for d in found.detections] == [BRACKET], "precondition: found"
    assert "polish_shift_mm" in found.detections[0].scores
    real = smear.polish

    def pushed(model, T, frame, blocked=None):
        f = real(model, T, frame, blocked)
        moved = f.T_base_part.copy()
        moved[:3, 3] += (D.POLISH_AGREE_MM + 0.5, 0.0, 0.0)
        return dataclasses.replace(f, T_base_part=moved)

    monkeypatch.setattr(smear, "polish", pushed)
    result = D.detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, params,
                      expected_plane=pb.BELT)
    assert result.detections == []
    assert any(r.reason.startswith("outline and smeared heights disagree") for r in result.rejections)


@pytest.mark.parametrize("seed", [2, 3])
def test_a_step_that_failed_is_not_rendered_again_unchanged(holder, monkeypatch, seed):
    """A polish near its minimum proposes a step that raises the cost. Levenberg's tenfold damping
    from the ~1e-6 a converging fit has decayed to shortens that step by under a percent, so the
    same pose was rendered up to four times (the precondition: without RETRY_DAMPING). With it, no
    two renderings of a fit are of one pose, and the polished pose stays within 0.005 mm / deg."""
    scene, frame, blocked = _lying_bracket(holder, seed)
    model = holder.by_name[BRACKET]
    rendered = []
    real = smear._Scene.unblurred
    monkeypatch.setattr(smear._Scene, "unblurred", lambda self, m, T: rendered.append(T.copy()) or real(self, m, T))

    def polished():
        rendered.clear()
        f = smear.polish(model, scene.T_base_part, frame, blocked)
        # (a tenth of what the fit counts as a move: smear.CONVERGED)
        repeats = sum(all(e < 0.002 for e in pose_error(a, b)) for a, b in zip(rendered[:-1], rendered[1:], strict=True))
        return f, repeats

    with monkeypatch.context() as m:
        m.setattr(smear, "RETRY_DAMPING", 0.0)
        before, repeats_before = polished()
    assert repeats_before > 0, "precondition: a failed step rendered again unchanged"
    after, repeats = polished()
    assert repeats == 0
    assert all(e < 0.005 for e in pose_error(after.T_base_part, before.T_base_part, model.symmetry_group))


def _normal_equations_in_numpy(scene, predicted, compared, centre, blur_column, r, w):
    """_Scene.normal_equations as numpy would take it: the Jacobian whole, then J^T W J."""
    cam, win = scene.camera, scene.window
    gv, gu = np.gradient(predicted)
    gu, gv = gu[compared], gv[compared]
    moving = (np.abs(gu) + np.abs(gv) > 1e-9) & scene.grid[compared]
    where = np.zeros_like(compared)
    where[compared] = moving
    vv, uu = np.nonzero(where)
    z = predicted[vv, uu]
    x = (uu + win.u0 - cam.cx) / cam.fx * z
    y = (vv + win.v0 - cam.cy) / cam.fy * z
    R_cb = scene.T_camera_base[:3, :3]
    e1, e2, up = scene.axes
    a = np.stack([x, y, z], axis=-1) @ scene.T_base_camera[:3, :3].T + scene.T_base_camera[:3, 3] - centre
    motions = [R_cb @ e1, R_cb @ e2, np.radians(1.0) * np.cross(up, a) @ R_cb.T]
    J = np.zeros((len(r), 4))
    rows = np.flatnonzero(moving)
    for k, dX in enumerate(motions):
        dX = np.atleast_2d(dX)
        du = cam.fx * (dX[:, 0] * z - x * dX[:, 2]) / z**2
        dv = cam.fy * (dX[:, 1] * z - y * dX[:, 2]) / z**2
        J[rows, k] = gu[rows] * du + gv[rows] * dv
    J[:, 3] = blur_column
    return J.T @ (J * w[:, None]), -J.T @ (w * r)


@pytest.mark.parametrize("seed", [0, 1])
def test_the_compiled_normal_equations_are_numpys(holder, seed):
    """The smeared fit's normal equations, compiled, agree with numpy's Jacobian taken whole, on a
    lying bracket's window at poses on and off the part; with the pose fixed, only the blur width
    has a column."""
    scene_, frame, blocked = _lying_bracket(holder, seed)
    model = holder.by_name[BRACKET]
    sigma0 = smear.first_sigma_px(frame.edge_band_px)
    for T in (scene_.T_base_part, _shifted(_turned(scene_.T_base_part, 2.0), 1.5, -1.0)):
        s = smear._scene_for(model, T, frame, sigma0, blocked)
        sharp = s.unblurred(model, T)
        predicted = s.blurred(sharp, sigma0)
        compared = s.compared(sharp)
        r = (s.observed - predicted)[compared]
        w = smear._cauchy_weights(r, smear.CAUCHY_SIGMAS * s.noise_mm)
        blur_column = -(s.blurred(sharp, sigma0 + smear.STEP_PX) - predicted)[compared] / smear.STEP_PX
        centre = transform_points(T, model.points.mean(axis=0)[None])[0]
        H, g = s.normal_equations(predicted, compared, centre, blur_column, r, w, False)
        H_ref, g_ref = _normal_equations_in_numpy(s, predicted, compared, centre, blur_column, r, w)
        assert np.abs(H_ref[:3, :3]).max() > 0, "precondition: the pose moves the prediction"
        np.testing.assert_allclose(H, H_ref, rtol=1e-9, atol=1e-9 * np.abs(H_ref).max())
        np.testing.assert_allclose(g, g_ref, rtol=1e-9, atol=1e-9 * np.abs(g_ref).max())
        H_fixed, g_fixed = s.normal_equations(predicted, compared, centre, blur_column, r, w, True)
        assert not H_fixed[:3].any() and not H_fixed[:, :3].any() and not g_fixed[:3].any()
        np.testing.assert_allclose(H_fixed[3, 3], H_ref[3, 3], rtol=1e-12)


def test_a_single_return_above_the_belt_is_not_judged_but_a_strip_of_them_is():
    height = np.zeros((14, 14))
    height[2, 2] = 9.0  # a flying pixel
    height[2, 8] = height[3, 9] = 9.0  # two, diagonal neighbours
    height[6:8, 1:11] = 9.0  # a strip two pixels wide: a 3 mm wall's top edge is five
    height[10:13, 4:7] = 9.0  # a small patch
    height[11, 10] = np.nan  # no return: belt
    seen = smear._seen_above(height, 4.5)
    assert not seen[:4].any() and not seen[11, 10]
    # a surface is seen but for its corners (a median), and not widened
    assert seen[6:8, 2:10].all() and seen[11, 4:7].all() and seen[10:13, 5].all()
    assert seen.sum() == 16 + 5


def test_a_thin_part_standing_in_clutter_is_not_judged_by_the_belts_flying_pixels(z_bracket, monkeypatch):
    """Time-of-flight clutter, seed 0, scene 5: three Z brackets on their sides (two 3 mm strips
    each, ~1400 returns judged). Picked because they lie above the belt, the window's flying
    pixels and noise tails were 4-7 % of what their true poses were judged on (each an outlier),
    and the true poses explained 0.90-0.94 of the returns, one of them by 0.001 over the 0.90 the
    smeared judgement needs. Left out, the same poses explain 0.95 or more."""
    scene = pb.make_scene(5, "clutter", z_bracket, "tof", 0)
    standing = [t for t in scene.parts if abs(t.T_base_object[2, 2]) < 0.2]
    assert len(standing) == 3

    def ratios():
        out = []
        for t in standing:
            seg, segment, blocked = _segment_of(scene.points_camera, scene.depth, scene.object_ids, t.object_id,
                                                z_bracket)
            frame = smear.Frame(np.asarray(scene.depth, float), pb.CAMERA, pb.T_BASE_CAMERA, seg.plane,
                                seg.noise.depth_mm, seg.noise.edge_band_px)
            sigma0 = smear.first_sigma_px(frame.edge_band_px)
            window = smear._scene_for(z_bracket.by_name[t.name], t.T_base_object, frame, sigma0, blocked)
            f = smear.fit(z_bracket.by_name[t.name], t.T_base_object, window, sigma0, pose_fixed=True)
            out.append(f.scores["smear_inlier_ratio"])
        return np.array(out)

    with monkeypatch.context() as m:
        m.setattr(smear, "SEEN_ABOVE_MEDIAN_PX", 1)  # every return above the belt judged
        before = ratios()
    assert before.min() < smear.MIN_INLIER_RATIO + 0.01, f"precondition: a true pose near the bar {before}"
    after = ratios()
    assert after.min() >= 0.95 and (after > before + 0.02).all(), (before, after)


def test_a_half_turn_the_inlier_ratio_cannot_tell_is_told_by_the_likelihood(z_bracket, monkeypatch):
    """Time-of-flight clutter, seed 0, scene 8: a Z bracket lying flat and its half turn on the
    belt differ over ~7400 pixels, mostly within the 3 sigma the inlier ratio counts (0.989 and
    0.983 of the returns explained). Where the two predictions differ, the returns favour the
    truth by ~4500 nats: decisive, so the half turn makes the pose no ambiguity."""
    scene = pb.make_scene(8, "clutter", z_bracket, "tof", 0)
    with monkeypatch.context() as m:
        m.setattr(smear, "evidence", lambda *args, **kwargs: smear.Evidence(0.0, 0))
        _, _, outcomes = bench_outcomes(scene, z_bracket)
        assert "rejected" in outcomes.values(), f"precondition: rejected as ambiguous without the likelihood {outcomes}"
    assert_every_part_found_and_nothing_else(*bench_outcomes(scene, z_bracket)[1:])


def test_a_fit_the_likelihood_favours_is_chosen_over_one_with_a_higher_inlier_ratio(z_bracket, monkeypatch):
    """Time-of-flight clutter, seed 0, scene 35: a flat Z bracket's segment holds a piece of its
    neighbour too. A fit 20 mm off explained 0.992 of the returns, the true pose 0.990; the
    returns where their predictions differ favour the truth by ~8500 nats, so it is the one
    judged (and the pose 20 mm off, beaten decisively, is no rival)."""
    scene = pb.make_scene(35, "clutter", z_bracket, "tof", 0)
    with monkeypatch.context() as m:
        m.setattr(smear, "LIKELIEST_ROUNDS", 0)
        _, _, outcomes = bench_outcomes(scene, z_bracket)
        assert "rejected" in outcomes.values(), f"precondition: rejected judged on the higher ratio {outcomes}"
    assert_every_part_found_and_nothing_else(*bench_outcomes(scene, z_bracket)[1:])


def test_a_polish_the_returns_do_not_favour_is_not_taken(z_bracket, monkeypatch):
    """Time-of-flight clutter, seed 1, scene 22: a Z bracket resting on its hull face, accepted by
    the normal path 0.09 deg off. Fitted through the smear it turned 1 deg about the belt normal
    (1.03 deg off: accepted wrong), its blur widened to 4.0 px (the frame's is 3.7); through that
    blur the returns favour the pose it started from (~22 nats), so that pose is kept."""
    scene = pb.make_scene(22, "clutter", z_bracket, "tof", 1)
    with monkeypatch.context() as m:
        m.setattr(D, "POLISH_MIN_NATS", -np.inf)  # every polish that explains the part taken
        _, _, outcomes = bench_outcomes(scene, z_bracket, 1)
        assert outcomes[4] == "accepted_wrong", f"precondition: polished off {outcomes}"
    _, scored, outcomes = bench_outcomes(scene, z_bracket, 1)
    assert_every_part_found_and_nothing_else(scored, outcomes)
    kept = dict(zip([t.object_id for t in scene.parts], scored["per_part"], strict=True))[4][2]
    assert kept["r_err_deg"] < 0.5, kept  # the normal fit's pose


def test_a_polish_whose_prediction_explains_the_part_poorly_is_not_taken(z_bracket, monkeypatch):
    """Time-of-flight clutter, seed 2, scene 39: a Z bracket tilted on its hull face, accepted by the
    normal path 0.53 mm and 0.05 deg off. Its smeared prediction explains only 0.900 of the
    returns, the truth's 0.898 (the polishes that help explain 0.975 or more), and fitted
    through it the bracket moved 0.9 mm and turned 1 deg, within the polish's agreement and with
    the likelihood for it (20 nats): 1.42 mm and 1.01 deg off, accepted wrong (the precondition,
    with the judgement's own 0.90 as the bar). The normal fit's pose is kept."""
    scene = pb.make_scene(39, "clutter", z_bracket, "tof", 2)
    with monkeypatch.context() as m:
        m.setattr(D, "POLISH_MIN_INLIER_RATIO", smear.MIN_INLIER_RATIO)
        _, _, outcomes = bench_outcomes(scene, z_bracket, 2)
        assert outcomes[3] == "accepted_wrong", f"precondition: polished off {outcomes}"
    _, scored, outcomes = bench_outcomes(scene, z_bracket, 2)
    assert_every_part_found_and_nothing_else(scored, outcomes)
    kept = dict(zip([t.object_id for t in scene.parts], scored["per_part"], strict=True))[3][2]
    assert kept["r_err_deg"] < 0.5 and kept["t_err_mm"] < 1.0, kept  # the normal fit's pose


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_seen_above_is_the_median_of_the_heights_around_each_return(seed):
    """_seen_above counts the pixels above instead of sorting: the same as the 3 x 3 median filter
    (no return as belt, edges repeated), on noisy heights with dropouts and strips."""
    from scipy import ndimage

    rng = np.random.default_rng(seed)
    height = rng.normal(0.0, 3.0, (97, 131))
    height[20:24, 10:90] += 9.0
    height[rng.random(height.shape) < 0.1] = np.nan
    tol = 4.5
    median = ndimage.median_filter(np.nan_to_num(height, nan=0.0), smear.SEEN_ABOVE_MEDIAN_PX, mode="nearest") > tol
    assert 0 < median.sum() < median.size // 4, "precondition: some returns, not most, seen above"
    np.testing.assert_array_equal(smear._seen_above(height, tol), median)
