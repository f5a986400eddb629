"""Paths of the BOP layout.

::

    ROOT/DATASET/camera.json (or camera_TYPE.json: T-LESS, HB, YCB-V; see dataset_camera_path)
    ROOT/DATASET/models/obj_OBJID.ply, models_info.json       (OBJID six digits, mm)
    ROOT/DATASET/SPLIT/SCENEID/scene_camera.json, scene_gt.json, scene_gt_info.json
    ROOT/DATASET/SPLIT/SCENEID/rgb/IMID.png (or rgb/IMID.jpg, gray/IMID.tif), depth/IMID.png
    ROOT/DATASET/SPLIT/SCENEID/mask/IMID_GTID.png, mask_visib/IMID_GTID.png
    ROOT/DATASET/test_targets_bop19.json (or test_targets_bop24.json: dltpose.bop.targets)

and the project's additions beside BOP's files: ``SPLIT/SCENEID/gt/IMID.exr`` (exact per-pixel
ground truth, :mod:`dltpose.bop.gt_exr`), ``SPLIT/SCENEID/scene_gt_coco.json`` and
``DATASET/keypoints/obj_OBJID.json`` (the keypoints the radial channels refer to, mm).

A complete scene (:func:`scene_is_complete`, the one definition every reader and the generator use):
the project's writer puts ``SCENEID/.incomplete`` in a scene folder before its first file and
``SCENEID/.complete`` after its last one (then removes ``.incomplete``); a scene folder is complete
when it holds ``.complete``, or when it holds neither marker and has ``scene_gt_info.json`` (a
scene the writer did not make, such as an official BOP split's, complete as published).
"""
from __future__ import annotations

import os
import re
from pathlib import Path

BOP_PATH_ENV = "BOP_PATH"
_OBJ_RE = re.compile(r"^obj_(\d{6})\.ply$")
_SCENE_RE = re.compile(r"^\d{6}$")


def bop_root(bop_path: str | Path | None = None) -> Path | None:
    """The BOP root from ``--bop-path``, else the ``BOP_PATH`` environment variable, else None."""
    p = bop_path if bop_path not in (None, "") else os.environ.get(BOP_PATH_ENV) or None
    return Path(p).expanduser() if p else None


def model_filename(obj_id: int) -> str:
    return f"obj_{int(obj_id):06d}.ply"


def model_path(models_dir: str | Path, obj_id: int) -> Path:
    return Path(models_dir) / model_filename(obj_id)


def models_info_path(models_dir: str | Path) -> Path:
    """``models_info.json`` of a models folder."""
    return Path(models_dir) / "models_info.json"


def model_ids(models_dir: str | Path) -> list[int]:
    """Object ids of the ``obj_OBJID.ply`` files in a folder, sorted."""
    d = Path(models_dir)
    if not d.is_dir():
        return []
    return sorted(int(m.group(1)) for f in d.iterdir() if (m := _OBJ_RE.match(f.name)))


def keypoints_dir(dataset_dir: str | Path) -> Path:
    """``DATASET/keypoints``: the keypoint files of a generated dataset."""
    return Path(dataset_dir) / "keypoints"


def keypoints_path(keypoints_folder: str | Path, obj_id: int) -> Path:
    """``obj_OBJID.json`` in a keypoints folder (:func:`keypoints_dir`, or one given by the user)."""
    return Path(keypoints_folder) / f"obj_{int(obj_id):06d}.json"


def scene_dir(split_dir: str | Path, scene_id: int) -> Path:
    return Path(split_dir) / f"{int(scene_id):06d}"


def scene_ids(split_dir: str | Path) -> list[int]:
    """Scene ids present in a split folder (six-digit sub-folders), sorted, complete or not."""
    d = Path(split_dir)
    if not d.is_dir():
        return []
    return sorted(int(f.name) for f in d.iterdir() if f.is_dir() and _SCENE_RE.match(f.name))


#: The writer's markers in a scene folder (see the module docstring).
SCENE_COMPLETE = ".complete"
SCENE_IN_PROGRESS = ".incomplete"


