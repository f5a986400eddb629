"""Generate synthetic training data: physics-placed scenes rendered in the BOP layout.

    python -m datagen.render --dataset icbin [--bop-path ROOT] [--out DIR] [--scenes N]
        [--frames-per-scene M] [--renderer blender|pyrender] [--cycles default|fast] [--samples N]
        [--denoise none|fast|accurate] [--seed S] [--shard I/N] [--workers K] [--split NAME]
        [--textures DIR] [--rgb-format auto|jpg|png] [--ray-address auto|local|HOST:PORT [--ray-cpus-per-task C]]

Output: ``OUT/DATASET/SPLIT/SCENEID/`` per scene (see :mod:`datagen.writer`), and beside the
splits ``OUT/DATASET/camera.json``, ``models/`` (the models used and their models_info.json) and
``keypoints/obj_OBJID.json`` (the keypoints the radial channels refer to).

Scenes are independent and seeded by (seed, scene id), so ``--shard I/N`` (scene ids with
id % N == I) and ``--workers K`` (separate processes: Blender is not thread-safe) produce the same
files as one process. A rerun skips complete scenes and redoes incomplete ones. ``--ray-address``
runs every scene as a task on a Ray cluster instead (see :mod:`datagen.ray_backend`; OUT must then
be on a filesystem that every node sees at the same path).

Every frame shows at least the preset's ``recipe.min_visible`` targets at ``min_visib_fract``
(:mod:`datagen.views`; the rejected camera draws are counted in the summary and each scene's
marker). ``--cycles fast`` is Cycles at 4 samples with OpenImageDenoise, about half the cost of
``default`` (16 samples, no denoiser) with less noise (``bench.cycles``; docs/datagen.md).

``--textures DIR`` dresses the bin, floor and walls in photographed PBR texture sets instead of
procedural textures: ``DIR/NAME/`` per set (ambientCG / BlenderProc's cc_textures layout),
``PREFIX_Color.jpg|png`` required, ``PREFIX_Roughness``, ``PREFIX_NormalGL`` /
``PREFIX_NormalDX`` / ``PREFIX_Normal`` (DirectX) optional, ``PREFIX_Displacement`` ignored
(:mod:`datagen.scene.pbr_textures`). A folder without any usable set stops the command before
anything is written. The sets are box-mapped (each face takes the plane of its dominant axis),
one repeat 0.5-2 m on the surface; both renderers use colour, roughness and normal maps. The
scene (layout, objects, lights, cameras) is the same with or without ``--textures``.

The RGB images of a ``train*`` split are JPEG (quality 95), as in BOP's own train_pbr sets, and
those of any other split lossless PNG (a generated test split stands in for BOP's real test
images, which are PNG); ``--rgb-format jpg|png`` chooses one for every split. The ground truth
(depth PNG, masks, the EXR) is lossless whatever the choice.

This module is the command only: arguments -> :class:`datagen.job.Job` -> a runner
(:mod:`datagen.runners`, :mod:`datagen.ray_backend`) -> the summary line.
"""
from __future__ import annotations

import argparse
import os
import sys
import time
from pathlib import Path
from typing import Sequence

from datagen.job import STAGES, Job, prepare_dataset_dir, scaled_camera
from datagen.renderers.blender import CYCLES_SETTINGS
from datagen.runners import run_in_pool, run_in_process
from datagen.views import REASONS
from datagen.writer import RGB_FORMATS
from dltpose.bop.layout import bop_root, scene_dir, scene_is_complete
from dltpose.cli import check_output_dir, note, run_cli
from dltpose.datasets import open_dataset
from dltpose.errors import DltposeError

DEFAULT_SCENES = 5
DEFAULT_FRAMES = 5


def parse_shard(text: str) -> tuple[int, int]:
    try:
        i, n = (int(x) for x in text.split("/"))
    except ValueError:
        raise DltposeError(f"--shard must be I/N with 0 <= I < N, got {text!r}") from None
    if not 0 <= i < n:
        raise DltposeError(f"--shard must be I/N with 0 <= I < N, got {text!r}")
    return i, n


def cycles_options(setting: str, samples: int | None, denoise: str | None) -> dict:
    """The Blender renderer's options: the named setting of
    :data:`~datagen.renderers.blender.CYCLES_SETTINGS`, with ``samples`` and ``denoise``
    ("none", "fast", "accurate") replacing its values when given."""
    options = dict(CYCLES_SETTINGS[setting])
    if samples is not None:
        options["samples"] = int(samples)
    if denoise is not None:
        options["denoise"] = None if denoise == "none" else denoise
    return options


