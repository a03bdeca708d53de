"""A second process that does a frame's independent work ahead of the frame matcher.

The frame matcher (perception.detect) works through a frame's segments one at a time, and what
it does is mostly short numpy steps that hold the GIL: two threads matching two segments at once
were 1.06-1.16x as fast as one. A queued segment's first match, though, depends on nothing the
matcher learns on the way, only on the frame and on where the other segments lie; so does what
comes next for a rejected segment on time of flight, its fit through the smear. So a worker
process does those while the matcher is busy elsewhere: it takes each batch of queued segments
from the back, the matcher works from the front, and each task is done once, by whichever of
them takes it first. The matcher uses the worker's result where the worker took the task
(waiting for it if need be: it has a head start), and does the task itself where the worker has
not started it.

What crosses between the processes: the frame's arguments once and each batch's (pickled by the
queue's feeder thread, so the matcher does not wait for the worker to read them), and each
result as bytes in which the part models are named by their index, not copied (the worker
was sent the same models as its first job; `PartModel` identity is what the matcher compares). A worker
that dies or fails a task costs nothing but time: the matcher does that task itself, and once
the worker is gone, every task.
"""

from __future__ import annotations

import io
import logging
import multiprocessing as mp
import pickle
import queue
from collections.abc import Callable, Sequence
from dataclasses import replace

import numpy as np

from perception.types import PartModel

log = logging.getLogger(__name__)

SLOTS = 512  # task numbers of a frame: its offered tasks below FOLLOW_UP, their follow-ups above
FOLLOW_UP = SLOTS // 2
FREE, MATCHER, WORKER = 0, 1, 2
RESULT_TIMEOUT_S = 20.0  # a worker this late with a task it took is taken for hung, and stopped (a
# segment's match takes seconds at most)
POLL_S = 0.5  # how often a wait checks that the worker is still alive
READY = -1  # the frame number of the message that says the worker has prepared its models


class _ModelPickler(pickle.Pickler):
    def __init__(self, file, models: Sequence[PartModel]):
        super().__init__(file, protocol=pickle.HIGHEST_PROTOCOL)
        self._index = {id(m): i for i, m in enumerate(models)}

    def persistent_id(self, obj):
        if isinstance(obj, PartModel):
            return self._index[id(obj)]
        return None


class _ModelUnpickler(pickle.Unpickler):
    def __init__(self, file, models: Sequence[PartModel]):
        super().__init__(file)
        self._models = models

    def persistent_load(self, pid):
        return self._models[pid]


def dumps(obj, models: Sequence[PartModel]) -> bytes:
    """obj pickled with every PartModel in it named by its index in `models`."""
    buf = io.BytesIO()
    _ModelPickler(buf, models).dump(obj)
    return buf.getvalue()


def loads(data: bytes, models: Sequence[PartModel]):
    """dumps' inverse: the models named are `models`' own objects."""
    return _ModelUnpickler(io.BytesIO(data), models).load()


class Reads:
    """The box of an image's pixels a task read through watch()'s views: rows v0:v1, columns
    u0:u1, or None while nothing is read. A result that depends on the image only through those
    reads is the same wherever the image is unchanged inside the box (inside: `same_inside`).

    Why: a first match reads the other segments' foreground (where its outline cannot show) only
    around its own part, but the frame's matcher relabels pixels anywhere as it cuts and joins.
    Compared over the whole image, 11 of the worker's 40 results in time-of-flight clutter (seed
    1, frames 0-9) were thrown away, all five of frame 8's; compared inside the box each task
    read, 7 of 42."""

    def __init__(self) -> None:
        self.box: tuple[int, int, int, int] | None = None

    def watch(self, image: np.ndarray) -> _Watched:
        return _Watched(image, self)

    def add(self, rows: tuple[int, int], cols: tuple[int, int]) -> None:
        if rows[1] <= rows[0] or cols[1] <= cols[0]:
            return  # nothing read
        if self.box is None:
            self.box = (*rows, *cols)
            return
        v0, v1, u0, u1 = self.box
        self.box = (min(v0, rows[0]), max(v1, rows[1]), min(u0, cols[0]), max(u1, cols[1]))


def same_inside(box: tuple[int, int, int, int] | None, a: np.ndarray, b: np.ndarray) -> bool:
    """Are images a and b equal inside `box` (Reads.box; None: nothing was read, so yes)?"""
    if box is None:
        return True
    v0, v1, u0, u1 = box
    return bool(np.array_equal(a[v0:v1, u0:u1], b[v0:v1, u0:u1]))


