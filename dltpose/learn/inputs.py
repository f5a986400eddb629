"""The network's input encodings of one segmented RGB-D crop. Shared by training and inference.

Two encodings, chosen per network (``model.json``'s ``input``, ``dltpose.train --input``):

* ``"minmax"`` (the paper's): 4 channels, R, G, B in [0, 1] and the depth min-max normalised
  over the crop's masked pixels (:func:`dltpose.learn.crop.normalise_input`). The crop's side
  follows the visible mask box, so this input carries no metric scale: a 30 %-visible object fills
  the crop like a whole one, and a flat face's millimetres of relief are stretched to [0, 1].
* ``"xyz"``: 6 channels, R, G, B in [0, 1] and the camera-frame point of every masked pixel with
  depth (OpenCV camera frame: x right, y down, z forward), relative to the per-axis median of
  those points and divided by the object's diameter, clipped to [-1, 1] (an object's points lie
  within one diameter of each other; the clip bounds background pixels that a too-large mask
  lets in). This is metric: the radial targets are distances in mm, and the network sees the
  surface's shape and size in the object's own units. Pixels off the mask or without depth read 0.

Every channel is 0 outside the crop mask and where the crop leaves the image.
"""
from __future__ import annotations

import numpy as np

from dltpose.errors import DltposeError
from dltpose.learn.crop import CropInfo, apply_crop, backproject_xyz, normalise_input

INPUT_MODES: dict[str, int] = {"minmax": 4, "xyz": 6}
#: The encoding of networks whose model card names none (cards written before the field existed).
LEGACY_INPUT = "minmax"
#: Camera-frame offsets are clipped to this many diameters.
XYZ_CLIP = 1.0


def input_channels(mode: str) -> int:
    """Number of input channels of an encoding."""
    check_input_mode(mode)
    return INPUT_MODES[mode]


def check_input_mode(mode: str) -> str:
    if mode not in INPUT_MODES:
        raise DltposeError(f"unknown network input {mode!r}; choose one of {', '.join(INPUT_MODES)}")
    return mode


def xyz_channels(depth_crop_mm: np.ndarray, mask_crop: np.ndarray, info: CropInfo, K: np.ndarray,
                 diameter_mm: float) -> np.ndarray:
    """(3, S, S) float32: the camera-frame points (mm) of the crop's pixels in ``mask_crop`` with
    depth > 0, minus their per-axis median, over ``diameter_mm``, clipped to [-XYZ_CLIP, XYZ_CLIP];
    0 elsewhere. ``depth_crop_mm`` (S, S) planar z; ``K`` (3, 3) px of the original image."""
    if not diameter_mm > 0:
        raise DltposeError(f"the xyz input needs the object's diameter > 0 mm, got {diameter_mm}")
    sel = np.asarray(mask_crop, dtype=bool) & (np.asarray(depth_crop_mm) > 0) & info.valid
    out = np.zeros((3, *sel.shape), dtype=np.float32)
    if not sel.any():
        return out
    rows, cols = np.nonzero(sel)
    xyz = backproject_xyz(np.asarray(depth_crop_mm)[rows, cols], info.src_rows[rows], info.src_cols[cols], K)
    for c, a in enumerate(xyz):
        rel = (a - _median(a)) / float(diameter_mm)
        np.maximum(rel, -XYZ_CLIP, out=rel)
        np.minimum(rel, XYZ_CLIP, out=rel)
        out[c, rows, cols] = rel
    return out


def _median(a: np.ndarray) -> float:
    """The median of a non-empty 1-D array, as np.median gives it (the mean of the two middle
    values for an even count), by one partition."""
    n = len(a)
    lo, hi = (n - 1) // 2, n // 2
    part = np.partition(a, [lo, hi])
    return 0.5 * (part[lo] + part[hi])


def encode_crop(rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray, info: CropInfo, K: np.ndarray,
                diameter_mm: float, mode: str) -> np.ndarray:
    """The network input (C, S, S) float32 of cropped arrays: ``rgb`` (S, S, 3) float in [0, 1],
    ``depth_mm`` (S, S) mm (0 = no measurement), ``mask`` (S, S) bool, sampled by ``info`` from an
    image with intrinsics ``K`` (3, 3) px; C = :func:`input_channels` (``mode``)."""
    if check_input_mode(mode) == "minmax":
        return normalise_input(rgb, depth_mm, mask)
    m = np.asarray(mask, dtype=bool)
    out = np.empty((6, *m.shape), dtype=np.float32)
    rgb_chw = out[:3]
    rgb_chw[:] = np.moveaxis(np.asarray(rgb, dtype=np.float32), -1, 0)
    np.maximum(rgb_chw, 0.0, out=rgb_chw)
    np.minimum(rgb_chw, 1.0, out=rgb_chw)
    rgb_chw *= m[None]
    out[3:] = xyz_channels(depth_mm, m, info, K, diameter_mm)
    return out


def encode_image(rgb_uint8: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray, info: CropInfo, K: np.ndarray,
                 diameter_mm: float, mode: str) -> np.ndarray:
    """:func:`encode_crop` of full-size arrays: ``rgb_uint8`` (H, W, 3), ``depth_mm`` (H, W) mm,
    ``mask`` (H, W) bool (the visible / detected mask), cropped by ``info``."""
    rgb = apply_crop(rgb_uint8, info).astype(np.float32) / np.float32(255.0)
    return encode_crop(rgb, apply_crop(depth_mm, info), apply_crop(mask, info, fill=False), info, K, diameter_mm, mode)
