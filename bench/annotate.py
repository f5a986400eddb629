"""``datagen.annotate`` throughput: frames per second on an official-form train_pbr split, and what
that means for one BOP dataset's 50,000 train_pbr frames.

    python -m bench.annotate [--json] [--frames 40] [--image-scale 1.0] [--workers 1,2]

Renders ``--frames`` IC-BIN frames with the pyrender generator (one scene per 10 frames) into a
temporary folder, copies them into the official form (JPEG RGB, no gt/, no keypoints/, no
markers) and runs the annotation on the copy, in this process with 1 worker or in K spawned
processes as ``datagen.annotate --workers K`` does; each run starts from a fresh copy. Reports
frames/s, ms per frame by part (reading the masks, the geometry render, the maps, the EXR write,
measured in the 1-worker run) and the hours 50,000 frames would take at that rate; on a cluster
the scenes shard (``--shard I/N``) with no shared state, so N machines divide the time by N.
"""
from __future__ import annotations

import json
import shutil
import tempfile
import time
from pathlib import Path

import numpy as np

from bench.report import emit, parser
from datagen import annotate as A
from dltpose.bop import layout
from dltpose.bop.images import read_rgb, write_rgb

BOP_TRAIN_PBR_FRAMES = 50_000


def make_split(out: Path, frames: int, image_scale: float) -> Path:
    """A generated IC-BIN train_pbr of ``frames`` frames; returns OUT/icbin."""
    from datagen.render import main as render_main
    scenes = max(1, -(-frames // 10))
    render_main(["--dataset", "icbin", "--renderer", "pyrender", "--scenes", str(scenes), "--frames-per-scene",
                 str(min(frames, 10)), "--image-scale", str(image_scale), "--out", str(out), "--seed", "0"])
    return out / "icbin"


def official_copy(src: Path, dst: Path) -> Path:
    shutil.copytree(src, dst, ignore=shutil.ignore_patterns("gt", "keypoints", ".complete", ".incomplete"))
    for p in sorted(dst.glob("train_pbr/*/rgb/*.png")):
        write_rgb(p.with_suffix(".jpg"), read_rgb(p))
        p.unlink()
    shutil.copytree(src / "keypoints", dst / "keypoints")
    return dst


def parts_per_frame(dataset_dir: Path) -> dict[str, float]:
    """ms per frame of each part, from one in-process pass over the copy's frames."""
    from dltpose.bop.camera import load_scene_camera
    from dltpose.bop.gt_exr import write_gt_exr
    from dltpose.bop.images import read_mask
    from dltpose.bop.scene_gt import load_scene_gt

    t = dict.fromkeys(("masks", "render", "maps", "write"), 0.0)
    n = 0
    with A.SceneAnnotator(A.AnnotateJob(str(dataset_dir), "train_pbr", resume=False)) as a:
        for sid in layout.complete_scene_ids(dataset_dir / "train_pbr"):
            sdir = layout.scene_dir(dataset_dir / "train_pbr", sid)
            cams, gts = load_scene_camera(layout.scene_camera_path(sdir)), load_scene_gt(layout.scene_gt_path(sdir))
            for im, cam in cams.items():
                poses = gts.get(im, [])
                t0 = time.perf_counter()
                masks = [read_mask(layout.mask_path(sdir, im, k, visib=True)) for k in range(len(poses))]
                t1 = time.perf_counter()
                H, W = masks[0].shape
                depth, index = a.render_models(cam.K, W, H, poses)
                t2 = time.perf_counter()
                frame, _ = A.gt_from_render(depth, index, masks, cam.K, poses, a.keypoints, a.infos)
                t3 = time.perf_counter()
                write_gt_exr(layout.gt_exr_path(sdir, im), frame)
                t4 = time.perf_counter()
                for k, dt in zip(t, (t1 - t0, t2 - t1, t3 - t2, t4 - t3)):
                    t[k] += dt
                n += 1
    return {k: 1000 * v / max(n, 1) for k, v in t.items()}


def main() -> None:
    ap = parser(__doc__.split("\n\n")[0])
    ap.add_argument("--frames", type=int, default=40)
    ap.add_argument("--image-scale", type=float, default=1.0)
    ap.add_argument("--workers", default="1,2", help="comma-separated worker counts (default 1,2)")
    args = ap.parse_args()
    tmp = Path(tempfile.mkdtemp(prefix="bench_annotate_"))
    try:
        src = make_split(tmp / "gen", args.frames, args.image_scale)
        rows = []
        parts = {}
        for workers in (int(w) for w in args.workers.split(",")):
            root = tmp / f"bop_{workers}"
            d = official_copy(src, root / "icbin")
            ids = layout.complete_scene_ids(d / "train_pbr")
            n = 0
            t0 = time.perf_counter()

            def count(st: A.SceneStats) -> None:
                nonlocal n
                n += st.counts["frames"]

            A.run_scenes(A.AnnotateJob(str(d), "train_pbr", resume=False), ids, workers, count)
            wall = time.perf_counter() - t0
            fps = n / wall
            rows.append({"workers": workers, "frames": n, "seconds": wall, "frames_per_s": fps,
                         "hours_for_50k": BOP_TRAIN_PBR_FRAMES / fps / 3600})
            if workers == 1:
                parts = parts_per_frame(d)
        H, W = read_rgb(next(iter(sorted(src.glob("train_pbr/*/rgb/*.png"))))).shape[:2]
        emit(f"datagen.annotate throughput (IC-BIN, {W}x{H}, pyrender geometry pass; wall time includes the "
             f"renderer's start)", ["workers", "frames", "seconds", "frames_per_s", "hours_for_50k"], rows, args.json,
             ms_per_frame_1_worker={k: round(v, 1) for k, v in parts.items()},
             instances_per_frame=float(np.mean([len(v) for p in sorted(src.glob("train_pbr/*/scene_gt.json"))
                                                for v in json.loads(p.read_text()).values()])))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
