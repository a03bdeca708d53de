"""The fine fit: its rest prior (a part on a belt lies on one of its faces) and its outline
(a sharp outline bounds each edge to its pixel pair)."""

from __future__ import annotations

import dataclasses

import numpy as np
import pytest
from perception_scenes import BRACKET

from perception import fine
from perception.geometry import invert, pose, rotation_about, se3_exp
from perception.types import Plane
from perception.verify import rest_tilt, support_gap

BELT = Plane(np.array([0.0, 0.0, 1.0]), 0.0)


@pytest.mark.parametrize(("axis", "deg", "lift"), [((1, 0, 0), 1.0, 0.3), ((0, 1, 0), -2.0, -0.5), ((1, 1, 0), 0.5, 0.0)])
def test_the_rest_prior_alone_puts_the_resting_face_on_the_belt(models, axis, deg, lift):
    model = models[BRACKET.name]
    T = pose(rotation_about((0, 0, 1), 0.7), (450.0, 10.0, lift)) @ rotation_about(axis, np.radians(deg))
    assert rest_tilt(model, T, BELT) == pytest.approx(abs(deg), abs=0.01)
    for _ in range(3):  # Gauss-Newton on the prior alone: it fixes height, roll and pitch, nothing else
        H, g = fine._rest_prior(model, BELT, T, 0.02)
        assert np.linalg.matrix_rank(H, tol=1e-6 * np.trace(H)) == 3
        xi = -np.linalg.pinv(H) @ g
        T = invert(se3_exp(xi) @ invert(T))
    assert rest_tilt(model, T, BELT) < 0.005
    assert abs(support_gap(model, T, BELT)) < 0.005


def test_a_bracket_on_its_side_next_to_neighbours_is_held_flat_by_the_belt(holder):
    """Stereo clutter: the thin walls of a bracket on its side are mostly mixed pixels, and without
    the prior the fit tilts it by ~0.9 deg, which the rest check rejects. With it, it is found."""
    from perception.detect import detect
    from sim_drivers import perception_bench as pb

    scene = pb.make_scene(19, "clutter", holder, "stereo", seed=0)
    target = next(t for t in scene.parts if t.object_id == 4)
    assert target.name == BRACKET.name and abs(target.T_base_object[2, 2]) < 0.1, "precondition: on its side"

    def outcome(params):
        result = detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, params)
        per_part = pb.score_scene(scene, [(d.part_name, d.T_base_part) for d in result.detections], holder)["per_part"]
        return {t.object_id: o for t, (_name, o, _rec) in zip(scene.parts, per_part, strict=True)}

    without = outcome(dataclasses.replace(pb.DETECT_PARAMS, rest_prior_sigma_mm=0.0))
    with_prior = outcome(pb.DETECT_PARAMS)
    assert without[4] == "rejected"
    assert with_prior[4] == "success"
    assert "accepted_wrong" not in with_prior.values()


def _single_part_segment(holder, index: int, seed: int):
    """A structured-light single-part bench scene's truth, model, segmentation and the part's segment."""
    from perception.detect import segment_scene
    from sim_drivers import perception_bench as pb

    scene = pb.make_scene(index, "single", holder, "structured_light", seed)
    truth = scene.parts[0]
    seg = segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, pb.BELT)
    return truth, holder.by_name[truth.name], seg, max(seg.segments, key=lambda s: len(s.points))


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_wide_gates_stopping_early_leave_the_final_pose_where_running_them_out_does(holder, monkeypatch, seed):
    """The wider gates only bring a pose into the finest gate's basin: stopping them once a step
    moves the part by 1 % of the gate costs no more iterations and ends on the pose that running them to
    convergence gives (structured-light singles, starts 3 mm and 3 deg off the truth)."""
    from perception.detect import FAST_GATES
    from perception.geometry import pose_error
    from sim_drivers import perception_bench as pb

    rng = np.random.default_rng(seed)
    for index in range(2):  # a blank and a bracket
        truth, model, seg, segment = _single_part_segment(holder, index, seed)
        # turned 3 deg about the vertical through the part and moved 3 mm along the belt (at 0.5 the
        # 4 mm gate stops short and the fit ends 1.6 mm off; at 0.05 it costs more iterations)
        centre = truth.T_base_object[:3, 3]
        direction = rng.normal(size=2)
        moved = np.r_[3.0 * direction / np.linalg.norm(direction), 0.0]
        turn = rotation_about((0, 0, 1), np.radians(3.0) * rng.choice([-1, 1]))
        start = pose(None, centre + moved) @ turn @ pose(None, -centre) @ truth.T_base_object

        args = (segment.surface, segment.edges, model, start, pb.T_BASE_CAMERA, FAST_GATES, 10)
        rest = {"belt": seg.plane, "rest_sigma_mm": pb.DETECT_PARAMS.rest_prior_sigma_mm}
        early = fine.refine(*args, **rest)
        monkeypatch.setattr(fine, "WIDE_GATE_STOP_SHARE", 0.0)
        full = fine.refine(*args, **rest)
        monkeypatch.undo()
        assert early.iterations <= full.iterations
        dt, dr = pose_error(early.T_base_part, full.T_base_part, model.symmetry_group)
        assert dt < 0.002 and dr < 0.002, (truth.name, dt, dr)
        et, er = pose_error(early.T_base_part, truth.T_base_object, model.symmetry_group)
        assert et < 0.05 and er < 0.1, (truth.name, et, er)


