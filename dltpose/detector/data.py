"""Training data for the detector: the ``scene_gt_coco.json`` files (the generator's, or BOP's
own) as torchvision detection samples; a scene without one is read from its ``mask_visib``
masks, ``scene_gt.json`` and ``scene_gt_info.json`` instead.

Layout read (BOP)::

    DATASET_DIR/SPLIT/SCENE_ID/rgb/IMID.png or .jpg
    DATASET_DIR/SPLIT/SCENE_ID/scene_gt_coco.json       images, annotations (RLE), categories
    DATASET_DIR/SPLIT/SCENE_ID/scene_gt.json, scene_gt_info.json

A sample is ``(image, target)``: ``image`` a float32 tensor (3, H, W) in [0, 1]; ``target`` a dict
with ``boxes`` (N, 4) float32 ``[x1, y1, x2, y2]`` px, ``labels`` (N,) int64 class indices
1..n_classes (0 is torchvision's background), ``masks`` (N, H, W) uint8 (1 inside), ``gt_ids``
(N,) int64 (index into the image's ``scene_gt.json`` list), and ints ``image_id``
(``scene_id * 1_000_000 + im_id``), ``scene_id``, ``im_id``.

Conventions:

* **Classes.** The object ids are sorted and numbered from 1: ``obj_ids[k]`` is class ``k + 1``
  (:func:`class_labels`).
* **Boxes** are the visible mask's box with pixel *edges* as coordinates: a mask whose pixels
  span columns ``c0..c1`` and rows ``r0..r1`` (inclusive) has the box ``[c0, r0, c1 + 1, r1 + 1]``,
  i.e. COCO's ``[x, y, w, h]`` becomes ``[x, y, x + w, y + h]``. A one-pixel mask has a 1 x 1 box.
  Boxes are computed from the decoded mask, so they agree with the mask after augmentation.
* **Which annotations.** Those with ``ignore`` true or a ``visib_fract`` below ``min_visib`` are
  dropped, and so are images left without annotations. ``visib_fract`` comes from
  ``scene_gt_info.json``: the COCO file lists, per image, one annotation for each instance with
  visible pixels, in ``scene_gt.json`` order (as the generator and the BOP toolkit write it);
  the pairing is checked against the object ids of ``scene_gt.json``.
* **Augmentation** (``augment=True``) draws from ``numpy.random.default_rng([seed, epoch,
  index])``, so a sample depends only on the seed, the epoch (:meth:`CocoDetectionDataset.set_epoch`)
  and its index, never on worker processes or the global generators: a horizontal flip
  (probability 0.5; masks and boxes flipped with the image) and colour jitter (brightness,
  contrast and saturation factors uniform in [1 - j, 1 + j], j = 0.2).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Sequence

import numpy as np
import torch
from tqdm import tqdm

from dltpose.bop import layout
from dltpose.bop.coco import counts_from_string, rle_decode
from dltpose.bop.fileio import load_json
from dltpose.bop.images import read_mask, read_rgb
from dltpose.bop.scene_gt import load_scene_gt, load_scene_gt_info
from dltpose.errors import BopFormatError, DatasetNotFoundError

IMAGE_ID_STRIDE = 1_000_000     # image_id = scene_id * IMAGE_ID_STRIDE + im_id
JITTER = 0.2                    # colour jitter: factors uniform in [1 - JITTER, 1 + JITTER]
FLIP_PROB = 0.5


def class_labels(obj_ids: Sequence[int]) -> dict[int, int]:
    """``{obj_id: class index}`` with the sorted object ids numbered 1..n (0 is the background)."""
    ids = sorted({int(i) for i in obj_ids})
    return {obj_id: k + 1 for k, obj_id in enumerate(ids)}


# ----------------------------------------------------------------------------------------------
# RLE


def check_segmentation(seg: Any, height: int, width: int, path: Path, where: str) -> None:
    """Check that ``seg`` is a COCO RLE of an image of ``height`` x ``width`` px (cheap: the
    counts are not decoded); raise :class:`BopFormatError` otherwise."""
    fld = f"{where}, 'segmentation'"
    if not isinstance(seg, dict) or "counts" not in seg or "size" not in seg:
        raise BopFormatError(path, fld, "expected a COCO RLE {'size': [h, w], 'counts': ...} "
                                        "(polygon segmentations are not supported)")
    size = seg["size"]
    if not isinstance(size, list) or size != [height, width]:
        raise BopFormatError(path, f"{fld}, 'size'", f"expected [{height}, {width}] (the image's height, width), "
                                                     f"got {size!r}")
    if not isinstance(seg["counts"], (list, str)):
        raise BopFormatError(path, f"{fld}, 'counts'", f"expected a list of run lengths or a compressed string, "
                                                       f"got {type(seg['counts']).__name__}")


def decode_segmentation(seg: Any, height: int, width: int, path: Path, where: str) -> np.ndarray:
    """(H, W) bool mask of a COCO RLE segmentation (``counts`` a list or a compressed string).
    Anything else, or a size other than ``[height, width]``, raises :class:`BopFormatError`."""
    check_segmentation(seg, height, width, path, where)
    fld = f"{where}, 'segmentation'"
    counts = seg["counts"]
    if isinstance(counts, str):
        try:
            counts = counts_from_string(counts)
        except ValueError as exc:
            raise BopFormatError(path, f"{fld}, 'counts'", str(exc)) from None
    if not isinstance(counts, list) or any(isinstance(c, bool) or not isinstance(c, int) or c < 0 for c in counts):
        raise BopFormatError(path, f"{fld}, 'counts'", "expected non-negative integer run lengths")
    if sum(counts) != height * width:
        raise BopFormatError(path, f"{fld}, 'counts'", f"run lengths sum to {sum(counts)}, expected "
                                                       f"{height} x {width} = {height * width}")
    return rle_decode({"size": [height, width], "counts": counts})


def mask_box_xyxy(mask: np.ndarray) -> np.ndarray:
    """(4,) float32 ``[x1, y1, x2, y2]`` of an (H, W) mask, edges convention (see module doc)."""
    cols = np.flatnonzero(mask.any(axis=0))
    rows = np.flatnonzero(mask.any(axis=1))
    if len(cols) == 0:
        raise ValueError("the box of an empty mask is undefined")
    return np.array([cols[0], rows[0], cols[-1] + 1, rows[-1] + 1], dtype=np.float32)


# ----------------------------------------------------------------------------------------------
# Index of the split


@dataclass
class _Ann:
    obj_id: int
    gt_id: int
    segmentation: Any            # a COCO RLE, or the path of a mask_visib PNG
    where: str                   # "annotations[k]" for error messages


@dataclass
class _Item:
    scene_id: int
    im_id: int
    rgb: Path
    width: int
    height: int
    coco_path: Path
    anns: list[_Ann] = field(default_factory=list)


def _int(v: Any, path: Path, fld: str) -> int:
    if isinstance(v, bool) or not isinstance(v, (int, float)) or (isinstance(v, float) and not v.is_integer()):
        raise BopFormatError(path, fld, f"expected an integer, got {v!r}")
    return int(v)


def _list(d: dict, key: str, path: Path) -> list:
    if key not in d:
        raise BopFormatError(path, f"'{key}'", "missing field")
    if not isinstance(d[key], list):
        raise BopFormatError(path, f"'{key}'", f"expected a list, got {type(d[key]).__name__}")
    return d[key]


def _get(e: Any, key: str, path: Path, where: str) -> Any:
    if not isinstance(e, dict):
        raise BopFormatError(path, where, f"expected an object, got {type(e).__name__}")
    if key not in e:
        raise BopFormatError(path, f"{where}, '{key}'", "missing field")
    return e[key]


def _scene_items_from_masks(scene: Path, scene_id: int, obj_ids: set[int] | None, min_visib: float
                            ) -> tuple[list[_Item], set[int]]:
    """:func:`_scene_items` for a scene without ``scene_gt_coco.json``: one annotation per
    instance with visible pixels from ``scene_gt.json`` and ``scene_gt_info.json``, its mask the
    ``mask_visib/IMID_GTID.png`` file (read when the sample is), image size from the image's header."""
    from dltpose.bop.integrity import check_image

    info_path = layout.scene_gt_info_path(scene)
    gt, info = load_scene_gt(layout.scene_gt_path(scene)), load_scene_gt_info(info_path)
    items, categories = [], set()
    for im_id in sorted(gt):
        if im_id not in info or len(info[im_id]) != len(gt[im_id]):
            raise BopFormatError(info_path, f"image {im_id}", f"does not list the {len(gt[im_id])} instances of "
                                                              f"scene_gt.json")
        categories |= {p.obj_id for p in gt[im_id]}
        image = layout.image_path(scene, im_id)
        anns = [_Ann(p.obj_id, g, layout.mask_path(scene, im_id, g, visib=True), f"mask_visib of GT {g}")
                for g, (p, i) in enumerate(zip(gt[im_id], info[im_id]))
                if i.px_count_visib > 0 and i.visib_fract >= min_visib and (obj_ids is None or p.obj_id in obj_ids)]
        if not anns:
            continue
        if not image.is_file():
            raise BopFormatError(image, None, layout.missing_image_message())
        size = check_image(image)
        if size is None:                 # a TIFF: its size from the pixels
            h, w = read_rgb(image).shape[:2]
        else:
            w, h = size
        items.append(_Item(scene_id, im_id, image, int(w), int(h), info_path, anns))
    return items, categories


