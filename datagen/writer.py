"""Writing rendered frames in the BOP layout plus one ground-truth EXR per frame.

For a scene folder ``OUT/DATASET/SPLIT/SCENEID/`` a :class:`SceneWriter` writes, per frame,
``rgb/IMID.jpg`` or ``rgb/IMID.png`` (:func:`rgb_extension`), ``depth/IMID.png`` (uint16,
depth_scale in scene_camera), ``mask/IMID_GTID.png`` (full silhouette),
``mask_visib/IMID_GTID.png`` (visible part) and ``gt/IMID.exr`` (:mod:`dltpose.bop.gt_exr`); at
the end ``scene_camera.json``, ``scene_gt.json``, ``scene_gt_info.json``, ``scene_gt_coco.json``
and, last, the completion marker ``.complete``; ``.incomplete`` marks the folder from its
creation until then (the markers and what makes a scene complete:
:func:`dltpose.bop.layout.scene_is_complete`). The scene is the unit of atomicity: a folder
without its marker is redone from scratch, so the per-frame files are written straight to their
names (a temporary name, a chmod and a rename per file cost as much as encoding a mask, at ~35
files a frame), and the scene JSONs and the marker through a temporary name and a rename.
The per-instance annotations (BOP's gt_info, COCO's) are computed by :mod:`datagen.instance_info`.
"""
from __future__ import annotations

import json
import shutil
import time
from concurrent.futures import Future, ThreadPoolExecutor
from functools import partial
from pathlib import Path

import numpy as np

from datagen.instance_info import coco_annotation, coco_document, gt_info_from_pixels, instance_pixels
from datagen.renderers import FrameImages
from datagen.scene import CameraView, Scene
from dltpose.bop import layout
from dltpose.bop.camera import SceneCamera, save_scene_camera
from dltpose.bop.fileio import save_json, write_text_atomic
from dltpose.bop.gt_exr import GtFrame, write_gt_exr
from dltpose.bop.images import write_depth, write_mask, write_rgb
from dltpose.bop.models_info import ModelInfo
from dltpose.bop.scene_gt import GtInfo, GtPose, save_scene_gt, save_scene_gt_info
from dltpose.geometry.dense_maps import frame_maps

DEPTH_SCALE = 0.1      # mm per depth-PNG unit of generated data: 0.1 mm steps up to 6.5 m
RGB_FORMATS = ("auto", "jpg", "png")
RGB_EXTENSIONS = tuple("." + f for f in RGB_FORMATS if f != "auto")
FILE_KINDS = ("rgb", "depth", "exr", "masks")     # the keys of SceneWriter.file_cpu


def rgb_extension(split: str, rgb_format: str = "auto") -> str:
    """The extension of the RGB files of a generated ``split``: ``rgb_format`` "jpg" or "png",
    or "auto": ".jpg" (quality 95) for a ``train*`` split, as BOP's own PBR training images
    (train_pbr) are, and lossless ".png" for any other (a test or validation split stands in for
    BOP's real test images, which are PNG)."""
    if rgb_format not in RGB_FORMATS:
        raise ValueError(f"rgb_format must be one of {', '.join(RGB_FORMATS)}, not {rgb_format!r}")
    if rgb_format == "auto":
        return ".jpg" if split.startswith("train") else ".png"
    return "." + rgb_format