def scene_is_complete(scene: str | Path) -> bool:
    """True when a scene folder is complete: it holds ``.complete``, or neither marker and a
    ``scene_gt_info.json`` (a scene the project's writer did not make)."""
    d = Path(scene)
    if (d / SCENE_COMPLETE).is_file():
        return True
    return not (d / SCENE_IN_PROGRESS).exists() and scene_gt_info_path(d).is_file()


def complete_scene_ids(split_dir: str | Path) -> list[int]:
    """The ids of a split folder's complete scenes (:func:`scene_is_complete`), sorted."""
    return [s for s in scene_ids(split_dir) if scene_is_complete(scene_dir(split_dir, s))]


def rgb_path(scene: str | Path, im_id: int, ext: str = ".png") -> Path:
    return Path(scene) / "rgb" / f"{int(im_id):06d}{ext}"


#: Where a frame's image may be, in the order looked for: ``rgb/IMID.png`` (BOP's real test sets and
#: this project's data), ``rgb/IMID.jpg`` (BOP's train_pbr), ``gray/IMID.tif`` (ITODD).
IMAGE_CANDIDATES = (("rgb", ".png"), ("rgb", ".jpg"), ("gray", ".tif"))


def image_path(scene: str | Path, im_id: int) -> Path:
    """The image file of frame ``im_id`` of a scene folder: the first of :data:`IMAGE_CANDIDATES`
    that exists; when none does, ``rgb/IMID.png`` (whose reader then says it is missing, and
    :func:`missing_image_message` what was looked for)."""
    for folder, ext in IMAGE_CANDIDATES:
        p = Path(scene) / folder / f"{int(im_id):06d}{ext}"
        if p.is_file():
            return p
    return rgb_path(scene, im_id)


def missing_image_message() -> str:
    """The words for a frame that has none of :data:`IMAGE_CANDIDATES`."""
    return "file not found (nor " + ", ".join(f"{f}/IMID{e}" for f, e in IMAGE_CANDIDATES[1:]) + ")"


#: The camera type of a dataset's test split where the split name does not say it (BOP's own
#: per-dataset settings: YCB-V's test images come from its "uw" camera).
DEFAULT_CAMERA_TYPE = {"ycbv": "uw", "tless": "primesense", "hb": "primesense"}


def dataset_camera_path(dataset_dir: str | Path, split: str | None = None) -> Path | None:
    """A dataset's sensor file: ``camera.json``; else ``camera_TYPE.json`` with TYPE the split
    name's suffix (``test_primesense`` -> primesense) or the dataset's default type
    (:data:`DEFAULT_CAMERA_TYPE`); else the only ``camera_*.json``; else None."""
    d = Path(dataset_dir)
    if (d / "camera.json").is_file():
        return d / "camera.json"
    types = []
    if split and "_" in split:
        types.append(split.split("_", 1)[1])
    if d.name in DEFAULT_CAMERA_TYPE:
        types.append(DEFAULT_CAMERA_TYPE[d.name])
    for t in types:
        if (d / f"camera_{t}.json").is_file():
            return d / f"camera_{t}.json"
    found = sorted(d.glob("camera_*.json"))
    return found[0] if len(found) == 1 else None


def depth_path(scene: str | Path, im_id: int) -> Path:
    return Path(scene) / "depth" / f"{int(im_id):06d}.png"


def mask_path(scene: str | Path, im_id: int, gt_id: int, visib: bool = False) -> Path:
    """``mask/IMID_GTID.png`` (full silhouette) or ``mask_visib/IMID_GTID.png`` (visible part)."""
    return Path(scene) / ("mask_visib" if visib else "mask") / f"{int(im_id):06d}_{int(gt_id):06d}.png"


def scene_camera_path(scene: str | Path) -> Path:
    return Path(scene) / "scene_camera.json"


def scene_gt_path(scene: str | Path) -> Path:
    return Path(scene) / "scene_gt.json"


def scene_gt_info_path(scene: str | Path) -> Path:
    return Path(scene) / "scene_gt_info.json"


def gt_exr_path(scene: str | Path, im_id: int) -> Path:
    """The per-frame ground-truth EXR (see :mod:`dltpose.bop.gt_exr`)."""
    return Path(scene) / "gt" / f"{int(im_id):06d}.exr"


def scene_gt_coco_path(scene: str | Path) -> Path:
    return Path(scene) / "scene_gt_coco.json"