def test_the_interval_terms_leave_an_edge_inside_its_pair_unpulled_and_pull_one_outside():
    half = np.full(5, 0.2)
    d = np.array([-0.1, 0.0, 0.1, 0.3, 2.0])  # inside, inside, inside, beyond by 0.1, far beyond
    r_eff, w = fine._interval_terms(d, half, sigma=0.12)  # the scatter a 0.2 mm interval makes
    pull = r_eff * w  # the gradient
    assert np.all(np.isfinite(pull)) and np.all(w > 0.0)
    midpoint_pull = d / 0.12**2  # the midpoint model's pull on the same offsets
    assert np.all(np.abs(pull[:3]) < 0.1 * np.abs(midpoint_pull[[0, 0, 2]]))  # (|d| = 0.1)
    assert pull[3] > 10.0 * abs(pull[2])  # beyond its interval an edge is pulled back
    assert 0.0 < pull[4] < pull[3] * 5.0  # ... and far beyond, robustly: bounded, not 20x
    assert np.all(np.sign(pull) == np.sign(d))


def test_the_interval_terms_become_the_midpoint_model_when_the_blur_outgrows_the_pair():
    rng = np.random.default_rng(0)
    d = rng.uniform(-0.3, 0.3, 200)
    half = rng.uniform(0.05, 0.1, 200)
    r_eff, w = fine._interval_terms(d, half, sigma=1.0)  # blur 1 mm over a 0.1 mm interval
    assert r_eff == pytest.approx(d, rel=0.02, abs=1e-4)
    assert np.all(w == pytest.approx(w[0], rel=0.02))  # every point weighted alike, by the blur


def test_edge_observations_carry_their_pixel_pair_and_say_when_the_outline_is_sharp(holder):
    from perception.detect import segment_scene
    from sim_drivers import perception_bench as pb

    camera_z = pb.T_BASE_CAMERA[:3, :3].T
    for profile, sharp in (("structured_light", True), ("stereo", False), ("tof", False)):
        scene = pb.make_scene(3, "single", holder, profile, seed=0)
        seg = segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, pb.BELT)
        edges = max(seg.segments, key=lambda s: len(s.edges.points)).edges
        assert edges.sharp is sharp, profile
        assert edges.steps.shape == edges.points.shape
        # one pixel along a row or a column of the image, at the point's depth
        steps_cam = edges.steps @ camera_z.T
        depth = (edges.points - pb.T_BASE_CAMERA[:3, 3]) @ camera_z[2]
        assert np.allclose(np.abs(steps_cam[:, :2]).max(axis=1), depth / pb.CAMERA.fx, rtol=1e-9)
        assert np.allclose(np.abs(steps_cam[:, :2]).min(axis=1), 0.0, atol=1e-12)
        assert np.allclose(steps_cam[:, 2], 0.0, atol=1e-12)


