"""Clutter: touching parts that one cluster merges, a tall part that comes apart into two clusters,
and distractors. Scenes come from the benchmark's generator (known ground truth per pixel); each
test first checks that its scene really shows the situation it is about, so it cannot pass vacuously.
"""

from __future__ import annotations

from collections import Counter
from dataclasses import replace

import numpy as np
import pytest
from perception_scenes import assert_every_part_found_and_nothing_else, bench_outcomes

from perception import detect as D
from perception import verify
from perception.detect import OVERSIZE_RATIO, detect, segment_scene
from perception.geometry import pose, pose_error, rotation_about
from sim_drivers import perception_bench as pb


def _segments(scene, holder):
    largest = max(m.diameter for m in holder.models)
    return segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, None,
                         OVERSIZE_RATIO * largest).segments


def _carved_segmentation(scene, holder):
    """The frame's segmentation as detect makes it (oversize clusters carved by the models)."""
    largest = max(m.diameter for m in holder.models)
    return segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, None,
                         OVERSIZE_RATIO * largest, holder.models)


def _outcomes(scene, holder):
    result = detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, pb.DETECT_PARAMS)
    dets = [(d.part_name, d.T_base_part) for d in result.detections]
    return [outcome for _, outcome, *_ in pb.score_scene(scene, dets, holder)["per_part"]]


def _parts_in(segment, scene) -> Counter:
    part_ids = {t.object_id for t in scene.parts}
    ids = scene.object_ids.ravel()[segment.pixels]
    return Counter(int(i) for i in ids if int(i) in part_ids)


def test_touching_parts_merged_into_one_cluster_are_each_found(holder):
    scene = pb.make_scene(0, "clutter", holder, "structured_light", seed=1)
    merged = [s for s in _segments(scene, holder)
              if sum(1 for n in _parts_in(s, scene).values() if n > 0.1 * len(s.pixels)) >= 2]
    assert merged, "precondition: two parts share one cluster"
    outcomes = _outcomes(scene, holder)
    assert outcomes.count("success") == len(scene.parts), outcomes


def test_a_tall_part_seen_as_two_clusters_is_found_once(holder):
    scene = pb.make_scene(10, "clutter", holder, "structured_light", seed=1)
    segments = _segments(scene, holder)
    split = [t for t in scene.parts
             if sum(1 for s in segments if _parts_in(s, scene)[t.object_id] > 500) >= 2]
    assert split, "precondition: one part's pixels fall into two clusters"
    outcomes = _outcomes(scene, holder)
    assert outcomes.count("success") == len(scene.parts), outcomes


def test_blanks_pressed_flush_together_are_carved_apart_by_their_footprints(holder):
    scene = pb.make_scene(1, "clutter", holder, "structured_light", seed=0)
    blanks = {t.object_id for t in scene.parts if t.name == "blank_100x100x5"}
    largest = max(m.diameter for m in holder.models)
    uncarved = segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, None,
                             OVERSIZE_RATIO * largest).segments
    assert any(sum(_parts_in(s, scene)[b] > 0.2 * len(s.pixels) for b in blanks) >= 3 for s in uncarved), (
        "precondition: three blanks in one cluster no gap divides")
    carved = segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, None,
                           OVERSIZE_RATIO * largest, holder.models).segments
    for b in blanks:  # each blank is (nearly all of) a segment of its own
        assert any(_parts_in(s, scene)[b] > 0.95 * len(s.pixels) for s in carved), b
    result = detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, pb.DETECT_PARAMS)
    dets = [(d.part_name, d.T_base_part) for d in result.detections]
    per_part = pb.score_scene(scene, dets, holder)["per_part"]
    assert [o for name, o, *_ in per_part if name == "blank_100x100x5"] == ["success"] * len(blanks), per_part
    assert "accepted_wrong" not in [o for _, o, *_ in per_part]


def test_cluttered_scenes_find_parts_or_reject_them_never_wrong(holder):
    outcomes = []
    for seed in (0, 3, 4):
        for index in range(2):
            scene = pb.make_scene(index, "clutter", holder, "structured_light", seed=seed)
            outcomes += _outcomes(scene, holder)
    assert "accepted_wrong" not in outcomes, outcomes
    # measured 22 of 23 (18 before the footprint carving: three blanks pressed flush in seed 0,
    # scene 1 formed one cluster); the miss is a bracket on its side whose outline coverage is 0.76
    assert outcomes.count("success") >= 0.85 * len(outcomes), outcomes


