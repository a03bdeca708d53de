"""Near-symmetric parts: a plate with one chamfered corner looks the same turned over but for the
corner. Its pose is accepted when the corners show which way round it lies; with all four hidden
(the chamfered one and the three the half turns take it to) it is rejected as ambiguous, never
accepted half-turned."""

from __future__ import annotations

import numpy as np
import pytest
from perception_scenes import (
    CAMERA,
    INTRINSICS,
    REPO,
    T_BASE_CAMERA,
    belt_object,
    bench_outcomes,
    without_top_corners,
)

from cell.config_loader import load_recipe
from cell.vision import model_spec
from perception.detect import OVERSIZE_RATIO, detect, match_segment, segment_scene
from perception.geometry import pose, pose_error, rotation_about, transform_points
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


def _scene(plate, yaw: float, seed: int, hide_corners: bool):
    T = pose(rotation_about((0, 0, 1), yaw), (450.0, 0.0, -float(np.asarray(plate.vertices)[:, 2].min())))
    obj = SceneObject(np.asarray(plate.vertices), np.asarray(plate.triangles), T, 1)
    frame, _ = render_frame([belt_object(), obj], T_BASE_CAMERA, INTRINSICS, PROFILES["structured_light"],
                            np.random.default_rng(seed))
    depth = np.array(frame.depth)
    if hide_corners:  # no returns around the corners (dark spots, reflections): what tells the twins apart
        depth = without_top_corners(depth, plate.vertices, T)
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
        blocked = ~np.isfinite(depth)  # "another segment" where the returns are missing
        blocked.ravel()[seg.segments[0].pixels] = False
        best, cands, _ = match_segment(seg.segments[0], depth, CAMERA, T_BASE_CAMERA, [plate], PARAMS, seg.plane,
                                       seg.noise, blocked)
        if best is not None:
            t_mm, r_deg = pose_error(best.T_base_part, T)
            assert t_mm < 1.0 and r_deg < 1.0, "a half-turned plate was accepted"
            outcomes.append("found")
        else:
            outcomes.append(next((c.verdict.reason for c in cands if c.verdict.reason.startswith("ambiguous")),
                                 "rejected otherwise"))
    assert any(o.startswith("ambiguous") for o in outcomes), outcomes


def test_a_twin_the_depth_explains_as_well_makes_the_pose_ambiguous_even_if_a_limit_rejects_it(model_cache, plate,
                                                                                                monkeypatch):
    """Time of flight smears the chamfer into the belt. In this cluttered bench scene the plate's
    flipped pose verified, and its twins explained the depth as well (quality 0.94 against 0.93,
    one of them missing the outline limit by a hundredth of a millimetre) with nothing in the
    returns to choose between them: that pose is judged ambiguous instead of accepted flipped (the
    plate is found the right way round later, from another piece of its segment)."""
    from perception import detect as D
    from sim_drivers import perception_bench as pb

    judged = []

    def recorded(best, *args):
        told, twins = disambiguate(best, *args)
        judged.append(told.verdict.reason)
        return told, twins

    disambiguate = D._disambiguate
    monkeypatch.setattr(D, "_disambiguate", recorded)
    holder = pb._Models((plate.spec,), model_cache)
    scene = pb.make_scene(5, "clutter", holder, "tof", 0)
    result = detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, pb.DETECT_PARAMS,
                    expected_plane=pb.BELT)
    outcomes = [o for _, o, _ in pb.score_scene(scene, [(d.part_name, d.T_base_part) for d in result.detections],
                                                   holder)["per_part"]]
    assert "accepted_wrong" not in outcomes, outcomes
    assert any(r.startswith("ambiguous") for r in judged), judged


def _tof_frame(plate, model_cache, index: int, seed: int, hide_corners: bool = False):
    """A single time-of-flight bench scene of the plate: its true pose and the frame as
    perception.smear takes it (noise and edge band as the frame shows them)."""
    from perception import smear
    from sim_drivers import perception_bench as pb

    holder = pb._Models((plate.spec,), model_cache)
    scene = pb.make_scene(index, "single", holder, "tof", seed)
    T = scene.parts[0].T_base_object
    depth = np.array(scene.depth, dtype=np.float64)
    if hide_corners:
        depth = without_top_corners(depth, plate.vertices, T)
    seg = segment_scene(scene.points_camera, depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, pb.BELT,
                        OVERSIZE_RATIO * plate.diameter)
    return T, smear.Frame(depth, pb.CAMERA, pb.T_BASE_CAMERA, seg.plane, seg.noise.depth_mm, seg.noise.edge_band_px)


