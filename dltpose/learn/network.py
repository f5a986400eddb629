"""DLTPose's network: a fully convolutional ResNet encoder-decoder for RGB-D crops.

    from dltpose.learn.network import RadialNet, build_network, network_config
    net = RadialNet(n_keypoints=4, backbone="resnet18", n_objects=1, in_channels=4)
    out = net(x)                        # x: (B, 4, H, W), H and W divisible by 32
    out["radial"]                       # (B, N_k, H, W), >= 0, decimetres
    out["nocs"]                         # (B, 3, H, W), NOCS coordinates (unitless, ~[0, 1])

Architecture (after PVNet's ResNet encoder-decoder, as the DLTPose paper uses it):

* **Encoder**: a ResNet (``BACKBONES``, :mod:`dltpose.learn.backbones`: torchvision's ResNet-18 ...
  152, or a slim ``resnetD-wM``, D = 10 or 18 BasicBlock layers, widths x M = 0.5 or 0.25) without
  pooling and fc layers, with a ``in_channels``-channel first convolution (RGB-D: 4). Its stages
  and strides: stem ``conv1-bn1-relu`` (stride 2), ``maxpool + layer1`` (4), ``layer2`` (8),
  ``layer3`` (16), ``layer4`` (32). ``layer4``'s output is the decoder's base. A slim encoder is a
  :class:`SlimResNet`: the same module names and strides, stem ``64 M`` and stages
  ``64 M, 128 M, 256 M, 512 M`` channels wide.
* **Input block**: one 3x3 conv-BN-ReLU on the raw input (stride 1), so that the last decoder
  stage sees full-resolution image features. 32 channels (``INPUT_BLOCK_WIDTH``), ``32 M`` with a
  slim encoder.
* **Decoder**: five up-sampling stages, each ``bilinear x2 -> concat(skip) -> 2 x (3x3 conv-BN-ReLU)``.
  The **five skip connections**, in decoder order, are:

  1. ``layer3`` (stride 16)
  2. ``layer2`` (stride 8)
  3. ``layer1`` (stride 4)
  4. the stem, after ``relu`` and before ``maxpool`` (stride 2)
  5. the input block (stride 1, input resolution)

* **Head**: a 1x1 conv to ``n_objects * (N_k + 3)`` channels; object ``o`` owns channels
  ``[o * (N_k + 3), (o + 1) * (N_k + 3))``: first its N_k radial maps, then its 3 NOCS maps.
  With ``n_objects > 1`` (one model per dataset) ``obj_index`` picks each sample's group (a
  batched gather). Radial channels pass through ``softplus`` (default) so that they are
  non-negative with a non-zero gradient everywhere (a plain ReLU can die at initialisation);
  ``radial_activation="relu"`` gives the paper's ReLU, with the radial biases initialised to
  +1 dm so that no unit starts dead. NOCS channels are linear (no activation): the NOCS losses
  pull them into [0, 1], and a sigmoid would saturate at the box faces. The head's weights start
  small (std 0.01) and its NOCS biases at 0.5, so every pixel starts near the box centre.
* **Offsets head** (``head="offsets"``, our option, not the paper's): each object's group holds
  ``3 N_k + 3`` channels, per pixel the N_k keypoints' camera-frame positions ``o_k`` (in object
  diameters, relative to the crop's median point, like the ``"xyz"`` input) and the NOCS; the
  radial map is ``diameter / 100 * |xyz(p) - o_k(p)|`` dm, with ``xyz(p)`` the pixel's input point
  (input channels 3-5, :mod:`dltpose.learn.inputs`). A spatially constant ``o_k`` gives exact
  distance fields, so the maps' within-crop variation comes from the measured geometry. Needs
  the ``"xyz"`` input and ``diameters_mm`` (one per object).

Decoder widths (output channels of the stages at strides 16, 8, 4, 2, 1): by default those of the
skips ``(C_layer3, C_layer2, C_layer1, C_stem, C_input)`` (ResNet-18/34: 256, 128, 64, 64, 32;
ResNet-50/101/152: 1024, 512, 256, 64, 32; a slim encoder's scale with it, ``resnet18-w0.5``:
128, 64, 32, 32, 16; ``-w0.25``: 64, 32, 16, 16, 8); ``decoder_width=w`` gives ``(8w, 4w, 2w, w, w)``.
All normalisation is ``nn.BatchNorm2d``, so ``nn.SyncBatchNorm.convert_sync_batchnorm`` works.

State-dict keys are part of the checkpoint format and must stay stable: ``encoder.*`` (torchvision's
own names: ``encoder.conv1``, ``encoder.bn1``, ``encoder.layer1`` ... ``encoder.layer4``, for the
slim encoders too),
``input_block.*``, ``decoder.0`` ... ``decoder.4`` (stride 16 ... 1) and ``head.*``.
"""
from __future__ import annotations