def test_a_flange_top_merged_with_a_distractor_does_not_hide_the_bracket(holder):
    """The flange top of a bracket standing on its base comes apart from the base (the wall between
    hides the belt) and merges with a distractor it touches at the same height. The base's pose
    predicts an outline there that its own segment cannot show: that outline is not asked for,
    and the flange top's depth is still checked."""
    scene = pb.make_scene(3, "clutter", holder, "stereo", seed=0)
    distractors = {int(i) for i in scene.object_ids.ravel() if i >= 1000}
    brackets = {t.object_id for t in scene.parts if t.name == "l_bracket_80x50x40"}
    ids = scene.object_ids.ravel()
    shared = [s for s in _segments(scene, holder)
              if any((ids[s.pixels] == b).sum() > 500 for b in brackets)
              and any((ids[s.pixels] == d).sum() > 500 for d in distractors)]
    assert shared, "precondition: a bracket's flange top and a distractor share one segment"
    outcomes = _outcomes(scene, holder)
    assert "accepted_wrong" not in outcomes, outcomes
    assert outcomes.count("success") == len(scene.parts), outcomes


@pytest.mark.parametrize(("profile", "index"), [("stereo", 3), ("structured_light", 29)])
def test_a_fragment_joined_with_a_distractors_segment_is_found_and_the_distractor_left_over(holder, profile, index):
    """A part comes apart into two segments, one of them shared with a touching distractor's top.
    The part is found all the same, and nothing is accepted wrong. (Stereo scene 40 showed this
    until flying pixels were dropped in the image: the wall of that bracket now holds its flange
    and base together. Of seed 0's 50 scenes, 6 show it in stereo and 6 in structured light;
    one of each is checked here.)"""
    scene = pb.make_scene(index, "clutter", holder, profile, seed=0)
    ids = scene.object_ids.ravel()
    distractors = {int(i) for i in ids if i >= 1000}
    segments = _segments(scene, holder)
    split = [t for t in scene.parts
             if sum(1 for s in segments if (ids[s.pixels] == t.object_id).sum() > 500) >= 2
             and any((ids[s.pixels] == t.object_id).sum() > 500 and (ids[s.pixels] == d).sum() > 500
                     for s in segments for d in distractors)]
    assert split, "precondition: a part in two segments, one of them shared with a distractor"
    outcomes = dict(zip([t.object_id for t in scene.parts], _outcomes(scene, holder), strict=True))
    assert "accepted_wrong" not in outcomes.values(), outcomes
    assert all(outcomes[t.object_id] == "success" for t in split), outcomes


def test_fragments_joined_into_a_part_that_leaves_a_distractor_over_are_accepted(holder, monkeypatch):
    """Two rejected fragments joined: the bracket verifies on the union but explains only part of
    it, and is accepted because it claims most of each fragment; what it leaves over (a touching
    distractor's top) is matched again and rejected (stereo, seed 0 scene 40)."""
    from perception import detect as det

    explained_both = []
    original = det._FrameMatcher._explains_both

    def recorded(self, *args):
        explained_both.append(original(self, *args))
        return explained_both[-1]

    monkeypatch.setattr(det._FrameMatcher, "_explains_both", recorded)
    scene = pb.make_scene(40, "clutter", holder, "stereo", seed=0)
    result = detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, pb.DETECT_PARAMS)
    assert any(explained_both), "precondition: a part is accepted on two joined fragments it explains"
    score = pb.score_scene(scene, [(d.part_name, d.T_base_part) for d in result.detections], holder)
    outcomes = [outcome for _, outcome, *_ in score["per_part"]]
    assert outcomes.count("success") == len(scene.parts), outcomes
    assert score["false_positives"] == 0 and score["distractors_accepted"] == 0


def test_two_parts_no_cut_separates_are_carved_apart_by_the_near_miss_silhouette(holder):
    """A tipped bracket and a bracket on its side share one segment that no erosion cuts. The
    tipped bracket's best pose explains most of it but is pulled 4.5 mm along by its neighbour's
    pixels and rejected. The pixels inside that pose's silhouette and those outside are matched
    again apart: the bracket on its side is found outside, and nothing is accepted wrong."""
    scene = pb.make_scene(40, "clutter", holder, "stereo", seed=0)
    up = {t.object_id: t.T_base_object[2, 2] for t in scene.parts}  # the part's z axis, upwards
    side = {t.object_id for t in scene.parts if abs(t.T_base_object[2, 1]) > 0.99}  # y up: on its side
    shared = [Counter({i: n for i, n in _parts_in(s, scene).items() if n > 2000}) for s in _segments(scene, holder)]
    pairs = [c.most_common() for c in shared if len(c) == 2]
    pairs = [(a, b) for (a, _), (b, _) in pairs if up[a] < -0.5 and b in side]
    assert pairs, "precondition: a tipped, upside-down bracket and one on its side share one segment"
    (_, neighbour), = pairs
    outcomes = dict(zip([t.object_id for t in scene.parts], _outcomes(scene, holder), strict=True))
    assert "accepted_wrong" not in outcomes.values(), outcomes
    assert outcomes[neighbour] == "success", outcomes


