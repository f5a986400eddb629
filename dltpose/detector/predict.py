"""Run a trained detector: RGB images in, scored instance masks out (the input of the pose stage).

::

    det = Detector.load("runs/detector/best.pt")            # or last.pt
    for d in det.detect(rgb):                                # rgb: (H, W, 3) uint8
        d.obj_id, d.score, d.mask, d.box_xyxy

A detection's ``mask`` is the Mask R-CNN mask probability, pasted at the input resolution, at
or above ``mask_thresh``; detections below ``score_thresh`` or whose mask is empty at that
threshold are dropped. ``box_xyxy`` is the predicted box in px (pixel-edge coordinates, see
:mod:`dltpose.detector.data`).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from dltpose.learn.checkpoint import CheckpointError
from dltpose.detector.model import build_from_config, read_detector_checkpoint
from dltpose.errors import DltposeError


@dataclass
class Detection:
    """One detected (or, from :mod:`dltpose.detector.oracle`, ground-truth) object instance.

    ``obj_id`` BOP object id; ``score`` in [0, 1]; ``mask`` (H, W) bool at image resolution;
    ``box_xyxy`` (4,) float32 ``[x1, y1, x2, y2]`` px; ``gt_id`` the ``scene_gt.json`` index for
    oracle detections, else None."""
    obj_id: int
    score: float
    mask: np.ndarray
    box_xyxy: np.ndarray
    gt_id: int | None = None


def _check_rgb(rgb: np.ndarray, k: int | None = None) -> np.ndarray:
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8 or 0 in rgb.shape:
        which = "" if k is None else f" {k}"
        raise DltposeError(f"detector input image{which}: expected an (H, W, 3) uint8 RGB image, "
                           f"got shape {rgb.shape} {rgb.dtype}")
    return rgb


class Detector:
    """A Mask R-CNN in eval mode with its class -> object id map (``obj_ids[k - 1]`` is class k).

    ``max_detections`` caps the detections per image (the model's ``box_detections_per_img``,
    100 by default). ``score_thresh`` is applied inside the model, before the mask head, so
    low-scoring boxes cost no mask computation: on the CPU the mask head is most of the time."""

    def __init__(self, model: torch.nn.Module, obj_ids: Sequence[int], device: str | torch.device = "cpu",
                 max_detections: int | None = None):
        self.device = torch.device(device)
        self.model = model.to(self.device).eval()
        self.obj_ids = [int(i) for i in obj_ids]
        if max_detections is not None:
            self.model.roi_heads.detections_per_img = int(max_detections)

    @classmethod
    def load(cls, checkpoint_path: str | Path, device: str | torch.device = "cpu",
             max_detections: int | None = None) -> "Detector":
        """The detector of a ``best.pt`` / ``last.pt`` written by ``python -m dltpose.detector.train``."""
        path = Path(checkpoint_path)
        ck = read_detector_checkpoint(path)
        cfg = ck["detector_config"]
        if not cfg.get("obj_ids"):
            raise CheckpointError(path, "the detector config has no obj_ids (class -> object id map)")
        model = build_from_config(cfg)
        try:
            model.load_state_dict(ck["model"])
        except RuntimeError as exc:
            raise CheckpointError(path, f"weights do not fit the stored detector config: "
                                        f"{str(exc).splitlines()[0]}") from None
        return cls(model, cfg["obj_ids"], device, max_detections)

    def detect(self, rgb_uint8: np.ndarray, score_thresh: float = 0.5, mask_thresh: float = 0.5) -> list[Detection]:
        """Detections in one (H, W, 3) uint8 RGB image, sorted by score, highest first."""
        return self.detect_batch([rgb_uint8], score_thresh, mask_thresh)[0]

    def detect_batch(self, images: Sequence[np.ndarray], score_thresh: float = 0.5, mask_thresh: float = 0.5,
                     batch_size: int = 4) -> list[list[Detection]]:
        """:meth:`detect` for several images (sizes may differ), ``batch_size`` at a time."""
        arrays = [_check_rgb(im, k if len(images) > 1 else None) for k, im in enumerate(images)]
        # torchvision keeps scores > roi_heads.score_thresh: the float32 just below ours keeps >=.
        self.model.roi_heads.score_thresh = float(np.nextafter(np.float32(score_thresh), np.float32(-np.inf)))
        out: list[list[Detection]] = []
        with torch.inference_mode():
            for i in range(0, len(arrays), max(1, int(batch_size))):
                chunk = [torch.from_numpy(np.ascontiguousarray(a)).permute(2, 0, 1).float().div_(255.0).to(self.device)
                         for a in arrays[i:i + batch_size]]
                for pred in self.model(chunk):
                    out.append(self._to_detections(pred, score_thresh, mask_thresh))
        return out

    def _to_detections(self, pred: dict[str, torch.Tensor], score_thresh: float, mask_thresh: float
                       ) -> list[Detection]:
        scores = pred["scores"].cpu().numpy()
        labels = pred["labels"].cpu().numpy()
        boxes = pred["boxes"].cpu().numpy().astype(np.float32)
        keep = np.flatnonzero(scores >= score_thresh)
        keep = keep[np.argsort(-scores[keep], kind="stable")]
        if len(keep) == 0:
            return []
        masks = (pred["masks"][torch.from_numpy(keep).to(pred["masks"].device), 0] >= mask_thresh).cpu().numpy()
        dets = []
        for j, m in zip(keep, masks):
            if m.any():
                dets.append(Detection(self.obj_ids[int(labels[j]) - 1], float(scores[j]), m, boxes[j]))
        return dets