from pathlib import Path
from typing import Any

import torch
import torch.nn as nn
import torch.nn.functional as F
import torchvision
from torchvision.models.resnet import BasicBlock

from dltpose.errors import DltposeError
from dltpose.learn.backbones import (BACKBONES, SLIM_BACKBONES, TORCHVISION_BACKBONES, check_backbone,  # noqa: F401
                                     is_torchvision, pretrained_check, slim_spec)

RADIAL_ACTIVATIONS: tuple[str, ...] = ("softplus", "relu")
#: "radial": the head outputs the radial maps (the paper's); "offsets": it outputs, per pixel and
#: keypoint, the keypoint's camera-frame position and the radial map is its distance to the pixel's
#: input point (needs the "xyz" input, :mod:`dltpose.learn.inputs`).
HEADS: tuple[str, ...] = ("radial", "offsets")
#: Input channels that hold the pixel's camera-frame point (diameters, crop-median centred) in
#: the "xyz" encoding.
XYZ_SLICE = slice(3, 6)
#: Output stride of the encoder; input height and width must be multiples of it.
STRIDE = 32
#: Width of the input block (the stride-1 skip) with a torchvision encoder (x M with a slim one).
INPUT_BLOCK_WIDTH = 32
#: Initial bias (decimetres) of the radial channels when ``radial_activation == "relu"``.
RELU_RADIAL_BIAS_DM = 1.0


class PretrainedWeightsError(DltposeError, ValueError):
    """A pretrained-weights file is missing, unreadable or does not fit the chosen backbone."""


def _skip_channels(backbone: str) -> tuple[int, int, int, int, int]:
    """Output channels of (stem, layer1, layer2, layer3, layer4) for a backbone name."""
    if backbone in SLIM_BACKBONES:
        spec = slim_spec(backbone)
        return (spec.stem_width, *spec.stage_widths)
    if backbone in ("resnet18", "resnet34"):
        return 64, 64, 128, 256, 512
    return 64, 256, 512, 1024, 2048


def _input_block_width(backbone: str) -> int:
    """Channels of the input block (the stride-1 skip): ``INPUT_BLOCK_WIDTH``, x M for a slim encoder."""
    if backbone in SLIM_BACKBONES:
        return int(round(INPUT_BLOCK_WIDTH * slim_spec(backbone).width))
    return INPUT_BLOCK_WIDTH


def _conv_bn_relu(cin: int, cout: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(cin, cout, 3, padding=1, bias=False), nn.BatchNorm2d(cout),
                         nn.ReLU(inplace=True))


class UpBlock(nn.Module):
    """Bilinear x2 up-sampling, concatenation with a skip, two 3x3 conv-BN-ReLU.

    forward(x (B, c_in, h, w), skip (B, c_skip, 2h, 2w)) -> (B, c_out, 2h, 2w).
    """

    def __init__(self, c_in: int, c_skip: int, c_out: int):
        super().__init__()
        self.conv = nn.Sequential(_conv_bn_relu(c_in + c_skip, c_out), _conv_bn_relu(c_out, c_out))

    def forward(self, x: torch.Tensor, skip: torch.Tensor) -> torch.Tensor:
        x = F.interpolate(x, size=skip.shape[-2:], mode="bilinear", align_corners=False)
        return self.conv(torch.cat([x, skip], dim=1))