def rejected_views(views: dict) -> str:
    """The summary's account of the camera draws (:mod:`datagen.views`' counters, summed)."""
    n = sum(views[f"rejected_{r}"] for r in REASONS)
    return (f"{n} of {views['drawn']} camera draws rejected ({views['rejected_too_close']} too close to an "
            f"object, {views['rejected_obstacle']} inside or behind an obstacle, {views['rejected_probe']} too "
            f"few targets visible in the geometry before Cycles, {views['rejected_full']} in the rendered frame)")


def select_gl(choice: str | None) -> str:
    """Fix the offscreen GL platform for this process and its workers (they inherit the
    environment) before anything imports OpenGL, and say which one is in use."""
    from datagen.renderers.gl_platform import select_platform
    try:
        gl = select_platform(choice)
    except (RuntimeError, ValueError) as exc:
        raise DltposeError(f"--gl / PYOPENGL_PLATFORM: {exc}") from None
    import importlib.metadata
    note(f"offscreen GL: {gl} (PyOpenGL {importlib.metadata.version('PyOpenGL')})")
    return gl


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m datagen.render", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="icbin", help="preset or custom dataset name (default: icbin)")
    ap.add_argument("--bop-path", help="BOP root with DATASET/models (default: $BOP_PATH; IC-BIN falls back to built-in models)")
    ap.add_argument("--out", type=Path, default=Path("out"), help="output root (default: ./out)")
    ap.add_argument("--scenes", type=int, default=DEFAULT_SCENES, help=f"number of scenes (default {DEFAULT_SCENES})")
    ap.add_argument("--frames-per-scene", type=int, default=DEFAULT_FRAMES,
                    help=f"camera views per scene (default {DEFAULT_FRAMES})")
    ap.add_argument("--renderer", choices=("blender", "pyrender"), default="blender",
                    help="blender: Cycles photoreal RGB (default); pyrender: fast rasterised RGB")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--shard", default="0/1", help="render only scene ids with id %% N == I (default 0/1)")
    ap.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--split", default="train_pbr", help="split folder name (default train_pbr)")
    ap.add_argument("--cycles", choices=tuple(CYCLES_SETTINGS), default="default",
                    help="Cycles speed / quality setting (blender): " + "; ".join(
                        f"{k}: {v['samples']} samples, denoiser {v['denoise'] or 'none'}"
                        for k, v in CYCLES_SETTINGS.items()) + " (default: default)")
    ap.add_argument("--samples", type=int, help="Cycles samples per pixel (blender; overrides --cycles)")
    ap.add_argument("--denoise", choices=("none", "fast", "accurate"),
                    help="OpenImageDenoise prefilter (blender; overrides --cycles)")
    ap.add_argument("--image-scale", type=float, default=1.0, help="scale the camera's image size (e.g. 0.5 for quick data)")
    ap.add_argument("--keypoints", type=Path, help="folder of obj_OBJID.json keypoints to use (default: computed)")
    ap.add_argument("--textures", type=Path, metavar="DIR",
                    help="photographed PBR texture sets for the bin, floor and walls instead of procedural ones: "
                         "DIR/NAME/NAME_*_Color.jpg|png with optional _Roughness, _NormalGL, _NormalDX or _Normal "
                         "(DirectX) maps (ambientCG / cc_textures layout)")
    ap.add_argument("--rgb-format", choices=RGB_FORMATS, default="auto",
                    help="RGB files: auto (default): JPEG for train* splits, as BOP's train_pbr, PNG for others; "
                         "or jpg / png for every split")
    ap.add_argument("--gl", choices=("egl", "osmesa"),
                    help="offscreen OpenGL for pyrender and the ground-truth passes (default: $PYOPENGL_PLATFORM, "
                         "else egl; osmesa is the fallback for machines without EGL)")
    ap.add_argument("--ray-address", metavar="ADDR",
                    help="render the scenes as tasks on a Ray cluster: auto (the running cluster, as Ray finds it), "
                         "HOST:PORT (its head node), ray://HOST[:PORT] (Ray Client: needs ray[client]), or local "
                         "(a Ray instance in this process with --workers CPUs). OUT must be shared by all nodes at "
                         "the same path")
    ap.add_argument("--ray-cpus-per-task", type=float, default=1.0, metavar="C",
                    help="CPUs Ray reserves per scene task (default 1; more for multi-threaded Cycles)")
    args = ap.parse_args(argv)
    if args.scenes < 1 or args.frames_per_scene < 1 or args.workers < 1:
        ap.error("--scenes, --frames-per-scene and --workers must be >= 1")
    if args.samples is not None and args.samples < 1:
        ap.error("--samples must be >= 1")
    if not args.ray_cpus_per_task > 0:
        ap.error("--ray-cpus-per-task must be > 0")
    if not 0.05 <= args.image_scale <= 4:
        ap.error("--image-scale must be within [0.05, 4]")
    shard_i, shard_n = parse_shard(args.shard)
    if args.textures is not None:       # before anything is written: an unusable folder stops here
        from datagen.scene.pbr_textures import scan_texture_sets
        scan = scan_texture_sets(args.textures)
        if scan.skipped:
            note(f"--textures {args.textures}: skipped {len(scan.skipped)}: " + "; ".join(scan.skipped[:10])
                 + ("; ..." if len(scan.skipped) > 10 else ""))
        note(f"--textures {args.textures}: {len(scan.sets)} texture sets")
        args.textures = scan.folder
    check_output_dir(args.out)
    ray_backend = None
    if args.ray_address is not None:
        from datagen import ray_backend       # ray itself is imported only on this path
        ray_backend.parse_ray_address(args.ray_address)
    gl = select_gl(args.gl)
    if ray_backend is not None:
        if args.workers > 1 and args.ray_address != ray_backend.LOCAL:
            note(f"--workers {args.workers} is ignored with --ray-address {args.ray_address}: "
                 f"the cluster's CPUs decide")
        env = {k: os.environ[k] for k in ("PYOPENGL_PLATFORM", "EGL_PLATFORM") if k in os.environ}
        note(ray_backend.connect(args.ray_address, args.workers, env))
    try:
        return _run(args, shard_i, shard_n, gl, ray_backend)
    finally:
        if ray_backend is not None:
            ray_backend.shutdown()


