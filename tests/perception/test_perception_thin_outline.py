"""A 3 mm sheet seen edge-on: the untuned Z bracket lying on its side shows the camera its Z profile,
strips 5 pixels wide. A stereo sensor's mixed pixels reach 3 pixels from a depth step, so the depth
comparison keeps none of them, and every such pose was rejected for want of visible pixels, the
true one too. There the pose is judged by its outline and surface fit (verify.outline_only), and
the camera must not see past the model farther than its mixed pixels reach from the surface it
saw: the bracket half turned 10 mm along its web, its foot where the top flange was, is caught by
that and by nothing else where neighbours hide the flange ends."""

from __future__ import annotations

from dataclasses import replace

import numpy as np
import pytest
from perception_scenes import assert_every_part_found_and_nothing_else, bench_outcomes

from perception import verify
from perception.types import Camera, Plane
from perception.verify import MIN_VISIBLE_PIXELS, Rendering, compare_depth

# single stereo scenes with the bracket on one of its sides (its two stable faces at 0.104 each)
ON_ITS_SIDE = {0: (36, 43, 58), 1: (20, 36, 38), 2: (4, 5, 19)}


def _strip_rendering(width_px: int = 5, length_px: int = 60, depth_mm: float = 500.0) -> Rendering:
    R = np.full((20, length_px + 10), np.inf)
    R[8 : 8 + width_px, 5 : 5 + length_px] = depth_mm
    return Rendering(0, 0, R, np.ones_like(R))


BELT = Plane(np.array([0.0, 0.0, -1.0]), 540.0)  # in the camera frame: 540 mm away, facing it
CAMERA = Camera(fx=500.0, fy=500.0, cx=35.0, cy=10.0, width=70, height=20)


def _observed(R: np.ndarray, belt_mm: float) -> np.ndarray:
    return np.where(np.isfinite(R), R, belt_mm)


def test_a_strip_narrower_than_the_band_leaves_the_depth_nothing_to_judge():
    rendering = _strip_rendering()
    observed = _observed(rendering.depth, 540.0)
    assert compare_depth(rendering, observed, CAMERA, 1.5, 1, BELT)["depth_core_pixels"] > MIN_VISIBLE_PIXELS
    scores = compare_depth(rendering, observed, CAMERA, 1.5, 3, BELT)
    assert scores["depth_core_pixels"] < MIN_VISIBLE_PIXELS
    assert scores["seen_past_share"] == 0.0


def test_the_camera_seeing_past_a_strip_counts_only_beyond_the_mixed_pixels():
    rendering = _strip_rendering()
    observed = _observed(rendering.depth, 540.0)
    # the sensor narrows the strip by a pixel each side: mixed pixels, not evidence against it
    observed[8, :] = observed[12, :] = 540.0
    assert compare_depth(rendering, observed, CAMERA, 1.5, 3, BELT)["seen_past_share"] == 0.0
    # the strip's last 20 pixels are not there at all: the camera saw the belt where the model is
    observed[8:13, 45:65] = 540.0
    share = compare_depth(rendering, observed, CAMERA, 1.5, 3, BELT)["seen_past_share"]
    # all but the 3 columns next to the end it saw (the band) count: 17 of 60 columns
    assert share == pytest.approx(17 / 60)


def _without_outline_judging(m):
    from perception import detect as D

    limits = D.frame_limits
    m.setattr(D, "frame_limits", lambda *a, **k: replace(limits(*a, **k), outline_judges_edges_only=False))


@pytest.mark.parametrize("seed", sorted(ON_ITS_SIDE))
def test_a_sheet_seen_edge_on_is_found_by_its_outline(z_bracket, monkeypatch, seed):
    from sim_drivers import perception_bench as pb

    def outcomes():
        found = []
        for index in ON_ITS_SIDE[seed]:
            result, _, by_object = bench_outcomes(pb.make_scene(index, "single", z_bracket, "stereo", seed), z_bracket,
                                                  seed)
            found.append((*by_object.values(), result))
        return found

    with monkeypatch.context() as m:
        _without_outline_judging(m)
        before = outcomes()
        assert any(o == "rejected" for o, _ in before), "precondition: rejected with the depth alone to judge"
        assert all(o != "accepted_wrong" for o, _ in before)
    after = outcomes()
    assert [o for o, _ in after].count("success") >= len(after) - 1, [o for o, _ in after]
    assert all(o != "accepted_wrong" for o, _ in after)
    judged_by_outline = [d for o, r in after if o == "success" for d in r.detections if d.scores["outline_only"]]
    assert judged_by_outline, "at least one was found on its outline alone"
    assert all(d.scores["depth_core_pixels"] < MIN_VISIBLE_PIXELS for d in judged_by_outline)


