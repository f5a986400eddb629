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
* ``"xyzrel"``: 9 channels, ``"xyz"``'s six and the colour relative to the crop's mean colour,
  ``min(1, 0.5 * c / mean_c)`` per channel c with ``mean_c`` over the masked pixels
  (:func:`relative_colour`): a grey-world white balance of the object's own pixels. A light's tint
  and brightness scale each channel of a diffuse surface alike, so they cancel in the ratio, and
  what stays is how a pixel's colour differs from the rest of the object: a print's gradient or
  its differently coloured sides as a local feature, where the raw colour makes the network
  compare distant pixels. The raw colour stays for views of one uniformly coloured side.

Every channel is 0 outside the crop mask and where the crop leaves the image. The ``xyz`` channels
are 3-5 in both metric encodings (:data:`XYZ_MODES`; the offsets head reads them).
"""
from __future__ import annotations

from typing import Sequence

import numpy as np

from dltpose.errors import DltposeError
from dltpose.learn.crop import CropInfo, apply_crop, backproject_xyz, normalise_input

INPUT_MODES: dict[str, int] = {"minmax": 4, "xyz": 6, "xyzrel": 9}
#: The encodings with the metric camera-frame points in channels 3-5.
XYZ_MODES = ("xyz", "xyzrel")
#: A crop's mean colour below this (of 1) counts as this, so that a black object does not divide by 0.
REL_MIN_MEAN = 1.0 / 255.0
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
    out = np.zeros((1, 3, *np.shape(mask_crop)), dtype=np.float32)
    _xyz_into(out, 0, np.asarray(depth_crop_mm)[None], np.asarray(mask_crop, dtype=bool)[None], [info], [K],
              [diameter_mm])
    return out[0]


def _xyz_into(out: np.ndarray, channel: int, depth_mm: np.ndarray, mask: np.ndarray, infos: Sequence[CropInfo],
              Ks: Sequence[np.ndarray], diameters_mm: Sequence[float]) -> None:
    """Write :func:`xyz_channels` of n crops into channels ``channel .. channel + 2`` of ``out``
    (n, C, S, S) float32, C-contiguous: the selected pixels of all crops gathered at once, each
    crop's back-projected and centred on its median (one partition), scattered back at once."""
    for d in diameters_mm:
        if not d > 0:
            raise DltposeError(f"the xyz input needs the object's diameter > 0 mm, got {d}")
    n, S, W = mask.shape
    rows = np.stack([i.src_rows for i in infos])
    cols = np.stack([i.src_cols for i in infos])
    sel = mask & (depth_mm > 0) & (rows >= 0)[:, :, None] & (cols >= 0)[:, None, :]
    flat = np.flatnonzero(sel)                              # crop by crop, row-major
    plane = S * W
    if not out.flags.c_contiguous:
        raise ValueError("_xyz_into writes through a flat view: out must be C-contiguous")
    o = out.reshape(-1)
    for ch in range(3):
        out[:, channel + ch] = 0.0
    if not len(flat):
        return
    b, rc = np.divmod(flat, plane)
    r, c = np.divmod(rc, W)
    z, v, u = depth_mm.reshape(-1)[flat], rows.reshape(-1)[b * S + r], cols.reshape(-1)[b * W + c]
    xyz = np.empty((3, len(flat)))
    ends = np.cumsum(np.bincount(b, minlength=n))
    for k in np.flatnonzero(np.diff(ends, prepend=0)):
        sl = slice(ends[k - 1] if k else 0, ends[k])
        vals = xyz[:, sl]
        vals[0], vals[1], vals[2] = backproject_xyz(z[sl], v[sl], u[sl], Ks[k])
        P = vals.shape[1]
        lo, hi = (P - 1) // 2, P // 2
        part = np.partition(vals, [lo, hi], axis=1)
        vals -= (0.5 * (part[:, lo] + part[:, hi]))[:, None]   # np.median's (the middle two's mean)
        vals /= float(diameters_mm[k])
    np.clip(xyz, -XYZ_CLIP, XYZ_CLIP, out=xyz)
    base = b * (out.shape[1] * plane) + rc
    for ch in range(3):
        o[base + (channel + ch) * plane] = xyz[ch]


