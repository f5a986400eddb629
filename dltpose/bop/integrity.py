"""Quick structural checks of a split's image files, read before long work starts.

A truncated or half-copied image is otherwise found only when a training loop reaches the frame,
minutes in, with a decoder's cryptic message. These checks read a few bytes per file, no pixels:

* PNG: the signature, the IHDR chunk (width, height) and the closing IEND chunk at the very end
  (a truncated PNG lacks it);
* JPEG: the start-of-image marker, the start-of-frame segment (width, height) and the
  end-of-image marker at the end (trailing zero bytes allowed);
* TIFF (ITODD's gray images): the header only;
* OpenEXR (single-part scanline, as :mod:`dltpose.bop.gt_exr` writes): the magic number, the
  header's attributes (dataWindow gives the size), then the chunk offset table, every chunk's
  8-byte header (y, size) and its data within the file. A table of zeros (the writer never
  finished) or a chunk past the end is an error.

Each check raises :class:`~dltpose.errors.BopFormatError` naming the file and saying, in words,
what is wrong; a good file returns its (width, height) in pixels (a TIFF: None). Files are memory-mapped, so
only the pages these bytes lie in are read.
"""
from __future__ import annotations

import mmap
import struct
from contextlib import contextmanager
from pathlib import Path
from typing import Iterator

from dltpose.errors import BopFormatError

PNG_SIGNATURE = b"\x89PNG\r\n\x1a\n"
PNG_IEND = b"\x00\x00\x00\x00IEND\xaeB`\x82"
EXR_MAGIC = b"\x76\x2f\x31\x01"
_EXR_TILED, _EXR_DEEP, _EXR_MULTIPART = 0x200, 0x800, 0x1000
_MAX_HEADER = 1 << 20
_JPEG_SOF = {0xC0, 0xC1, 0xC2, 0xC3, 0xC5, 0xC6, 0xC7, 0xC9, 0xCA, 0xCB, 0xCD, 0xCE, 0xCF}


@contextmanager
def _mapped(path: Path) -> Iterator[bytes]:
    """The file's bytes, memory-mapped: slicing reads only the pages it touches (b"" when empty)."""
    try:
        with open(path, "rb") as f:
            if f.seek(0, 2) == 0:
                yield b""
                return
            with mmap.mmap(f.fileno(), 0, access=mmap.ACCESS_READ) as m:
                yield m
    except FileNotFoundError:
        raise BopFormatError(path, None, "file not found") from None
    except OSError as e:
        raise BopFormatError(path, None, f"cannot read it ({e.strerror or e})") from None


def check_png(path: str | Path) -> tuple[int, int]:
    """(width, height) of a structurally complete PNG file (see the module docstring)."""
    path = Path(path)
    with _mapped(path) as b:
        if b[:8] != PNG_SIGNATURE:
            raise BopFormatError(path, None, f"not a PNG file ({len(b)} bytes, no PNG signature)")
        if len(b) < 33 or b[12:16] != b"IHDR":
            raise BopFormatError(path, None, f"truncated PNG: {len(b)} bytes, no complete IHDR header")
        if b[-len(PNG_IEND):] != PNG_IEND:
            raise BopFormatError(path, None, f"truncated PNG: {len(b)} bytes and no closing IEND chunk "
                                             f"(an interrupted write or copy); re-render or restore it")
        return struct.unpack(">II", b[16:24])


def check_jpeg(path: str | Path) -> tuple[int, int]:
    """(width, height) of a structurally complete JPEG file: SOI at the start, a start-of-frame
    segment (the size), EOI at the end."""
    path = Path(path)
    with _mapped(path) as b:
        if b[:2] != b"\xff\xd8":
            raise BopFormatError(path, None, f"not a JPEG file ({len(b)} bytes, no start-of-image marker)")
        if not b[-4096:].rstrip(b"\x00").endswith(b"\xff\xd9"):
            raise BopFormatError(path, None, f"truncated JPEG: {len(b)} bytes and no end-of-image marker "
                                             f"(an interrupted write or copy); re-render or restore it")
        i = 2
        while i + 9 <= len(b):          # segments until start-of-scan: FF, marker, 2-byte length
            if b[i] != 0xFF:
                break
            marker = b[i + 1]
            if marker == 0xFF:
                i += 1
                continue
            (length,) = struct.unpack(">H", b[i + 2:i + 4])
            if marker in _JPEG_SOF:
                h, w = struct.unpack(">HH", b[i + 5:i + 9])
                return w, h
            if marker == 0xDA:
                break
            i += 2 + length
        raise BopFormatError(path, None, "JPEG without a start-of-frame segment before its image data")