class SlimResNet(nn.Module):
    """A narrow BasicBlock ResNet encoder (:mod:`dltpose.learn.backbones`' ``resnetD-wM``) with
    torchvision's module names and strides: ``conv1`` (7x7, stride 2, ``in_channels`` -> stem width),
    ``bn1``, ``relu``, ``maxpool`` (3x3, stride 2), ``layer1`` ... ``layer4`` (``blocks[i]``
    BasicBlocks of ``widths[i]`` channels, strides 1, 2, 2, 2; the first block of a stage gets
    torchvision's downsample, 1x1 conv + BN, where the width or the stride changes). Randomly
    initialised as torchvision initialises a ResNet (Kaiming normal, fan-out, for the convolutions;
    BN weight 1, bias 0). No pooling or fc layers."""

    def __init__(self, in_channels: int, stem: int, widths: tuple[int, int, int, int],
                 blocks: tuple[int, int, int, int]):
        super().__init__()
        self.conv1 = nn.Conv2d(in_channels, stem, kernel_size=7, stride=2, padding=3, bias=False)
        self.bn1 = nn.BatchNorm2d(stem)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(kernel_size=3, stride=2, padding=1)
        c_in = stem
        for i, (c, n) in enumerate(zip(widths, blocks)):
            stride = 1 if i == 0 else 2
            layers = []
            for k in range(n):
                s = stride if k == 0 else 1
                down = None
                if s != 1 or c_in != c:
                    down = nn.Sequential(nn.Conv2d(c_in, c, kernel_size=1, stride=s, bias=False), nn.BatchNorm2d(c))
                layers.append(BasicBlock(c_in, c, stride=s, downsample=down))
                c_in = c
            setattr(self, f"layer{i + 1}", nn.Sequential(*layers))
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm2d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)


def _make_encoder(backbone: str, in_channels: int) -> nn.Module:
    """A randomly initialised ResNet without avgpool/fc, conv1 taking ``in_channels``: torchvision's
    for its names, a :class:`SlimResNet` for the slim ones."""
    if backbone in SLIM_BACKBONES:
        spec = slim_spec(backbone)
        return SlimResNet(in_channels, spec.stem_width, spec.stage_widths, spec.blocks)
    resnet = getattr(torchvision.models, backbone)(weights=None)
    resnet.conv1 = nn.Conv2d(in_channels, 64, kernel_size=7, stride=2, padding=3, bias=False)
    nn.init.kaiming_normal_(resnet.conv1.weight, mode="fan_out", nonlinearity="relu")
    del resnet.avgpool, resnet.fc
    return resnet