def _found_where_the_normal_path_missed(holder, scene, seed, *left_out):
    """Object ids missed with each of `left_out` ((owner, attribute, stand-in)) patched into
    perception.detect, and the outcomes and score without them."""
    with pytest.MonkeyPatch.context() as mp:
        for patch in left_out:
            mp.setattr(*patch)
        _, _, before = bench_outcomes(scene, holder, seed)
    missed = {k for k, o in before.items() if o != "success"}
    _, scored, outcomes = bench_outcomes(scene, holder, seed)
    assert scored["false_positives"] == 0 and scored["distractors_accepted"] == 0
    assert "accepted_wrong" not in outcomes.values(), outcomes
    return missed, outcomes, scored


@pytest.mark.parametrize(("seed", "index"), [(2, 18), (2, 25), (1, 28)])
def test_a_part_seen_in_part_is_found_from_placements_moved_onto_it(holder, seed, index):
    """Structured-light clutter: a bracket whose end went to a neighbour's segment. The yaw search
    aligns the segment's centroid with the model's, 7 mm apart for scene 18's; refined from there
    the pose stops 6 mm along the part and is rejected (the precondition: without the recentred
    starts). From the placements moved to their best footprint overlap it is found."""
    scene = pb.make_scene(index, "clutter", holder, "structured_light", seed)
    missed, outcomes, scored = _found_where_the_normal_path_missed(
        holder, scene, seed, (D._FrameMatcher, "_match_recentred", lambda self, segment: None))
    assert missed, "precondition: a part the centred placements miss"
    assert all(outcomes[k] == "success" for k in missed), outcomes
    errors = {t.object_id: e for t, (_, _, e) in zip(scene.parts, scored["per_part"], strict=True)}
    assert all(errors[k]["t_err_mm"] < 0.05 and errors[k]["r_err_deg"] < 0.05 for k in missed), errors


def _standing_sliver(scene, z_bracket):
    """The segment holding most of a Z bracket that stands on its end, and that bracket's truth."""
    standing = [t for t in scene.parts if abs(t.T_base_object[2, 2]) < 0.01]  # its z axis level
    ids = scene.object_ids.ravel()
    segments = segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS,
                             pb.BELT, OVERSIZE_RATIO * z_bracket.models[0].diameter, z_bracket.models).segments
    for t in standing:
        seen = int((ids == t.object_id).sum())
        holding = max(segments, key=lambda s: int((ids[s.pixels] == t.object_id).sum()))
        share = (ids[holding.pixels] == t.object_id).sum() / seen
        if 0.5 < share < 0.7 and np.mean(ids[holding.pixels] == t.object_id) > 0.9:
            return holding, t
    return None, None


@pytest.mark.parametrize("index", [5, 24, 41])
def test_a_part_standing_on_its_end_seen_in_part_is_placed_on_it_off_its_centroid(z_bracket, monkeypatch, index):
    """Structured-light clutter, seed 2: a Z bracket standing on its end, 30-40 % of its pixels in
    a neighbour's segment. At its true yaw the placement centred on the segment's centroid scores
    F1 0.21-0.35, so that yaw is no peak of the centred yaw grid, and every peak, moved to its best
    overlap, lay farther than 3 mm and 5 deg from it (in scene 5 all were 180 deg off), and the
    bracket was rejected (the precondition: without the placements scored off the centroid).
    Scored moved off the centroid too, the grid has a peak there, which the recentring takes within
    3 mm and 5 deg, and every part is found."""
    scene = pb.make_scene(index, "clutter", z_bracket, "structured_light", 2)
    sliver, truth = _standing_sliver(scene, z_bracket)
    assert sliver is not None, "precondition: a standing bracket 50-70 % in one segment of its own"
    model = z_bracket.models[0]

    def placed_on_it(hypotheses) -> bool:
        errors = [pose_error(h.T_base_part, truth.T_base_object, model.symmetry_group) for h in hypotheses]
        return any(t < 3.0 and r < 5.0 for t, r in errors)

    def recentred(off_centroid: bool):
        return D.coarse.yaw_hypotheses(sliver.points, model, pb.BELT, pb.DETECT_PARAMS.yaw_step_deg,
                                       pb.DETECT_PARAMS.yaw_hypotheses, recentre=True, off_centroid=off_centroid)

    assert not placed_on_it(recentred(False)), "precondition: no centred peak's placement near the truth"
    with monkeypatch.context() as m:
        m.setattr(D, "OFF_CENTROID_MIN_F1", 2.0)  # no placement scored off the centroid is refined
        _, _, before = bench_outcomes(scene, z_bracket, 2)
        assert before[truth.object_id] == "rejected", before
    assert placed_on_it(recentred(True))
    _, scored, outcomes = bench_outcomes(scene, z_bracket, 2)
    assert_every_part_found_and_nothing_else(scored, outcomes)


