"""Training samples: one RGB-D crop per visible object instance of a BOP split, with dense targets.

Reads only the data contract: the BOP layout (``DIR/DATASET/SPLIT/SCENE_ID/{rgb, depth,
scene_gt.json, scene_gt_info.json, scene_camera.json}``, ``DIR/DATASET/models/models_info.json``,
``DIR/DATASET/keypoints/obj_OBJID.json``) and the per-frame ground-truth EXR
``SCENE/gt/IMID.exr`` (:mod:`dltpose.bop.gt_exr`).

Per instance with ``visib_fract >= min_visib`` (and at least one visible pixel), a sample is the
S x S nearest-neighbour crop (:mod:`dltpose.learn.crop`) of the square box around its visible mask:

* input side (augmentable, :mod:`dltpose.learn.augment`): RGB from ``rgb/IMID.png`` or ``.jpg`` and sensor-like
  depth from ``depth/IMID.png`` (quantised, mm), segmented by the object's visible mask (the
  EXR ``instance`` channel == gt_id + 1, which is what ``mask_visib/IMID_GTID.png`` holds);
* targets (never augmented): from the EXR, on ``target_mask`` = GT visible mask AND EXR depth
  > 0 AND the (augmented) input mask AND input depth > 0, the pixels whose prediction inference
  uses. ``radial`` in DECIMETRES (mm / 100), in the stored keypoint order.
* objects with symmetries (models_info ``symmetries_discrete`` and/or ``symmetries_continuous``):
  radial and NOCS targets come from the canonical symmetric pose of
  :func:`dltpose.geometry.canonical_pose.target_pose` (the one twin of the recorded pose that a
  fixed rule picks from the view), recomputed from the EXR depth. The recorded pose's maps depend
  on which twin was recorded, which no image shows; the canonical pose's are a function of the view.

Radial targets come from the EXR's ``radial.*`` channels when the dataset's keypoints are the
ones the EXR was written with (``DIR/DATASET/keypoints/obj_*.json``); with another
``keypoints_dir`` they are recomputed exactly from the EXR depth + instance + K + pose
(:mod:`dltpose.geometry.dense_maps`), so keypoints can change without re-rendering.

Reproducibility: augmentation uses ``np.random.default_rng([seed, epoch, index])``, independent
of DataLoader workers and order; call :meth:`InstanceDataset.set_epoch` before each epoch (with
``persistent_workers=False``, the default, so that workers see the new epoch). Decoding a frame
(the EXR mostly) is the slow part: a small per-process LRU keeps the last ``cache_frames`` frames,
and :class:`ImageGroupedSampler` yields indices grouped by image so that consecutive samples hit it.

Every crop of an instance reads one *window* of its frame: the native-resolution rectangle that
holds every box the augmenter's box jitter can give (the unaugmented box alone without
augmentation). A window holds the pixels that do not change from epoch to epoch: RGB, input
depth, the visible mask and the targets of the target pose (:class:`Window`). A crop is two
nearest-neighbour gathers from its window, so a dataset with a window store (``store_mb``) decodes
each frame and computes each instance's targets once, and returns the same bytes as one without.
"""
from __future__ import annotations

import sys
from collections import OrderedDict
from collections.abc import Sequence as SequenceABC
from dataclasses import dataclass
from pathlib import Path
from typing import Iterator, Sequence

import numpy as np
import torch
from torch.utils.data import Dataset, Sampler, default_collate

from dltpose.geometry import dense_maps as gtmaps
from dltpose.learn.augment import AugmentConfig, Augmenter
from dltpose.bop import layout
from dltpose.bop.camera import load_scene_camera
from dltpose.bop.gt_exr import GtFrame, read_gt_exr
from dltpose.bop.images import read_depth, read_rgb
from dltpose.bop.models_info import ModelInfo, load_models_info
from dltpose.bop.scene_gt import load_scene_gt, load_scene_gt_info
from dltpose.datasets.symmetry_check import check_symmetries
from dltpose.geometry.canonical_pose import SymmetryGroupError, symmetry_group, target_pose
from dltpose.learn.crop import CropInfo, backproject_points, crop_box, crop_indices, gather_crop
from dltpose.learn.inputs import LEGACY_INPUT, check_input_mode, encode_crops
from dltpose.errors import BopFormatError, DatasetNotFoundError, DltposeError
from dltpose.geometry.keypoints import load_keypoints

RADIAL_UNIT_MM = 100.0      # radial targets are mm / 100 = decimetres


# --- objects --------------------------------------------------------------------------------------