class RadialNet(nn.Module):
    """DLTPose's encoder-decoder: radial maps (dm, >= 0) and NOCS maps from an RGB-D crop.

    Args:
        n_keypoints: N_k, the number of radial channels per object.
        backbone: one of ``BACKBONES`` (:mod:`dltpose.learn.backbones`).
        n_objects: number of objects sharing the network (the head has one (N_k + 3)-channel group
            per object; ``forward`` then needs ``obj_index``).
        in_channels: input channels (4 for RGB-D).
        pretrained: optional path of a torchvision ResNet ``state_dict`` (``.pth``) for the
            encoder; conv1 is adapted to ``in_channels`` (see ``load_pretrained_backbone``).
            Torchvision backbones only (a slim one raises ``PretrainedWeightsError``).
        decoder_width: ``None`` for the encoder's skip widths, or ``w`` for (8w, 4w, 2w, w, w).
        radial_activation: ``"softplus"`` (default) or ``"relu"`` (bias initialised to +1 dm).
    """

    def __init__(self, n_keypoints: int, backbone: str = "resnet18", n_objects: int = 1,
                 in_channels: int = 4, pretrained: str | Path | None = None,
                 decoder_width: int | None = None, radial_activation: str = "softplus",
                 head: str = "radial", diameters_mm: list[float] | None = None):
        super().__init__()
        check_backbone(backbone)
        if pretrained is not None:
            try:
                pretrained_check(backbone)
            except ValueError as exc:
                raise PretrainedWeightsError(f"{pretrained}: {exc}") from None
        for name, value in (("n_keypoints", n_keypoints), ("n_objects", n_objects),
                            ("in_channels", in_channels)):
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"{name} must be a positive integer, got {value!r}")
        if decoder_width is not None and (not isinstance(decoder_width, int) or decoder_width < 1):
            raise ValueError(f"decoder_width must be None or a positive integer, got {decoder_width!r}")
        if radial_activation not in RADIAL_ACTIVATIONS:
            raise ValueError(f"unknown radial_activation {radial_activation!r}; choose one of "
                             f"{', '.join(RADIAL_ACTIVATIONS)}")
        if head not in HEADS:
            raise ValueError(f"unknown head {head!r}; choose one of {', '.join(HEADS)}")
        if head == "offsets":
            if in_channels < XYZ_SLICE.stop:
                raise ValueError(f"the offsets head reads the xyz input channels {XYZ_SLICE.start}-{XYZ_SLICE.stop - 1}; "
                                 f"in_channels is {in_channels}")
            if diameters_mm is None or len(diameters_mm) != n_objects or not all(float(d) > 0 for d in diameters_mm):
                raise ValueError(f"the offsets head needs diameters_mm, one positive value per object ({n_objects}), "
                                 f"got {diameters_mm!r}")
        self.head_kind = head
        self.diameters_mm = None if diameters_mm is None else [float(d) for d in diameters_mm]
        self.register_buffer("_diam_dm", torch.tensor(self.diameters_mm or [1.0] * n_objects) / 100.0,
                             persistent=False)
        self.n_keypoints = n_keypoints
        self.backbone = backbone
        self.n_objects = n_objects
        self.in_channels = in_channels
        self.decoder_width = decoder_width
        self.radial_activation = radial_activation

        c_stem, c1, c2, c3, c4 = _skip_channels(backbone)
        c_in = _input_block_width(backbone)
        if decoder_width is None:
            widths = (c3, c2, c1, c_stem, c_in)
        else:
            w = decoder_width
            widths = (8 * w, 4 * w, 2 * w, w, w)
        self.decoder_widths = widths

        self.encoder = _make_encoder(backbone, in_channels)
        self.input_block = _conv_bn_relu(in_channels, c_in)
        skips = (c3, c2, c1, c_stem, c_in)
        blocks, c_prev = [], c4
        for c_skip, c_out in zip(skips, widths):
            blocks.append(UpBlock(c_prev, c_skip, c_out))
            c_prev = c_out
        self.decoder = nn.ModuleList(blocks)
        self.radial_channels = n_keypoints * (3 if head == "offsets" else 1)
        self.group_channels = self.radial_channels + 3
        self.head = nn.Conv2d(c_prev, n_objects * self.group_channels, kernel_size=1)
        self._init_head()
        if pretrained is not None:
            load_pretrained_backbone(self, pretrained)

    def _init_head(self) -> None:
        nn.init.normal_(self.head.weight, std=0.01)
        bias = torch.zeros(self.n_objects, self.group_channels)
        if self.radial_activation == "relu" and self.head_kind == "radial":
            bias[:, : self.n_keypoints] = RELU_RADIAL_BIAS_DM
        bias[:, self.radial_channels:] = 0.5  # NOCS start at the box centre
        with torch.no_grad():
            self.head.bias.copy_(bias.reshape(-1))

    def features(self, x: torch.Tensor) -> torch.Tensor:
        """Decoder output before the head: (B, in_channels, H, W) -> (B, decoder_widths[-1], H, W)."""
        self._check_input(x)
        e = self.encoder
        s1 = self.input_block(x)
        s2 = e.relu(e.bn1(e.conv1(x)))
        s4 = e.layer1(e.maxpool(s2))
        s8 = e.layer2(s4)
        s16 = e.layer3(s8)
        y = e.layer4(s16)
        for block, skip in zip(self.decoder, (s16, s8, s4, s2, s1)):
            y = block(y, skip)
        return y

    def head_all(self, x: torch.Tensor) -> torch.Tensor:
        """Raw head output for every object: (B, in_channels, H, W) -> (B, n_objects, group_channels, H, W)
        (``group_channels`` = N_k + 3, or 3 N_k + 3 with the offsets head).

        No activation is applied (``forward`` applies it to the selected group). The head runs in
        float32 under any autocast: the radial maps are decimetres wanted to a fraction of a mm,
        and bfloat16's 8-bit mantissa would round 1.5 dm to 1.2 mm.
        """
        f = self.features(x)
        with torch.autocast(f.device.type, enabled=False):
            y = self.head(f.float())
        b, _, h, w = y.shape
        return y.view(b, self.n_objects, self.group_channels, h, w)

    def forward(self, x: torch.Tensor, obj_index: torch.Tensor | None = None) -> dict[str, torch.Tensor]:
        """x: (B, in_channels, H, W) -> {"radial": (B, N_k, H, W) dm >= 0, "nocs": (B, 3, H, W)}.

        obj_index: (B,) long in [0, n_objects); required when n_objects > 1, optional otherwise.
        """
        y = self.head_all(x)
        b = y.shape[0]
        if obj_index is None:
            if self.n_objects > 1:
                raise ValueError(f"this network has {self.n_objects} objects: forward needs obj_index (B,)")
            g = y[:, 0]
        else:
            obj_index = torch.as_tensor(obj_index, device=y.device)
            if obj_index.shape != (b,) or obj_index.dtype not in (torch.int64, torch.int32):
                raise ValueError(f"obj_index must be an integer tensor of shape ({b},), got "
                                 f"{tuple(obj_index.shape)} {obj_index.dtype}")
            if not torch.jit.is_tracing() and b > 0 and (int(obj_index.min()) < 0
                                                        or int(obj_index.max()) >= self.n_objects):
                raise ValueError(f"obj_index values must lie in [0, {self.n_objects}), got "
                                 f"{obj_index.tolist()}")
            g = y[torch.arange(b, device=y.device), obj_index.long()]
        nocs = g[:, self.radial_channels:]
        if self.head_kind == "offsets":
            oi = torch.zeros(b, dtype=torch.long, device=y.device) if obj_index is None else obj_index.long()
            h, w = g.shape[-2:]
            kp = g[:, : self.radial_channels].reshape(b, self.n_keypoints, 3, h, w)
            d = x[:, XYZ_SLICE].unsqueeze(1) - kp
            radial = torch.sqrt((d * d).sum(dim=2) + 1e-12) * self._diam_dm[oi].view(b, 1, 1, 1)
            return {"radial": radial, "nocs": nocs}
        radial = g[:, : self.n_keypoints]
        radial = F.softplus(radial) if self.radial_activation == "softplus" else F.relu(radial)
        return {"radial": radial, "nocs": nocs}

    def _check_input(self, x: torch.Tensor) -> None:
        if x.ndim != 4 or x.shape[1] != self.in_channels:
            raise ValueError(f"input must be (B, {self.in_channels}, H, W), got {tuple(x.shape)}")
        h, w = x.shape[-2:]
        if h % STRIDE or w % STRIDE or h == 0 or w == 0:
            raise ValueError(f"input height and width must be positive multiples of {STRIDE}, "
                             f"got {h}x{w}")


