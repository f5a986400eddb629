"""Generator throughput per stage, peak memory and memory growth, for both renderers.

    python -m bench.render [--json] [--frames 200] [--blender-frames 10] [--renderers pyrender,blender]
        [--image-scale 1.0] [--samples 16] [--workers 1,2] [--reference-samples 256] [--quality-scale 0.5]

Runs whole scenes of the IC-BIN preset exactly as ``datagen.render`` does (sampling, physics,
render, ground truth, BOP + EXR writing) into a temporary folder, and reports ms per frame by
stage (wall time of the worker's own thread), the CPU time of encoding and writing each kind of
file (``rgb_file`` ... ``masks_file``: the writer's threads, which overlap the next frame's
render), the process's CPU time over all its threads (``cpu_ms``: OpenGL's and the encoders'
included; two cores give at most 2000 ms of CPU a second), complete frames/s, peak resident
memory and the growth of resident memory between the end of the first scene and the end of the
run. ``frames_per_s`` counts every scene; ``steady_frames_per_s`` is the rate of a long run,
after each worker's first scene, which also pays the worker's one-time costs (Blender's import
for physics, the collision shapes, the shader compilation): the frames finished between the
moment the last worker finished its first scene and the moment the first worker finished its
last one (every worker past its warm-up and still busy), over that time; NaN when those moments
do not leave a gap (too few scenes a worker: give ``--frames`` at least 3 scenes a worker).
``warmup_s``: how much longer a worker's first scene took than its frames at the steady rate
(mean over workers). With 1 worker everything runs in this process;
with K > 1, scenes go to K spawned worker processes as ``datagen.render --workers K`` does
(frames/s from the first scene handed out to the last one collected, after every worker has
started; stage times and memory are then summed / taken over the workers' reports).

With ``blender`` among the renderers it also prints :mod:`bench.cycles`' two tables: the
generator's Cycles frames against a bare Cycles scene of the same content (the ratio), and the
named Cycles settings' seconds per frame and error against a high-sample render of one frame.
"""
from __future__ import annotations

import itertools
import multiprocessing as mp
import os
import resource
import shutil
import tempfile
import time
from pathlib import Path

from bench.report import emit, parser
from datagen import runners
from datagen.blender_io import quiet_stdout
from datagen.job import STAGES, Job, SceneWorker, prepare_dataset_dir, scaled_camera
from datagen.writer import FILE_KINDS
from dltpose.datasets import open_dataset


# Per frame: the worker's stages (wall), the CPU of the writer's threads by kind of file, and the
# process's CPU over all its threads (renderer and encoders included).
COLUMNS = (*STAGES, *(f"{k}_file" for k in FILE_KINDS), "cpu")


def add_stats(totals: dict, stats: dict) -> None:
    """Add one scene's statistics (:meth:`datagen.job.SceneWorker.render_scene`, plus ``cpu_s``)
    to ``totals`` (seconds by :data:`COLUMNS`)."""
    for k, v in stats["timings"].items():
        totals[k] += v
    for k, v in stats["file_cpu"].items():
        totals[f"{k}_file"] += v
    totals["cpu"] += stats["cpu_s"]


def rss_mb() -> float:
    with open("/proc/self/statm") as f:
        return int(f.read().split()[1]) * resource.getpagesize() / 2 ** 20


def _started(_: int) -> int:
    time.sleep(0.5)          # long enough for every worker to pick up one of these
    return 0


def steady_rates(scenes: list[dict], workers: int) -> dict:
    """``steady_frames_per_s`` and ``warmup_s`` (see the module docstring) from per-scene
    statistics with ``worker`` (any id of the process that rendered it), ``first`` (its first
    scene there), ``frames``, ``wall_s`` and ``frame_times`` (``time.monotonic()`` as each frame
    was written: one clock for all processes of the machine)."""
    nan = {"steady_frames_per_s": float("nan"), "warmup_s": float("nan")}
    by_worker: dict = {}
    for s in scenes:
        by_worker.setdefault(s["worker"], []).append(s)
    if not by_worker or any(not any(s["first"] for s in ss) for ss in by_worker.values()):
        return nan
    start = max(max(s["frame_times"], default=-float("inf")) for s in scenes if s["first"])
    stop = min(max((t for s in ss for t in s["frame_times"]), default=-float("inf")) for ss in by_worker.values())
    if not stop > start:
        return nan
    done = sum(start < t <= stop for s in scenes for t in s["frame_times"])
    rate = done / (stop - start)
    first = [s["wall_s"] - s["frames"] * workers / rate for s in scenes if s["first"]]
    return {"steady_frames_per_s": rate, "warmup_s": sum(first) / len(first)}


_SCENES_IN_THIS_WORKER = itertools.count()


def _scene_in_worker(scene_id: int) -> dict:
    c0, t0 = time.process_time(), time.perf_counter()
    stamps: list[float] = []
    stats = runners.render_in_pool_worker(scene_id, on_frame=lambda: stamps.append(time.monotonic()))
    stats["wall_s"] = time.perf_counter() - t0
    stats["cpu_s"] = time.process_time() - c0
    stats["frame_times"], stats["worker"] = stamps, os.getpid()
    stats["first"] = next(_SCENES_IN_THIS_WORKER) == 0
    stats["rss_mb"] = rss_mb()
    stats["peak_rss_mb"] = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024
    return stats