# The half turns about the plate's axes through its bounding-box centre (the part origin): each
# maps the outline onto itself but for the chamfered corner. (near_symmetries' own are fitted to
# the whole mesh, and shift the outline up to 0.9 mm: the returns along every edge tell those.)
HALF_TURNS = [np.diag([*d, 1.0]) for d in ([-1.0, -1.0, 1.0], [1.0, -1.0, -1.0], [-1.0, 1.0, -1.0])]


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_where_a_twin_differs_the_returns_tell_the_plate_from_it_on_time_of_flight(plate, model_cache, seed):
    """Time of flight smears the chamfer into the belt: the plate and a turned twin verified within
    0.01 of each other in half of 40 single scenes. Compared where their predictions differ, the
    returns favour the truth decisively over each twin, and each twin put first decisively less."""
    from perception import smear

    for index in (1, 8):
        T, frame = _tof_frame(plate, model_cache, index, seed)
        for S in HALF_TURNS:
            for_truth, for_twin = smear.evidence(plate, T, T @ S, frame), smear.evidence(plate, T @ S, T, frame)
            assert for_truth.decisive and for_truth.nats > 0, (index, for_truth)
            assert for_twin.decisive and for_twin.nats < 0, (index, for_twin)
            assert np.isclose(for_truth.nats, -for_twin.nats) and for_truth.pixels == for_twin.pixels


def test_with_the_corners_unseen_the_returns_do_not_decide(plate, model_cache):
    """No returns around the four corners: nothing tells the twins apart, and the ratio says so."""
    from perception import smear

    T, frame = _tof_frame(plate, model_cache, 1, 0, hide_corners=True)
    for S in HALF_TURNS:
        told = smear.evidence(plate, T, T @ S, frame)
        assert not told.decisive, told


def test_on_time_of_flight_the_plate_is_found_the_right_way_round_or_rejected(plate, model_cache):
    """Over three seeds' single scenes the plate is found in most (it was 15 % of 40 while twins were
    told apart by the verification's quality alone), and never accepted turned or off."""
    from sim_drivers import perception_bench as pb

    holder = pb._Models((plate.spec,), model_cache)
    outcomes = []
    for seed in (0, 1, 2):
        for index in range(4):
            scene = pb.make_scene(index, "single", holder, "tof", seed)
            params = DetectParams(**{**pb.DETECT_PARAMS.__dict__, "seed": seed})
            result = detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, params,
                            expected_plane=pb.BELT)
            dets = [(d.part_name, d.T_base_part) for d in result.detections]
            outcomes.append(pb.score_scene(scene, dets, holder)["per_part"][0][1])
    assert "accepted_wrong" not in outcomes, outcomes
    assert outcomes.count("success") >= 6, outcomes


@pytest.mark.parametrize(("seed", "index", "others_found"), [(0, 6, True), (0, 10, False), (1, 6, True)])
def test_in_time_of_flight_clutter_a_plate_the_fit_holds_loosely_is_not_accepted(plate, model_cache, monkeypatch,
                                                                                  seed, index, others_found):
    """Told from its twins by the returns, a plate touching its neighbours in time-of-flight clutter
    was accepted the right way round but 1.16-1.45 deg off, its fit's own rotation sigma
    0.132-0.138 deg (under the 0.15 limit of a fine sensor; the other plates of 40 such frames held
    at most 0.11). Above 1 mm of noise the limit is 0.12, and it is rejected (in two of the
    frames, other plates are still found)."""
    from perception import detect as D
    from sim_drivers import perception_bench as pb

    holder = pb._Models((plate.spec,), model_cache)
    scene = pb.make_scene(index, "clutter", holder, "tof", seed)
    params = DetectParams(**{**pb.DETECT_PARAMS.__dict__, "seed": seed})

    def outcomes() -> list[str]:
        result = detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, params,
                        expected_plane=pb.BELT)
        dets = [(d.part_name, d.T_base_part) for d in result.detections]
        return [o for _, o, _ in pb.score_scene(scene, dets, holder)["per_part"]]

    with monkeypatch.context() as m:
        m.setattr(D, "NOISY_ROTATION_SIGMA_DEG", params.max_rotation_sigma_deg)
        assert "accepted_wrong" in outcomes(), "precondition: a plate accepted off at the fine sensor's limit"
    found = outcomes()
    assert "accepted_wrong" not in found, found
    assert ("success" in found) == others_found, found