def test_a_quarter_of_a_part_is_not_placed_off_its_centroid(z_bracket, monkeypatch):
    """Stereo clutter, seed 1, scene 34: a Z bracket standing on its end, a quarter of it (321
    pixels) in a segment of its own once its neighbour is found. Placed off the centroid at F1 0.55
    it refined 2.9 mm off and was accepted (the precondition: off-centroid placements refined from
    RECENTRED_MIN_F1, as the centred ones are). Refined only from OFF_CENTROID_MIN_F1, every part
    is found right."""
    scene = pb.make_scene(34, "clutter", z_bracket, "stereo", 1)
    with monkeypatch.context() as m:
        m.setattr(D, "OFF_CENTROID_MIN_F1", D.RECENTRED_MIN_F1)
        _, _, before = bench_outcomes(scene, z_bracket, 1)
    assert "accepted_wrong" in before.values(), "precondition: a bracket accepted off"
    _, scored, outcomes = bench_outcomes(scene, z_bracket, 1)
    assert_every_part_found_and_nothing_else(scored, outcomes)


def test_a_segment_a_part_found_since_claims_a_piece_of_is_matched_without_it(holder):
    """Structured-light clutter, seed 1, scene 29: two touching brackets are cut apart, and the
    smaller piece keeps 1173 pixels of the larger one's end. The larger is found in its own piece;
    the smaller piece, still holding that end, is rejected (the precondition: without the trim,
    and without the placements scored off the centroid, which find it there too). Matched again
    without the pixels the found part claims, the second bracket is found."""
    scene = pb.make_scene(29, "clutter", holder, "structured_light", 1)
    missed, outcomes, _ = _found_where_the_normal_path_missed(
        holder, scene, 1, (D._FrameMatcher, "_trimmed", lambda self, work: None), (D, "OFF_CENTROID_MIN_F1", 2.0))
    assert missed, "precondition: a part lost without the trim"
    assert all(outcomes[k] == "success" for k in missed), outcomes


def _claim_less_what_is_in_front(self, segment, best, ms):
    """A stand-in for _FrameMatcher._accept whose claim leaves out the pixels the camera saw more
    than 1.5 mm in front of the part (a neighbour's end seen over it stays unclaimed)."""
    r = best.verdict.rendering
    h, w = r.depth.shape
    seen = np.full((h, w), np.nan)
    v0, u0 = max(r.v0, 0), max(r.u0, 0)
    v1, u1 = min(r.v0 + h, self.depth.shape[0]), min(r.u0 + w, self.depth.shape[1])
    seen[v0 - r.v0 : v1 - r.v0, u0 - r.u0 : u1 - r.u0] = self.depth[v0:v1, u0:u1]
    behind = verify.Rendering(r.u0, r.v0, np.where(seen < r.depth - 1.5, np.inf, r.depth), None)
    self.claimed |= D._silhouette_mask(behind, self.claimed.shape, self.reach_px)
    self.accepted.append((segment, best, ms))


