"""Running a job's scenes: in this process, or in a pool of spawned worker processes.

Both hand each scene to a :class:`~datagen.job.SceneWorker` and pass its statistics (see
:meth:`~datagen.job.SceneWorker.render_scene`) to ``on_result`` as it finishes; the Ray runner
(:mod:`datagen.ray_backend`) does the same on a cluster. Scenes are independent and seeded by
(seed, scene id), so every runner writes the same bytes.
"""
from __future__ import annotations

import multiprocessing as mp
from typing import Callable, Iterable

from datagen.job import Job, SceneWorker

_WORKER: SceneWorker | None = None       # a pool process's worker, set up by init_pool_worker


def run_in_process(job: Job, scene_ids: Iterable[int], on_result: Callable[[dict], None],
                   on_frame: Callable[[], None] | None = None) -> None:
    """Render ``scene_ids`` one after the other with one worker in this process, calling
    ``on_frame()`` after every frame and ``on_result(stats)`` after every scene; the renderer
    is closed at the end (also on error)."""
    with SceneWorker(job) as worker:
        for sid in scene_ids:
            on_result(worker.render_scene(sid, on_frame=on_frame))


def init_pool_worker(job: Job) -> None:
    """A pool process's initializer: set up its worker (renderer included) once."""
    global _WORKER
    _WORKER = SceneWorker(job)


def render_in_pool_worker(scene_id: int, on_frame: Callable[[], None] | None = None) -> dict:
    """One scene in a pool process set up by :func:`init_pool_worker` (``on_frame()`` after
    each frame); returns its statistics."""
    return _WORKER.render_scene(scene_id, on_frame=on_frame)


def run_in_pool(job: Job, scene_ids: Iterable[int], workers: int, on_result: Callable[[dict], None]) -> None:
    """Render ``scene_ids`` in ``workers`` spawned processes (fresh interpreters: bpy and EGL
    dislike fork), each with its own renderer, calling ``on_result(stats)`` in this process as
    scenes finish (in any order)."""
    ctx = mp.get_context("spawn")
    with ctx.Pool(workers, initializer=init_pool_worker, initargs=(job,)) as pool:
        for stats in pool.imap_unordered(render_in_pool_worker, list(scene_ids)):
            on_result(stats)
