"""Ground-truth "detections" from the visible-mask PNGs: the inference's ``--oracle-masks`` mode,
for ablations (pose error without detection error) and for tests.

One :class:`~dltpose.detector.predict.Detection` per ``scene_gt.json`` instance of the image whose
``visib_fract`` is at least ``min_visib`` and that has visible pixels: ``mask`` read from
``mask_visib/IMID_GTID.png``, ``score = visib_fract``, ``box_xyxy`` the mask's box (pixel-edge
convention of :mod:`dltpose.detector.data`), ``gt_id`` the instance's index. Sorted by score,
highest first (ties by gt_id).
"""
from __future__ import annotations

from pathlib import Path


from dltpose.bop import layout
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