def run(renderer: str, frames: int, frames_per_scene: int, image_scale: float, options: dict,
        workers: int = 1) -> dict:
    """One row of the table: ``frames`` (whole scenes) of the IC-BIN preset rendered into a
    temporary folder, removed afterwards."""
    out = Path(tempfile.mkdtemp(prefix=f"bench_render_{renderer}_"))
    try:
        source = open_dataset("icbin")
        camera = scaled_camera(source.preset.camera, image_scale)
        prepare_dataset_dir(source, out / "icbin", camera, None, 0)
        job = Job("icbin", None, str(out), "train_pbr", 0, frames_per_scene, renderer, options, image_scale)
        scenes, wall, extra = (_in_pool(job, frames, workers) if workers > 1 else _in_process(job, frames))
    finally:
        shutil.rmtree(out, ignore_errors=True)
    totals = dict.fromkeys(COLUMNS, 0.0)
    for stats in scenes:
        add_stats(totals, stats)
    done = sum(s["frames"] for s in scenes)
    row = {"renderer": renderer, "workers": workers, "frames": done, "scenes": len(scenes),
           "size": f"{camera.width}x{camera.height}", "frames_per_s": done / wall, **steady_rates(scenes, workers)}
    row.update({f"{k}_ms": 1000 * v / done for k, v in totals.items()})
    row.update(extra)
    return row


def _in_pool(job: Job, frames: int, workers: int) -> tuple[list[dict], float, dict]:
    """The scenes' statistics in the order they finished, the wall seconds and the memory columns."""
    n_scenes = -(-frames // job.frames)
    scenes = []
    with mp.get_context("spawn").Pool(workers, initializer=runners.init_pool_worker, initargs=(job,)) as pool:
        pool.map(_started, range(workers), chunksize=1)
        t0 = time.perf_counter()
        scenes.extend(pool.imap_unordered(_scene_in_worker, range(n_scenes)))
        wall = time.perf_counter() - t0
    return scenes, wall, {"peak_rss_mb": max(s["peak_rss_mb"] for s in scenes), "rss_growth_mb": float("nan")}


def _in_process(job: Job, frames: int) -> tuple[list[dict], float, dict]:
    """As :func:`_in_pool`, with everything in this process."""
    scenes, done, rss_first = [], 0, None
    worker = SceneWorker(job)
    t0 = time.perf_counter()
    while done < frames:
        c0, s0 = time.process_time(), time.perf_counter()
        stamps: list[float] = []
        stats = worker.render_scene(len(scenes), on_frame=lambda: stamps.append(time.monotonic()))
        stats.update(cpu_s=time.process_time() - c0, wall_s=time.perf_counter() - s0, first=not scenes,
                     frame_times=stamps, worker=0)
        done += stats["frames"]
        scenes.append(stats)
        if rss_first is None:
            rss_first = rss_mb()
    wall = time.perf_counter() - t0
    worker.close()
    return scenes, wall, {"peak_rss_mb": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
                          "rss_growth_mb": rss_mb() - rss_first}


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--renderers", default="pyrender,blender")
    ap.add_argument("--frames", type=int, default=200, help="frames for pyrender (default 200)")
    ap.add_argument("--blender-frames", type=int, default=10, help="frames for blender (default 10)")
    ap.add_argument("--frames-per-scene", type=int, default=25, help="the IC-BIN recipe's 25 (default)")
    ap.add_argument("--image-scale", type=float, default=1.0)
    ap.add_argument("--samples", type=int, default=16, help="Cycles samples (blender)")
    ap.add_argument("--workers", default="1", help="comma-separated worker counts to run (default 1; e.g. 1,2)")
    ap.add_argument("--reference-samples", type=int, default=256, help="Cycles samples of the quality reference")
    ap.add_argument("--quality-scale", type=float, default=0.5, help="image scale of the quality comparison")
    args = ap.parse_args()
    # Pools first (most workers first): spawned workers inherit this process's sys.path, and once
    # bpy is imported here it holds Blender's script folders, where a second "bpy" package
    # shadows the real module.
    counts = sorted({int(w) for w in args.workers.split(",")}, reverse=True)
    with quiet_stdout(args.json):          # Blender prints to file descriptor 1: keep --json's stdout JSON
        rows, extra = measure(args, counts)
    emit("datagen per-frame cost (IC-BIN preset; stage ms summed over workers)",
         ["renderer", "workers", "size", "frames", "scenes", "frames_per_s", "steady_frames_per_s", "warmup_s", "sample_ms", "physics_ms", "views_ms",
          "render_ms", "gt_ms", "write_ms", *(f"{k}_file_ms" for k in FILE_KINDS), "cpu_ms", "peak_rss_mb",
          "rss_growth_mb"], rows, args.json,
         **({k: extra[k] for k in ("cycles_vs_bare", "cycles_settings")} if extra and args.json else {}))
    if extra and not args.json:
        from bench import cycles
        cycles.emit_tables(extra["cycles_vs_bare"], extra["cycles_settings"], False)


def measure(args, counts: list[int]) -> tuple[list[dict], dict]:
    """The per-renderer rows, and with Cycles among the renderers its two tables (else {})."""
    rows = []
    for r in args.renderers.split(","):
        for k in counts:
            opts = {"samples": args.samples} if r == "blender" else {}
            n = args.frames if r == "pyrender" else args.blender_frames
            # Whole scenes are rendered: Cycles' few frames come from one scene of that many.
            per_scene = args.frames_per_scene if r == "pyrender" else min(args.frames_per_scene, n)
            rows.append(run(r, n, per_scene, args.image_scale, opts, k))
    extra = {}
    if "blender" in args.renderers.split(","):
        from bench import cycles
        with tempfile.TemporaryDirectory(prefix="bench_cycles_") as tmp:
            overhead, quality = cycles.measure(min(args.blender_frames, 3), args.samples, args.image_scale,
                                               args.reference_samples, args.quality_scale, f"{tmp}/bare.png")
        extra = {"cycles_vs_bare": overhead, "cycles_settings": quality}
    return rows, extra


if __name__ == "__main__":
    main()