def _sliver_scene_outcomes(holder, wait: bool, screen: bool, refit: bool = False):
    """Stereo clutter, seed 1, scene 22, with _claim_less_what_is_in_front as the claim: the score
    and the outcomes, with the wait for a fragment's part, the screen of segments no model
    explains and the refit of a part found on a piece with its other pieces each kept or left
    out (the refit left out unless asked for: it finds this bracket too, and these tests are about
    the other two)."""
    scene = pb.make_scene(22, "clutter", holder, "stereo", 1)
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(D._FrameMatcher, "_accept", _claim_less_what_is_in_front)
        if not wait:
            mp.setattr(D._FrameMatcher, "_seen_mostly_elsewhere", lambda self, segment, found: False)
        if not refit:
            mp.setattr(D._FrameMatcher, "_with_its_fragments", lambda *args, **kwargs: None)
        if not screen:
            mp.setattr(pb, "DETECT_PARAMS", replace(pb.DETECT_PARAMS, min_footprint_f1=0.0))
        _, scored, outcomes = bench_outcomes(scene, holder, 1)
    return scored, outcomes


def test_a_part_found_on_a_fragment_of_it_waits_for_the_segment_with_the_rest(holder):
    """Stereo clutter, seed 1, scene 22: bracket 4's end is seen over bracket 7 and falls into its
    segment. With a claim that leaves out what is seen in front of the claiming part (a stand-in),
    that end is left over as a 775-pixel piece and matched first, before the segment holding the
    5651 other pixels where the camera sees the bracket; accepted on the piece it is 0.76 mm and
    2.1 deg off (the precondition, with the wait left out). Found on a segment holding less than
    half of what is seen of it, the part waits for the rest of the frame, and is found from the
    segment holding the rest. (The piece's footprint F1 is 0.05: the screen of segments no model
    explains rejects it too, so it is left out here, to reach the wait.)"""
    _, unguarded = _sliver_scene_outcomes(holder, wait=False, screen=False)
    scored, outcomes = _sliver_scene_outcomes(holder, wait=True, screen=False)
    assert "accepted_wrong" in unguarded.values(), "precondition: a part accepted wrong on a fragment of it"
    assert_every_part_found_and_nothing_else(scored, outcomes)


def test_a_part_found_on_a_fragment_of_it_is_fitted_again_with_the_rest(holder):
    """The wait's scene without the wait: the bracket accepted 0.76 mm and 2.1 deg off on its end
    is fitted again from there on its end and the segment holding the rest (which its silhouette
    holds most of), and found right."""
    scored, outcomes = _sliver_scene_outcomes(holder, wait=False, screen=False, refit=True)
    assert_every_part_found_and_nothing_else(scored, outcomes)


def _segments_matched_of(holder, scene, object_id: int, seed: int, refit_first: bool):
    """How many of the frame's top-level matches were of segments mostly of this object, and the
    outcomes; refit_first False: a part found on a segment that holds too little of it waits for
    the rest of the frame without first being refitted with its fragments."""
    matched = []
    match = D._FrameMatcher._match

    def counting(self, work):
        ids = scene.object_ids.ravel()[work.segment.pixels]
        matched.append(np.count_nonzero(ids == object_id) > 0.5 * len(ids))
        return match(self, work)

    with_fragments = D._FrameMatcher._with_its_fragments
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(D._FrameMatcher, "_match", counting)
        if not refit_first:
            mp.setattr(D._FrameMatcher, "_with_its_fragments",
                       lambda self, segment, found, holding_most=False:
                       None if holding_most else with_fragments(self, segment, found))
        _, scored, outcomes = bench_outcomes(scene, holder, seed)
    return sum(matched), scored, outcomes


def test_a_part_in_many_fragments_is_refitted_with_them_before_each_is_matched_alone(holder):
    """Time-of-flight clutter, seed 2, scene 3: the segmentation cuts an L bracket into eight
    segments. Found on the largest (16279 pixels) from its recentred placement, which holds less
    than half of what is seen of it, the part used to wait for the rest of the frame, and each of
    the seven other fragments was matched alone first and rejected (the precondition: eight or
    more matches of its segments), 5 s of a 7 s frame. Refitted with the fragments its silhouette
    holds most of before it waits, it is found at once, and its fragments are not matched."""
    scene = pb.make_scene(3, "clutter", holder, "tof", 2)
    waited, _, waited_outcomes = _segments_matched_of(holder, scene, 3, 2, refit_first=False)
    assert waited >= 8 and waited_outcomes[3] == "success", "precondition: each fragment matched alone first"
    matched, scored, outcomes = _segments_matched_of(holder, scene, 3, 2, refit_first=True)
    assert matched <= 2, f"{matched} matches of the bracket's segments"
    assert_every_part_found_and_nothing_else(scored, outcomes)


