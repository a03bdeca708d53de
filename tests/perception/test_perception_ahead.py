"""The second process (perception.ahead): the same detections, whoever matched what, and a worker
that fails or dies costs nothing but time."""

from __future__ import annotations

import multiprocessing.spawn
import os
import threading
import time

import numpy as np
import pytest

from perception import ahead
from perception import detect as D
from sim_drivers import perception_bench as pb

# --- the worker on its own, with toy tasks (module-level: the worker imports them by name) ---------


def square(i, models, base):
    return base + i * i, (ahead.FOLLOW_UP + i, plus_one, (i,)) if i == 2 else None


def plus_one(task, models, base, i):
    return base + i + 1, None


def fails(i, models):
    raise ValueError(f"task {i} cannot be done")


def dies(i, models):
    os._exit(3)


@pytest.fixture
def worker():
    w = ahead.AheadWorker([])
    assert w.wait_ready(), "the worker never said it was ready"
    yield w
    w.close()


def _after_the_worker_had_time(w, fn, frame_args, order, extra=()):
    w.begin_frame(frame_args)
    w.offer(fn, order, extra)
    time.sleep(2.0)  # (the matcher is busy elsewhere meanwhile)


def test_the_worker_does_offered_tasks_and_their_follow_ups(worker):
    _after_the_worker_had_time(worker, square, (100,), [3, 2, 1])
    assert [worker.take(i) for i in (1, 2, 3)] == [101, 104, 109]
    assert worker.take(ahead.FOLLOW_UP + 2) == 103
    assert worker.taken == {"offered": 3, "follow_up": 1}
    worker.end_frame()
    # a task the matcher takes before the worker starts it is the matcher's: None, do it yourself
    worker.begin_frame((0,))
    assert worker.take(5) is None
    worker.offer(square, [5])
    time.sleep(1.0)
    assert worker.take(5) is None


def test_a_task_the_worker_fails_is_left_to_the_matcher(worker):
    _after_the_worker_had_time(worker, fails, (), [1, 0])
    assert worker.take(0) is None and worker.take(1) is None
    assert worker.alive  # a failed task is not a dead worker
    _after_the_worker_had_time(worker, square, (10,), [4])
    assert worker.take(4) == 26


def test_a_worker_that_dies_costs_the_matcher_nothing_but_its_tasks(worker):
    _after_the_worker_had_time(worker, dies, (), [0])
    assert worker.take(0) is None
    assert not worker.alive
    worker.begin_frame((1,))
    worker.offer(square, [1])
    assert worker.take(1) is None  # at once: nothing is waited for from a dead worker


def test_results_name_the_matchers_own_models(holder):
    models = holder.models
    blob = ahead.dumps({"best": models[1], "all": [models[0], models[1]]}, models)
    assert len(blob) < 1000  # the models are named, not copied
    back = ahead.loads(blob, models)
    assert back["best"] is models[1] and back["all"][0] is models[0]


def test_reads_bound_every_read_of_a_watched_image():
    image = np.arange(60).reshape(6, 10)
    reads = ahead.Reads()
    watched = reads.watch(image)
    assert watched.shape == (6, 10) and reads.box is None
    np.testing.assert_array_equal(watched[1:3, 2:5], image[1:3, 2:5])  # what is read is the image
    assert reads.box == (1, 3, 2, 5)
    watched[4, 0:0]  # an empty read reads nothing
    assert reads.box == (1, 3, 2, 5)
    assert watched[np.array([5, 2]), np.array([8, 9])].tolist() == [58, 29]
    assert reads.box == (1, 6, 2, 10)
    watched[0, :2]
    assert reads.box == (0, 6, 0, 10)
    other = ahead.Reads()
    other.watch(image)[np.array([-1]), 3]  # from the end: the whole axis, to be safe
    assert other.box == (0, 6, 3, 4)
    for unbounded in (lambda w: w[image > 3], lambda w: w[2], lambda w: w & True, lambda w: np.asarray(w).sum()):
        with pytest.raises(TypeError):
            unbounded(ahead.Reads().watch(image))


def test_images_are_compared_inside_the_box_read():
    a = np.zeros((6, 10), dtype=bool)
    b = a.copy()
    b[5, 9] = True
    assert ahead.same_inside((0, 5, 0, 10), a, b) and ahead.same_inside(None, a, b)
    assert not ahead.same_inside((0, 6, 8, 10), a, b)


# --- the frame matcher with the worker -----------------------------------------------------------


def _detections(result):
    return [(d.part_name, d.T_base_part) for d in result.detections]


