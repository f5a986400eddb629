"""The detector network: torchvision's Mask R-CNN with one class per object.

``build_maskrcnn(n_classes, backbone, ...)`` builds it with random weights (nothing is ever
downloaded); a backbone pre-trained on ImageNet may be given as a local file. ``n_classes``
counts the objects; torchvision's background class 0 is added on top, so the box and mask heads
have ``n_classes + 1`` outputs and class ``k`` (1..n) is ``obj_ids[k - 1]``.

Backbones: ``resnet50`` (torchvision's ``maskrcnn_resnet50_fpn``), ``resnet18`` and ``resnet34``
(the same ResNet-FPN with a smaller trunk, for CPU), ``mobilenet_v3`` (MobileNetV3-Large with
an FPN on its last two stages, anchors of 32..512 px at every level as in torchvision's
``fasterrcnn_mobilenet_v3_large_fpn``).

Normalisation follows torchvision: training from scratch uses ordinary ``BatchNorm2d`` with
every layer trainable; with a pre-trained backbone the batch norms are frozen
(``FrozenBatchNorm2d``) and the first layers stay fixed (``trainable_layers`` 3 of 5 for a
ResNet, 3 of 6 for MobileNet). :func:`detector_config` records those choices, so
:func:`build_from_config` rebuilds the same architecture for loading a checkpoint.

Images are resized inside the model so that the short side is ``min_size`` px (the long side at
most ``max_size``); predictions come back at the input resolution.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
from torch import nn
from torchvision.models.detection import MaskRCNN
from torchvision.models.detection.anchor_utils import AnchorGenerator
from torchvision.models.detection.backbone_utils import mobilenet_backbone, resnet_fpn_backbone
from torchvision.models.detection.faster_rcnn import FastRCNNPredictor, TwoMLPHead
from torchvision.ops.misc import FrozenBatchNorm2d

from dltpose.learn.checkpoint import CheckpointError, load_checkpoint
from dltpose.errors import DltposeError

BACKBONES = ("resnet50", "resnet18", "resnet34", "mobilenet_v3")
ARCH = "maskrcnn"
CHECKPOINT_KIND = "dltpose-detector"
CHECKPOINT_VERSION = 1
_ALL_LAYERS = {"resnet50": 5, "resnet18": 5, "resnet34": 5, "mobilenet_v3": 6}
_PRETRAINED_LAYERS = 3
BOX_HEAD_DIM = 1024             # torchvision's width of the two-layer box head


def _check(n_classes: int, backbone: str) -> None:
    if backbone not in BACKBONES:
        raise DltposeError(f"unknown detector backbone {backbone!r}; choose one of {', '.join(BACKBONES)}")
    if int(n_classes) < 1:
        raise DltposeError(f"the detector needs at least one object class, got n_classes={n_classes}")


def detector_config(n_classes: int, backbone: str = "resnet50", min_size: int = 480, max_size: int = 640,
                    pretrained_backbone: str | Path | None = None, frozen_bn: bool | None = None,
                    trainable_layers: int | None = None, obj_ids: list[int] | None = None,
                    box_head_dim: int = BOX_HEAD_DIM, **kw: Any) -> dict[str, Any]:
    """Everything needed to rebuild the model, as a plain dict (stored in checkpoints).

    ``frozen_bn`` and ``trainable_layers`` default as torchvision's (see the module doc);
    ``obj_ids`` (sorted, length ``n_classes``) maps class ``k`` to ``obj_ids[k - 1]``;
    ``box_head_dim`` is the width of the box head's two fully connected layers (torchvision's
    1024 holds 14 M of ResNet-18 Mask R-CNN's 31 M parameters; 256 is a quarter of its cost);
    ``kw`` are further plain ``MaskRCNN`` keyword arguments (e.g. ``box_detections_per_img``)."""
    _check(n_classes, backbone)
    pre = pretrained_backbone is not None
    if obj_ids is not None:
        obj_ids = sorted(int(i) for i in obj_ids)
        if len(obj_ids) != n_classes or len(set(obj_ids)) != n_classes:
            raise DltposeError(f"obj_ids {obj_ids} must be {n_classes} distinct ids (one per class)")
    return {"arch": ARCH, "backbone": backbone, "n_classes": int(n_classes), "min_size": int(min_size),
            "max_size": int(max_size), "frozen_bn": bool(pre if frozen_bn is None else frozen_bn),
            "trainable_layers": int(trainable_layers if trainable_layers is not None
                                    else (_PRETRAINED_LAYERS if pre else _ALL_LAYERS[backbone])),
            "obj_ids": obj_ids, "box_head_dim": int(box_head_dim), "kwargs": dict(kw)}


def _read_weights(path: Path) -> dict[str, torch.Tensor]:
    if not path.is_file():
        raise CheckpointError(path, "pre-trained backbone weights not found")
    try:
        sd = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # torch raises many types for a foreign or truncated file
        raise CheckpointError(path, f"not a readable weights file ({type(exc).__name__}: "
                                    f"{str(exc).splitlines()[0] if str(exc) else ''})") from None
    for key in ("state_dict", "model"):
        if isinstance(sd, dict) and isinstance(sd.get(key), dict):
            sd = sd[key]
    if not isinstance(sd, dict):
        raise CheckpointError(path, f"expected a state dict, found {type(sd).__name__}")
    return sd


def _load_backbone_weights(body: nn.Module, path: Path, backbone: str) -> None:
    """Load an ImageNet classifier's state dict (torchvision key names, ``fc``/``classifier``
    ignored) into the feature trunk ``body``; every trunk parameter must be present."""
    sd = _read_weights(path)
    if backbone == "mobilenet_v3":                    # classifier keys: features.N...
        sd = {k[len("features."):]: v for k, v in sd.items() if k.startswith("features.")}
    own = body.state_dict()
    picked = {k: v for k, v in sd.items() if k in own}
    missing = [k for k in own if k not in picked and not k.endswith("num_batches_tracked")]
    if missing:
        raise CheckpointError(path, f"not {backbone} backbone weights: {len(missing)} of {len(own)} trunk "
                                    f"tensors missing (e.g. {missing[0]!r})")
    bad = [k for k, v in picked.items() if tuple(v.shape) != tuple(own[k].shape)]
    if bad:
        raise CheckpointError(path, f"not {backbone} backbone weights: {bad[0]!r} has shape "
                                    f"{tuple(picked[bad[0]].shape)}, expected {tuple(own[bad[0]].shape)}")
    body.load_state_dict(picked, strict=False)


def build_from_config(cfg: dict[str, Any], pretrained_backbone: str | Path | None = None) -> MaskRCNN:
    """The Mask R-CNN described by a :func:`detector_config` dict, with random weights (or the
    trunk from ``pretrained_backbone``)."""
    if cfg.get("arch") != ARCH:
        raise DltposeError(f"not a Mask R-CNN detector config (arch {cfg.get('arch')!r})")
    backbone, n_classes = cfg["backbone"], int(cfg["n_classes"])
    _check(n_classes, backbone)
    norm = FrozenBatchNorm2d if cfg["frozen_bn"] else nn.BatchNorm2d
    layers = int(cfg["trainable_layers"])
    kw = dict(cfg.get("kwargs") or {})
    if backbone == "mobilenet_v3":
        bb = mobilenet_backbone(backbone_name="mobilenet_v3_large", weights=None, fpn=True, norm_layer=norm,
                                trainable_layers=layers)
        sizes = ((32, 64, 128, 256, 512),) * 3
        kw.setdefault("rpn_anchor_generator", AnchorGenerator(sizes, ((0.5, 1.0, 2.0),) * len(sizes)))
    else:
        bb = resnet_fpn_backbone(backbone_name=backbone, weights=None, norm_layer=norm, trainable_layers=layers)
    if pretrained_backbone is not None:
        _load_backbone_weights(bb.body, Path(pretrained_backbone), backbone)
    model = MaskRCNN(bb, num_classes=n_classes + 1, min_size=int(cfg["min_size"]), max_size=int(cfg["max_size"]),
                     **kw)
    dim = int(cfg.get("box_head_dim", BOX_HEAD_DIM))
    if dim != BOX_HEAD_DIM:
        res = model.roi_heads.box_roi_pool.output_size[0]                 # 7: RoIAlign output side
        model.roi_heads.box_head = TwoMLPHead(bb.out_channels * res * res, dim)
        model.roi_heads.box_predictor = FastRCNNPredictor(dim, n_classes + 1)
    return model


def build_maskrcnn(n_classes: int, backbone: str = "resnet50", min_size: int = 480, max_size: int = 640,
                   pretrained_backbone: str | Path | None = None, **kw: Any) -> MaskRCNN:
    """Mask R-CNN for ``n_classes`` objects (+ background) on ``backbone`` (one of
    :data:`BACKBONES`); ``kw`` go to :func:`detector_config` (``frozen_bn``,
    ``trainable_layers``, ``obj_ids``, ``box_head_dim``) or on to ``MaskRCNN``. ``pretrained_backbone`` is a local
    ``.pth`` of the torchvision ImageNet classifier of that backbone; nothing is downloaded."""
    cfg = detector_config(n_classes, backbone, min_size, max_size, pretrained_backbone, **kw)
    return build_from_config(cfg, pretrained_backbone)


def detector_checkpoint(model: nn.Module, cfg: dict[str, Any], extra: dict[str, Any] | None = None) -> dict[str, Any]:
    """The checkpoint dict of a detector: its config (:func:`detector_config`), weights, and
    ``extra`` entries (training state)."""
    return {"kind": CHECKPOINT_KIND, "version": CHECKPOINT_VERSION, "detector_config": cfg,
            "model": model.state_dict(), **(extra or {})}


def read_detector_checkpoint(path: str | Path) -> dict[str, Any]:
    """A checkpoint written by :func:`detector_checkpoint` (e.g. ``best.pt``), checked to be one."""
    path = Path(path)
    ck = load_checkpoint(path)
    if ck.get("kind") != CHECKPOINT_KIND or "detector_config" not in ck or "model" not in ck:
        raise CheckpointError(path, f"not a detector checkpoint (kind {ck.get('kind')!r})")
    if ck.get("version") != CHECKPOINT_VERSION:
        raise CheckpointError(path, f"detector checkpoint version {ck.get('version')!r}; this code reads "
                                    f"version {CHECKPOINT_VERSION}")
    return ck