STEPPED_BLOCK = PARTS / "meshes" / "stepped_block_70x45x35.stl"


@pytest.fixture(scope="module")
def stepped(model_cache):
    from sim_drivers import perception_bench as pb

    return pb._Models([pb.spec_from_mesh(STEPPED_BLOCK)], model_cache)


def test_a_half_turn_on_the_belt_maps_a_rectangular_footprint_onto_itself(stepped):
    """Standing on its step the block's footprint is its 70 x 45 bounding rectangle: turned half about
    the belt normal through the footprint's centre it covers the same rectangle (the centre is not
    the centroid, which lies 7 mm towards the step)."""
    from perception.types import Plane
    from perception.verify import half_turned_on_belt

    block = stepped.models[0]
    belt = Plane(np.array([0.0, 0.0, 1.0]), 0.0)
    upside_down = pose(t=(450.0, 10.0, 17.5)) @ rotation_about((1, 0, 0), np.pi)  # the step's top on the belt
    turned = half_turned_on_belt(block, upside_down, belt)
    assert np.degrees(np.arccos(np.clip((np.trace(upside_down[:3, :3].T @ turned[:3, :3]) - 1) / 2, -1, 1))) > 179
    for T in (upside_down, turned):
        v = transform_points(T, np.asarray(block.vertices))
        assert np.allclose(v[:, :2].min(axis=0), [415.0, -12.5], atol=1e-6)
        assert np.allclose(v[:, :2].max(axis=0), [485.0, 32.5], atol=1e-6)
        assert np.isclose(v[:, 2].min(), 0.0, atol=1e-6)


def test_a_footprint_without_area_is_not_turned():
    """A mesh of one flat face standing on its edge has a footprint with no area (no hull): the pose
    is returned as it is (its twin is then the pose itself, and not tried), not an error."""
    from types import SimpleNamespace

    from perception.types import Plane
    from perception.verify import half_turned_on_belt

    on_edge = SimpleNamespace(vertices=np.array([[0.0, 0.0, 0.0], [10.0, 0.0, 0.0], [0.0, 0.0, 10.0], [10.0, 0.0, 10.0]]))
    T = pose(t=(450.0, 0.0, 0.0))
    assert np.array_equal(half_turned_on_belt(on_edge, T, Plane(np.array([0.0, 0.0, 1.0]), 0.0)), T)


@pytest.mark.parametrize(("profile", "seed", "index"), [("structured_light", 0, 43), ("stereo", 0, 89),
                                                        ("tof", 0, 105), ("tof", 0, 67),
                                                        ("tof", 0, 188)])
def test_a_part_the_camera_sees_alike_half_turned_is_never_accepted_turned(stepped, monkeypatch, profile, seed,
                                                                          index):
    """The stepped block has no symmetry, declared or near: it is benched from its bare mesh. Standing
    on its step, a camera above sees a flat 70 x 45 rectangle whichever end the step is at. Without
    the half-turned twin it was accepted 180 deg off in 4-5 % of 200 single scenes on each sensor;
    with it, it is rejected as ambiguous, or found the right way round. (Time of flight scene 67 is
    accepted through the smeared fit, whose twins gain the half turn too; in scene 188 the refit
    from the half turn runs away, and the half turn is judged where it lies.)"""
    from perception import detect as D
    from sim_drivers import perception_bench as pb

    def outcome():
        scene = pb.make_scene(index, "single", stepped, profile, seed)
        result = D.detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, stepped.models,
                          pb.DETECT_PARAMS, expected_plane=pb.BELT)
        dets = [(d.part_name, d.T_base_part) for d in result.detections]
        return pb.score_scene(scene, dets, stepped)["per_part"][0][1], result

    with monkeypatch.context() as m:
        m.setattr(D.verify, "rendered_alike", lambda *args: False)
        assert outcome()[0] == "accepted_wrong", "precondition: accepted half turned without the twin"
    found, result = outcome()
    assert found in ("success", "rejected"), found
    if found == "rejected":
        assert any(r.reason.startswith(D.AMBIGUOUS) for r in result.rejections), [r.reason for r in result.rejections]


