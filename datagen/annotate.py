"""Write the per-frame ground-truth EXR (``gt/IMID.exr``) for an existing BOP split.

    python -m datagen.annotate --bop-path ROOT --dataset NAME --split SPLIT [--workers K]
        [--shard I/N] [--keypoints DIR] [--seed S]

For a split that this project did not render (BOP's ``train_pbr``, ``train_real``, a real test
set), every annotated model of every image is rendered alone, at its ``scene_gt`` pose with the
image's ``cam_K``, by the pyrender renderer's exact geometry pass (no colour pass). The EXR then
holds the contract of :mod:`dltpose.bop.gt_exr`, as the generator writes it:

* ``instance``: GT id + 1 where the split's own ``mask_visib/IMID_GTID.png`` is set **and** the
  rendered models put that instance in front; 0 elsewhere. The official masks come from the
  dataset's renderer and know about the bin, distractors and other clutter that the models do not;
  the render decides only where the model itself does not reach (the pixel is dropped and counted);
* ``depth``: planar camera z (mm) of the first model surface at each pixel centre, 0 where no
  model is seen (the official depth images also show the bin, distractors and sensor noise; the
  EXR's geometry is that of the models);
* ``radial.*`` and ``nocs.*``: from that depth and the poses (:func:`dltpose.geometry.dense_maps.frame_maps`),
  for the keypoints of ``ROOT/NAME/keypoints/`` (copied from ``--keypoints DIR``, else kept,
  else computed, seeded by ``--seed``).

What disagreed is counted per frame and summed: mask_visib pixels the model does not cover
(``uncovered``) and those where another model is in front (``occluded``).

Scenes are independent: ``--shard I/N`` takes scene ids with id % N == I, ``--workers K`` runs K
processes (each with its own GL context). Every EXR is written to a temporary name and renamed;
a scene is done when ``SCENEID/gt/.annotated`` (this module's marker, a JSON summary) exists. A
rerun skips done scenes and, in the others, frames whose EXR exists.
"""
from __future__ import annotations

import argparse
import hashlib
import json
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Callable, Iterable, Sequence

import numpy as np

from dltpose.bop import layout
from dltpose.bop.camera import CameraIntrinsics, load_scene_camera
from dltpose.bop.fileio import write_text_atomic
from dltpose.bop.gt_exr import GtFrame, write_gt_exr
from dltpose.bop.images import read_mask, read_rgb
from dltpose.bop.models_info import ModelInfo, load_models_info
from dltpose.bop.scene_gt import GtPose, load_scene_gt
from dltpose.cli import check_output_dir, note, run_cli
from dltpose.errors import BopFormatError, DltposeError
from dltpose.geometry.dense_maps import frame_maps

ANNOTATED = ".annotated"          # SCENEID/gt/.annotated: this module's per-scene completion marker
COUNTS = ("frames", "instances", "mask_visib_px", "instance_px", "uncovered_px", "occluded_px")
PARTS = ("masks", "render", "maps", "write")     # a frame's work, timed in SceneStats.timings


def annotated_marker(scene: Path) -> Path:
    """``SCENEID/gt/.annotated``: present when every frame of the scene has its EXR."""
    return layout.gt_exr_path(scene, 0).parent / ANNOTATED


def keypoints_digest(keypoints: dict[int, np.ndarray]) -> str:
    """A short digest of the keypoints (by object id) that radial maps refer to."""
    h = hashlib.sha256()
    for obj_id in sorted(keypoints):
        h.update(np.int64(obj_id).tobytes())
        h.update(np.ascontiguousarray(keypoints[obj_id], dtype=np.float64).tobytes())
    return h.hexdigest()[:16]