def load_pretrained_backbone(model: RadialNet, path: str | Path) -> None:
    """Load a torchvision ResNet ``state_dict`` file into ``model.encoder``, in place.

    The file holds the ``state_dict`` of a torchvision ResNet of ``model.backbone``'s kind (also
    accepted: a dict with that under ``"state_dict"``). ``fc.*`` is ignored. conv1's RGB filters
    (64, 3, 7, 7) are copied into input channels 0-2 and every further channel (depth) gets their
    mean over the RGB channels. Raises ``PretrainedWeightsError`` naming the file when it is
    missing, unreadable or its keys or shapes do not fit.
    """
    path = Path(path)
    try:
        pretrained_check(model.backbone)
    except ValueError as exc:
        raise PretrainedWeightsError(f"{path}: {exc}") from None
    if not path.is_file():
        raise PretrainedWeightsError(f"{path}: pretrained-weights file not found")
    try:
        state = torch.load(path, map_location="cpu", weights_only=True)
    except Exception as exc:  # noqa: BLE001 - any failure to unpickle is the file's fault
        raise PretrainedWeightsError(f"{path}: not a readable torch state_dict ({exc})") from exc
    if isinstance(state, dict) and isinstance(state.get("state_dict"), dict):
        state = state["state_dict"]
    if not isinstance(state, dict) or not all(isinstance(v, torch.Tensor) for v in state.values()):
        raise PretrainedWeightsError(f"{path}: expected a state_dict (a dict of name -> tensor)")
    state = {k: v for k, v in state.items() if not k.startswith("fc.")}
    w = state.get("conv1.weight")
    if w is None or w.ndim != 4 or tuple(w.shape[2:]) != (7, 7) or w.shape[:2] != (64, 3):
        got = None if w is None else tuple(w.shape)
        raise PretrainedWeightsError(f"{path}: expected 'conv1.weight' of shape (64, 3, 7, 7) as in a "
                                     f"torchvision {model.backbone}, got {got}")
    cin = model.in_channels
    adapted = w.mean(dim=1, keepdim=True).repeat(1, cin, 1, 1)
    n_rgb = min(3, cin)
    adapted[:, :n_rgb] = w[:, :n_rgb]
    state["conv1.weight"] = adapted
    own = model.encoder.state_dict()
    missing = sorted(set(own) - set(state))
    unexpected = sorted(set(state) - set(own))
    if missing or unexpected:
        raise PretrainedWeightsError(
            f"{path}: keys do not fit a torchvision {model.backbone}: {len(missing)} missing "
            f"(e.g. {missing[:3]}), {len(unexpected)} unexpected (e.g. {unexpected[:3]})")
    bad = [(k, tuple(v.shape), tuple(own[k].shape)) for k, v in state.items() if v.shape != own[k].shape]
    if bad:
        k, got, want = bad[0]
        raise PretrainedWeightsError(f"{path}: {len(bad)} tensors have the wrong shape for a torchvision "
                                     f"{model.backbone}, e.g. {k!r}: {got}, expected {want}")
    model.encoder.load_state_dict(state, strict=True)