class SceneWriter:
    """Collects one scene's frames. ``keypoints[obj_id]`` (N_k, 3) mm and ``infos[obj_id]`` give
    the radial and NOCS channels; ``categories`` the COCO category names by object id.

    Image files are encoded and written on background threads (PNG, JPEG and EXR encoders
    release the GIL), overlapping with the rendering of the next frame; at most one frame is in
    flight, and :meth:`finish` waits for all of them (and re-raises their errors) before the
    marker. ``file_cpu`` sums those threads' CPU seconds by kind of file (:data:`FILE_KINDS`)."""

    def __init__(self, scene_dir: Path, scene: Scene, keypoints: dict[int, np.ndarray],
                 infos: dict[int, ModelInfo], categories: dict[int, str], depth_scale: float = DEPTH_SCALE,
                 rgb_ext: str = ".png"):
        if rgb_ext not in RGB_EXTENSIONS:
            raise ValueError(f"rgb_ext must be one of {', '.join(RGB_EXTENSIONS)}, not {rgb_ext!r}")
        self.dir = Path(scene_dir)
        if self.dir.exists():
            shutil.rmtree(self.dir)          # an incomplete earlier attempt: redo it from scratch
        self.dir.mkdir(parents=True)
        write_text_atomic(self.dir / layout.SCENE_IN_PROGRESS, "")
        for sub in (layout.rgb_path(self.dir, 0).parent, layout.depth_path(self.dir, 0).parent,
                    layout.mask_path(self.dir, 0, 0).parent, layout.mask_path(self.dir, 0, 0, visib=True).parent,
                    layout.gt_exr_path(self.dir, 0).parent):
            sub.mkdir(exist_ok=True)          # once, so that the frames' straight writes need no mkdir
        self.rgb_ext = rgb_ext
        self.scene = scene
        self.keypoints, self.infos, self.categories = keypoints, infos, categories
        self.depth_scale = depth_scale
        self.cameras: dict[int, SceneCamera] = {}
        self.gt: dict[int, list[GtPose]] = {}
        self.gt_info: dict[int, list[GtInfo]] = {}
        self.coco_images: list[dict] = []
        self.coco_annotations: list[dict] = []
        self.timings = {"gt": 0.0, "write": 0.0}      # seconds, summed over frames
        self.file_cpu = dict.fromkeys(FILE_KINDS, 0.0)   # CPU seconds of the encoding threads
        self._pool = ThreadPoolExecutor(max_workers=2)
        self._pending: list[Future] = []

    def _wait(self) -> None:
        pending, self._pending = self._pending, []
        for f in pending:
            kind, seconds = f.result()
            self.file_cpu[kind] += seconds

    @staticmethod
    def _timed(kind: str, write) -> tuple[str, float]:
        t0 = time.thread_time()
        write()
        return kind, time.thread_time() - t0

    def add_frame(self, im_id: int, view: CameraView, images: FrameImages) -> None:
        scene, d = self.scene, self.dir
        targets = scene.targets
        K = scene.camera.K
        poses = []
        for obj in targets:
            R, t = scene.pose_in_view(obj, view)
            poses.append(GtPose(obj.obj_id, R, t))
        depth = np.asarray(images.depth_mm, dtype=np.float32)
        idx = np.asarray(images.object_index)
        # Targets come first in scene.objects, so target k is object index k + 1, which is also its
        # scene_gt index + 1: the EXR's instance channel keeps those and zeroes everything else.
        instance = np.where((idx >= 1) & (idx <= len(targets)), idx, 0).astype(np.uint32)
        t0 = time.perf_counter()
        maps = frame_maps(depth, instance, K, poses, self.keypoints, self.infos, dtype=np.float32)
        t1 = time.perf_counter()
        self.timings["gt"] += t1 - t0
        self._wait()                                   # bound the work in flight to one frame
        rgb_path = layout.rgb_path(d, im_id, self.rgb_ext)
        # Straight writes (atomic=False): the scene folder is the unit of atomicity.
        jobs = [("exr", partial(write_gt_exr, layout.gt_exr_path(d, im_id),
                                GtFrame(depth, instance, maps["radial"], maps["nocs"]), atomic=False)),
                ("rgb", partial(write_rgb, rgb_path, images.rgb, atomic=False)),
                ("depth", partial(write_depth, layout.depth_path(d, im_id), depth, self.depth_scale, atomic=False))]
        infos = []
        pixels = instance_pixels(instance, len(targets))
        shape = instance.shape
        for k, full in enumerate(images.full_masks):
            full = np.asarray(full, dtype=bool)
            rows, cols = pixels[k]
            visible = np.zeros(shape, dtype=bool)
            visible[rows, cols] = True
            jobs += [("masks", partial(write_mask, layout.mask_path(d, im_id, k), full, atomic=False)),
                     ("masks", partial(write_mask, layout.mask_path(d, im_id, k, visib=True), visible, atomic=False))]
            info = gt_info_from_pixels(full, rows, cols, depth)
            infos.append(info)
            if info.px_count_visib > 0:
                self.coco_annotations.append(coco_annotation(len(self.coco_annotations), im_id, poses[k].obj_id,
                                                             info, rows, cols, shape))
        self._pending = [self._pool.submit(self._timed, *job) for job in jobs]     # the EXR, the largest, first
        self.timings["write"] += time.perf_counter() - t1
        self.cameras[im_id] = SceneCamera(K.copy(), self.depth_scale, view.R_w2c.copy(), view.t_w2c_mm.copy())
        self.gt[im_id] = poses
        self.gt_info[im_id] = infos
        self.coco_images.append({"id": int(im_id), "file_name": rgb_path.relative_to(d).as_posix(),
                                 "width": int(scene.camera.width), "height": int(scene.camera.height)})

    def finish(self, summary: dict) -> None:
        """Write the scene's JSON files, then the completion marker (last)."""
        t0 = time.perf_counter()
        try:
            self._wait()
        finally:
            self._pool.shutdown(wait=True)
        save_scene_camera(layout.scene_camera_path(self.dir), self.cameras)
        save_scene_gt(layout.scene_gt_path(self.dir), self.gt)
        save_scene_gt_info(layout.scene_gt_info_path(self.dir), self.gt_info)
        coco = coco_document(f"{self.scene.dataset} synthetic scene {self.scene.scene_id}", self.scene.dataset,
                             self.categories, self.coco_images, self.coco_annotations)
        save_json(layout.scene_gt_coco_path(self.dir), coco)
        write_text_atomic(self.dir / layout.SCENE_COMPLETE, json.dumps(summary, sort_keys=True, default=float) + "\n")
        (self.dir / layout.SCENE_IN_PROGRESS).unlink()
        self.timings["write"] += time.perf_counter() - t0