def _scene_items(scene: Path, scene_id: int, obj_ids: set[int] | None, min_visib: float
                 ) -> tuple[list[_Item], set[int]]:
    """The images of one scene with their kept annotations, and the scene's category ids (from
    the masks when the scene has no ``scene_gt_coco.json``, :func:`_scene_items_from_masks`)."""
    coco_path = layout.scene_gt_coco_path(scene)
    if not coco_path.is_file():
        return _scene_items_from_masks(scene, scene_id, obj_ids, min_visib)
    coco = load_json(coco_path)
    if not isinstance(coco, dict):
        raise BopFormatError(coco_path, None, f"expected a COCO object {{...}}, got {type(coco).__name__}")
    categories = {_int(_get(c, "id", coco_path, f"categories[{k}]"), coco_path, f"categories[{k}], 'id'")
                  for k, c in enumerate(_list(coco, "categories", coco_path))}
    info_path = layout.scene_gt_info_path(scene)
    gt, info = load_scene_gt(layout.scene_gt_path(scene)), load_scene_gt_info(info_path)

    items: dict[int, _Item] = {}
    for k, im in enumerate(_list(coco, "images", coco_path)):
        where = f"images[{k}]"
        im_id = _int(_get(im, "id", coco_path, where), coco_path, f"{where}, 'id'")
        name = _get(im, "file_name", coco_path, where)
        if not isinstance(name, str):
            raise BopFormatError(coco_path, f"{where}, 'file_name'", f"expected a path string, got {name!r}")
        w = _int(_get(im, "width", coco_path, where), coco_path, f"{where}, 'width'")
        h = _int(_get(im, "height", coco_path, where), coco_path, f"{where}, 'height'")
        items[im_id] = _Item(scene_id, im_id, scene / name, w, h, coco_path)

    per_image: dict[int, list[tuple[int, dict]]] = {}
    for k, a in enumerate(_list(coco, "annotations", coco_path)):
        where = f"annotations[{k}]"
        im_id = _int(_get(a, "image_id", coco_path, where), coco_path, f"{where}, 'image_id'")
        if im_id not in items:
            raise BopFormatError(coco_path, f"{where}, 'image_id'", f"image {im_id} is not listed in 'images'")
        cat = _int(_get(a, "category_id", coco_path, where), coco_path, f"{where}, 'category_id'")
        if cat not in categories:
            raise BopFormatError(coco_path, f"{where}, 'category_id'", f"{cat} is not listed in 'categories'")
        check_segmentation(_get(a, "segmentation", coco_path, where), items[im_id].height, items[im_id].width,
                           coco_path, where)
        per_image.setdefault(im_id, []).append((k, a))

    for im_id, anns in per_image.items():
        if im_id not in gt or im_id not in info:
            raise BopFormatError(info_path, f"image {im_id}", "missing (the COCO file annotates it)")
        if len(gt[im_id]) != len(info[im_id]):
            raise BopFormatError(info_path, f"image {im_id}", f"{len(info[im_id])} instances, but scene_gt.json "
                                                              f"has {len(gt[im_id])}")
        visible = [g for g, i in enumerate(info[im_id]) if i.px_count_visib > 0]
        if len(visible) != len(anns):
            raise BopFormatError(coco_path, f"image {im_id}", f"{len(anns)} annotations, but scene_gt_info.json has "
                                                              f"{len(visible)} instances with visible pixels; "
                                                              "expected one annotation per visible instance, in "
                                                              "scene_gt.json order")
        for g, (k, a) in zip(visible, anns):
            where = f"annotations[{k}]"
            if a["category_id"] != gt[im_id][g].obj_id:
                raise BopFormatError(coco_path, f"{where}, 'category_id'",
                                     f"{a['category_id']}, but the matching scene_gt.json instance {g} of image "
                                     f"{im_id} is object {gt[im_id][g].obj_id}; annotations must follow "
                                     "scene_gt.json order")
            if bool(a.get("ignore", False)) or info[im_id][g].visib_fract < min_visib:
                continue
            if obj_ids is not None and a["category_id"] not in obj_ids:
                continue
            items[im_id].anns.append(_Ann(int(a["category_id"]), g, a["segmentation"], where))
    return [items[i] for i in sorted(items) if items[i].anns], categories