def count_parameters(model: nn.Module, trainable_only: bool = False) -> int:
    """Number of parameters (elements) of ``model``; BatchNorm running statistics are not counted."""
    return sum(p.numel() for p in model.parameters() if p.requires_grad or not trainable_only)


_CONFIG_KEYS = ("n_keypoints", "backbone", "n_objects", "in_channels", "decoder_width", "radial_activation", "head",
                "diameters_mm")


def network_config(model: RadialNet) -> dict[str, Any]:
    """The constructor arguments that rebuild ``model``'s architecture (JSON-serialisable).

    ``pretrained`` is not stored: a checkpoint carries the weights themselves.
    """
    names = {"head": "head_kind"}
    cfg = {k: getattr(model, names.get(k, k)) for k in _CONFIG_KEYS}
    if cfg["head"] == "radial":      # the paper's head: the configuration of networks before the option
        del cfg["head"], cfg["diameters_mm"]
    return cfg


def build_network(config: dict[str, Any]) -> RadialNet:
    """A ``RadialNet`` from a config dict (keys as ``network_config``; ``n_keypoints`` required,
    ``pretrained`` optional). Unknown keys raise ``ValueError``."""
    allowed = set(_CONFIG_KEYS) | {"pretrained"}
    unknown = sorted(set(config) - allowed)
    if unknown:
        raise ValueError(f"unknown network config keys {unknown}; allowed: {sorted(allowed)}")
    if "n_keypoints" not in config:
        raise ValueError("network config needs 'n_keypoints'")
    return RadialNet(**config)