def _run(args: argparse.Namespace, shard_i: int, shard_n: int, gl: str, ray_backend) -> int:
    """Prepare the output, render the scenes still to do (in-process, in a Pool or, when
    ``ray_backend`` is that module rather than None, on Ray) and print the summary."""
    from tqdm import tqdm

    source = open_dataset(args.dataset, args.bop_path)
    camera = scaled_camera(source.preset.camera, args.image_scale)
    out = args.out / source.name
    prepare_dataset_dir(source, out, camera, args.keypoints, args.seed)
    options = cycles_options(args.cycles, args.samples, args.denoise) if args.renderer == "blender" else {}
    job = Job(args.dataset, args.bop_path, str(args.out), args.split, args.seed, args.frames_per_scene,
              args.renderer, options, args.image_scale, None if args.textures is None else str(args.textures),
              args.rgb_format)
    ids = [i for i in range(args.scenes) if i % shard_n == shard_i]
    split_dir = out / args.split
    todo = [i for i in ids if not scene_is_complete(scene_dir(split_dir, i))]
    if len(todo) < len(ids):
        note(f"{len(ids) - len(todo)} of {len(ids)} scenes already complete in {split_dir}: skipping them")
    totals = dict.fromkeys(STAGES, 0.0)
    frames = removed = 0
    views = dict.fromkeys(("drawn",) + tuple(f"rejected_{r}" for r in REASONS), 0)
    t_start = time.perf_counter()
    bar = tqdm(total=len(todo) * args.frames_per_scene, unit="frame", desc=f"{source.name} {args.split}",
               file=sys.stderr, disable=None)

    def collect(stats: dict) -> None:
        nonlocal frames, removed
        frames += stats["frames"]
        removed += stats["removed"]
        for k in views:
            views[k] += stats["views"][k]
        for k, v in stats["timings"].items():
            totals[k] += v

    def collect_scene(stats: dict) -> None:       # runners that report whole scenes only
        collect(stats)
        bar.update(stats["frames"])

    try:
        if ray_backend is not None:
            ray_backend.run_scenes(ray_backend.portable_job(job, bop_root(args.bop_path)), todo,
                                   (out / "camera.json").resolve(), gl, args.ray_cpus_per_task, collect_scene)
            ray_backend.check_visible({sid: scene_dir(split_dir, sid) for sid in todo}, scene_is_complete)
        elif args.workers == 1 or len(todo) <= 1:
            run_in_process(job, todo, collect, on_frame=lambda: bar.update(1))
        else:
            run_in_pool(job, todo, args.workers, collect_scene)
    finally:
        bar.close()
    wall = time.perf_counter() - t_start
    per = ", ".join(f"{k} {1000 * v / max(frames, 1):.0f} ms" for k, v in totals.items())
    print(f"wrote {frames} frames of {len(todo)} scenes to {split_dir} in {wall:.1f} s "
          f"({frames / wall if wall > 0 else 0:.2f} frames/s); physics removed {removed} objects; "
          f"{rejected_views(views)}; "
          f"per frame: {per}" + (" (summed over Ray workers)" if ray_backend is not None else
                                 f" (summed over {args.workers} workers)" if args.workers > 1 else ""))
    return 0


if __name__ == "__main__":
    run_cli(main)