def relative_colour(rgb_chw: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(n, 3, S, S) float32: ``min(1, 0.5 * c / mean_c)`` of n crops' RGB ``rgb_chw`` (n, 3, S, S)
    in [0, 1], ``mean_c`` each crop's channel mean over its ``mask`` (n, S, S) bool (at least
    :data:`REL_MIN_MEAN`); 0 off the mask. A crop's mean colour reads 0.5 in every channel."""
    m = np.asarray(mask, dtype=np.float32)[:, None]
    count = np.maximum(m.sum(axis=(2, 3)), 1.0)                            # (n, 1)
    mean = (np.asarray(rgb_chw, dtype=np.float32) * m).sum(axis=(2, 3)) / count
    scale = (0.5 / np.maximum(mean, REL_MIN_MEAN)).astype(np.float32)      # (n, 3)
    out = rgb_chw * scale[:, :, None, None]
    np.minimum(out, 1.0, out=out)
    out *= m
    return out


def encode_crops(rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray, infos: Sequence[CropInfo],
                 Ks: Sequence[np.ndarray], diameters_mm: Sequence[float], mode: str) -> np.ndarray:
    """The network inputs (n, C, S, S) float32 of n cropped samples: ``rgb`` (n, S, S, 3) float in
    [0, 1], ``depth_mm`` (n, S, S) mm (0 = no measurement), ``mask`` (n, S, S) bool, crop k sampled
    by ``infos[k]`` from an image with intrinsics ``Ks[k]`` (3, 3) px, its object's diameter
    ``diameters_mm[k]``; C = :func:`input_channels` (``mode``)."""
    m = np.asarray(mask, dtype=bool)
    if check_input_mode(mode) == "minmax":
        return np.stack([normalise_input(r, d, mk) for r, d, mk in zip(rgb, depth_mm, m)])
    out = np.empty((len(m), INPUT_MODES[mode], *m.shape[1:]), dtype=np.float32)
    rgb_chw = out[:, :3]
    rgb_chw[:] = np.asarray(rgb, dtype=np.float32).transpose(0, 3, 1, 2)
    np.maximum(rgb_chw, 0.0, out=rgb_chw)
    np.minimum(rgb_chw, 1.0, out=rgb_chw)
    rgb_chw *= m[:, None]
    _xyz_into(out, 3, np.asarray(depth_mm), m, infos, Ks, diameters_mm)
    if mode == "xyzrel":
        out[:, 6:9] = relative_colour(rgb_chw, m)
    return out


def encode_crop(rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray, info: CropInfo, K: np.ndarray,
                diameter_mm: float, mode: str) -> np.ndarray:
    """The network input (C, S, S) float32 of cropped arrays: ``rgb`` (S, S, 3) float in [0, 1],
    ``depth_mm`` (S, S) mm (0 = no measurement), ``mask`` (S, S) bool, sampled by ``info`` from an
    image with intrinsics ``K`` (3, 3) px; C = :func:`input_channels` (``mode``)
    (:func:`encode_crops` of one)."""
    return encode_crops(np.asarray(rgb)[None], np.asarray(depth_mm)[None], np.asarray(mask)[None], [info], [K],
                        [diameter_mm], mode)[0]


def encode_image(rgb_uint8: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray, info: CropInfo, K: np.ndarray,
                 diameter_mm: float, mode: str) -> np.ndarray:
    """:func:`encode_crop` of full-size arrays: ``rgb_uint8`` (H, W, 3), ``depth_mm`` (H, W) mm,
    ``mask`` (H, W) bool (the visible / detected mask), cropped by ``info``."""
    rgb = apply_crop(rgb_uint8, info).astype(np.float32) / np.float32(255.0)
    return encode_crop(rgb, apply_crop(depth_mm, info), apply_crop(mask, info, fill=False), info, K, diameter_mm, mode)