def _no_half_turns(m, D):
    m.setattr(D.verify, "rendered_alike", lambda *args: False)


def _replaced_at_the_near_symmetry_margin(m, D):
    m.setattr(D, "VIEW_TWIN_MARGIN", D.AMBIGUITY_MARGIN)


@pytest.mark.parametrize(("index", "weakened"), [(17, _no_half_turns), (35, _replaced_at_the_near_symmetry_margin)])
def test_in_clutter_the_half_turn_seen_alike_is_never_accepted(stepped, monkeypatch, index, weakened):
    """Time-of-flight clutter of stepped blocks, seed 0. Scene 17: through the smear a poor fit of
    the block (0.70 explained) had its half turn fitted well (0.98), accepted 180 deg off; the turn
    back from there explains the returns as well. Scene 35: the half turn of the pose found
    verified 0.011 better than the truth and replaced it at the margin a near-symmetric twin
    needs (0.01); one the camera sees alike must be 0.05 better."""
    from perception import detect as D
    from sim_drivers import perception_bench as pb

    def outcomes():
        scene = pb.make_scene(index, "clutter", stepped, "tof", 0)
        result = D.detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, stepped.models,
                          pb.DETECT_PARAMS, expected_plane=pb.BELT)
        dets = [(d.part_name, d.T_base_part) for d in result.detections]
        return [o for _, o, *_ in pb.score_scene(scene, dets, stepped)["per_part"]]

    with monkeypatch.context() as m:
        weakened(m, D)
        assert "accepted_wrong" in outcomes(), "precondition: a block accepted half turned"
    found = outcomes()
    assert "accepted_wrong" not in found and "success" in found, found


def _standing_on_its_foot(z_bracket):
    """The Z bracket on the belt on its 30 mm foot, its 20 mm top flange 22-25 mm up."""
    z = z_bracket.models[0]
    return z, pose(rotation_about((0, 0, 1), 0.4), (450.0, 0.0, -float(np.asarray(z.vertices)[:, 2].min())))


def test_a_part_standing_on_a_low_foot_is_turned_about_its_top(z_bracket):
    """Turned through the centre of its footprint, the Z's top flange lands where its foot was; turned
    through the centre of its top, only the 3 mm foot moves, and seen over the belt it looks alike
    within time of flight's tolerance (4.5 mm), not within a fine sensor's (1.5 mm)."""
    from perception.types import Plane
    from perception.verify import half_turned_on_belt, rendered_alike, seen_alike_half_turn

    z, T = _standing_on_its_foot(z_bracket)
    belt = Plane(np.array([0.0, 0.0, 1.0]), 0.0)
    about_top = half_turned_on_belt(z, T, belt, about_top=True)
    top = transform_points(T, np.asarray(z.vertices))
    top = top[top[:, 2] > 24.0]
    turned_top = transform_points(about_top, np.asarray(z.vertices))
    turned_top = turned_top[turned_top[:, 2] > 24.0]
    assert np.allclose(np.sort(top[:, :2], axis=0), np.sort(turned_top[:, :2], axis=0), atol=1e-6)
    assert not rendered_alike(z, T, half_turned_on_belt(z, T, belt), CAMERA, T_BASE_CAMERA, 4.5, belt)
    assert rendered_alike(z, T, about_top, CAMERA, T_BASE_CAMERA, 4.5, belt)
    assert not rendered_alike(z, T, about_top, CAMERA, T_BASE_CAMERA, 1.5, belt)
    assert not rendered_alike(z, T, about_top, CAMERA, T_BASE_CAMERA, 4.5)  # seen without the belt: no foot
    assert np.allclose(seen_alike_half_turn(z, T, belt, CAMERA, T_BASE_CAMERA, 4.5), about_top)
    assert seen_alike_half_turn(z, T, belt, CAMERA, T_BASE_CAMERA, 1.5) is None


