"""Image files of the BOP layout: RGB (PNG/JPEG), 16-bit depth PNG and binary mask PNG.

Depth PNGs hold ``uint16`` values; ``depth_mm = value * depth_scale`` with the depth_scale of the
image's scene_camera entry. 0 means "no measurement". Masks are 8-bit PNGs, 255 inside, 0 outside.
"""
from __future__ import annotations

import struct
import zlib
from functools import lru_cache
from pathlib import Path

import cv2
import numpy as np

from dltpose.bop.fileio import write_bytes
from dltpose.errors import BopFormatError

_UINT16_MAX = 65535


def _read(path: Path, flags: int) -> np.ndarray:
    if not path.is_file():
        raise BopFormatError(path, None, "file not found")
    img = cv2.imread(str(path), flags)
    if img is None:
        raise BopFormatError(path, None, "not a readable image (corrupt or unsupported format)")
    return img


def _encode(path: Path, img: np.ndarray, params: list[int] | None = None) -> bytes:
    ext = path.suffix.lower()
    if ext not in (".png", ".jpg", ".jpeg", ".tif", ".tiff"):
        raise BopFormatError(path, None, f"unsupported image extension {ext!r} (use .png or .jpg)")
    ok, buf = cv2.imencode(ext, img, params or [])
    if not ok:
        raise BopFormatError(path, None, "OpenCV could not encode the image")
    return buf.tobytes()


def read_rgb(path: str | Path) -> np.ndarray:
    """(H, W, 3) uint8 RGB (a grey image is returned as three equal channels)."""
    img = _read(Path(path), cv2.IMREAD_COLOR)
    return cv2.cvtColor(img, cv2.COLOR_BGR2RGB)


def write_rgb(path: str | Path, rgb: np.ndarray, jpeg_quality: int = 95, atomic: bool = True) -> None:
    """Write (H, W, 3) uint8 RGB as PNG or JPEG (by extension), atomically unless ``atomic`` is
    False (:func:`dltpose.bop.fileio.write_bytes`). JPEG keeps full-resolution colour (4:4:4):
    the usual 4:2:0 chroma subsampling bleeds an object's colour across its silhouette, by up
    to 126 grey levels on a 640x480 IC-BIN frame at quality 95 (4:4:4: at most 24, mean 1.1;
    the file 129 instead of 88 KB)."""
    path = Path(path)
    rgb = np.asarray(rgb)
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"{path}: expected an (H, W, 3) uint8 RGB image, got {rgb.shape} {rgb.dtype}")
    params = ([cv2.IMWRITE_JPEG_QUALITY, int(jpeg_quality), cv2.IMWRITE_JPEG_SAMPLING_FACTOR,
               cv2.IMWRITE_JPEG_SAMPLING_FACTOR_444] if path.suffix.lower() in (".jpg", ".jpeg") else None)
    write_bytes(path, _encode(path, cv2.cvtColor(rgb, cv2.COLOR_RGB2BGR), params), atomic)


