"""``datagen.annotate`` throughput: frames per second on an official-form train_pbr split, and what
that means for one BOP dataset's 50,000 train_pbr frames.

    python -m bench.annotate [--json] [--frames 40] [--image-scale 1.0] [--workers 1,2]

Renders ``--frames`` IC-BIN frames with the pyrender generator (one scene per 10 frames) into a
temporary folder, copies them into the official form (JPEG RGB, no gt/, no keypoints/, no
markers) and runs the annotation on the copy, in this process with 1 worker or in K spawned
processes as ``datagen.annotate --workers K`` does; each run starts from a fresh copy. Reports
frames/s, ms per frame by part (reading the masks, the geometry render, the maps, the EXR write:
the annotator's own timings in the 1-worker run) and the hours 50,000 frames would take at that rate; on a cluster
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
            stats: list[A.SceneStats] = []
            t0 = time.perf_counter()
            A.run_scenes(A.AnnotateJob(str(d), "train_pbr", resume=False), ids, workers, stats.append)
            wall = time.perf_counter() - t0
            n = sum(st.counts["frames"] for st in stats)
            fps = n / wall
            rows.append({"workers": workers, "frames": n, "seconds": wall, "frames_per_s": fps,
                         "hours_for_50k": BOP_TRAIN_PBR_FRAMES / fps / 3600})
            if workers == 1:
                parts = {k: 1000 * sum(st.timings[k] for st in stats) / max(n, 1) for k in A.PARTS}
        H, W = read_rgb(next(iter(sorted(src.glob("train_pbr/*/rgb/*.*"))))).shape[:2]
        emit(f"datagen.annotate throughput (IC-BIN, {W}x{H}, pyrender geometry pass; wall time includes the "
             f"renderer's start)", ["workers", "frames", "seconds", "frames_per_s", "hours_for_50k"], rows, args.json,
             ms_per_frame_1_worker={k: round(v, 1) for k, v in parts.items()},
             instances_per_frame=float(np.mean([len(v) for p in sorted(src.glob("train_pbr/*/scene_gt.json"))
                                                for v in json.loads(p.read_text()).values()])))
    finally:
        shutil.rmtree(tmp, ignore_errors=True)


if __name__ == "__main__":
    main()