@dataclass
class ObjectSpec:
    """One object: ``keypoints`` (N_k, 3) mm in the object frame, ``pairs`` (the keypoint file's
    symmetric pairs, a record of how Algorithm 1 placed them; targets do not use them),
    ``symmetric`` (models_info lists symmetries), ``info``."""
    obj_id: int
    keypoints: np.ndarray
    pairs: list[tuple[int, int]]
    symmetric: bool
    info: ModelInfo

    def target_pose(self, R: np.ndarray, t_mm: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """The pose the dense targets are computed with
        (:func:`dltpose.geometry.canonical_pose.target_pose`). Model -> camera, mm."""
        return target_pose(self.info, R, t_mm)


def load_object_specs(dataset_dir: str | Path, obj_ids: Sequence[int] | None = None,
                      keypoints_dir: str | Path | None = None) -> dict[int, ObjectSpec]:
    """``{obj_id: ObjectSpec}`` (sorted) for ``obj_ids`` (None: every object of
    ``dataset_dir/models/models_info.json``), keypoints from ``keypoints_dir/obj_OBJID.json``
    (default ``dataset_dir/keypoints``). A missing object or keypoint file raises BopFormatError;
    a listed symmetry that does not map its model onto itself raises
    :class:`dltpose.datasets.symmetry_check.SymmetryMismatchError` (unless
    ``DLTPOSE_TRUST_SYMMETRIES`` is set)."""
    dataset_dir = Path(dataset_dir)
    info_path = layout.models_info_path(dataset_dir / "models")
    infos = load_models_info(info_path)
    kdir = Path(keypoints_dir) if keypoints_dir is not None else layout.keypoints_dir(dataset_dir)
    ids = sorted(infos) if obj_ids is None else sorted({int(i) for i in obj_ids})
    check_symmetries(dataset_dir / "models", infos, ids, info_path)
    out = {}
    for obj_id in ids:
        if obj_id not in infos:
            raise BopFormatError(info_path, f"object {obj_id}", f"missing (objects listed: {sorted(infos)})")
        kp = layout.keypoints_path(kdir, obj_id)
        if keypoints_dir is None and not kp.is_file():
            raise BopFormatError(kp, None, f"file not found: the radial targets refer to the keypoints that "
                                           f"datagen.render (or, for a BOP split it did not make, python -m "
                                           f"datagen.annotate --bop-path {dataset_dir.parent} --dataset "
                                           f"{dataset_dir.name} --split SPLIT) writes there")
        ks = load_keypoints(kp)
        try:
            symmetry_group(infos[obj_id])
        except SymmetryGroupError as e:
            raise BopFormatError(info_path, f"object {obj_id} symmetries", str(e)) from None
        out[obj_id] = ObjectSpec(obj_id, ks.keypoints, list(ks.pairs), infos[obj_id].is_symmetric, infos[obj_id])
    return out


# --- files ----------------------------------------------------------------------------------------

def check_split_files(split_dir: Path, scene_ids: Sequence[int] | None = None, progress: bool = True) -> int:
    """Read the structure (:mod:`dltpose.bop.integrity`: headers, sizes, no pixels) of every
    frame's files that training reads, its image (:func:`dltpose.bop.layout.image_path`), ``depth/IMID.png`` and
    ``gt/IMID.exr``, in the complete scenes ``scene_ids`` (None: all) of ``split_dir``, frames
    listed by each scene_camera.json; their sizes must agree. The first bad file raises
    BopFormatError naming it. Returns the number of frames checked."""
    from tqdm import tqdm

    from dltpose.bop.integrity import check_exr, check_image, check_png

    split_dir = Path(split_dir)
    frames = []
    for sid in complete_scenes(split_dir, scene_ids):
        scene = layout.scene_dir(split_dir, sid)
        frames += [(scene, im) for im in sorted(load_scene_camera(layout.scene_camera_path(scene)))]
    for scene, im in tqdm(frames, unit="frame", desc="checking files", file=sys.stderr,
                          disable=None if progress else True):
        image = layout.image_path(scene, im)
        if not image.is_file():
            raise BopFormatError(image, None, layout.missing_image_message())
        size = check_image(image)
        exr = layout.gt_exr_path(scene, im)
        if not exr.is_file():
            root, name = split_dir.parent.parent, split_dir.parent.name
            raise BopFormatError(exr, None, f"file not found: training needs the per-frame ground-truth EXRs, which "
                                            f"datagen.render writes; for a split it did not make (such as BOP's own "
                                            f"train_pbr) write them with python -m datagen.annotate --bop-path {root} "
                                            f"--dataset {name} --split {split_dir.name}")
        for path, check in ((layout.depth_path(scene, im), check_png), (exr, check_exr)):
            got = check(path)
            if size is not None and tuple(got) != tuple(size):
                raise BopFormatError(path, None, f"{got[0]} x {got[1]} px, but the frame's RGB image is "
                                                 f"{size[0]} x {size[1]} px")
            size = size or got
    return len(frames)


# --- index ----------------------------------------------------------------------------------------

@dataclass(frozen=True)
class InstanceRef:
    """One object instance of an image: GT id = its position in the image's scene_gt list."""
    scene_id: int
    im_id: int
    gt_id: int
    obj_id: int
    visib_fract: float


@dataclass
class _SplitIndex:
    refs: list[InstanceRef]
    R: np.ndarray                         # (N, 3, 3) model -> camera
    t_mm: np.ndarray                      # (N, 3) mm
    cameras: dict[tuple[int, int], tuple[np.ndarray, float]]   # (scene, im) -> (K (3, 3) px, depth_scale)


def complete_scenes(split_dir: Path, scene_ids: Sequence[int] | None = None) -> list[int]:
    """Ids of the complete scenes of ``split_dir`` (:func:`dltpose.bop.layout.scene_is_complete`),
    sorted. A missing split, a split without complete scenes or a requested scene that is missing
    or incomplete raises DatasetNotFoundError."""
    if not split_dir.is_dir():
        raise DatasetNotFoundError(f"{split_dir}: split folder not found (expected "
                                   f"DIR/DATASET/SPLIT/SCENE_ID/ with scene_gt.json, rgb/, depth/, gt/)")
    done = layout.complete_scene_ids(split_dir)
    if scene_ids is not None:
        want = sorted({int(s) for s in scene_ids})
        missing = [s for s in want if s not in done]
        if missing:
            raise DatasetNotFoundError(f"{split_dir}: scene(s) {missing} not found or incomplete "
                                       f"(no .complete marker, or no scene_gt_info.json); complete scenes: {done}")
        done = want
    if not done:
        raise DatasetNotFoundError(f"{split_dir}: no complete scene folders (six-digit SCENE_ID/ with a "
                                   f".complete marker, or BOP's scene_gt_info.json and no .incomplete marker)")
    return done


def _scan_split(dataset_dir: Path, split: str, obj_ids: Sequence[int] | None, min_visib: float,
                scene_ids: Sequence[int] | None) -> _SplitIndex:
    split_dir = Path(dataset_dir) / split
    keep = None if obj_ids is None else {int(i) for i in obj_ids}
    refs, Rs, ts, cams = [], [], [], {}
    for sid in complete_scenes(split_dir, scene_ids):
        sdir = layout.scene_dir(split_dir, sid)
        gt_path, info_path = layout.scene_gt_path(sdir), layout.scene_gt_info_path(sdir)
        cam_path = layout.scene_camera_path(sdir)
        poses, infos, cameras = load_scene_gt(gt_path), load_scene_gt_info(info_path), load_scene_camera(cam_path)
        for im_id, plist in poses.items():
            ilist = infos.get(im_id)
            if ilist is None or len(ilist) != len(plist):
                got = "missing" if ilist is None else f"{len(ilist)} entries"
                raise BopFormatError(info_path, f"image {im_id}", f"{got}, but scene_gt.json lists {len(plist)} instances")
            if im_id not in cameras:
                raise BopFormatError(cam_path, f"image {im_id}", "missing (it is listed in scene_gt.json)")
            used = False
            for gt_id, (p, inf) in enumerate(zip(plist, ilist)):
                if (keep is not None and p.obj_id not in keep) or inf.px_count_visib <= 0 \
                        or inf.visib_fract < min_visib:
                    continue
                refs.append(InstanceRef(sid, im_id, gt_id, p.obj_id, float(inf.visib_fract)))
                Rs.append(p.R)
                ts.append(p.t_mm)
                used = True
            if used:
                cams[(sid, im_id)] = (np.asarray(cameras[im_id].K, dtype=np.float64), float(cameras[im_id].depth_scale))
    R = np.asarray(Rs, dtype=np.float64).reshape(-1, 3, 3)
    t = np.asarray(ts, dtype=np.float64).reshape(-1, 3)
    return _SplitIndex(refs, R, t, cams)


def index_instances(dataset_dir: str | Path, split: str, obj_ids: Sequence[int] | None = None,
                    min_visib: float = 0.1, scene_ids: Sequence[int] | None = None) -> list[InstanceRef]:
    """The instances of ``dataset_dir/split`` with ``visib_fract >= min_visib`` and at least one
    visible pixel, of objects ``obj_ids`` (None: all), in complete scenes (``scene_ids``: only
    those), ordered by (scene, image, GT id)."""
    return _scan_split(Path(dataset_dir), split, obj_ids, min_visib, scene_ids).refs


# --- frames ---------------------------------------------------------------------------------------

@dataclass
class Frame:
    """One decoded image: ``rgb`` (H, W, 3) uint8, ``depth_mm`` (H, W) float32 from the depth PNG
    (sensor-like input), ``gt`` the EXR (exact depth, instance, radial mm, NOCS)."""
    rgb: np.ndarray
    depth_mm: np.ndarray
    gt: GtFrame


def load_frame(scene: Path, im_id: int, depth_scale: float) -> Frame:
    """Read the image (:func:`dltpose.bop.layout.image_path`), depth/IMID.png and gt/IMID.exr of a
    scene folder; sizes must agree."""
    rgb = read_rgb(layout.image_path(scene, im_id))
    depth_file = layout.depth_path(scene, im_id)
    depth = read_depth(depth_file, depth_scale)
    exr_file = layout.gt_exr_path(scene, im_id)
    g = read_gt_exr(exr_file)
    if depth.shape != rgb.shape[:2]:
        raise BopFormatError(depth_file, None, f"size {depth.shape} differs from the RGB image's {rgb.shape[:2]}")
    if g.depth_mm.shape != rgb.shape[:2]:
        raise BopFormatError(exr_file, "channel 'depth'",
                             f"size {g.depth_mm.shape} differs from the RGB image's {rgb.shape[:2]}")
    return Frame(rgb, depth, g)


# --- windows --------------------------------------------------------------------------------------

@dataclass(frozen=True)
class Window:
    """The pixels of one instance that its crops read: rows ``r0 .. r0 + h`` and columns
    ``c0 .. c0 + w`` of a frame of ``frame_hw`` (H, W) px, at native resolution.

    ``u8`` (h, w, 5) uint8: R, G, B, the visible mask (the EXR instance channel == gt_id + 1) and
    the target base mask (visible AND EXR depth > 0); ``f32`` (h, w, 1 + N_k + 3) float32: the
    input depth (mm, from the depth PNG), the radial map (mm, stored keypoint order) and the NOCS
    map of the target pose ``R_t``, ``t_t_mm`` (model -> camera), both 0 off the target base;
    ``box``: the instance's unaugmented crop box ``(x0, y0, side)`` in frame px."""
    r0: int
    c0: int
    frame_hw: tuple[int, int]
    box: tuple[float, float, float]
    u8: np.ndarray
    f32: np.ndarray
    R_t: np.ndarray
    t_t_mm: np.ndarray

    @property
    def nbytes(self) -> int:
        return int(self.u8.nbytes + self.f32.nbytes)

    def crop(self, info: CropInfo) -> tuple[np.ndarray, np.ndarray] | None:
        """(``u8``, ``f32``) sampled by ``info`` (S x S of the frame): (S, S, 5) and
        (S, S, 1 + N_k + 3), 0 where the crop leaves the frame; None when the crop reads a frame
        pixel outside this window."""
        h, w = self.u8.shape[:2]
        rows, cols = info.src_rows - self.r0, info.src_cols - self.c0
        vr, vc = info.src_rows >= 0, info.src_cols >= 0
        if ((rows[vr] < 0) | (rows[vr] >= h)).any() or ((cols[vc] < 0) | (cols[vc] >= w)).any():
            return None
        # The same sampling in window coordinates (-1 stays outside the frame). Channel-last
        # arrays: each gathered pixel is one contiguous run (twice as fast as channel-first).
        rows[~vr], cols[~vc] = -1, -1
        return gather_crop(self.u8, rows, cols), gather_crop(self.f32, rows, cols)


def window_reach(augment: AugmentConfig | None) -> float:
    """Half the side, in box sides, of the square around a box's centre that holds every box
    :meth:`dltpose.learn.augment.Augmenter.box` can make of it (0.5: the box itself)."""
    if augment is None:
        return 0.5
    return float(augment.box_shift) + 0.5 * (1.0 + float(augment.box_scale))


# --- dataset --------------------------------------------------------------------------------------

class InstanceDataset(Dataset):
    """Per-instance RGB-D crops with dense targets (see the module docstring).

    ``__getitem__(i)`` returns a dict of tensors (S = crop_size, N_k keypoints per object):

    ``input`` (C, S, S) float32: the encoding ``input_mode`` of :mod:`dltpose.learn.inputs`
    (``"minmax"``: segmented R, G, B in [0, 1] and min-max normalised depth, C = 4; ``"xyz"``:
    R, G, B and the metric camera-frame points, C = 6; ``"xyzrel"``: those and the colour relative
    to the crop's mean, C = 9); ``mask`` (1, S, S) float32: the input mask
    (augmented); ``depth_mm`` (1, S, S) float32: the input depth crop in mm (augmented, not
    masked); ``target_mask`` (1, S, S) float32: GT visible mask AND EXR depth > 0 AND the input
    mask AND input depth > 0 (after augmentation: where inference would use the prediction),
    where losses apply; ``radial`` (N_k, S, S) float32 dm (channel c: keypoint c), 0 off
    target_mask; ``nocs`` (3, S, S) float32, 0 off target_mask; ``obj_id``, ``obj_index``
    (position in ``obj_ids``), ``index``, ``scene_id``, ``im_id``, ``gt_id`` int64 scalars;
    ``K`` (3, 3) and ``K_crop`` (3, 3) float32 px; ``src_rows``, ``src_cols`` (S,) int64 (-1
    outside the image); ``R_gt`` (3, 3) and ``t_gt_mm`` (3,) float32 (model -> camera, mm);
    ``R_target``, ``t_target_mm``: the pose the targets were computed with (the canonical
    symmetric pose of symmetric objects, else the GT pose).

    All shapes are fixed. :meth:`__getitems__` makes a batch of them at once (a DataLoader with
    ``collate_fn=collate_batch`` uses it; torch's default collate of single samples gives the
    same batch).
    """

    def __init__(self, dataset_dir: str | Path, split: str, obj_ids: Sequence[int] | None = None, *,
                 crop_size: int = 128, pad: float = 1.2, min_visib: float = 0.1,
                 augment: AugmentConfig | dict | None = None, seed: int = 0,
                 keypoints_dir: str | Path | None = None, scene_ids: Sequence[int] | None = None,
                 cache_frames: int = 4, input_mode: str = LEGACY_INPUT, store_mb: float = 0.0):
        self.dataset_dir = Path(dataset_dir)
        self.split = split
        self.split_dir = self.dataset_dir / split
        if int(seed) < 0:
            raise DltposeError(f"seed must be >= 0, got {seed}")
        self.crop_size, self.pad, self.seed, self.epoch = int(crop_size), float(pad), int(seed), 0
        self.input_mode = check_input_mode(input_mode)
        self.specs = load_object_specs(self.dataset_dir, obj_ids, keypoints_dir)
        self.obj_ids = sorted(self.specs)
        nk = {len(s.keypoints) for s in self.specs.values()}
        if len(nk) != 1:
            raise DltposeError(f"every object needs the same number of keypoints for batching, got "
                               f"{ {o: len(s.keypoints) for o, s in self.specs.items()} }")
        self.num_keypoints = nk.pop()
        # Per channel of a window's f32 crop: input depth, radial mm -> dm, NOCS.
        self._divisors = np.array([1.0] + [RADIAL_UNIT_MM] * self.num_keypoints + [1.0] * 3, dtype=np.float32)
        self._from_exr = {o: self._same_as_rendered(s) for o, s in self.specs.items()}
        idx = _scan_split(self.dataset_dir, split, self.obj_ids, float(min_visib), scene_ids)
        if not idx.refs:
            raise DltposeError(f"{self.split_dir}: no instances of objects {self.obj_ids} with visib_fract >= {min_visib}")
        self.refs, self._R, self._t, self._cameras = idx.refs, idx.R, idx.t_mm, idx.cameras
        self._by_key = {(r.scene_id, r.im_id, r.gt_id): i for i, r in enumerate(self.refs)}
        self.augmenter = None if augment is None else Augmenter(augment)
        self.cache_frames = int(cache_frames)
        self._cache: OrderedDict[tuple[int, int], Frame] = OrderedDict()
        self.cache_stats = {"hits": 0, "misses": 0}
        if not float(store_mb) >= 0:
            raise DltposeError(f"store_mb must be >= 0, got {store_mb}")
        self._reach = window_reach(None if self.augmenter is None else self.augmenter.config)
        self.store_budget = int(float(store_mb) * 2 ** 20)
        self._store: dict[int, Window] = {}
        self.store_stats = {"windows": 0, "bytes": 0, "full": False}

    def _same_as_rendered(self, spec: ObjectSpec) -> bool:
        """True when ``spec``'s keypoints are those of DIR/DATASET/keypoints (what the EXR holds)."""
        path = layout.keypoints_path(layout.keypoints_dir(self.dataset_dir), spec.obj_id)
        if not path.is_file():
            return False
        k = load_keypoints(path).keypoints
        return k.shape == spec.keypoints.shape and bool(np.allclose(k, spec.keypoints, rtol=0, atol=1e-6))

    def __len__(self) -> int:
        return len(self.refs)

    def set_epoch(self, epoch: int) -> None:
        """Select the augmentation stream of ``epoch`` (see the module docstring)."""
        self.epoch = int(epoch)

    def image_groups(self) -> list[list[int]]:
        """Dataset indices grouped by image (scene, im_id), in index order."""
        groups: dict[tuple[int, int], list[int]] = {}
        for i, r in enumerate(self.refs):
            groups.setdefault((r.scene_id, r.im_id), []).append(i)
        return list(groups.values())

    def frame(self, scene_id: int, im_id: int) -> Frame:
        """The decoded frame, from the LRU cache when present."""
        key = (scene_id, im_id)
        f = self._cache.get(key)
        if f is not None:
            self._cache.move_to_end(key)
            self.cache_stats["hits"] += 1
            return f
        self.cache_stats["misses"] += 1
        f = load_frame(layout.scene_dir(self.split_dir, scene_id), im_id, self._cameras[key][1])
        if self.cache_frames > 0:
            self._cache[key] = f
            while len(self._cache) > self.cache_frames:
                self._cache.popitem(last=False)
        return f

    def _visible(self, f: Frame, ref: InstanceRef) -> np.ndarray:
        """(H, W) bool: the instance's visible pixels in the EXR (what mask_visib holds)."""
        visib = f.gt.instance == ref.gt_id + 1
        if not visib.any():
            exr = layout.gt_exr_path(layout.scene_dir(self.split_dir, ref.scene_id), ref.im_id)
            raise BopFormatError(exr, "channel 'instance'", f"no pixel of instance {ref.gt_id} (value "
                                 f"{ref.gt_id + 1}), but scene_gt_info.json gives it visib_fract {ref.visib_fract}")
        return visib

    def window(self, index: int, whole_frame: bool = False) -> Window:
        """The :class:`Window` of sample ``index``: from the store, or built from its frame (and
        stored while the store's budget lasts). ``whole_frame``: the whole frame (any crop of it;
        never stored)."""
        if not whole_frame:
            w = self._store.get(index)
            if w is not None:
                return w
        w = self._build_window(index, whole_frame)
        if not whole_frame and self.store_budget > 0 and not self.store_stats["full"]:
            if self.store_stats["bytes"] + w.nbytes <= self.store_budget:
                self._store[index] = w
                self.store_stats["windows"] += 1
                self.store_stats["bytes"] += w.nbytes
            else:
                self.store_stats["full"] = True
        return w

    def _build_window(self, index: int, whole_frame: bool) -> Window:
        ref = self.refs[index]
        f = self.frame(ref.scene_id, ref.im_id)
        K = self._cameras[(ref.scene_id, ref.im_id)][0]
        visib = self._visible(f, ref)
        H, W = visib.shape
        box = crop_box(visib, self.pad)
        if whole_frame:
            r0, r1, c0, c1 = 0, H, 0, W
        else:
            # One pixel beyond the reach on each side absorbs the floor() of crop_indices.
            half = self._reach * box[2]
            cx, cy = box[0] + 0.5 * box[2], box[1] + 0.5 * box[2]
            c0, c1 = max(0, int(np.floor(cx - half)) - 1), min(W, int(np.floor(cx + half)) + 2)
            r0, r1 = max(0, int(np.floor(cy - half)) - 1), min(H, int(np.floor(cy + half)) + 2)
        win = (slice(r0, r1), slice(c0, c1))
        vis, gt_depth = visib[win], f.gt.depth_mm[win]
        base = vis & (gt_depth > 0)
        spec = self.specs[ref.obj_id]
        R, t = self._R[index], self._t[index]
        R_t, t_t = spec.target_pose(R, t)
        nk = len(spec.keypoints)
        f32 = np.zeros((r1 - r0, c1 - c0, 4 + nk), dtype=np.float32)
        f32[..., 0] = f.depth_mm[win]
        recorded = bool(np.array_equal(R_t, R) and np.array_equal(t_t, t))
        if self._from_exr[ref.obj_id] and recorded:
            if f.gt.radial_mm.shape[2] != nk:
                exr = layout.gt_exr_path(layout.scene_dir(self.split_dir, ref.scene_id), ref.im_id)
                raise BopFormatError(exr, "channels 'radial.*'", f"{f.gt.radial_mm.shape[2]} channels, but "
                                     f"object {ref.obj_id} has {nk} keypoints")
            f32[..., 1:1 + nk] = f.gt.radial_mm[win] * base[..., None]
            f32[..., 1 + nk:] = f.gt.nocs[win] * base[..., None]
        else:
            rows, cols = np.nonzero(base)
            pts = gtmaps.camera_to_object(backproject_points(gt_depth[rows, cols], rows + r0, cols + c0, K), R_t, t_t)
            f32[rows, cols, 1:1 + nk] = gtmaps.radial_distances(pts, spec.keypoints)
            f32[rows, cols, 1 + nk:] = gtmaps.nocs(pts, spec.info)
        u8 = np.empty((r1 - r0, c1 - c0, 5), dtype=np.uint8)
        u8[..., :3] = f.rgb[win]
        u8[..., 3], u8[..., 4] = vis, base
        return Window(r0, c0, (H, W), box, u8, f32, R_t, t_t)

    def _crop(self, index: int, info: CropInfo, w: Window | None = None) -> tuple[Window, np.ndarray, np.ndarray]:
        """(the window, its u8 and f32 crops by ``info``): see :meth:`Window.crop`. ``w``: the
        sample's window when the caller has it."""
        w = self.window(index) if w is None else w
        got = w.crop(info)
        if got is None:                    # a box beyond the window's reach (not one the augmenter makes)
            w = self.window(index, whole_frame=True)
            got = w.crop(info)
        return w, got[0], got[1]

    def radial_target(self, scene_id: int, im_id: int, gt_id: int, info: CropInfo) -> np.ndarray:
        """(N_k, S, S) float32 radial target in dm of instance ``gt_id`` on the crop ``info``, exactly
        as training would ask the network for it (canonical symmetric pose, units), 0 off the
        target mask: the oracle network of ``dltpose.infer --oracle-radial``. An instance this
        dataset does not index (another object, or below ``min_visib``) raises KeyError."""
        index = self._by_key[(int(scene_id), int(im_id), int(gt_id))]
        _, _, f32 = self._crop(index, info)
        radial = np.moveaxis(f32[..., 1:1 + self.num_keypoints], -1, 0)
        return np.ascontiguousarray(radial) / np.float32(RADIAL_UNIT_MM)

    def __getitem__(self, index: int) -> dict[str, torch.Tensor]:
        return self.__getitems__([index])[0]

    def __getitems__(self, indices: Sequence[int]) -> "SampleBatch":
        """The samples ``indices``, made together: a :class:`SampleBatch`, whose ``collated`` is
        the batch (each key of :meth:`__getitem__` with a leading batch axis: what torch's default
        collate makes of the samples, and the same bytes) and which reads as the sequence of the
        samples. A DataLoader hands its batches' indices here; with ``collate_fn=collate_batch``
        the batch passes as it is, with the default collate the samples are stacked again. Each
        sample's crop and augmentation are drawn from its own generator, so a sample does not
        depend on the others in its batch; the augmentation and the encoding run once over the
        batch."""
        B, S, nk = len(indices), self.crop_size, self.num_keypoints
        u8 = np.empty((B, S, S, 5), dtype=np.uint8)
        f32 = np.empty((B, S, S, 4 + nk), dtype=np.float32)
        refs = [self.refs[i] for i in indices]
        Ks = [self._cameras[(r.scene_id, r.im_id)][0] for r in refs]
        infos, draws, R_t, t_t = [], [], [], []
        for b, (index, K) in enumerate(zip(indices, Ks)):
            w = self.window(index)
            box = w.box
            rng = None
            if self.augmenter is not None:
                rng = np.random.default_rng([self.seed, self.epoch, int(index)])
                box = self.augmenter.box(box, rng)
            info = crop_indices(box, S, *w.frame_hw, K)
            w, u8[b], f32[b] = self._crop(index, info, w)
            infos.append(info)
            R_t.append(w.R_t)
            t_t.append(w.t_t_mm)
            if rng is not None:
                draws.append(self.augmenter.draw(rng, (S, S), bool(u8[b, ..., 3].any())))
        rgb = u8[..., :3].astype(np.float32) / np.float32(255.0)
        in_mask = u8[..., 3] > 0
        depth = f32[..., 0].copy()
        if draws:
            rgb, depth, in_mask = self.augmenter.apply(rgb, depth, in_mask, draws)
        # The loss applies where inference uses the prediction: inside the mask the network is
        # given, with depth (an eroded mask or a depth hole takes its pixels out of both).
        tmask = (u8[..., 4] > 0) & in_mask & (depth > 0)
        # Whole-array ops on the contiguous crops (channel 0, the input depth, is copied above):
        # the maps are 0 off the target mask and the radial channels in dm.
        f32 *= tmask[..., None]
        f32 /= self._divisors
        maps = torch.from_numpy(f32[..., 1:].transpose(0, 3, 1, 2).copy())           # (B, N_k + 3, S, S)
        ids = torch.from_numpy(np.array([[r.obj_id, self.obj_ids.index(r.obj_id), i, r.scene_id, r.im_id, r.gt_id]
                                         for r, i in zip(refs, indices)], dtype=np.int64).reshape(B, 6))
        poses = torch.from_numpy(np.concatenate(
            [np.asarray(self._R[list(indices)]).reshape(B, 9), np.asarray(self._t[list(indices)]).reshape(B, 3),
             np.reshape(R_t, (B, 9)), np.reshape(t_t, (B, 3)), np.reshape(Ks, (B, 9)),
             np.reshape([i.K_crop for i in infos], (B, 9))], axis=1).astype(np.float32))
        diameters = [self.specs[r.obj_id].info.diameter_mm for r in refs]
        return SampleBatch({
            "input": torch.from_numpy(encode_crops(rgb, depth, in_mask, infos, Ks, diameters, self.input_mode)),
            "mask": torch.from_numpy(in_mask[:, None].astype(np.float32)),
            "depth_mm": torch.from_numpy(depth[:, None]),
            "target_mask": torch.from_numpy(tmask[:, None].astype(np.float32)),
            "radial": maps[:, :nk], "nocs": maps[:, nk:],
            "obj_id": ids[:, 0], "obj_index": ids[:, 1], "index": ids[:, 2], "scene_id": ids[:, 3], "im_id": ids[:, 4],
            "gt_id": ids[:, 5],
            "K": poses[:, 24:33].view(B, 3, 3), "K_crop": poses[:, 33:42].view(B, 3, 3),
            "src_rows": torch.from_numpy(np.stack([i.src_rows for i in infos])),
            "src_cols": torch.from_numpy(np.stack([i.src_cols for i in infos])),
            "R_gt": poses[:, 0:9].view(B, 3, 3), "t_gt_mm": poses[:, 9:12],
            "R_target": poses[:, 12:21].view(B, 3, 3), "t_target_mm": poses[:, 21:24],
        })


class SampleBatch(SequenceABC):
    """Samples made together (:meth:`InstanceDataset.__getitems__`): ``collated`` holds the batch
    (dict of tensors with a leading batch axis); item ``i`` is sample ``i`` (views into it)."""

    def __init__(self, collated: dict[str, torch.Tensor]):
        self.collated = collated
        self._n = len(collated["index"])

    def __len__(self) -> int:
        return self._n

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        if not -self._n <= i < self._n:
            raise IndexError(i)
        return {k: v[i] for k, v in self.collated.items()}


def collate_batch(batch):
    """A DataLoader's ``collate_fn`` for :class:`InstanceDataset`: a :class:`SampleBatch` passes as
    its ``collated`` batch; anything else goes to torch's default collate."""
    if isinstance(batch, SampleBatch):
        return batch.collated
    return default_collate(batch)


class ImageGroupedSampler(Sampler[int]):
    """Every index of an :class:`InstanceDataset` once per epoch, a few images at a time: the
    images in a seeded random order (``default_rng([seed, epoch])``) are taken ``images_per_group``
    at a time and, with ``shuffle``, the instances of each group are shuffled together, so that a
    batch mixes instances of several images while every frame is still decoded once per epoch (the
    dataset's ``cache_frames`` must hold a group: with fewer, frames are decoded again). One image
    per group gives batches of one image's instances, whose shared lighting, scene and pose
    statistics make a poor gradient (and BatchNorm) sample. Call :meth:`set_epoch` each epoch (as
    with DistributedSampler). Without ``shuffle``: index order."""

    def __init__(self, dataset: InstanceDataset, shuffle: bool = True, seed: int = 0, images_per_group: int = 1):
        if int(images_per_group) < 1:
            raise DltposeError(f"images_per_group must be >= 1, got {images_per_group}")
        self.groups = dataset.image_groups()
        self.shuffle, self.seed, self.epoch = bool(shuffle), int(seed), 0
        self.images_per_group = int(images_per_group)

    def set_epoch(self, epoch: int) -> None:
        self.epoch = int(epoch)

    def __len__(self) -> int:
        return sum(len(g) for g in self.groups)

    def __iter__(self) -> Iterator[int]:
        if not self.shuffle:
            return iter([i for g in self.groups for i in g])
        rng = np.random.default_rng([self.seed, self.epoch])
        images = rng.permutation(len(self.groups))
        out = []
        for k in range(0, len(images), self.images_per_group):
            pool = [i for gi in images[k:k + self.images_per_group] for i in self.groups[gi]]
            out.extend(int(i) for i in rng.permutation(pool))
        return iter(out)