def gt_from_render(depth_mm: np.ndarray, object_index: np.ndarray, masks_visib: Sequence[np.ndarray],
                   K: np.ndarray, poses: Sequence[GtPose], keypoints: dict[int, np.ndarray],
                   infos: dict[int, ModelInfo]) -> tuple[GtFrame, dict[str, int]]:
    """One frame's EXR content from the models-only render and the split's visible masks.

    ``depth_mm`` (H, W) float32 and ``object_index`` (H, W) int (GT id + 1 of the front model, 0
    for none) are the render of the frame's models alone; ``masks_visib[k]`` (H, W) bool the
    split's ``mask_visib`` of GT id k. Returns the :class:`GtFrame` and the pixel counts of
    :data:`COUNTS` (``frames`` and ``instances`` included)."""
    H, W = depth_mm.shape
    instance = np.zeros((H, W), dtype=np.uint32)
    n_mask = n_uncov = n_occl = 0
    for k, m in enumerate(masks_visib):
        if m.shape != (H, W):
            raise ValueError(f"mask_visib of GT id {k} is {m.shape[1]} x {m.shape[0]} px, the frame {W} x {H}")
        front = object_index[m]
        n_mask += int(m.sum())
        n_uncov += int((front == 0).sum())
        n_occl += int(((front != 0) & (front != k + 1)).sum())
        instance[m & (object_index == k + 1)] = k + 1
    depth = np.asarray(depth_mm, dtype=np.float32)          # 0 where no model: the render's
    maps = frame_maps(depth, instance, K, poses, keypoints, infos, dtype=np.float32)
    counts = {"frames": 1, "instances": len(poses), "mask_visib_px": n_mask,
              "instance_px": int((instance > 0).sum()), "uncovered_px": n_uncov, "occluded_px": n_occl}
    return GtFrame(depth, instance, maps["radial"], maps["nocs"]), counts


@dataclass(frozen=True)
class AnnotateJob:
    """What every worker needs (picklable): the dataset folder ``ROOT/NAME``, the split, and
    whether existing EXRs of unfinished scenes are kept (``resume``)."""
    dataset_dir: str
    split: str
    resume: bool = True


@dataclass
class SceneStats:
    scene_id: int
    counts: dict[str, int] = field(default_factory=lambda: dict.fromkeys(COUNTS, 0))
    kept: int = 0                 # frames whose EXR an earlier run had written
    worst: list = field(default_factory=list)     # (disagreeing fraction, im_id) of the worst frames
    seconds: float = 0.0
    timings: dict[str, float] = field(default_factory=lambda: dict.fromkeys(PARTS, 0.0))   # s per part, summed