def read_depth(path: str | Path, depth_scale: float) -> np.ndarray:
    """Depth in millimetres, (H, W) float32, from a 16-bit PNG; 0 where there is no measurement."""
    path = Path(path)
    raw = _read(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2 or raw.dtype != np.uint16:
        raise BopFormatError(path, None, f"a depth PNG must be single-channel 16-bit, got {raw.dtype} "
                                         f"with shape {raw.shape}")
    return raw.astype(np.float32) * np.float32(depth_scale)


def depth_to_png_values(depth_mm: np.ndarray, depth_scale: float, path: str | Path = "<depth>") -> np.ndarray:
    """Quantise depth in mm to BOP's uint16 units (round to nearest); error if it does not fit."""
    d = np.asarray(depth_mm, dtype=np.float64)
    if d.ndim != 2:
        raise ValueError(f"{path}: expected an (H, W) depth map, got shape {d.shape}")
    if not np.all(np.isfinite(d)) or (d < 0).any():
        raise ValueError(f"{path}: depth must be finite and >= 0 mm (0 = no measurement)")
    q = np.rint(d / depth_scale)
    if q.max(initial=0) > _UINT16_MAX:
        raise ValueError(f"{path}: depth up to {d.max():.1f} mm does not fit a 16-bit PNG at depth_scale "
                         f"{depth_scale} mm/unit (max {_UINT16_MAX * depth_scale:.1f} mm); use a larger depth_scale")
    return q.astype(np.uint16)


def encode_depth_png(values: np.ndarray) -> bytes:
    """An (H, W) uint16 image as a 16-bit greyscale PNG.

    A standard PNG with PNG's "Up" filter on every row (each byte minus the one above it, zeros
    above the first: a surface's depth changes little from row to row), one zlib stream at
    level 1. On four 640x480 IC-BIN frames: 9.0 ms and 110 KB a frame, against OpenCV's 12.6 ms and 182 KB."""
    v = np.asarray(values)
    if v.ndim != 2 or v.dtype != np.uint16:
        raise ValueError(f"expected an (H, W) uint16 image, got {v.dtype} with shape {v.shape}")
    h, w = v.shape
    be = v.astype(">u2").view(np.uint8).reshape(h, 2 * w)      # PNG stores samples big-endian
    raw = np.empty((h, 2 * w + 1), dtype=np.uint8)
    raw[:, 0] = 2                                               # filter type Up (above the first row: zeros)
    raw[0, 1:] = be[0]
    np.subtract(be[1:], be[:-1], out=raw[1:, 1:])               # modulo 256, as the filter is defined
    return _grey_png(w, h, 16, zlib.compress(raw.tobytes(), 1))


def write_depth(path: str | Path, depth_mm: np.ndarray, depth_scale: float, atomic: bool = True) -> None:
    """Write depth in mm as a 16-bit PNG of ``round(depth_mm / depth_scale)``
    (:func:`encode_depth_png`), atomically unless ``atomic`` is False
    (:func:`dltpose.bop.fileio.write_bytes`)."""
    path = Path(path)
    if path.suffix.lower() != ".png":
        raise BopFormatError(path, None, "depth images are written as .png")
    write_bytes(path, encode_depth_png(depth_to_png_values(depth_mm, depth_scale, path)), atomic)


def read_mask(path: str | Path) -> np.ndarray:
    """(H, W) bool mask from an 8-bit PNG (any non-zero value is inside)."""
    path = Path(path)
    raw = _read(path, cv2.IMREAD_UNCHANGED)
    if raw.ndim != 2:
        raise BopFormatError(path, None, f"a mask PNG must be single-channel, got shape {raw.shape}")
    return raw > 0


def _png_chunk(tag: bytes, data: bytes) -> bytes:
    return struct.pack(">I", len(data)) + tag + data + struct.pack(">I", zlib.crc32(tag + data))


def _grey_png(w: int, h: int, bit_depth: int, zlib_stream: bytes) -> bytes:
    """A greyscale, non-interlaced PNG file around its image data (one zlib stream of filtered rows)."""
    ihdr = struct.pack(">IIBBBBB", w, h, bit_depth, 0, 0, 0, 0)
    return b"\x89PNG\r\n\x1a\n" + _png_chunk(b"IHDR", ihdr) + _png_chunk(b"IDAT", zlib_stream) + _png_chunk(b"IEND", b"")


def _mask_deflater():
    """A raw deflate stream for mask rows (runs of 0 and 255): level 1 with zlib's run-length
    strategy (Z_RLE: matches at distance 1 only)."""
    return zlib.compressobj(1, zlib.DEFLATED, -15, 8, zlib.Z_RLE)


@lru_cache(maxsize=4096)
def _zeros_deflate(n: int, final: bool) -> bytes:
    """Raw deflate blocks of ``n`` zero bytes, byte-aligned and self-contained (full flush), so
    that they can be spliced into any stream."""
    c = _mask_deflater()
    return c.compress(bytes(n)) + c.flush(zlib.Z_FINISH if final else zlib.Z_FULL_FLUSH)


def _adler32_zeros(adler: int, n: int) -> int:
    """Adler-32 continued over ``n`` zero bytes: s1 is unchanged, s2 grows by n * s1."""
    s1, s2 = adler & 0xFFFF, adler >> 16
    return (((s2 + n * s1) % 65521) << 16) | s1


def encode_mask_png(mask: np.ndarray) -> bytes:
    """An (H, W) bool mask as an 8-bit greyscale PNG (255 inside, 0 outside).

    A standard PNG (filter 0 on every row, one zlib stream), built so that the all-zero rows
    above and below the mask cost nothing: their deflate blocks are cached by length and spliced
    around the compressed rows that hold the mask. About 8x faster than a generic encoder for
    the mostly empty masks of a BOP frame (0.18 vs 1.4 ms at 640x480), which matters at ~90
    masks per frame. Deflate runs with zlib's run-length strategy (:func:`_mask_deflater`),
    made for rows of 0 and 255: on IC-BIN frames a third of the bytes of level 1's
    default strategy (14 against 44 KB for 25 masks), at the same speed."""
    m = np.asarray(mask, dtype=bool)
    h, w = m.shape
    stride = w + 1                                    # filter byte + one byte per pixel
    rows = np.flatnonzero(m.any(axis=1))
    r0, r1 = (int(rows[0]), int(rows[-1]) + 1) if len(rows) else (h, h)
    mid = np.zeros((r1 - r0, stride), dtype=np.uint8)
    mid[:, 1:] = m[r0:r1]
    mid[:, 1:] *= 255
    mid_bytes = mid.tobytes()
    adler = _adler32_zeros(1, r0 * stride)
    adler = zlib.adler32(mid_bytes, adler)
    adler = _adler32_zeros(adler, (h - r1) * stride)
    parts = [b"\x78\x01"]                              # zlib header: deflate, 32 KiB window, fastest
    if r0:
        parts.append(_zeros_deflate(r0 * stride, r0 == h))
    if r1 > r0:
        c = _mask_deflater()
        parts.append(c.compress(mid_bytes) + c.flush(zlib.Z_FINISH if r1 == h else zlib.Z_FULL_FLUSH))
    if r1 < h:
        parts.append(_zeros_deflate((h - r1) * stride, True))
    parts.append(struct.pack(">I", adler))
    return _grey_png(w, h, 8, b"".join(parts))


def write_mask(path: str | Path, mask: np.ndarray, atomic: bool = True) -> None:
    """Write an (H, W) bool mask as an 8-bit PNG (255 inside), atomically unless ``atomic`` is
    False (:func:`dltpose.bop.fileio.write_bytes`)."""
    path = Path(path)
    m = np.asarray(mask)
    if m.ndim != 2 or 0 in m.shape:
        raise ValueError(f"{path}: expected a non-empty (H, W) mask, got shape {m.shape}")
    if path.suffix.lower() != ".png":
        raise BopFormatError(path, None, "masks are written as .png")
    write_bytes(path, encode_mask_png(m), atomic)