def test_fragments_are_joined_without_the_edge_of_a_part_found_beside_them(holder):
    """Stereo clutter, seed 1, scene 26: a bracket on its side comes apart into two fragments, one
    left over beside a blank, the other cut from a distractor. Their union held 140 pixels of the
    blank found beside them, which put its footprint beyond the largest model, and it was never
    matched (the precondition: the union with those pixels). Joined without them, it is found."""
    scene = pb.make_scene(26, "clutter", holder, "stereo", 1)
    missed, outcomes, _ = _found_where_the_normal_path_missed(
        holder, scene, 1, (D._FrameMatcher, "_unclaimed_union", lambda self, a, b: np.union1d(a.pixels, b.pixels)))
    assert missed, "precondition: the fragments' union with the blank's edge is too large to match"
    assert all(outcomes[k] == "success" for k in missed), outcomes


def test_a_segment_no_models_top_view_explains_is_rejected_without_refining_a_pose(holder, monkeypatch):
    """Structured-light clutter, seed 0, scene 2: two distractors, each a segment of its own, whose
    footprints no model's top view explains (best yaw F1 0.05 and 0.09). They are rejected with
    that reason before any pose is refined on them; matched without the screen (the
    precondition), placements are refined on them and none verifies. Every part is still found."""
    scene = pb.make_scene(2, "clutter", holder, "structured_light", 0)
    largest = max(m.diameter for m in holder.models)
    seg = segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS,
                        pb.BELT, OVERSIZE_RATIO * largest)
    ids = scene.object_ids.ravel()
    distractors = [s for s in seg.segments if np.mean(ids[s.pixels] >= 1000) > 0.95]
    assert len(distractors) == 2, "precondition: two segments that are distractors"
    refined = []
    real_refine = D.fine.refine

    def matched(segment, params):
        refined.clear()
        with monkeypatch.context() as m:
            m.setattr(D.fine, "refine", lambda *a, **k: refined.append(1) or real_refine(*a, **k))
            best, cands, ms = D.match_segment(segment, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models,
                                              params, seg.plane, seg.noise)
        return best, cands, ms, len(refined)

    unscreened = replace(pb.DETECT_PARAMS, min_footprint_f1=0.0)
    for segment in distractors:
        best, cands, ms, refinements = matched(segment, unscreened)
        assert best is None and refinements > 0, "precondition: without the screen, poses are refined"
        best, cands, ms, refinements = matched(segment, pb.DETECT_PARAMS)
        assert best is None and cands == [] and refinements == 0
        assert D._rejection(segment, cands, ms).reason.startswith(D.UNEXPLAINED)
    _, scored, outcomes = bench_outcomes(scene, holder, 0)
    assert_every_part_found_and_nothing_else(scored, outcomes)


def test_placements_recentred_onto_a_distractor_that_explain_little_of_it_are_not_refined(holder, monkeypatch):
    """Structured-light clutter, seed 2, scene 0: two distractors' segments are rejected, and the
    yaw search's placements, moved to their best footprint overlap, explain them at F1 0.29 and
    0.39. Refined from there (the precondition: recentred starts from an F1 of 0.25 on, as RANSAC's
    are) they verify nothing; below RECENTRED_MIN_F1 they are not refined, and every part is still
    found."""
    scene = pb.make_scene(0, "clutter", holder, "structured_light", 2)
    ids = scene.object_ids.ravel()
    on_distractors = []
    real = D._FrameMatcher._match_segment

    def spy(self, segment, starts=None, **kwargs):
        if starts is not None and all(h.source == D.coarse.RECENTRED for _, h in starts):
            on_distractors.append(np.mean(ids[segment.pixels] >= 1000) > 0.95)
        return real(self, segment, starts, **kwargs)

    monkeypatch.setattr(D._FrameMatcher, "_match_segment", spy)
    with monkeypatch.context() as m:
        m.setattr(D, "RECENTRED_MIN_F1", pb.DETECT_PARAMS.ransac_min_yaw_score)
        bench_outcomes(scene, holder, 2)
    assert any(on_distractors), "precondition: recentred placements refined on a distractor's segment"
    on_distractors.clear()
    _, scored, outcomes = bench_outcomes(scene, holder, 2)
    assert not any(on_distractors)
    assert_every_part_found_and_nothing_else(scored, outcomes)