# ----------------------------------------------------------------------------------------------
# Augmentation


def _jitter(img: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """Brightness, contrast and saturation jitter of an (H, W, 3) float32 image in [0, 1]."""
    b, c, s = rng.uniform(1.0 - JITTER, 1.0 + JITTER, size=3)
    img = img * np.float32(b)
    grey = img @ np.array([0.299, 0.587, 0.114], dtype=np.float32)          # (H, W)
    img = (img - grey.mean()) * np.float32(c) + grey.mean()
    grey = img @ np.array([0.299, 0.587, 0.114], dtype=np.float32)
    img = grey[..., None] + (img - grey[..., None]) * np.float32(s)
    return np.clip(img, 0.0, 1.0).astype(np.float32)


def flip_boxes(boxes: np.ndarray, width: int) -> np.ndarray:
    """Boxes (N, 4) xyxy (edges convention) of a horizontally flipped image of ``width`` px."""
    out = boxes.copy()
    out[:, 0] = width - boxes[:, 2]
    out[:, 2] = width - boxes[:, 0]
    return out


# ----------------------------------------------------------------------------------------------
# Dataset


class CocoDetectionDataset(torch.utils.data.Dataset):
    """Instance masks of a BOP split as torchvision detection samples (see the module doc).

    ``dataset_dir`` is ``ROOT/DATASET``; ``obj_ids`` the objects to detect (default: every
    category of the chosen scenes' COCO files), which fixes the class indices; ``scene_ids`` a
    subset of the split's scenes (default all)."""

    def __init__(self, dataset_dir: str | Path, split: str, obj_ids: Sequence[int] | None = None,
                 scene_ids: Sequence[int] | None = None, min_visib: float = 0.1, augment: bool = False,
                 seed: int = 0):
        self.dataset_dir = Path(dataset_dir)
        self.split_dir = self.dataset_dir / split
        if not self.split_dir.is_dir():
            raise DatasetNotFoundError(f"{self.split_dir}: no such split folder (expected "
                                       "DATASET_DIR/SPLIT/SCENE_ID/scene_gt_coco.json)")
        present = layout.complete_scene_ids(self.split_dir)
        if scene_ids is None:
            scene_ids = present
        missing = sorted(set(int(s) for s in scene_ids) - set(present))
        if missing:
            raise DatasetNotFoundError(f"{self.split_dir}: scene(s) {missing} not found or incomplete "
                                       f"(complete: {present})")
        if not scene_ids:
            raise DatasetNotFoundError(f"{self.split_dir}: no complete scene folders (six-digit names) found")
        self.min_visib, self.augment, self.seed, self.epoch = float(min_visib), bool(augment), int(seed), 0
        wanted = None if obj_ids is None else {int(i) for i in obj_ids}
        items: list[_Item] = []
        categories: set[int] = set()
        ids = sorted(int(s) for s in scene_ids)
        for sid in tqdm(ids, desc=f"indexing {self.split_dir.name}", unit="scene", leave=False,
                        disable=len(ids) < 4):
            its, cats = _scene_items(layout.scene_dir(self.split_dir, sid), sid, wanted, self.min_visib)
            items += its
            categories |= cats
        self.obj_ids: list[int] = sorted(wanted if wanted is not None else categories)
        if not self.obj_ids:
            raise DatasetNotFoundError(f"{self.split_dir}: the COCO files list no categories")
        unknown = sorted(set(self.obj_ids) - categories)
        if unknown:
            raise DatasetNotFoundError(f"{self.split_dir}: object(s) {unknown} are not categories of the COCO "
                                       f"files (those are {sorted(categories)})")
        self.labels = class_labels(self.obj_ids)
        self.items = items
        if not items:
            raise DatasetNotFoundError(f"{self.split_dir}: no image has an annotation with visib_fract >= "
                                       f"{self.min_visib} of the objects {self.obj_ids}")

    def __len__(self) -> int:
        return len(self.items)

    def keys(self) -> list[tuple[int, int]]:
        """``(scene_id, im_id)`` of every sample, in index order."""
        return [(it.scene_id, it.im_id) for it in self.items]

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation draws of ``epoch`` (no effect without ``augment``)."""
        self.epoch = int(epoch)

    def __getitem__(self, index: int) -> tuple[torch.Tensor, dict[str, Any]]:
        it = self.items[index]
        rgb = read_rgb(it.rgb)
        if rgb.shape[:2] != (it.height, it.width):
            raise BopFormatError(it.coco_path, f"image {it.im_id}, 'width'/'height'",
                                 f"{it.width} x {it.height}, but {it.rgb} is {rgb.shape[1]} x {rgb.shape[0]}")
        masks = np.stack([read_mask(a.segmentation) if isinstance(a.segmentation, Path)
                          else decode_segmentation(a.segmentation, it.height, it.width, it.coco_path, a.where)
                          for a in it.anns])
        if masks.shape[1:] != (it.height, it.width):
            raise BopFormatError(it.anns[0].segmentation, None, f"{masks.shape[2]} x {masks.shape[1]} px, but the "
                                                                f"image {it.rgb} is {it.width} x {it.height}")
        for a, m in zip(it.anns, masks):
            if not m.any():
                raise BopFormatError(it.coco_path, f"{a.where}, 'segmentation'", "empty mask")
        img = rgb.astype(np.float32) / 255.0
        if self.augment:
            rng = np.random.default_rng([self.seed, self.epoch, index])
            if rng.random() < FLIP_PROB:
                img, masks = img[:, ::-1], masks[:, :, ::-1]
            img = _jitter(np.ascontiguousarray(img), rng)
        boxes = np.stack([mask_box_xyxy(m) for m in masks])
        target = {
            "boxes": torch.from_numpy(boxes),
            "labels": torch.tensor([self.labels[a.obj_id] for a in it.anns], dtype=torch.int64),
            "masks": torch.from_numpy(np.ascontiguousarray(masks).astype(np.uint8)),
            "gt_ids": torch.tensor([a.gt_id for a in it.anns], dtype=torch.int64),
            "image_id": it.scene_id * IMAGE_ID_STRIDE + it.im_id,
            "scene_id": it.scene_id,
            "im_id": it.im_id,
        }
        image = torch.from_numpy(np.ascontiguousarray(img.transpose(2, 0, 1)))
        return image, target


def collate(batch: list) -> tuple[list[torch.Tensor], list[dict[str, Any]]]:
    """DataLoader collate for detection: a list of images and a list of targets (sizes may differ)."""
    images, targets = zip(*batch)
    return list(images), list(targets)