class SceneAnnotator:
    """One process's annotator: the models_info, keypoints and model paths of the dataset, and
    pyrender renderers (geometry only) for the cameras met so far."""

    MAX_RENDERERS = 2      # one GL context each; datasets with a per-image K reuse the last ones

    def __init__(self, job: AnnotateJob):
        from dltpose.geometry.keypoints import load_keypoints

        self.job = job
        d = Path(job.dataset_dir)
        self.models = d / "models"
        self.infos = load_models_info(layout.models_info_path(self.models))
        kp = layout.keypoints_dir(d)
        self.keypoints = {i: load_keypoints(layout.keypoints_path(kp, i)).keypoints for i in self.infos}
        self.digest = keypoints_digest(self.keypoints)
        self._renderers: dict[tuple, object] = {}

    def renderer(self, K: np.ndarray, width: int, height: int):
        key = (width, height, tuple(np.round(np.asarray(K, dtype=np.float64).ravel(), 9)))
        r = self._renderers.pop(key, None)
        if r is None:
            from datagen.renderers import make_renderer
            while len(self._renderers) >= self.MAX_RENDERERS:
                self._renderers.pop(next(iter(self._renderers))).close()
            r = make_renderer("pyrender", CameraIntrinsics(np.asarray(K, dtype=np.float64), width, height),
                              rgb=False, shadows=False)
        self._renderers[key] = r         # most recently used last
        return r

    def render_models(self, K: np.ndarray, width: int, height: int, poses: Sequence[GtPose]):
        """(depth_mm, object_index) of the frame's models alone, seen by camera K."""
        from datagen.scene import CameraView, Material, Scene, SceneObject

        objects = [SceneObject(f"gt_{k}", "target", p.T, Material(), obj_id=p.obj_id,
                               mesh_path=layout.model_path(self.models, p.obj_id)) for k, p in enumerate(poses)]
        cam = CameraIntrinsics(np.asarray(K, dtype=np.float64), width, height)
        scene = Scene("annotate", 0, 0, cam, objects, [])
        img = self.renderer(K, width, height).render(scene, CameraView(np.eye(3), np.zeros(3)))
        return img.depth_mm, img.object_index

    def annotate_scene(self, scene_id: int, on_frame: Callable[[], None] | None = None) -> SceneStats:
        """Write the EXRs of one scene (skipping those an earlier run wrote, when resuming), then
        its marker; returns what it did and what disagreed."""
        t0 = time.perf_counter()
        sdir = layout.scene_dir(Path(self.job.dataset_dir) / self.job.split, scene_id)
        cams = load_scene_camera(layout.scene_camera_path(sdir))
        gts = load_scene_gt(layout.scene_gt_path(sdir))
        st = SceneStats(scene_id)
        gt_dir = annotated_marker(sdir).parent
        for tmp in gt_dir.glob(".*.tmp") if gt_dir.is_dir() else ():
            tmp.unlink()             # a killed run's unfinished write (its EXR was never renamed into place)
        for im_id, cam in cams.items():
            poses = gts.get(im_id, [])
            path = layout.gt_exr_path(sdir, im_id)
            if self.job.resume and path.is_file():
                st.kept += 1
            else:
                t0 = time.perf_counter()
                masks = [read_mask(layout.mask_path(sdir, im_id, k, visib=True)) for k in range(len(poses))]
                if masks:
                    H, W = masks[0].shape
                else:
                    H, W = read_rgb(layout.image_path(sdir, im_id)).shape[:2]
                t1 = time.perf_counter()
                if poses:
                    depth, index = self.render_models(cam.K, W, H, poses)
                else:
                    depth, index = np.zeros((H, W), np.float32), np.zeros((H, W), np.int32)
                t2 = time.perf_counter()
                try:
                    frame, counts = gt_from_render(depth, index, masks, cam.K, poses, self.keypoints, self.infos)
                except ValueError as exc:
                    raise BopFormatError(layout.mask_path(sdir, im_id, 0, visib=True).parent, f"image {im_id}",
                                         str(exc)) from None
                t3 = time.perf_counter()
                write_gt_exr(path, frame)
                for part, dt in zip(PARTS, (t1 - t0, t2 - t1, t3 - t2, time.perf_counter() - t3)):
                    st.timings[part] += dt
                for k, v in counts.items():
                    st.counts[k] += v
                bad = counts["uncovered_px"] + counts["occluded_px"]
                if bad:
                    st.worst.append((bad / max(counts["mask_visib_px"], 1), im_id))
            if on_frame:
                on_frame()
        st.worst = sorted(st.worst, reverse=True)[:3]
        write_text_atomic(annotated_marker(sdir), json.dumps(
            {"frames": len(cams), "keypoints": self.digest, **st.counts}, sort_keys=True) + "\n")
        st.seconds = time.perf_counter() - t0
        return st

    def close(self) -> None:
        for r in self._renderers.values():
            r.close()
        self._renderers.clear()

    def __enter__(self):
        return self

    def __exit__(self, *exc):
        self.close()


_WORKER: SceneAnnotator | None = None


def _init_worker(job: AnnotateJob) -> None:
    global _WORKER
    _WORKER = SceneAnnotator(job)


def _annotate_in_worker(scene_id: int) -> SceneStats:
    return _WORKER.annotate_scene(scene_id)