class _Watched:
    """A 2-D image that can only be indexed, by a key of two slices, integers or integer arrays;
    each read goes into its Reads. Any other use fails (TypeError): a read it could not bound
    would make the box a lie, and a task that fails is done again by the matcher."""

    def __init__(self, image: np.ndarray, reads: Reads):
        self._image, self._reads = image, reads

    @property
    def shape(self) -> tuple[int, ...]:
        return self._image.shape

    def __array__(self, *args, **kwargs):
        raise TypeError("a watched image is read by indexing, not as an array")

    def __getitem__(self, key):
        if not isinstance(key, tuple) or len(key) != 2 or self._image.ndim != 2:
            raise TypeError(f"a watched image is read by (rows, columns) keys, not {key!r}")
        self._reads.add(_extent(key[0], self._image.shape[0]), _extent(key[1], self._image.shape[1]))
        return self._image[key]


def _extent(index, size: int) -> tuple[int, int]:
    """The rows (or columns) [first, last + 1) an index reads along an axis of `size`."""
    if isinstance(index, slice):
        start, stop, step = index.indices(size)
        taken = range(start, stop, step)
        return (min(taken), max(taken) + 1) if len(taken) else (0, 0)
    if isinstance(index, (int, np.integer)):
        k = int(index) + size if index < 0 else int(index)
        return k, k + 1
    index = np.asarray(index)
    if index.dtype.kind not in "iu":
        raise TypeError(f"a watched image is read by slices, integers or integer arrays, not {index.dtype}")
    if not index.size:
        return 0, 0
    if index.min() < 0:
        return 0, size  # (negative indices count from the end: the whole axis, to be safe)
    return int(index.min()), int(index.max()) + 1


def _picklable(runtime: dict) -> dict:
    """A model's runtime objects that pickle (numpy caches: the closest-point grid, the carve's
    footprints); the others (open3d's raycasting scene) the worker's prepare_models builds."""
    out = {}
    for key, value in runtime.items():
        try:
            pickle.dumps(value, protocol=pickle.HIGHEST_PROTOCOL)
        except Exception:
            continue
        out[key] = value
    return out


def _serve(jobs, results, lock, frame_no, owner) -> None:
    """The worker: take the models (the first job) and prepare them, then run the frame's tasks
    it can take, newest offer first (the matcher works through what it queued last first too),
    follow-ups last."""
    from perception.detect import prepare_models  # (the detect module imports this one)

    models = jobs.get()
    prepare_models(models)
    results.put((READY, READY, None))
    frame, frame_args, tasks = None, (), []
    while True:
        try:
            job = jobs.get(block=not tasks)  # new offers before the next task; wait when idle
        except queue.Empty:
            job = False
        if job is None:
            return
        if job is not False:
            if job[0] == "frame":
                frame, frame_args, tasks = job[1], job[2], []
            elif job[1] == frame:
                _, _, fn, order, extra = job
                tasks[0:0] = [(i, fn, extra) for i in order]
            continue
        i, task, extra = tasks.pop(0)
        with lock:
            if frame_no.value != frame or owner[i] != FREE:
                continue  # the frame is over, or the matcher took the task
            owner[i] = WORKER
        try:
            result, follow_up = task(i, models, *frame_args, *extra)
            data = dumps(result, models)
        except Exception as exc:  # the matcher does the task itself
            log.warning("worker failed task %d: %s: %s", i, type(exc).__name__, exc)
            results.put((frame, i, None))
            continue
        results.put((frame, i, data))
        if follow_up is not None:
            tasks.append(follow_up)  # after every offered task: those come first