def test_a_sliver_no_model_explains_is_not_matched_into_a_wrong_pose(holder):
    """The scene of the wait's test (stereo seed 1, scene 22, with its claim stand-in and without
    the wait): a 775-pixel end of a bracket whose footprint no model explains (F1 0.05). Matched
    all the same (the precondition), the yaw search's placements refine into a wrong pose that
    verifies, 0.76 mm and 2.1 deg off; rejected as unexplained, every part is found."""
    _, matched = _sliver_scene_outcomes(holder, wait=False, screen=False)
    scored, outcomes = _sliver_scene_outcomes(holder, wait=False, screen=True)
    assert "accepted_wrong" in matched.values(), "precondition: the sliver matched into a wrong pose"
    assert_every_part_found_and_nothing_else(scored, outcomes)


def _ransac_spy(monkeypatch):
    """Per match_segment call, [its segment's pixels, its `ransac`, whether RANSAC ran in it]."""
    calls = []
    match, ransac = D.match_segment, D.coarse.ransac_hypotheses

    def spied_match(segment, *args, **kwargs):
        calls.append([segment.pixels, kwargs.get("ransac", args[9] if len(args) > 9 else D.RANSAC_FALLBACK), False])
        return match(segment, *args, **kwargs)

    def spied_ransac(*args, **kwargs):
        calls[-1][2] = True
        return ransac(*args, **kwargs)

    monkeypatch.setattr(D, "match_segment", spied_match)
    monkeypatch.setattr(D.coarse, "ransac_hypotheses", spied_ransac)
    return calls


def test_ransac_is_not_run_on_a_cluster_of_touching_parts_the_cuts_resolve(holder, monkeypatch):
    scene = pb.make_scene(2, "clutter", holder, "structured_light", seed=1)
    calls = _ransac_spy(monkeypatch)
    seg = _carved_segmentation(scene, holder)
    pairs = []
    for s in seg.segments:
        if sum(1 for n in _parts_in(s, scene).values() if n > 0.1 * len(s.pixels)) < 2:
            continue
        best, _, _ = D.match_segment(s, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, pb.DETECT_PARAMS,
                                     seg.plane, seg.noise)
        if best is None and calls[-1][2]:
            pairs.append(s)
    assert pairs, "precondition: touching parts in one cluster, on which match_segment's fallback runs RANSAC in vain"
    calls.clear()
    outcomes = _outcomes(scene, holder)
    assert outcomes.count("success") == len(scene.parts), outcomes
    for pair in pairs:  # matched, rejected and cut apart, without RANSAC
        on_pair = [c for c in calls if np.array_equal(c[0], pair.pixels)]
        assert on_pair and not any(ran for *_, ran in on_pair)


def _only_ransac_finds(scene, monkeypatch):
    """The yaw search's placements of a single-part scene moved 25 mm and 40 deg off, and RANSAC's
    hypotheses replaced by a stand-in 2 mm and 3 deg off the truth (on the demo parts FPFH + RANSAC
    itself found no pose within 10 mm / 10 deg of 10 single parts, see the closing notes): only
    RANSAC can find the part. Returns _ransac_spy's calls."""
    (truth,) = scene.parts
    yaw = D.coarse.yaw_hypotheses
    off = pose(rotation_about((0, 0, 1), np.radians(40.0)), (25.0, 0.0, 0.0))
    near_truth = truth.T_base_object @ pose(rotation_about((0, 0, 1), np.radians(3.0)), (2.0, 1.0, 0.0))
    monkeypatch.setattr(D.coarse, "yaw_hypotheses", lambda *a, **k: [
        D.coarse.Hypothesis(off @ h.T_base_part, h.score, h.source) for h in yaw(*a, **k)])
    monkeypatch.setattr(D.coarse, "ransac_hypotheses", lambda f, model, *a, **k: [
        D.coarse.Hypothesis(near_truth if model.name == truth.name else np.eye(4), 0.5, "ransac")])
    return _ransac_spy(monkeypatch)


@pytest.mark.parametrize("profile", ["structured_light", "stereo"])
@pytest.mark.parametrize("index", [0, 2])  # two blanks
def test_ransac_is_the_last_resort_of_a_part_nothing_else_finds(holder, monkeypatch, profile, index):
    """Only RANSAC's hypotheses can find the part (_only_ransac_finds): they do, once everything
    else has rejected its segment."""
    scene = pb.make_scene(index, "single", holder, profile, seed=0)
    calls = _only_ransac_finds(scene, monkeypatch)
    without = bench_outcomes(scene, holder, params=replace(pb.DETECT_PARAMS, ransac_min_yaw_score=1.01))[2]
    assert set(without.values()) == {"rejected"}, "precondition: without RANSAC the part is not found"
    calls.clear()
    _, _, outcome = bench_outcomes(scene, holder)
    assert set(outcome.values()) == {"success"}, outcome
    # once everything else has rejected the blank's segment (a bracket is found through RANSAC
    # as the fallback of a piece tried on the way)
    assert {r for _, r, ran in calls if ran} == {D.RANSAC_ONLY}


