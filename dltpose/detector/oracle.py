"""Detections that do not come from the run's detector: ground-truth "detections" from the
visible-mask PNGs (the inference's ``--oracle-masks`` mode, for ablations: pose error without
detection error, and for tests), and those of a file in the BOP challenge's format
(``--detections``, :func:`external_image_detections`).

One :class:`~dltpose.detector.predict.Detection` per ``scene_gt.json`` instance of the image whose
``visib_fract`` is at least ``min_visib`` and that has visible pixels: ``mask`` read from
``mask_visib/IMID_GTID.png``, ``score = visib_fract``, ``box_xyxy`` the mask's box (pixel-edge
convention of :mod:`dltpose.detector.data`), ``gt_id`` the instance's index. Sorted by score,
highest first (ties by gt_id).
"""
from __future__ import annotations

from pathlib import Path


from dltpose.bop import layout
from dltpose.bop.detections import ExternalDetection
from dltpose.bop.images import read_mask
from dltpose.bop.scene_gt import GtInfo, GtPose, load_scene_gt, load_scene_gt_info
from dltpose.detector.data import mask_box_xyxy
from dltpose.detector.predict import Detection
from dltpose.errors import BopFormatError


def oracle_detections(scene_dir: str | Path, im_id: int, scene_gt: dict[int, list[GtPose]] | None = None,
                      scene_gt_info: dict[int, list[GtInfo]] | None = None,
                      min_visib: float = 0.1) -> list[Detection]:
    """Detections of image ``im_id`` of the scene folder from its ground truth (see module doc).
    ``scene_gt`` / ``scene_gt_info`` are the parsed files (read from the folder when None)."""
    scene = Path(scene_dir)
    gt = load_scene_gt(layout.scene_gt_path(scene)) if scene_gt is None else scene_gt
    info = load_scene_gt_info(layout.scene_gt_info_path(scene)) if scene_gt_info is None else scene_gt_info
    im_id = int(im_id)
    if im_id not in gt:
        raise BopFormatError(layout.scene_gt_path(scene), f"image {im_id}", "not in scene_gt.json")
    if im_id not in info:
        raise BopFormatError(layout.scene_gt_info_path(scene), f"image {im_id}", "not in scene_gt_info.json")
    if len(gt[im_id]) != len(info[im_id]):
        raise BopFormatError(layout.scene_gt_info_path(scene), f"image {im_id}",
                             f"{len(info[im_id])} instances, but scene_gt.json has {len(gt[im_id])}")
    dets = []
    for gt_id, (pose, inf) in enumerate(zip(gt[im_id], info[im_id])):
        if inf.visib_fract < min_visib or inf.px_count_visib <= 0:
            continue
        path = layout.mask_path(scene, im_id, gt_id, visib=True)
        mask = read_mask(path)
        if not mask.any():
            raise BopFormatError(path, None, f"empty, but scene_gt_info.json gives px_count_visib "
                                             f"{inf.px_count_visib}")
        dets.append(Detection(int(pose.obj_id), float(inf.visib_fract), mask, mask_box_xyxy(mask), gt_id))
    order = sorted(range(len(dets)), key=lambda k: (-dets[k].score, dets[k].gt_id))
    return [dets[k] for k in order]


def external_image_detections(entries: list[ExternalDetection], shape: tuple[int, int], path: Path,
                              obj_ids: set[int], score_thresh: float, skipped: dict[int, int]) -> list[Detection]:
    """One image's :class:`Detection` list from a detections file's entries (highest score
    first): those of objects in ``obj_ids`` with score >= ``score_thresh`` and a non-empty mask;
    the others' objects are counted in ``skipped`` (object id -> count). A mask of another size
    than the image (``shape`` (H, W)) is an error naming ``path``."""
    out = []
    for e in entries:
        if e.score < score_thresh:
            continue
        if e.obj_id not in obj_ids:
            skipped[e.obj_id] = skipped.get(e.obj_id, 0) + 1
            continue
        mask = e.mask()
        if mask.shape != tuple(shape):
            raise BopFormatError(path, f"scene {e.scene_id} image {e.im_id} segmentation size",
                                 f"{mask.shape[0]} x {mask.shape[1]} (H x W), but the image is {shape[0]} x {shape[1]}")
        if mask.any():
            out.append(Detection(int(e.obj_id), float(e.score), mask, mask_box_xyxy(mask)))
    return out