# Structured-light brackets whose outline runs near a low-order pixel slope (bench seed 0: scene 1
# at 18.3 deg, near atan 1/3; scene 11 at 44.2 deg; scene 43 at 0.8 deg, along a row): fitted by
# the midpoints they were turned 0.035-0.050 deg; by the intervals 0.008-0.038 deg.
@pytest.mark.parametrize("index", [1, 11, 43])
def test_a_sharp_outline_at_a_low_order_pixel_slope_turns_the_bracket_less(holder, monkeypatch, index):
    from perception import detect as D
    from sim_drivers import perception_bench as pb

    scene = pb.make_scene(index, "single", holder, "structured_light", seed=0)
    assert scene.parts[0].name == BRACKET.name

    def rotation_error() -> float:
        result = D.detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models,
                          pb.DETECT_PARAMS, expected_plane=pb.BELT)
        scored = pb.score_scene(scene, [(d.part_name, d.T_base_part) for d in result.detections], holder)
        assert [o for _n, o, _r in scored["per_part"]] == ["success"]
        return scored["errors"][0]["r_err_deg"]

    by_intervals = rotation_error()
    monkeypatch.setattr(D, "SHARP_OUTLINE_NOISE_MM", 0.0)  # every outline fitted by its midpoints
    by_midpoints = rotation_error()
    assert by_midpoints > 0.03, "precondition: the shared phase turns the midpoint fit"
    assert by_intervals < 0.85 * by_midpoints
    assert by_intervals < 0.04


def test_only_edges_beside_a_face_at_grazing_incidence_are_left_out(models):
    model = models[BRACKET.name]
    above = np.array([0.0, 0.0, 600.0])  # the walls at 3-7 deg from the view: none left out
    _e, _m, idx = fine.silhouette_edges(model, above)
    assert fine.beside_a_grazing_face(model, above, idx).mean() < 0.01  # (the bend's small facets)
    rng = np.random.default_rng(0)
    for _ in range(20):
        cam = rng.normal(size=3)
        cam *= 600.0 / np.linalg.norm(cam)
        _e, _m, idx = fine.silhouette_edges(model, cam)
        flagged = fine.beside_a_grazing_face(model, cam, idx)
        v = cam[None] - model.edge_points[idx]
        v /= np.linalg.norm(v, axis=1, keepdims=True)
        cos = np.einsum("ikj,ij->ik", model.edge_face_normals[idx], v)
        # a silhouette edge has one face seen and one turned away: either may be the grazing one
        assert np.all((cos[:, 0] > fine.FRONT_FACING_COS) != (cos[:, 1] > fine.FRONT_FACING_COS))
        grazing = (cos > fine.GRAZING_COS) & (cos <= fine.PARTLY_SEEN_COS)
        assert np.array_equal(flagged, grazing.any(axis=1))
        assert flagged.any() or not grazing.any()


# Structured-light clutter (bench seed 0): brackets away from the camera's axis show faces at
# 70-84 deg that the sensor partly returns, beside edges the model calls the outline. Fitted to
# those edges they were 0.07-0.13 mm off; without them within 0.02 mm.
@pytest.mark.parametrize("index", [14, 26, 45])
def test_a_bracket_beside_a_grazing_face_is_not_pulled_off_by_it(holder, monkeypatch, index):
    from perception import detect as D
    from sim_drivers import perception_bench as pb

    scene = pb.make_scene(index, "clutter", holder, "structured_light", seed=0)

    def bracket_errors() -> list[float]:
        result = D.detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models,
                          pb.DETECT_PARAMS, expected_plane=pb.BELT)
        scored = pb.score_scene(scene, [(d.part_name, d.T_base_part) for d in result.detections], holder)
        assert scored["false_positives"] == 0
        assert "accepted_wrong" not in [o for _n, o, _r in scored["per_part"]]
        return [e["t_err_mm"] for e in scored["errors"] if e["part"] == BRACKET.name and "t_err_mm" in e]

    left_out = bracket_errors()
    monkeypatch.setattr(fine, "GRAZING_COS", fine.PARTLY_SEEN_COS)  # no band: every edge fitted
    fitted = bracket_errors()
    assert max(fitted) > 0.07, "precondition: a bracket pulled off by a grazing face's edge"
    assert max(left_out) < 0.03
    assert len(left_out) >= len(fitted)