def check_tiff(path: str | Path) -> None:
    """A TIFF file's byte-order mark and magic number (its size needs the first IFD: not read)."""
    path = Path(path)
    with _mapped(path) as b:
        if b[:4] not in (b"II*\x00", b"MM\x00*") or len(b) < 16:
            raise BopFormatError(path, None, f"not a TIFF file ({len(b)} bytes, no TIFF header)")


def check_image(path: str | Path) -> tuple[int, int] | None:
    """The check of an image file by its extension (.png, .jpg/.jpeg, .tif/.tiff): its (width,
    height), or None for a TIFF."""
    ext = Path(path).suffix.lower()
    if ext == ".png":
        return check_png(path)
    if ext in (".jpg", ".jpeg"):
        return check_jpeg(path)
    if ext in (".tif", ".tiff"):
        return check_tiff(path)
    raise BopFormatError(path, None, f"unsupported image extension {ext!r} (.png, .jpg or .tif)")


def check_exr(path: str | Path) -> tuple[int, int]:
    """(width, height) of a structurally complete single-part scanline OpenEXR file (see the
    module docstring); tiled, deep and multi-part files get the header check only."""
    path = Path(path)
    with _mapped(path) as b:
        return _check_exr(path, b)


def _check_exr(path: Path, b) -> tuple[int, int]:
    """:func:`check_exr` on the file's bytes ``b`` (bytes or a memory map)."""
    n = len(b)
    if n < 8 or b[:4] != EXR_MAGIC:
        raise BopFormatError(path, None, f"not an OpenEXR file ({n} bytes, no OpenEXR magic number)")
    flags = struct.unpack("<I", b[4:8])[0]
    pos, window, header_done = 8, None, False
    while pos < min(n, _MAX_HEADER):
        end = b.find(b"\0", pos)
        if end < 0:
            break
        name = b[pos:end]
        pos = end + 1
        if not name:
            header_done = True
            break
        end = b.find(b"\0", pos)
        if end < 0 or end + 5 > n:
            break
        kind = b[pos:end]
        size = struct.unpack("<i", b[end + 1:end + 5])[0]
        pos = end + 5
        if size < 0 or pos + size > n:
            break
        if name == b"dataWindow" and kind == b"box2i" and size == 16:
            window = struct.unpack("<4i", b[pos:pos + 16])
        pos += size
    if not header_done:
        raise BopFormatError(path, None, f"truncated OpenEXR: {n} bytes, the header does not end "
                                         f"(an interrupted write or copy); re-render or restore it")
    if window is None:
        raise BopFormatError(path, "header", "no dataWindow attribute")
    width, height = window[2] - window[0] + 1, window[3] - window[1] + 1
    if width < 1 or height < 1:
        raise BopFormatError(path, "header 'dataWindow'", f"empty image window {list(window)}")
    if flags & (_EXR_TILED | _EXR_DEEP | _EXR_MULTIPART):
        return width, height
    if pos + 8 > n:
        raise BopFormatError(path, None, f"truncated OpenEXR: {n} bytes, the chunk offset table is missing")
    first = struct.unpack("<Q", b[pos:pos + 8])[0]
    # The chunks follow the offset table, so the first offset says how long the table is.
    chunks = (first - pos) // 8 if first > pos and (first - pos) % 8 == 0 else 0
    if not 1 <= chunks <= height:
        raise BopFormatError(path, None, f"incomplete OpenEXR: the chunk offset table is not valid (first "
                                         f"offset {first}; the writer did not finish?); re-render or restore it")
    if pos + 8 * chunks > n:
        raise BopFormatError(path, None, f"truncated OpenEXR: {n} bytes, its chunk offset table ({chunks} "
                                         f"entries) ends at byte {pos + 8 * chunks}; re-render or restore it")
    offsets = struct.unpack(f"<{chunks}Q", b[pos:pos + 8 * chunks])
    for k, off in enumerate(offsets):
        if off + 8 > n:
            raise BopFormatError(path, None, f"truncated OpenEXR: chunk {k + 1} of {chunks} starts at byte {off}, "
                                             f"the file has {n} bytes (an interrupted write or copy); re-render "
                                             f"or restore it")
        size = struct.unpack("<i", b[off + 4:off + 8])[0]
        if size < 0 or off + 8 + size > n:
            raise BopFormatError(path, None, f"truncated OpenEXR: chunk {k + 1} of {chunks} ends at byte "
                                             f"{off + 8 + size}, the file has {n} bytes (an interrupted write or "
                                             f"copy); re-render or restore it")
    return width, height
