"""2D detections in the BOP challenge's format: the results JSON of its 2D detection and
segmentation tasks, the form in which BOP publishes default detections for every core dataset.

A JSON list, one entry per detection::

    {"scene_id": 48, "image_id": 1, "category_id": 2, "score": 0.98,
     "bbox": [x, y, w, h], "segmentation": {"counts": ..., "size": [H, W]}, "time": 0.07}

``category_id`` is the BOP object id; ``bbox`` px (x, y of the top-left corner, width, height);
``segmentation`` a COCO RLE of the mask (``counts`` compressed string or list,
:mod:`dltpose.bop.coco`); ``time`` the seconds the detector spent on the whole image (the same for
all detections of an image; BOP adds it to the pose stage's time). Entries without a segmentation
are rejected: the pose stage needs the mask.
"""
from __future__ import annotations

import json
from dataclasses import dataclass
from pathlib import Path
from typing import Any, Sequence

import numpy as np

from dltpose.bop.coco import rle_counts, rle_decode
from dltpose.bop.fileio import load_json, write_text_atomic
from dltpose.errors import BopFormatError

_REQUIRED = ("scene_id", "image_id", "category_id", "score", "segmentation")


@dataclass
class ExternalDetection:
    """One entry: ``obj_id``, ``score``, ``bbox_xywh`` (4,) px or None, ``rle`` (COCO RLE dict),
    ``time_s`` (the image's detection time, 0 when absent)."""
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    rle: dict
    bbox_xywh: list[float] | None = None
    time_s: float = 0.0

    def mask(self) -> np.ndarray:
        """(H, W) bool."""
        return rle_decode(self.rle)

    def to_json(self) -> dict[str, Any]:
        d = {"scene_id": int(self.scene_id), "image_id": int(self.im_id), "category_id": int(self.obj_id),
             "score": float(self.score), "segmentation": self.rle, "time": float(self.time_s)}
        if self.bbox_xywh is not None:
            d["bbox"] = [float(v) for v in self.bbox_xywh]
        return d


def _number(v: Any, path: Path, where: str, integer: bool = False) -> float:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (integer and float(v) != int(v)):
        raise BopFormatError(path, where, f"expected {'an integer' if integer else 'a number'}, got {v!r}")
    return int(v) if integer else float(v)


def load_detections(path: str | Path) -> dict[tuple[int, int], list[ExternalDetection]]:
    """Read a detections file into ``{(scene_id, im_id): [detections, highest score first]}``.
    Every entry is checked here (fields, types, the RLE's size and counts, not decoded), so a bad
    file fails at once with the entry's index and field."""
    path = Path(path)
    data = load_json(path)
    if not isinstance(data, list):
        raise BopFormatError(path, None, f"expected a JSON list of detections, got {type(data).__name__}")
    out: dict[tuple[int, int], list[ExternalDetection]] = {}
    for i, e in enumerate(data):
        where = f"entry {i}"
        if not isinstance(e, dict):
            raise BopFormatError(path, where, f"expected an object, got {type(e).__name__}")
        missing = [k for k in _REQUIRED if k not in e]
        if missing:
            raise BopFormatError(path, where, f"missing {', '.join(missing)}"
                                 + (" (the pose stage needs each detection's mask)" if "segmentation" in missing else ""))
        sid = _number(e["scene_id"], path, f"{where} scene_id", integer=True)
        im = _number(e["image_id"], path, f"{where} image_id", integer=True)
        obj = _number(e["category_id"], path, f"{where} category_id", integer=True)
        score = _number(e["score"], path, f"{where} score")
        t = _number(e.get("time", 0.0), path, f"{where} time")
        seg = e["segmentation"]
        if not isinstance(seg, dict) or "counts" not in seg or "size" not in seg:
            raise BopFormatError(path, f"{where} segmentation", "expected a COCO RLE {\"counts\": ..., \"size\": [H, W]}")
        size = seg["size"]
        if not (isinstance(size, list) and len(size) == 2 and all(isinstance(v, int) and v > 0 for v in size)):
            raise BopFormatError(path, f"{where} segmentation size", f"expected [height, width], got {size!r}")
        try:
            rle_counts(seg)                       # checked here, decoded when its image is reached
        except (ValueError, TypeError) as exc:
            raise BopFormatError(path, f"{where} segmentation counts", str(exc)) from None
        box = e.get("bbox")
        if box is not None and not (isinstance(box, list) and len(box) == 4):
            raise BopFormatError(path, f"{where} bbox", f"expected [x, y, w, h], got {box!r}")
        out.setdefault((sid, im), []).append(ExternalDetection(sid, im, obj, score, seg, box, t))
    for dets in out.values():
        dets.sort(key=lambda d: -d.score)
    return out


def save_detections(path: str | Path, detections: Sequence[ExternalDetection]) -> None:
    """Write detections as the BOP challenge's JSON list, atomically."""
    write_text_atomic(path, json.dumps([d.to_json() for d in detections]) + "\n")
