"""Instance detection for the pose stage: torchvision Mask R-CNN, one class per object.

* :mod:`dltpose.detector.data` — the generator's ``scene_gt_coco.json`` as training samples.
* :mod:`dltpose.detector.model` — :func:`build_maskrcnn` (ResNet-50/34/18-FPN, MobileNetV3-FPN),
  the config stored in checkpoints.
* :mod:`dltpose.detector.train` — ``python -m dltpose.detector.train`` (checkpoints, resume,
  TensorBoard).
* :mod:`dltpose.detector.predict` — :class:`Detector` (``Detector.load(path).detect(rgb)``) and
  :class:`Detection`.
* :mod:`dltpose.detector.oracle` — ground-truth detections from the ``mask_visib`` PNGs
  (``--oracle-masks``).
"""
from dltpose.detector.predict import Detection, Detector

__all__ = ["Detection", "Detector"]
