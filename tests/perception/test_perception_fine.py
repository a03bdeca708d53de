"""The fine fit's rest prior: a part on a belt lies on one of its faces."""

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


def test_a_bracket_on_its_side_next_to_neighbours_is_held_flat_by_the_belt(model_cache):
    """Stereo clutter: the thin walls of a bracket on its side are mostly mixed pixels, and without
    the prior the fit tilts it by ~0.9 deg, which the rest check rejects. With it, it is found."""
    from perception_scenes import REPO

    from cell.config_loader import load_recipe
    from cell.vision import model_spec
    from perception.detect import detect
    from sim_drivers import perception_bench as pb

    specs = [model_spec(load_recipe(p)) for p in sorted((REPO / "configs" / "parts").glob("*.yaml"))]
    holder = pb._Models(specs, model_cache)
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


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_the_wide_gates_stopping_early_leave_the_final_pose_where_running_them_out_does(model_cache, monkeypatch, seed):
    """The wider gates only bring a pose into the finest gate's basin: stopping them once a step
    moves the part by 1 % of the gate costs no more iterations and ends on the pose that running them to
    convergence gives (structured-light singles, starts 3 mm and 3 deg off the truth)."""
    from perception_scenes import REPO

    from cell.config_loader import load_recipe
    from cell.vision import model_spec
    from perception.detect import FAST_GATES, segment_scene
    from perception.geometry import pose_error
    from sim_drivers import perception_bench as pb

    specs = [model_spec(load_recipe(p)) for p in sorted((REPO / "configs" / "parts").glob("*.yaml"))]
    holder = pb._Models(specs, model_cache)
    rng = np.random.default_rng(seed)
    for index in range(2):  # a blank and a bracket
        scene = pb.make_scene(index, "single", holder, "structured_light", seed)
        truth = scene.parts[0]
        model = holder.by_name[truth.name]
        seg = segment_scene(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, pb.DETECT_PARAMS, pb.BELT)
        segment = max(seg.segments, key=lambda s: len(s.points))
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
