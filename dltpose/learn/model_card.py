"""``model.json``: the model card of one trained radial-map network (``RUN/models/NAME/``).

Training writes it when it starts; inference, the report and the benchmarks read it. It says what
inference needs without the checkpoint: the network's configuration, the crop size and padding,
the input encoding (``input``; cards without it are ``"minmax"``),
and per object its keypoints (mm, object frame), symmetric pairs, whether it is symmetric and its
diameter (mm). The training configuration and scene split are recorded for the report.

Written as indented JSON with the fields in the order of :class:`ModelCard` (same card, same
bytes). Reading checks every field that inference uses and names the file and the field when one
is missing or malformed.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any

import numpy as np

from dltpose.bop.fields import as_float, as_int, as_int_key, require
from dltpose.bop.fileio import load_json, write_text_atomic
from dltpose.errors import BopFormatError
from dltpose.learn.inputs import INPUT_MODES, LEGACY_INPUT

KIND = "dltpose-radialnet"


@dataclass
class ObjectCard:
    """What the network knows of one object: keypoints (N_k, 3) mm in the object frame, the
    keypoint index pairs swapped by its symmetry, whether it is symmetric, its diameter (mm)."""
    keypoints_mm: np.ndarray
    pairs: list[tuple[int, int]]
    symmetric: bool
    diameter_mm: float


@dataclass
class ModelCard:
    name: str
    dataset: str
    obj_ids: list[int]
    network: dict[str, Any]              # :func:`dltpose.learn.network.network_config`
    crop_size: int                       # network input side, px
    pad: float                           # crop box = mask box grown by this fraction
    objects: dict[int, ObjectCard]
    parameters: int = 0
    train_scenes: list[int] = field(default_factory=list)
    val_scenes: list[int] = field(default_factory=list)
    config: dict[str, Any] = field(default_factory=dict)   # the training configuration
    input: str = LEGACY_INPUT            # the input encoding (:mod:`dltpose.learn.inputs`)
    kind: str = KIND

    def to_json(self) -> dict[str, Any]:
        return {"kind": self.kind, "name": self.name, "dataset": self.dataset, "obj_ids": list(self.obj_ids),
                "network": self.network, "crop_size": self.crop_size, "pad": self.pad, "input": self.input,
                "objects": {str(o): {"keypoints_mm": np.asarray(c.keypoints_mm, dtype=np.float64).tolist(),
                                     "pairs": [list(p) for p in c.pairs], "symmetric": bool(c.symmetric),
                                     "diameter_mm": float(c.diameter_mm)}
                            for o, c in self.objects.items()},
                "parameters": self.parameters, "train_scenes": list(self.train_scenes),
                "val_scenes": list(self.val_scenes), "config": self.config}

    def save(self, path: str | Path) -> None:
        write_text_atomic(Path(path), json.dumps(self.to_json(), indent=1) + "\n")

    @classmethod
    def load(cls, path: str | Path) -> ModelCard:
        path = Path(path)
        d = load_json(path)
        kind = require(d, "kind", path, "")
        if kind != KIND:
            raise BopFormatError(path, "'kind'", f"expected {KIND!r}, got {kind!r}: not a DLTPose model card")
        obj_ids = require(d, "obj_ids", path, "")
        if not isinstance(obj_ids, list) or not obj_ids:
            raise BopFormatError(path, "'obj_ids'", f"expected a non-empty list of object ids, got {obj_ids!r}")
        obj_ids = [as_int(o, path, "'obj_ids'", minimum=1) for o in obj_ids]
        network = require(d, "network", path, "")
        if not isinstance(network, dict):
            raise BopFormatError(path, "'network'", "expected an object {...} (the network configuration)")
        objs = require(d, "objects", path, "")
        if not isinstance(objs, dict):
            raise BopFormatError(path, "'objects'", "expected an object mapping object ids to entries")
        objects: dict[int, ObjectCard] = {}
        for k, v in objs.items():
            o = as_int_key(k, path, "object")
            where = f"object {o}"
            kp = require(v, "keypoints_mm", path, where)
            try:
                kp = np.asarray(kp, dtype=np.float64)
            except (TypeError, ValueError):
                kp = np.zeros((0,))
            if kp.ndim != 2 or kp.shape[1] != 3 or len(kp) < 4 or not np.isfinite(kp).all():
                raise BopFormatError(path, f"{where}, 'keypoints_mm'", "expected N >= 4 finite 3D points (mm)")
            try:
                pairs = [(int(a), int(b)) for a, b in v.get("pairs", [])]
            except (TypeError, ValueError):
                raise BopFormatError(path, f"{where}, 'pairs'", "expected a list of keypoint index pairs") from None
            objects[o] = ObjectCard(kp, pairs, bool(v.get("symmetric", False)),
                                    as_float(require(v, "diameter_mm", path, where), path, f"{where}, 'diameter_mm'",
                                             positive=True))
        mode = d.get("input", LEGACY_INPUT)
        if mode not in INPUT_MODES:
            raise BopFormatError(path, "'input'", f"unknown input encoding {mode!r}; known: {', '.join(INPUT_MODES)}")
        if isinstance(network.get("in_channels"), int) and network["in_channels"] != INPUT_MODES[mode]:
            raise BopFormatError(path, "'network', 'in_channels'", f"{network['in_channels']}, but the input "
                                 f"{mode!r} has {INPUT_MODES[mode]} channels")
        missing = [o for o in obj_ids if o not in objects]
        if missing:
            raise BopFormatError(path, "'objects'", f"no entry for object {missing[0]} of 'obj_ids'")
        return cls(name=str(require(d, "name", path, "")), dataset=str(require(d, "dataset", path, "")),
                   obj_ids=obj_ids, network=network,
                   crop_size=as_int(require(d, "crop_size", path, ""), path, "'crop_size'", minimum=1),
                   pad=as_float(require(d, "pad", path, ""), path, "'pad'"), objects=objects,
                   parameters=int(d.get("parameters", 0)), train_scenes=list(d.get("train_scenes", [])),
                   val_scenes=list(d.get("val_scenes", [])), config=dict(d.get("config", {})), input=mode, kind=kind)
