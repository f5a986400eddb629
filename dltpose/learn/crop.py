"""Square object crops by nearest-neighbour index sampling, and the network's segmented input.

Shared by training and inference (numpy only). Conventions: images are (H, W[, C]) arrays indexed
[row, column]; pixel centres sit at integer coordinates (OpenCV, x = column right, y = row down).
A crop *box* ``(x0, y0, side)`` is given in "edge" coordinates, where original pixel k covers
[k, k + 1): crop pixel (i, j) of an S x S crop covers [x0 + j s, x0 + (j + 1) s) with
``s = side / S`` and samples the original pixel whose area holds its centre::

    src_cols[j] = floor(x0 + (j + 0.5) s),    src_rows[i] = floor(y0 + (i + 0.5) s)

(-1 where that falls outside the image: those crop pixels read as empty). Sampling is separable
and nearest for every map (RGB, depth, masks, radial, NOCS), so each crop pixel IS an original
integer pixel: its camera-frame point is the exact back-projection of original pixel
(src_cols[j], src_rows[i]) with its depth and the original K (:func:`backproject_crop`).

``K_crop`` maps camera points to crop pixel coordinates (crop pixel centres at integers): the
centre of crop pixel j lies at original position ``x0 + (j + 0.5) s - 0.5``, so
``fx' = fx / s``, ``cx' = (cx - x0 + 0.5) / s - 0.5`` (same for y). Because of the nearest
sampling, K_crop is exact for projection into the crop's continuous grid but a crop pixel's
sampled original pixel may be up to half an original pixel away from that centre.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np


@dataclass(frozen=True)
class CropInfo:
    """How an S x S crop samples the original image.

    ``src_rows`` (S,) int64 and ``src_cols`` (S,) int64: the original row / column each crop
    row / column samples (-1 outside the image); ``box_xywh`` (4,) float64: the square box
    ``[x0, y0, side, side]`` in original px (edge coordinates, see the module docstring);
    ``K_crop`` (3, 3) float64 px: the intrinsics of the crop; ``size``: S."""
    src_rows: np.ndarray
    src_cols: np.ndarray
    box_xywh: np.ndarray
    K_crop: np.ndarray
    size: int

    @property
    def scale(self) -> float:
        """Original px per crop px, ``side / S``."""
        return float(self.box_xywh[2]) / self.size

    @property
    def valid(self) -> np.ndarray:
        """(S, S) bool: crop pixels that sample a pixel inside the original image."""
        return (self.src_rows >= 0)[:, None] & (self.src_cols >= 0)[None, :]


def mask_bbox(mask: np.ndarray) -> tuple[int, int, int, int]:
    """``(x, y, w, h)`` px of the True pixels of an (H, W) mask (inclusive pixel extent)."""
    m = np.asarray(mask, dtype=bool)
    if m.ndim != 2:
        raise ValueError(f"expected an (H, W) mask, got shape {m.shape}")
    rows = np.flatnonzero(m.any(axis=1))
    cols = np.flatnonzero(m.any(axis=0))
    if len(rows) == 0:
        raise ValueError("the mask is empty: no box to crop around")
    return int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)


def crop_box(mask: np.ndarray, pad: float = 1.2, min_side_px: float = 8) -> tuple[float, float, float]:
    """The square box ``(x0, y0, side)`` (original px, edge coordinates) centred on the bounding
    box of the True pixels of ``mask`` (H, W) bool, with ``side = max(pad * max(w, h), min_side_px)``.

    The box may extend beyond the image. An empty mask raises ValueError."""
    if pad <= 0 or min_side_px <= 0:
        raise ValueError(f"pad and min_side_px must be > 0, got {pad}, {min_side_px}")
    x, y, w, h = mask_bbox(mask)
    side = max(float(pad) * max(w, h), float(min_side_px))
    cx, cy = x + 0.5 * w, y + 0.5 * h          # centre of the pixel extent [x, x + w)
    return cx - 0.5 * side, cy - 0.5 * side, side


def crop_K(K: np.ndarray, box: tuple[float, float, float], size: int) -> np.ndarray:
    """(3, 3) intrinsics of the ``size`` x ``size`` crop of ``box`` (see the module docstring)."""
    x0, y0, side = (float(v) for v in box)
    s = side / size
    K = np.asarray(K, dtype=np.float64)
    Kc = K.copy()
    Kc[0, 0], Kc[0, 1], Kc[1, 1] = K[0, 0] / s, K[0, 1] / s, K[1, 1] / s
    Kc[0, 2] = (K[0, 2] - x0 + 0.5) / s - 0.5
    Kc[1, 2] = (K[1, 2] - y0 + 0.5) / s - 0.5
    return Kc


def _src(origin: float, s: float, size: int, limit: int) -> np.ndarray:
    idx = np.floor(origin + (np.arange(size) + 0.5) * s).astype(np.int64)
    idx[(idx < 0) | (idx >= limit)] = -1
    return idx


def crop_indices(box: tuple[float, float, float], size: int, H: int, W: int,
                 K: np.ndarray | None = None) -> CropInfo:
    """The nearest-neighbour sampling of ``box`` (x0, y0, side) into a ``size`` x ``size`` crop of
    an H x W image. ``K`` (3, 3) px of the original image gives ``K_crop``; with ``K`` None,
    ``K_crop`` is the affine map A from original to crop pixel coordinates
    (``[j, i, 1] = A [u, v, 1]``, so that K_crop = A K for any K)."""
    size = int(size)
    if size < 1:
        raise ValueError(f"crop size must be >= 1, got {size}")
    x0, y0, side = (float(v) for v in box)
    if not side > 0:
        raise ValueError(f"crop box side must be > 0, got {side}")
    s = side / size
    K = np.eye(3) if K is None else K
    return CropInfo(_src(y0, s, size, int(H)), _src(x0, s, size, int(W)),
                    np.array([x0, y0, side, side], dtype=np.float64), crop_K(K, (x0, y0, side), size), size)


def apply_crop(image: np.ndarray, info: CropInfo, fill=0) -> np.ndarray:
    """The (S, S[, C]) crop of ``image`` (H, W[, C]), same dtype; pixels outside the image get ``fill``."""
    return gather_crop(image, info.src_rows, info.src_cols, fill)


def gather_crop(image: np.ndarray, rows: np.ndarray, cols: np.ndarray, fill=0) -> np.ndarray:
    """(len(rows), len(cols)[, C]) pixels ``image[rows[i], cols[j]]`` of ``image`` (H, W[, C]), same
    dtype; ``fill`` where a row or column is -1 (:class:`CropInfo`'s ``src_rows``, ``src_cols``)."""
    img = np.asarray(image)
    r = np.clip(rows, 0, img.shape[0] - 1)
    c = np.clip(cols, 0, img.shape[1] - 1)
    out = img.take(r, axis=0).take(c, axis=1)      # separable: two gathers, faster than one 2D gather
    out_r, out_c = rows < 0, cols < 0
    if out_r.any():
        out[out_r] = fill
    if out_c.any():
        out[:, out_c] = fill
    return out


def backproject_crop(depth_crop_mm: np.ndarray, info: CropInfo, K: np.ndarray) -> np.ndarray:
    """(S, S, 3) float64 camera-frame points mm of the crop's pixels: the back-projection, with the
    ORIGINAL image's ``K`` (3, 3) px, of original pixel (src_cols[j], src_rows[i]) at depth
    ``depth_crop_mm[i, j]`` (planar z, mm); 0 where the depth is 0 or the pixel is outside the image."""
    z = np.asarray(depth_crop_mm, dtype=np.float64) * info.valid
    return backproject_points(z, info.src_rows[:, None], info.src_cols[None, :], K)


def backproject_xyz(depth_mm: np.ndarray, rows: np.ndarray, cols: np.ndarray, K: np.ndarray
                    ) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """(x, y, z) float64 camera-frame coordinates mm of original pixels (``cols``, ``rows``) at
    depths ``depth_mm`` (planar z, mm; the three broadcast together, e.g. (P,) each), with the
    original image's ``K`` (3, 3) px."""
    z = np.asarray(depth_mm, dtype=np.float64)
    K = np.asarray(K, dtype=np.float64)
    v = np.asarray(rows, dtype=np.float64)
    u = np.asarray(cols, dtype=np.float64)
    y = (v - K[1, 2]) * z / K[1, 1]
    x = ((u - K[0, 2]) * z - K[0, 1] * y) / K[0, 0]
    return x, y, z


def backproject_points(depth_mm: np.ndarray, rows: np.ndarray, cols: np.ndarray, K: np.ndarray) -> np.ndarray:
    """(..., 3) float64 camera-frame points mm: :func:`backproject_xyz` stacked on the last axis."""
    return np.stack(backproject_xyz(depth_mm, rows, cols, K), axis=-1)


def normalise_depth(depth_mm: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """(H, W) float32 depth scaled to [0, 1] by the min and max of the pixels in ``mask`` with
    depth > 0: ``(d - min) / (max - min)`` there (0.5 everywhere if max == min), 0 elsewhere."""
    d = np.asarray(depth_mm, dtype=np.float32)
    sel = np.asarray(mask, dtype=bool) & (d > 0)
    out = np.zeros(d.shape, dtype=np.float32)
    if not sel.any():
        return out
    vals = d[sel]
    lo, hi = float(vals.min()), float(vals.max())
    out[sel] = 0.5 if hi <= lo else (vals - lo) / (hi - lo)
    return out


def normalise_input(rgb: np.ndarray, depth_mm: np.ndarray, mask: np.ndarray) -> np.ndarray:
    """The network input (4, S, S) float32 from cropped arrays: ``rgb`` (S, S, 3) float in [0, 1]
    (values are clipped to it), ``depth_mm`` (S, S), ``mask`` (S, S) bool. Channels R, G, B and
    depth normalised by :func:`normalise_depth`, all multiplied by the mask (segmented input)."""
    m = np.asarray(mask, dtype=bool)
    out = np.empty((4, *m.shape), dtype=np.float32)
    out[:3] = np.clip(np.moveaxis(np.asarray(rgb, dtype=np.float32), -1, 0), 0.0, 1.0)
    out[3] = normalise_depth(depth_mm, m)
    out *= m[None]
    return out
