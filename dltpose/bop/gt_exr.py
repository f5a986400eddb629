"""The per-frame ground-truth EXR of the data contract: ``SCENE/gt/IMID.exr``.

Channels (all H x W, scanline, ZSTD compression at level :data:`ZSTD_LEVEL`, lossless):

| channel | type | meaning |
| --- | --- | --- |
| ``depth`` | float32 | planar camera z of the first surface, mm; 0 where there is no surface |
| ``instance`` | uint32 | index into the image's scene_gt list + 1; 0 for background, statics and distractors |
| ``radial.0`` ... ``radial.{N_k-1}`` | float32 | distance mm from the pixel's 3D point to keypoint j of the pixel's own object (raw keypoint order of ``keypoints/obj_OBJID.json``); 0 where instance is 0 |
| ``nocs.x``, ``nocs.y``, ``nocs.z`` | float32 | the pixel's object coordinates normalised per axis by the object's bounding box from models_info, ``(p - min) / size``; 0 where instance is 0 |

Written with the OpenEXR package (OpenCV builds cannot read EXR), to a temporary name then renamed.
"""
from __future__ import annotations

import re
from dataclasses import dataclass
from functools import lru_cache
from pathlib import Path

import numpy as np

from dltpose.bop.fileio import atomic_path
from dltpose.errors import BopFormatError

_RADIAL = re.compile(r"^radial\.(\d+)$")

#: The ZSTD level the EXRs are written with. OpenEXR's ZSTD is Blosc2 (byte shuffle + zstd) at a
#: library-wide level, 5 unless set, which the Python binding does not expose; it is set through
#: the C function its module exports. Measured on a 640x480 IC-BIN frame (9 channels, 11 MB
#: raw): level 5 about 190 ms and 2.28 MB, level 4 about 80 ms and 2.30 MB. Levels 1-3 are no
#: faster here, and their bytes depend on which zstd the process has bound: the binding's zstd
#: symbols are interposed by any libzstd.so.1 in the global namespace (Mesa's, pulled in when
#: OpenGL starts, is the system's, or pymeshlab's bundled 1.4.8 when pymeshlab loaded first).
#: Levels 4 and 5 give the same bytes from zstd 1.4.8, 1.5.4, 1.5.7 and the binding's own copy
#: (tests/test_datagen_parts.py), so a seed keeps its bytes whatever the process loaded.
ZSTD_LEVEL = 4


@lru_cache(maxsize=1)
def _zstd_setter():
    """The binding's C setter of its ZSTD level, or None when it has none (it then writes at
    its own default: the same pixels, slower)."""
    import ctypes

    import OpenEXR

    try:
        fn = ctypes.CDLL(OpenEXR.__file__).exr_set_default_zstd_compression_level
    except (OSError, AttributeError):
        return None
    fn.argtypes, fn.restype = [ctypes.c_int], None
    return fn


def _set_zstd_level() -> None:
    """Set the binding's process-wide ZSTD level to :data:`ZSTD_LEVEL`. Called before every
    write (one C call), so that whatever else in the process set the level, ours is used."""
    fn = _zstd_setter()
    if fn is not None:
        fn(ZSTD_LEVEL)


@dataclass
class GtFrame:
    """The EXR's content: ``depth_mm`` (H, W) float32, ``instance`` (H, W) uint32,
    ``radial_mm`` (H, W, N_k) float32, ``nocs`` (H, W, 3) float32."""
    depth_mm: np.ndarray
    instance: np.ndarray
    radial_mm: np.ndarray
    nocs: np.ndarray


def write_gt_exr(path: str | Path, frame: GtFrame, atomic: bool = True) -> None:
    """Write one frame's ground truth (see the module docstring), atomically unless ``atomic``
    is False (then straight to ``path``, whose folder must exist:
    :func:`dltpose.bop.fileio.write_bytes` says when that is safe)."""
    import OpenEXR

    d = np.ascontiguousarray(frame.depth_mm, dtype=np.float32)
    H, W = d.shape
    channels = {"depth": d, "instance": np.ascontiguousarray(frame.instance, dtype=np.uint32)}
    radial = np.asarray(frame.radial_mm, dtype=np.float32).reshape(H, W, -1)
    for j in range(radial.shape[2]):
        channels[f"radial.{j}"] = np.ascontiguousarray(radial[:, :, j])
    nocs = np.asarray(frame.nocs, dtype=np.float32).reshape(H, W, 3)
    for j, a in enumerate("xyz"):
        channels[f"nocs.{a}"] = np.ascontiguousarray(nocs[:, :, j])
    header = {"compression": OpenEXR.ZSTD_COMPRESSION, "type": OpenEXR.scanlineimage}  # lossless, faster than ZIP
    _set_zstd_level()
    if not atomic:
        with OpenEXR.File(header, channels) as f:
            f.write(str(path))
        return
    with atomic_path(path) as tmp:
        with OpenEXR.File(header, channels) as f:
            f.write(str(tmp))


def read_gt_exr(path: str | Path) -> GtFrame:
    """Read a ground-truth EXR; missing channels or wrong types raise :class:`BopFormatError`."""
    import OpenEXR

    path = Path(path)
    if not path.is_file():
        raise BopFormatError(path, None, "file not found")
    try:
        with OpenEXR.File(str(path)) as f:
            ch = {k: np.array(v.pixels) for k, v in f.channels().items()}
    except Exception as exc:  # the binding raises plain RuntimeErrors for corrupt files
        raise BopFormatError(path, None, f"not a readable EXR file ({exc})") from None
    for name in ("depth", "instance", "nocs.x", "nocs.y", "nocs.z"):
        if name not in ch:
            raise BopFormatError(path, f"channel '{name}'", f"missing (channels present: {', '.join(sorted(ch))})")
    if ch["instance"].dtype != np.uint32:
        raise BopFormatError(path, "channel 'instance'", f"expected uint32, got {ch['instance'].dtype}")
    idx = sorted(int(m.group(1)) for k in ch if (m := _RADIAL.match(k)))
    if idx != list(range(len(idx))):
        raise BopFormatError(path, "channels 'radial.*'", f"expected radial.0 ... radial.N-1, got {idx}")
    H, W = ch["depth"].shape
    radial = np.stack([ch[f"radial.{j}"] for j in idx], axis=2) if idx else np.zeros((H, W, 0), np.float32)
    nocs = np.stack([ch[f"nocs.{a}"] for a in "xyz"], axis=2)
    return GtFrame(ch["depth"].astype(np.float32, copy=False), ch["instance"], radial.astype(np.float32, copy=False),
                   nocs.astype(np.float32, copy=False))