def run_scenes(job: AnnotateJob, scene_ids: Iterable[int], workers: int, on_scene: Callable[[SceneStats], None],
               on_frame: Callable[[], None] | None = None) -> None:
    """Annotate ``scene_ids`` in this process (``workers`` 1) or in spawned processes."""
    ids = list(scene_ids)
    if workers <= 1 or len(ids) <= 1:
        with SceneAnnotator(job) as a:
            for sid in ids:
                on_scene(a.annotate_scene(sid, on_frame))
        return
    with mp.get_context("spawn").Pool(workers, initializer=_init_worker, initargs=(job,)) as pool:
        for st in pool.imap_unordered(_annotate_in_worker, ids):
            on_scene(st)


def check_split(dataset_dir: Path, split: str, scene_ids: Sequence[int], infos: dict[int, ModelInfo]) -> int:
    """Check, before any rendering, what every scene needs: scene_camera.json and scene_gt.json
    readable, every pose's object among ``infos`` (models_info), every mask_visib file there.
    Returns the frame count."""
    frames = 0
    for sid in scene_ids:
        sdir = layout.scene_dir(dataset_dir / split, sid)
        cams = load_scene_camera(layout.scene_camera_path(sdir))
        gts = load_scene_gt(layout.scene_gt_path(sdir))
        extra = sorted(set(gts) - set(cams))
        if extra:
            raise BopFormatError(layout.scene_gt_path(sdir), f"image {extra[0]}", "has no scene_camera.json entry")
        for im_id in cams:
            for k, p in enumerate(gts.get(im_id, [])):
                if p.obj_id not in infos:
                    raise BopFormatError(layout.scene_gt_path(sdir), f"image {im_id} GT {k} obj_id",
                                         f"object {p.obj_id} is not in {layout.models_info_path(dataset_dir / 'models')}")
                m = layout.mask_path(sdir, im_id, k, visib=True)
                if not m.is_file():
                    raise BopFormatError(m, None, "file not found: annotation takes the visible part of every "
                                                  "instance from the split's mask_visib")
        frames += len(cams)
    return frames


