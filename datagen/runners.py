"""Running a job's scenes: in this process, or in a pool of spawned worker processes.

Both hand each scene to a :class:`~datagen.job.SceneWorker` and pass its statistics (see
:meth:`~datagen.job.SceneWorker.render_scene`) to ``on_result`` as it finishes; the Ray runner
(:mod:`datagen.ray_backend`) does the same on a cluster. Scenes are independent and seeded by
(seed, scene id), so every runner writes the same bytes.
"""
from __future__ import annotations

import contextlib
import multiprocessing as mp
import os
import sys
from typing import Callable, Iterable, Iterator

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
    with _blender_script_paths_hidden():
        pool = ctx.Pool(workers, initializer=init_pool_worker, initargs=(job,))
    with pool:
        for stats in pool.imap_unordered(render_in_pool_worker, list(scene_ids)):
            on_result(stats)


@contextlib.contextmanager
def _blender_script_paths_hidden() -> Iterator[None]:
    """Take the folders that importing bpy put on ``sys.path`` off it while the pool starts.

    A spawned process starts from its parent's ``sys.path``. Once this process has imported bpy
    (reading a dataset's models can), that path holds Blender's ``scripts/modules``, whose
    pure-Python ``bpy`` package would shadow the compiled module in the child and fail on
    ``import _bpy``. The child's own ``import bpy`` puts the folders back."""
    bpy = sys.modules.get("bpy")
    if bpy is None:
        yield
        return
    root = os.path.abspath(bpy.utils.resource_path("LOCAL")) + os.sep    # .../bpy/<version>/
    saved = list(sys.path)
    sys.path[:] = [p for p in saved if not os.path.abspath(p).startswith(root)]
    try:
        yield
    finally:
        sys.path[:] = saved
