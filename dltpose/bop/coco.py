"""COCO instance annotations as BOP writes them (``scene_gt_coco.json``), with RLE masks.

RLE follows COCO: the mask is read in column-major (Fortran) order and ``counts`` alternates run
lengths of 0s and 1s, starting with 0s (a mask starting with 1 has a first count of 0);
``size`` is ``[height, width]``. Boxes are ``[x, y, w, h]`` in px.

``counts`` is a list of ints (uncompressed, as BOP's ``scene_gt_coco.json``) or COCO's compressed
string (as in BOP's published default detections): every count after the second is stored as its
difference to the count two before, and each value as 5-bit groups, least significant first, one
character each (``48 + group``, ``+ 32`` when another group follows), the last group's bit 4 the
sign.
"""
from __future__ import annotations

import numpy as np


def rle_encode(mask: np.ndarray) -> dict:
    """Uncompressed COCO RLE of an (H, W) bool mask."""
    m = np.asarray(mask, dtype=bool)
    flat = m.ravel(order="F").astype(np.int8)
    change = np.flatnonzero(np.diff(flat)) + 1
    bounds = np.concatenate([[0], change, [flat.size]])
    counts = np.diff(bounds).tolist()
    if flat.size and flat[0] == 1:
        counts = [0] + counts
    return {"counts": [int(c) for c in counts], "size": [int(m.shape[0]), int(m.shape[1])]}


def counts_to_string(counts: list[int]) -> str:
    """COCO's compressed form of RLE counts (see the module docstring)."""
    out = []
    for i, x in enumerate(counts):
        x = int(x) - (int(counts[i - 2]) if i > 2 else 0)
        more = True
        while more:
            c = x & 0x1F
            x >>= 5
            more = x != -1 if c & 0x10 else x != 0
            out.append(chr(48 + (c | 0x20 if more else c)))
    return "".join(out)


def counts_from_string(text: str) -> list[int]:
    """RLE counts from COCO's compressed string (see the module docstring); ValueError when malformed."""
    counts: list[int] = []
    p, n = 0, len(text)
    while p < n:
        x = k = 0
        more = True
        while more:
            if p >= n:
                raise ValueError("compressed RLE string ends inside a count")
            c = ord(text[p]) - 48
            if not 0 <= c < 64:
                raise ValueError(f"compressed RLE string holds the invalid character {text[p]!r} "
                                 f"(codes 48-111 only)")
            x |= (c & 0x1F) << (5 * k)
            more = bool(c & 0x20)
            p += 1
            k += 1
            if not more and c & 0x10:
                x |= -1 << (5 * k)
        if len(counts) > 2:
            x += counts[-2]
        counts.append(x)
    return counts


def rle_counts(rle: dict) -> list[int]:
    """The run lengths of a COCO RLE (``counts`` a list or a compressed string), checked against
    its ``size`` without building the mask: ValueError when negative or not adding up to H * W."""
    h, w = (int(v) for v in rle["size"])
    counts = rle["counts"]
    if isinstance(counts, (str, bytes)):
        counts = counts_from_string(counts.decode("ascii") if isinstance(counts, bytes) else counts)
    counts = [int(c) for c in counts]
    if any(c < 0 for c in counts) or sum(counts) != h * w:
        raise ValueError(f"RLE counts sum to {sum(counts)} (negative runs: {sum(c < 0 for c in counts)}), "
                         f"but size {h} x {w} has {h * w} pixels")
    return counts


def rle_decode(rle: dict) -> np.ndarray:
    """(H, W) bool mask from a COCO RLE, ``counts`` uncompressed (a list) or compressed (a string).
    ValueError when the counts are negative or do not add up to H * W (:func:`rle_counts`)."""
    h, w = (int(v) for v in rle["size"])
    counts = rle_counts(rle)
    vals = np.zeros(h * w, dtype=bool)
    pos, val = 0, False
    for c in counts:
        vals[pos:pos + c] = val
        pos += c
        val = not val
    return vals.reshape((h, w), order="F")


def bbox_xywh(mask: np.ndarray) -> list[int]:
    """BOP's box of a mask: ``[x_min, y_min, width, height]`` px, ``[-1, -1, -1, -1]`` if empty."""
    m = np.asarray(mask, dtype=bool)
    cols = np.flatnonzero(m.any(axis=0))
    if len(cols) == 0:
        return [-1, -1, -1, -1]
    rows = np.flatnonzero(m.any(axis=1))
    return [int(cols[0]), int(rows[0]), int(cols[-1] - cols[0] + 1), int(rows[-1] - rows[0] + 1)]


def rle_from_pixels(rows: np.ndarray, cols: np.ndarray, shape: tuple[int, int]) -> dict:
    """Uncompressed COCO RLE of the mask holding exactly the pixels (rows, cols): the same as
    ``rle_encode`` of that mask, computed from the pixel list alone (no full-image pass)."""
    h, w = int(shape[0]), int(shape[1])
    pos = np.sort(np.asarray(cols, dtype=np.int64) * h + np.asarray(rows, dtype=np.int64))
    if len(pos) == 0:
        return {"counts": [h * w], "size": [h, w]}
    breaks = np.flatnonzero(np.diff(pos) != 1) + 1
    starts = pos[np.concatenate([[0], breaks])]
    ends = pos[np.concatenate([breaks - 1, [len(pos) - 1]])] + 1       # exclusive
    counts = np.empty(2 * len(starts) + 1, dtype=np.int64)
    counts[0] = starts[0]
    counts[1:-1:2] = ends - starts
    counts[2:-1:2] = starts[1:] - ends[:-1]
    counts[-1] = h * w - ends[-1]
    out = counts.tolist()
    if out[-1] == 0:
        out.pop()
    return {"counts": [int(c) for c in out], "size": [h, w]}