@pytest.mark.parametrize("index", [24, 27])
def test_judged_by_its_outline_a_sheet_is_never_accepted_half_turned(z_bracket, monkeypatch, index):
    """Stereo clutter, seed 0: beside neighbours that hide its flange ends, the bracket half turned
    about its web (10 mm off, 180 deg) has as good an outline as the truth (coverage 0.93 and
    0.99); only the camera seeing past its foot tells it."""
    from sim_drivers import perception_bench as pb

    def outcomes():
        return list(bench_outcomes(pb.make_scene(index, "clutter", z_bracket, "stereo", 0), z_bracket)[2].values())

    with monkeypatch.context() as m:
        m.setattr(verify, "_seen_past_share", lambda *args: 0.0)
        assert "accepted_wrong" in outcomes(), "precondition: accepted half turned on its outline alone"
    found = outcomes()
    assert "accepted_wrong" not in found and "success" in found, found


def _segment_holding(scene, holder, object_id: int):
    """The frame's segmentation as detection makes it, and its segment holding most of the object."""
    from perception.detect import OVERSIZE_RATIO, segment_scene
    from sim_drivers import perception_bench as pb

    largest = max(m.diameter for m in holder.models)
    seg = segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, pb.BELT,
                        OVERSIZE_RATIO * largest, holder.models)
    ids = scene.object_ids.ravel()
    return seg, max(seg.segments, key=lambda s: int(np.count_nonzero(ids[s.pixels] == object_id)))


def test_a_sheet_on_its_side_is_not_pulled_across_its_thickness(z_bracket):
    """Structured light clutter, seed 0, scene 16: a bracket on its side, far off the optical axis,
    shows its 3 mm top edges, and the walls below them at grazing incidence (mostly no returns).
    Beside a grazing face the model's outline is left out of the fit (the sensor returns some of
    the face), and the scene's outline points along it are 3 mm from the edge across the sheet:
    matched there, inside the 4 mm first gate, they pulled the fit 3.25 mm off even from the true
    pose, and the bracket was rejected. The points nearest a left-out edge are left out too."""
    from scipy.spatial import cKDTree

    from perception import fine
    from perception.geometry import invert, transform_points
    from sim_drivers import perception_bench as pb

    scene = pb.make_scene(16, "clutter", z_bracket, "structured_light", 0)
    truth = next(t for t in scene.parts if t.object_id == 7)
    model = z_bracket.by_name[truth.name]
    seg, segment = _segment_holding(scene, z_bracket, truth.object_id)
    # the mechanism: a good share of the outline points lie nearest a left-out edge, and within the
    # first gate of a kept one
    cam = transform_points(invert(truth.T_base_object), pb.T_BASE_CAMERA[:3, 3][None])[0]
    e, _, idx = fine.silhouette_edges(model, cam)
    left_out = fine.beside_a_grazing_face(model, cam, idx)
    observed = transform_points(invert(truth.T_base_object), segment.edges.points)
    nearest = cKDTree(e).query(observed)[1]
    to_kept = cKDTree(e[~left_out]).query(observed[left_out[nearest]])[0]
    assert np.count_nonzero((to_kept > 2.0) & (to_kept < 4.0)) > 0.1 * len(observed)
    fit = fine.refine(segment.surface, segment.edges, model, truth.T_base_object, pb.T_BASE_CAMERA,
                      gates_mm=(4.0, 2.0, 1.0), belt=seg.plane, rest_sigma_mm=pb.DETECT_PARAMS.rest_prior_sigma_mm)
    shift = np.linalg.norm(transform_points(fit.T_base_part, model.points.mean(axis=0)[None])
                           - transform_points(truth.T_base_object, model.points.mean(axis=0)[None]))
    assert shift < 0.1, shift
    assert_every_part_found_and_nothing_else(*bench_outcomes(scene, z_bracket)[1:])