def _footprint_turns_only(m, D):
    turn = D.verify.half_turned_on_belt
    m.setattr(D.verify, "half_turned_on_belt", lambda model, T, plane, about_top=False: turn(model, T, plane))


def _smeared_fits_need_not_explain_their_segment(m, D):
    m.setattr(D.smear, "MIN_FITNESS", 0.0)


@pytest.mark.parametrize(("index", "weakened"), [(1, _footprint_turns_only),
                                                 (40, _smeared_fits_need_not_explain_their_segment)])
def test_an_untuned_thin_bracket_in_time_of_flight_clutter_is_never_accepted_off(z_bracket, monkeypatch, index,
                                                                                 weakened):
    """The Z bracket was made late and benched from its bare mesh. In time-of-flight clutter (seed 0)
    scene 1 accepted it through the smear half turned about its top flange, 23 mm off: its foot is
    3 mm high, within the noise of the belt, and the footprint's half turn did not look alike.
    Turned about its top too, the scene accepted one beside a distractor through the smear, its
    prediction explaining 0.74 of the segment (true poses: at least 0.885). Since the smeared
    judgement lets the likelihood choose between fits alike, scene 1 no longer does; scene 40 does:
    without the bar, a bracket is accepted on a distractor's segment, explaining 0.59 of it."""
    from perception import detect as D
    from sim_drivers import perception_bench as pb

    def scored():
        scene = pb.make_scene(index, "clutter", z_bracket, "tof", 0)
        result = D.detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, z_bracket.models,
                          pb.DETECT_PARAMS, expected_plane=pb.BELT)
        return pb.score_scene(scene, [(d.part_name, d.T_base_part) for d in result.detections], z_bracket)

    with monkeypatch.context() as m:
        weakened(m, D)
        before = scored()
        assert before["false_positives"] or any(o == "accepted_wrong" for _, o, _ in before["per_part"]), \
            "precondition: a bracket accepted where there is none"
    after = scored()
    outcomes = [o for _, o, _ in after["per_part"]]
    assert after["false_positives"] == 0 and "accepted_wrong" not in outcomes, (after["false_positives"], outcomes)
    assert outcomes.count("success") >= 3, outcomes


@pytest.mark.parametrize("index, rounds", [(131, None), (181, 1)])
def test_a_pose_found_as_a_twin_is_judged_against_its_own_twins(stepped, monkeypatch, index, rounds):
    """Time of flight, seed 0. Single scene 131: through the smear, three poor starts (0.32-0.37 of
    the returns explained) and the turn back from one's half turn, 180 deg off, at 0.967. That
    pose's own half turn, the truth, explains the returns as well: it is ambiguous, not accepted.
    (Its precondition, accepted half turned without the rule, no longer shows with the numerical
    libraries installed now: the scene stays as a check, without it.) Scene 181: the best's twins
    are fitted, and the turn back of one of them (0.970 explained, 180 deg off) is the best then;
    its own twins are fitted too (the precondition: the best's twins fitted once, as before)."""
    from perception import smear
    from sim_drivers import perception_bench as pb

    def outcome():
        scene = pb.make_scene(index, "single", stepped, "tof", 0)
        result, _, by_object = bench_outcomes(scene, stepped)
        return [*by_object.values()][0], result

    if rounds is not None:
        with monkeypatch.context() as m:
            m.setattr(smear, "BEST_TWIN_ROUNDS", rounds)
            assert outcome()[0] == "accepted_wrong", "precondition: accepted half turned"
    found, result = outcome()
    assert found in ("success", "rejected"), found
    if found == "rejected":
        assert any(smear.AMBIGUOUS in r.reason for r in result.rejections), [r.reason for r in result.rejections]