class AheadWorker:
    """One worker process for a set of prepared models; see the module doc.

    begin_frame() with what every task of the frame needs, offer() tasks as they come up, take()
    each task's result before doing it (None: do it yourself), end_frame() when done. The worker
    starts at once and prepares its own copy of the models (a few seconds; wait_ready() waits for
    that); tasks offered before it is ready are simply done by the matcher.
    """

    def __init__(self, models: Sequence[PartModel]):
        ctx = mp.get_context("spawn")  # not fork: open3d's thread pool does not survive a fork
        self._models = list(models)
        self._lock = ctx.Lock()
        self._frame_no = ctx.RawValue("q", 0)
        self._owner = ctx.RawArray("b", SLOTS)
        self._jobs = ctx.Queue()
        self._results = ctx.Queue()
        # The models go as the first job, not as the process's arguments: start() writes those
        # to the child's pipe itself, and a child that dies before reading them all (megabytes
        # of meshes and grids) leaves that write blocked for good. The queue's feeder thread
        # writes the job instead, and a dead child costs it alone.
        self._proc = ctx.Process(target=_serve, name="cellctl-ahead", daemon=True,
                                 args=(self._jobs, self._results, self._lock, self._frame_no, self._owner))
        self._proc.start()
        self._jobs.put([replace(m, runtime=_picklable(m.runtime)) for m in self._models])
        self._offered = False  # a frame's tasks are out, and may be taken
        self._done: dict[int, bytes | None] = {}
        # results the matcher got over the worker's life: of offered tasks, of follow-ups
        self.taken = {"offered": 0, "follow_up": 0}

    def wait_ready(self, timeout_s: float = 60.0) -> bool:
        """Wait until the worker has prepared its models (so that its preparation does not run
        beside the first frames); False if it did not in time, or is gone."""
        waited = 0.0
        while self.alive and waited < timeout_s:
            try:
                frame, _, _ = self._results.get(timeout=POLL_S)
            except queue.Empty:
                waited += POLL_S
                continue
            if frame == READY:
                return True
        return False

    @property
    def alive(self) -> bool:
        return self._proc is not None and self._proc.is_alive()

    def begin_frame(self, frame_args: tuple) -> None:
        """A new frame, whose tasks all get frame_args (pickled once, by the queue's feeder)."""
        self.end_frame()
        if not self.alive:
            return
        with self._lock:
            for i in range(SLOTS):
                self._owner[i] = FREE
        self._offered = True
        self._jobs.put(("frame", self._frame_no.value, frame_args))

    def offer(self, fn: Callable, order: Sequence[int], extra: tuple = ()) -> None:
        """Tasks the worker may run, in `order` (numbers below FOLLOW_UP, each offered once a
        frame) and before those offered earlier: task i is fn(i, models, *frame_args, *extra),
        run unless the matcher took it first. A task returns (result, follow_up): follow_up
        None, or a task (j, fn2, extra2) the worker may run after every offered one, as
        fn2(j, models, *frame_args, *extra2) (j from FOLLOW_UP on). Tasks are module-level
        functions."""
        order = [i for i in order if 0 <= i < FOLLOW_UP]
        if self._offered and order and self.alive:
            self._jobs.put(("tasks", self._frame_no.value, fn, order, extra))

    def take(self, i: int):
        """The worker's result of task i, or None where the matcher is to do it (the worker has
        not started it, failed it, or is gone; or the matcher asked for it before)."""
        if not self._offered or not 0 <= i < SLOTS or self._proc is None:
            return None
        with self._lock:
            owner = self._owner[i]
            if owner == FREE:
                self._owner[i] = MATCHER
            if owner != WORKER:
                return None
        data = self._wait_for(i)
        if data is None:
            return None
        self.taken["offered" if i < FOLLOW_UP else "follow_up"] += 1
        return loads(data, self._models)

    def _wait_for(self, i: int) -> bytes | None:
        waited = 0.0
        while i not in self._done:
            try:
                frame, k, data = self._results.get(timeout=POLL_S)
            except queue.Empty:
                waited += POLL_S
                if not self.alive or waited >= RESULT_TIMEOUT_S:
                    self._stop("gone" if not self.alive else "hung")
                    return None
                continue
            if frame == self._frame_no.value:
                self._done[k] = data  # (an earlier frame's result is dropped)
        return self._done.pop(i)

    def end_frame(self) -> None:
        """No more tasks of this frame for the worker; its results not taken are dropped."""
        with self._lock:
            self._frame_no.value += 1
        self._offered = False
        self._done.clear()
        try:
            while True:
                self._results.get_nowait()  # (bytes: dropped without unpickling what they hold)
        except (queue.Empty, OSError, ValueError):
            pass

    def _stop(self, why: str) -> None:
        log.warning("the second process is %s; matching goes on in one", why)
        self.close()

    def close(self) -> None:
        proc, self._proc = self._proc, None
        if proc is None:
            return
        try:
            self._jobs.put(None)
            proc.join(timeout=2.0)
        finally:
            if proc.is_alive():
                proc.terminate()
                proc.join(timeout=2.0)
            for q in (self._jobs, self._results):
                q.close()
                q.cancel_join_thread()

    def __enter__(self) -> AheadWorker:
        return self

    def __exit__(self, *exc) -> None:
        self.close()