@pytest.mark.parametrize("index", [10, 42])
def test_a_part_found_on_one_of_its_pieces_is_fitted_again_with_the_others(z_bracket, monkeypatch, index):
    """Structured light clutter, seed 2: the image split cut a bracket in two. A piece's outline is
    blocked where its other piece lies, so a fit on one piece has only that piece's outline, and
    it was accepted 1.1-1.3 mm along its web, every criterion passed. Refitted from there on both
    pieces (the segments its silhouette holds most of), it comes to the truth."""
    from perception import detect as D
    from sim_drivers import perception_bench as pb

    scene = pb.make_scene(index, "clutter", z_bracket, "structured_light", 2)
    ids = scene.object_ids.ravel()
    seg, _ = _segment_holding(scene, z_bracket, 7)
    shares = sorted((np.count_nonzero(ids[s.pixels] == 7) / np.count_nonzero(ids == 7) for s in seg.segments),
                    reverse=True)
    assert shares[1] > 0.4, "precondition: the bracket is in two segments"
    with monkeypatch.context() as m:
        m.setattr(D._FrameMatcher, "_with_its_fragments", lambda *args, **kwargs: None)
        assert bench_outcomes(scene, z_bracket, 2)[2][7] == "accepted_wrong", "precondition: accepted off on one piece"
    assert_every_part_found_and_nothing_else(*bench_outcomes(scene, z_bracket, 2)[1:])


def _full_block_sigma_mm(segment, noise) -> float:
    """1-sigma of a surface point averaging a full block (b x b pixels, b ~ the 2 mm block at the
    segment's depth), as the rmse floor assumed for every segment before it took their own."""
    from perception import detect as D
    from perception.geometry import invert, transform_points
    from sim_drivers import perception_bench as pb

    z = float(np.median(transform_points(invert(pb.T_BASE_CAMERA), segment.surface)[:, 2]))
    return noise.depth_mm / max(1, round(D.SURFACE_VOXEL_MM * pb.CAMERA.fx / z))


@pytest.mark.parametrize("index", [36, 181])
def test_a_sheet_on_its_side_is_allowed_the_rmse_its_narrow_strips_give(z_bracket, index):
    """Stereo singles, seed 0: a bracket on its side shows the camera its 3 mm top edges, and the
    segment's surface points average the few pixels of the strip a 2 mm block holds, not the 16 of
    a full block. Its true pose measured 0.55-0.57 mm rmse at 0.5 mm noise, over the recipe's
    0.5 mm and over 3.2 sigma of a full block's point (0.39 mm): scene 181 was rejected for it
    alone. The floor comes from the segment's own blocks (SceneSegment.surface_noise_gain)."""
    from perception import detect as D
    from sim_drivers import perception_bench as pb

    scene = pb.make_scene(index, "single", z_bracket, "stereo", 0)
    truth = scene.parts[0]
    seg, segment = _segment_holding(scene, z_bracket, truth.object_id)
    model = z_bracket.by_name[truth.name]
    full_block_floor = D.NOISE_RMSE_SIGMAS * _full_block_sigma_mm(segment, seg.noise)
    old_max = max(model.spec.max_rmse_mm, full_block_floor)
    at_truth = verify.segment_fit(model, truth.T_base_object, segment.surface, D.frame_limits(
        pb.DETECT_PARAMS, seg.noise).tolerance_mm)["rmse_mm"]
    assert at_truth > old_max, "precondition: the true pose's rmse fails a full block's floor"
    # the strip's blocks hold a few pixels: a point's sigma is over twice a full block's
    assert segment.surface_noise_gain * seg.noise.depth_mm > 2.0 * _full_block_sigma_mm(segment, seg.noise)
    v = D._verify(model, truth.T_base_object, pb.T_BASE_CAMERA, scene.depth, pb.CAMERA, segment, pb.DETECT_PARAMS,
                  seg.plane, seg.noise)
    assert "rmse" not in v.reason, v.reason
    assert_every_part_found_and_nothing_else(*bench_outcomes(scene, z_bracket)[1:])


def test_a_full_segment_keeps_the_rmse_floor_of_its_full_blocks(holder):
    """A demo part's wide faces on stereo: most of its surface blocks are full, so its points'
    sigma is within a third of a full block's, and so is the rmse floor (no slack gained where
    the surface is wide)."""
    from perception import detect as D
    from sim_drivers import perception_bench as pb

    scene = pb.make_scene(0, "single", holder, "stereo", 0)
    seg, segment = _segment_holding(scene, holder, scene.parts[0].object_id)
    full_blocks_floor = D.NOISE_RMSE_SIGMAS * _full_block_sigma_mm(segment, seg.noise)
    floor = D.segment_limits(pb.DETECT_PARAMS, seg.noise, segment).rmse_floor_mm
    assert full_blocks_floor <= floor < 1.35 * full_blocks_floor, (floor, full_blocks_floor)