def test_silhouette_normals_lie_across_the_edge_and_the_view_and_samples_are_unoccluded(models):
    """m is the unit normal to both the edge and the viewing ray, and a sample kept is the first
    thing of the part on its ray from the camera (ray cast against the mesh, every sample)."""
    import open3d as o3d

    from perception.models import mesh_scene

    rng = np.random.default_rng(1)
    for name in models:
        model = models[name]
        for _ in range(10):
            cam = rng.normal(size=3)
            cam *= rng.uniform(300.0, 900.0) / np.linalg.norm(cam)
            e, m, idx = fine.silhouette_edges(model, cam)
            assert len(idx) > 20
            view = (cam[None] - e) / np.linalg.norm(cam[None] - e, axis=1, keepdims=True)
            np.testing.assert_allclose(np.linalg.norm(m, axis=1), 1.0, atol=1e-12)
            np.testing.assert_allclose(np.einsum("ij,ij->i", m, model.edge_dirs[idx]), 0.0, atol=1e-9)
            np.testing.assert_allclose(np.einsum("ij,ij->i", m, view), 0.0, atol=1e-9)
            _, _, every = fine.silhouette_edges(model, cam, check_visibility=False)
            rays = np.hstack([np.broadcast_to(cam, (len(every), 3)), -(cam[None] - model.edge_points[every])])
            t = mesh_scene(model).cast_rays(o3d.core.Tensor(rays.astype(np.float32)))["t_hit"].numpy()
            unoccluded = every[t > 1.0 - 0.05 / np.linalg.norm(cam[None] - model.edge_points[every], axis=1)]
            assert set(idx) == set(unoccluded)


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_a_fit_holding_little_of_the_surface_in_its_first_gate_is_abandoned_there(holder, seed):
    """With min_first_gate_share, a fit stops after the first of its gates exactly when it holds less
    than that share of the surface points within the gate; a fit that holds more runs on as it
    would without the limit, to the bit. Starts from on the part to a diameter off it."""
    from perception.detect import FAST_GATES
    from sim_drivers import perception_bench as pb

    rng = np.random.default_rng(seed)
    outcomes = set()
    for index in range(2):  # a blank and a bracket
        truth, model, seg, segment = _single_part_segment(holder, index, seed)
        rest = {"belt": seg.plane, "rest_sigma_mm": pb.DETECT_PARAMS.rest_prior_sigma_mm}
        for offset in (3.0, 0.3 * model.diameter, 0.6 * model.diameter, 1.2 * model.diameter):
            direction = rng.normal(size=2)
            start = pose(None, np.r_[offset * direction / np.linalg.norm(direction), 0.0]) @ truth.T_base_object
            args = (segment.surface, segment.edges, model, start, pb.T_BASE_CAMERA, FAST_GATES, 10)
            limited = fine.refine(*args, **rest, min_first_gate_share=0.5)
            free = fine.refine(*args, **rest)
            assert limited.first_gate_share == free.first_gate_share
            assert limited.abandoned == (limited.first_gate_share < 0.5), (truth.name, offset)
            assert not free.abandoned
            if limited.abandoned:
                assert limited.iterations < free.iterations  # the gates after the first were not run
            else:
                assert np.array_equal(limited.T_base_part, free.T_base_part)
                assert limited.iterations == free.iterations
            outcomes.add(limited.abandoned)
            # one gate is all the fit there is: nothing to abandon it for
            single = fine.refine(segment.surface, segment.edges, model, start, pb.T_BASE_CAMERA, (4.0,), 10, **rest,
                                 min_first_gate_share=1.0)
            assert not single.abandoned
    assert outcomes == {True, False}, "precondition: starts on both sides of the limit"


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_robust_scale_is_numpys_median_absolute_deviation_to_the_bit(seed):
    """Compiled below COMPILED_MEDIAN_MAX residuals, numpy's above: odd and even counts, ties, both sides."""
    rng = np.random.default_rng(seed)
    for n in [10, 11, 12, 13, 257, 1000, 1001, fine.COMPILED_MEDIAN_MAX, fine.COMPILED_MEDIAN_MAX + 1, 6001]:
        r = rng.standard_cauchy(n) * rng.uniform(0.01, 3.0)
        for residuals in (r, np.round(r, 1)):  # rounded: many equal values
            expected = max(1.4826 * float(np.median(np.abs(residuals - np.median(residuals)))), 1e-9)
            assert fine._robust_scale(residuals, 1e-9) == expected, n
    assert fine._robust_scale(np.zeros(9), 0.05) == 0.05  # too few residuals: the floor