def main(argv: Sequence[str] | None = None) -> int:
    from tqdm import tqdm

    from datagen.job import prepare_keypoints
    from datagen.render import parse_shard, select_gl

    ap = argparse.ArgumentParser(prog="python -m datagen.annotate", description=__doc__.split("\n\n")[0])
    ap.add_argument("--bop-path", required=True, type=Path, help="BOP root holding NAME/models and NAME/SPLIT")
    ap.add_argument("--dataset", required=True, help="dataset folder name under the root (e.g. icbin, lmo, tless)")
    ap.add_argument("--split", required=True, help="split folder (e.g. train_pbr, test, train_primesense)")
    ap.add_argument("--workers", type=int, default=1, help="worker processes (default 1)")
    ap.add_argument("--shard", default="0/1", help="annotate only scene ids with id %% N == I (default 0/1)")
    ap.add_argument("--keypoints", type=Path, help="folder of obj_OBJID.json keypoints (default: the dataset's "
                                                   "keypoints/ folder, else computed)")
    ap.add_argument("--seed", type=int, default=0, help="seed of computed keypoints (default 0)")
    ap.add_argument("--overwrite", action="store_true", help="rewrite EXRs that exist (default: resume)")
    ap.add_argument("--gl", choices=("egl", "osmesa"), help="offscreen OpenGL (default: $PYOPENGL_PLATFORM, else egl)")
    args = ap.parse_args(argv)
    if args.workers < 1:
        ap.error("--workers must be >= 1")
    shard_i, shard_n = parse_shard(args.shard)
    dataset_dir = args.bop_path / args.dataset
    models = dataset_dir / "models"
    if not layout.models_info_path(models).is_file():
        raise DltposeError(f"{layout.models_info_path(models)}: file not found: --bop-path ROOT must hold "
                           f"ROOT/{args.dataset}/models/ with models_info.json and obj_OBJID.ply")
    infos = load_models_info(layout.models_info_path(models))
    for obj_id in infos:
        if not layout.model_path(models, obj_id).is_file():
            raise BopFormatError(layout.model_path(models, obj_id), None, "file not found (listed in models_info.json)")
    split_dir = dataset_dir / args.split
    all_ids = layout.complete_scene_ids(split_dir)
    if not all_ids:
        raise DltposeError(f"{split_dir}: no complete scene folders (SCENEID/ with scene_gt_info.json)")
    ids = [i for i in all_ids if i % shard_n == shard_i]
    check_output_dir(split_dir, "--split")
    done = {i for i in ids if not args.overwrite and annotated_marker(layout.scene_dir(split_dir, i)).is_file()}
    todo = [i for i in ids if i not in done]
    frames = check_split(dataset_dir, args.split, todo, infos)

    existing = {i: p for i in infos if (p := layout.keypoints_path(layout.keypoints_dir(dataset_dir), i)).is_file()}
    if args.keypoints is not None and existing and done:
        from dltpose.geometry.keypoints import load_keypoints
        given = {i: load_keypoints(layout.keypoints_path(args.keypoints, i)).keypoints for i in infos}
        old = {i: load_keypoints(p).keypoints for i, p in existing.items()}
        if keypoints_digest(given) != keypoints_digest(old):
            raise DltposeError(f"--keypoints {args.keypoints} differs from {layout.keypoints_dir(dataset_dir)}, which "
                               f"{len(done)} annotated scenes use: pass --overwrite to redo them all, or use "
                               f"python -m datagen.regt for the radial channels alone")
    keypoints = prepare_keypoints(dataset_dir, {i: layout.model_path(models, i) for i in infos}, args.keypoints,
                                  args.seed)
    select_gl(args.gl)
    if done:
        note(f"{len(done)} of {len(ids)} scenes already annotated in {split_dir}: skipping them")
    job = AnnotateJob(str(dataset_dir), args.split, resume=not args.overwrite)
    totals = dict.fromkeys(COUNTS, 0)
    parts = dict.fromkeys(PARTS, 0.0)
    kept, worst = 0, []
    t_start = time.perf_counter()
    bar = tqdm(total=frames, unit="frame", desc=f"annotate {args.dataset} {args.split}", file=sys.stderr,
               disable=None)

    def collect(st: SceneStats) -> None:
        nonlocal kept
        kept += st.kept
        for k, v in st.counts.items():
            totals[k] += v
        for k, v in st.timings.items():
            parts[k] += v
        worst.extend((f, st.scene_id, im) for f, im in st.worst)
        if args.workers > 1:
            bar.update(st.counts["frames"] + st.kept)

    try:
        run_scenes(job, todo, args.workers, collect, on_frame=(lambda: bar.update(1)) if args.workers == 1 else None)
    finally:
        bar.close()
    wall = time.perf_counter() - t_start
    n = totals["frames"]
    print(f"annotated {n} frames of {len(todo)} scenes in {split_dir} in {wall:.1f} s "
          f"({n / wall if wall > 0 else 0:.2f} frames/s); kept {kept} EXRs of an earlier run; "
          f"keypoints {keypoints_digest(keypoints)}; per frame: "
          + ", ".join(f"{k} {1000 * v / max(n, 1):.0f} ms" for k, v in parts.items())
          + (f" (summed over {args.workers} workers)" if args.workers > 1 else ""))
    mv = max(totals["mask_visib_px"], 1)
    print(f"mask_visib pixels {totals['mask_visib_px']}: in the EXR {totals['instance_px']} "
          f"({100 * totals['instance_px'] / mv:.3f} %), the model does not reach {totals['uncovered_px']} "
          f"({100 * totals['uncovered_px'] / mv:.3f} %), another model in front {totals['occluded_px']} "
          f"({100 * totals['occluded_px'] / mv:.3f} %)")
    for f, sid, im in sorted(worst, reverse=True)[:3]:
        print(f"  most disagreeing: scene {sid} image {im}: {100 * f:.2f} % of its mask_visib pixels")
    return 0


if __name__ == "__main__":
    run_cli(main)