@pytest.mark.parametrize(("profile", "seed", "index"), [("tof", 1, 5), ("structured_light", 0, 2)])
def test_a_frame_matched_with_the_second_process_gives_the_same_detections(holder, monkeypatch, profile, seed,
                                                                           index):
    """Time of flight seed 1 scene 5: three parts, a cluster the first match rejects and the worker
    fits through the smear too; structured light seed 0 scene 2: four parts."""
    scene = pb.make_scene(index, "clutter", holder, profile, seed)
    params = D.DetectParams(**{**pb.DETECT_PARAMS.__dict__, "seed": seed})
    D.prepare_models(holder.models)

    def run(worker=None):
        return D.detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, params,
                        expected_plane=pb.BELT, ahead=worker)

    alone = run()
    offer = D._FrameMatcher._offer_first_matches

    def offer_then_wait(self):
        offer(self)
        time.sleep(3.0)  # a head start, so that the worker has results however loaded the machine

    monkeypatch.setattr(D._FrameMatcher, "_offer_first_matches", offer_then_wait)
    with ahead.AheadWorker(holder.models) as worker:
        assert worker.wait_ready()
        both = run(worker)
        taken = dict(worker.taken)
    assert taken["offered"] >= 1
    if profile == "tof":
        assert taken["follow_up"] >= 1
    assert len(alone.detections) == len(both.detections) == len(scene.parts)
    for (name_a, T_a), (name_b, T_b) in zip(_detections(alone), _detections(both), strict=True):
        assert name_a == name_b
        np.testing.assert_allclose(T_a, T_b, atol=1e-9)
    assert [r.reason for r in alone.rejections] == [r.reason for r in both.rejections]


def test_a_workers_result_stands_where_pixels_it_never_read_were_relabelled(holder, monkeypatch):
    """Time of flight seed 1 scene 0: the matcher joins two pieces of one segment with a neighbour
    whose foreground takes belt pixels beside them, after the worker matched the frame's other
    segments. Compared over the whole image (the precondition), those results were thrown away;
    compared inside the box each match read, more of them stand, with the same detections."""
    scene = pb.make_scene(0, "clutter", holder, "tof", 1)
    params = D.DetectParams(**{**pb.DETECT_PARAMS.__dict__, "seed": 1})
    D.prepare_models(holder.models)
    offer, from_ahead = D._FrameMatcher._offer_first_matches, D._FrameMatcher._from_ahead
    used = []

    def offer_then_wait(self):
        offer(self)
        time.sleep(8.0)  # the worker matches every offered segment before the matcher starts

    def counted(self, task, segment, labels):
        out = from_ahead(self, task, segment, labels)
        used.append(out is not None)
        return out

    def run(worker=None):
        return D.detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, params,
                        expected_plane=pb.BELT, ahead=worker)

    alone = run()
    monkeypatch.setattr(D._FrameMatcher, "_offer_first_matches", offer_then_wait)
    monkeypatch.setattr(D._FrameMatcher, "_from_ahead", counted)
    with ahead.AheadWorker(holder.models) as worker:
        assert worker.wait_ready()
        with monkeypatch.context() as m:
            m.setattr(ahead, "same_inside", lambda box, a, b: np.array_equal(a, b))
            run(worker)
        used_whole, used[:] = sum(used), []
        both = run(worker)
        used_box = sum(used)
    assert used_box > used_whole, (used_box, used_whole)
    assert len(alone.detections) == len(both.detections) == len(scene.parts)
    for (name_a, T_a), (name_b, T_b) in zip(_detections(alone), _detections(both), strict=True):
        assert name_a == name_b
        np.testing.assert_allclose(T_a, T_b, atol=1e-9)
    assert [r.reason for r in alone.rejections] == [r.reason for r in both.rejections]


def test_a_dead_worker_leaves_the_frame_to_the_matcher(holder):
    scene = pb.make_scene(2, "clutter", holder, "structured_light", 0)
    params = D.DetectParams(**{**pb.DETECT_PARAMS.__dict__, "seed": 0})
    D.prepare_models(holder.models)
    with ahead.AheadWorker(holder.models) as worker:
        assert worker.wait_ready()
        worker._proc.kill()
        worker._proc.join()
        result = D.detect(scene.points_camera, scene.depth, pb.CAMERA, pb.T_BASE_CAMERA, holder.models, params,
                          expected_plane=pb.BELT, ahead=worker)
        assert worker.taken == {"offered": 0, "follow_up": 0}
    assert len(result.detections) == len(scene.parts)


def test_a_worker_that_dies_at_start_holds_nothing_up(holder, monkeypatch):
    """The child exits before it reads anything (as one killed while it starts would). The
    matcher's side must not wait on it: not in starting it, which had blocked for good on writing
    the models to the child's pipe, nor in waiting for it to be ready."""
    spawn_command = multiprocessing.spawn.get_command_line

    def exits_at_once(**kwargs):
        spawn_command(**kwargs)  # (as multiprocessing would, then a child that reads nothing)
        return [multiprocessing.spawn.get_executable(), "-c", "import os; os._exit(7)"]

    monkeypatch.setattr(multiprocessing.spawn, "get_command_line", exits_at_once)
    started: list[ahead.AheadWorker] = []
    starting = threading.Thread(target=lambda: started.append(ahead.AheadWorker(holder.models)), daemon=True)
    starting.start()
    starting.join(timeout=30.0)
    assert started, "starting a worker whose process died at once did not return"
    worker = started[0]
    try:
        assert not worker.wait_ready(timeout_s=30.0)
        assert not worker.alive
        worker.begin_frame((1,))
        worker.offer(square, [1])
        assert worker.take(1) is None
    finally:
        worker.close()