@pytest.mark.parametrize("index", [0, 2])  # two blanks
def test_ransac_is_left_out_of_a_frame_too_noisy_for_fpfh(holder, monkeypatch, index):
    """Time of flight (1.5 mm of noise, above ransac_max_noise_mm): RANSAC's hypotheses are never
    tried, not even as the last resort, though here they would find the part (_only_ransac_finds).
    Allowed at any noise, they do, from the last resort."""
    scene = pb.make_scene(index, "single", holder, "tof", seed=0)
    calls = _only_ransac_finds(scene, monkeypatch)
    result, _, outcome = bench_outcomes(scene, holder)
    assert set(outcome.values()) == {"rejected"}, outcome
    assert calls and not any(ran for *_, ran in calls)
    assert not result.detections
    calls.clear()
    _, _, allowed = bench_outcomes(scene, holder, params=replace(pb.DETECT_PARAMS, ransac_max_noise_mm=np.inf))
    assert set(allowed.values()) == {"success"}, allowed
    assert {r for _, r, ran in calls if ran} == {D.RANSAC_ONLY}


def test_the_fast_paths_start_is_not_refined_again_when_it_fails(holder, monkeypatch):
    """Where the fast path's pose of the best top-view placement fails verification, the other
    placements are tried, and its own candidate stands for that placement: no start is refined
    twice. Structured light seed 1 scene 0: a bracket whose best placement fails and whose third
    is found."""
    scene = pb.make_scene(0, "clutter", holder, "structured_light", seed=1)
    starts = []
    refine = D.fine.refine

    def spied_refine(surface, edges, model, T, *args, **kwargs):
        starts.append(T.copy())
        return refine(surface, edges, model, T, *args, **kwargs)

    monkeypatch.setattr(D.fine, "refine", spied_refine)
    seg = _carved_segmentation(scene, holder)
    tried = 0
    for s in seg.segments:
        starts.clear()
        best, cands, _ = D.match_segment(s, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models,
                                         pb.DETECT_PARAMS, seg.plane, seg.noise)
        if best is not None and any(not c.verdict.accepted for c in cands) and len(starts) >= 3:
            tried += 1
        repeated = [i for i in range(len(starts)) for j in range(i) if np.array_equal(starts[i], starts[j])]
        assert not repeated, f"segment {s.index}: starts refined twice"
    assert tried, "precondition: a part found after its fast path failed, among other placements"
    _, scored, outcomes = bench_outcomes(scene, holder, seed=1)
    assert_every_part_found_and_nothing_else(scored, outcomes)


# (time of flight scene 6, not 0: scene 0's starts abandoned were mostly RANSAC's, which time of
# flight no longer tries)
@pytest.mark.parametrize(("profile", "seed", "index"), [("structured_light", 1, 2), ("stereo", 1, 6), ("tof", 1, 6)])
def test_starts_abandoned_in_their_first_gate_change_no_segments_outcome(holder, monkeypatch, profile, seed, index):
    """A start whose fit holds less of the segment's surface within its first gate than
    ABANDON_FITNESS_SHARE of the recipe's min_fitness is abandoned unverified. On every segment of a cluttered frame the part
    found (or the rejection) is the one found when every start is refined and verified in full;
    the frames hold touching parts, fragments and distractors, where most starts fail."""
    scene = pb.make_scene(index, "clutter", holder, profile, seed=seed)
    seg = _carved_segmentation(scene, holder)
    abandoned = 0
    for s in seg.segments:
        args = (s, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, pb.DETECT_PARAMS, seg.plane, seg.noise)
        best, cands, _ = D.match_segment(*args)
        given_up = [c for c in cands if c.refinement is not None and c.refinement.abandoned]
        abandoned += len(given_up)
        assert not any(c.verdict.accepted for c in given_up)
        with monkeypatch.context() as m:
            m.setattr(D, "_fit_limits", lambda model: {})
            full, _, _ = D.match_segment(*args)
        assert (best is None) == (full is None), s.index
        if best is not None:
            assert best.model.name == full.model.name
            dt, dr = pose_error(best.T_base_part, full.T_base_part, best.model.symmetry_group)
            assert dt < 0.01 and dr < 0.01, (s.index, dt, dr)
    assert abandoned >= 3, "precondition: starts abandoned in the frame"
