"""The names ``--backbone`` accepts (``dltpose.train --backbone``, the pipelines' ``train.backbone``,
``model.json``'s ``network.backbone``) and what each name means. No torch here, so that the
command lines and the pipeline configuration can check a name without importing it.

Two families:

* **torchvision ResNets** (``TORCHVISION_BACKBONES``): ``resnet18``, ``resnet34`` (BasicBlock),
  ``resnet50``, ``resnet101``, ``resnet152`` (Bottleneck), torchvision's own modules, stage widths
  64, 128, 256, 512 (x4 for Bottleneck). The only ones ``--pretrained`` weights fit.
* **slim ResNets** (``SLIM_BACKBONES``), sized for a few CPU cores, named ``resnetD-wM``:

  - ``D`` the depth, ``10`` (one BasicBlock per stage) or ``18`` (two, as torchvision's ResNet-18);
  - ``M`` the width multiplier, ``0.5`` or ``0.25``: the stem is ``64 M`` channels wide and the
    four stages ``64 M, 128 M, 256 M, 512 M`` (torchvision's BasicBlock, its downsample 1x1 conv
    + BN where the width or stride changes).

  The names: ``resnet18-w0.5``, ``resnet18-w0.25``, ``resnet10-w0.5``, ``resnet10-w0.25``. They
  keep torchvision's module names (``conv1``, ``bn1``, ``layer1`` ... ``layer4``), so a network's
  state-dict keys and skip wiring are those of the torchvision backbones; they start from random
  (Kaiming) weights, as every backbone here does without ``--pretrained``.
"""
from __future__ import annotations

from dataclasses import dataclass

TORCHVISION_BACKBONES: tuple[str, ...] = ("resnet18", "resnet34", "resnet50", "resnet101", "resnet152")
#: BasicBlocks per stage of each slim depth.
SLIM_DEPTHS: dict[int, tuple[int, int, int, int]] = {10: (1, 1, 1, 1), 18: (2, 2, 2, 2)}
#: Width multipliers of the slim backbones, as written in their names.
SLIM_WIDTHS: tuple[str, ...] = ("0.5", "0.25")
SLIM_BACKBONES: tuple[str, ...] = tuple(f"resnet{d}-w{m}" for d in (18, 10) for m in SLIM_WIDTHS)
BACKBONES: tuple[str, ...] = TORCHVISION_BACKBONES + SLIM_BACKBONES


@dataclass(frozen=True)
class SlimSpec:
    """A slim backbone: BasicBlocks per stage and the width multiplier."""
    name: str
    blocks: tuple[int, int, int, int]
    width: float

    @property
    def stem_width(self) -> int:
        return int(round(64 * self.width))

    @property
    def stage_widths(self) -> tuple[int, int, int, int]:
        return tuple(int(round(c * self.width)) for c in (64, 128, 256, 512))


def check_backbone(name: str) -> str:
    """``name`` when it is one of ``BACKBONES``; ``ValueError`` listing them otherwise."""
    if name not in BACKBONES:
        raise ValueError(f"unknown backbone {name!r}; choose one of {', '.join(BACKBONES)} "
                         f"(slim ones: resnetD-wM, D in {'/'.join(str(d) for d in sorted(SLIM_DEPTHS))}, "
                         f"M in {'/'.join(SLIM_WIDTHS)})")
    return name


def is_torchvision(name: str) -> bool:
    """True for the torchvision ResNets (the backbones ``--pretrained`` weights fit)."""
    return check_backbone(name) in TORCHVISION_BACKBONES


def slim_spec(name: str) -> SlimSpec:
    """The :class:`SlimSpec` of a slim backbone name (``ValueError`` for any other name)."""
    if check_backbone(name) not in SLIM_BACKBONES:
        raise ValueError(f"{name!r} is a torchvision backbone, not a slim one ({', '.join(SLIM_BACKBONES)})")
    depth, width = name[len("resnet"):].split("-w")
    return SlimSpec(name, SLIM_DEPTHS[int(depth)], float(width))


def pretrained_check(name: str) -> None:
    """``ValueError`` when ``--pretrained`` weights cannot apply to backbone ``name``."""
    if not is_torchvision(name):
        raise ValueError(f"pretrained weights fit the torchvision backbones ({', '.join(TORCHVISION_BACKBONES)}) "
                         f"only; {name} starts from random weights")
