"""Per-instance annotations of one frame, from its masks and depth: BOP's ``scene_gt_info`` entry
(:class:`~dltpose.bop.scene_gt.GtInfo`) and COCO's instance annotation (the visible mask as an
uncompressed, column-major RLE), the way the BOP toolkit computes them.

Images are (H, W), pixel (row, col); boxes are BOP's ``[x, y, w, h]`` px (``[-1, -1, -1, -1]``
when empty); depth in mm, 0 where no surface.
"""
from __future__ import annotations

import numpy as np

from dltpose.bop.coco import bbox_xywh, rle_from_pixels
from dltpose.bop.scene_gt import GtInfo

COCO_IGNORE_BELOW = 0.1      # visible fraction under which a COCO annotation is marked "ignore"


def gt_info(full: np.ndarray, visible: np.ndarray, depth_mm: np.ndarray) -> GtInfo:
    """BOP's annotation of one instance from its full and visible masks and the frame's depth:
    px_count_valid counts full-mask pixels with depth, visib_fract = visible / full."""
    n_all = int(full.sum())
    n_vis = int(visible.sum())
    return GtInfo(bbox_obj=bbox_xywh(full), bbox_visib=bbox_xywh(visible), px_count_all=n_all,
                  px_count_valid=int((full & (depth_mm > 0)).sum()), px_count_visib=n_vis,
                  visib_fract=float(n_vis / n_all) if n_all else 0.0)


def instance_pixels(instance: np.ndarray, n: int) -> list[tuple[np.ndarray, np.ndarray]]:
    """(rows, cols) of the pixels of instances 1..n (each in row-major order), from one pass
    over the image."""
    instance = np.asarray(instance)
    flat = np.flatnonzero(instance)
    ids = instance.reshape(-1).take(flat)
    if n + 1 < 2 ** 16:
        # Ids above n only need to sort after n: clipped to n + 1, the keys fit 16 bits, and
        # numpy's stable sort of 16-bit keys is a radix sort (a merge sort for wider ones).
        ids = np.minimum(ids, n + 1).astype(np.uint16)
    order = np.argsort(ids, kind="stable")
    flat, ids = flat.take(order), ids.take(order)
    starts = np.searchsorted(ids, np.arange(1, n + 2))
    rows, cols = np.divmod(flat, instance.shape[1])
    return [(rows[starts[k]:starts[k + 1]], cols[starts[k]:starts[k + 1]]) for k in range(n)]


def gt_info_from_pixels(full: np.ndarray, rows: np.ndarray, cols: np.ndarray, depth_mm: np.ndarray) -> GtInfo:
    """:func:`gt_info` with the visible mask given as its pixels; works on the full mask's box."""
    x, y, w, h = bbox_xywh(full)
    if w < 0:
        n_all = n_valid = 0
    else:
        crop = full[y:y + h, x:x + w]
        n_all = int(crop.sum())
        n_valid = int((crop & (depth_mm[y:y + h, x:x + w] > 0)).sum())
    n_vis = int(len(rows))
    box_v = ([int(cols.min()), int(rows.min()), int(cols.max() - cols.min() + 1), int(rows.max() - rows.min() + 1)]
             if n_vis else [-1, -1, -1, -1])
    return GtInfo(bbox_obj=[x, y, w, h], bbox_visib=box_v, px_count_all=n_all, px_count_valid=n_valid,
                  px_count_visib=n_vis, visib_fract=float(n_vis / n_all) if n_all else 0.0)


def coco_annotation(ann_id: int, im_id: int, obj_id: int, info: GtInfo, rows: np.ndarray, cols: np.ndarray,
                    shape: tuple[int, int]) -> dict:
    """COCO's annotation of one visible instance: its box and pixel count from ``info``, its
    visible pixels (``rows``, ``cols``) as an RLE of an image of ``shape``, category = object id."""
    return {"id": ann_id, "image_id": int(im_id), "category_id": int(obj_id), "iscrowd": 0,
            "area": info.px_count_visib, "bbox": info.bbox_visib, "segmentation": rle_from_pixels(rows, cols, shape),
            "ignore": info.visib_fract < COCO_IGNORE_BELOW}


def coco_document(description: str, supercategory: str, categories: dict[int, str], images: list[dict],
                  annotations: list[dict]) -> dict:
    """A COCO instances file (``scene_gt_coco.json``): ``categories`` by object id."""
    return {"info": {"description": description}, "licenses": [],
            "categories": [{"id": i, "name": n, "supercategory": supercategory} for i, n in sorted(categories.items())],
            "images": images, "annotations": annotations}
