"""BOP'19 results CSV: ``scene_id,im_id,obj_id,score,R,t,time``.

``R`` is 9 numbers row-wise and ``t`` 3 numbers in mm, each space-separated, mapping model to
camera; ``time`` is the wall-clock seconds spent on the whole image (the same for every estimate
of an image; -1 if not measured). Files are named ``METHOD_DATASET-SPLIT.csv``.
"""
from __future__ import annotations

import csv
import io
import math
import re
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from dltpose.bop.fields import check_rotation
from dltpose.bop.fileio import write_text_atomic
from dltpose.errors import BopFormatError

HEADER = ["scene_id", "im_id", "obj_id", "score", "R", "t", "time"]
_NAME_RE = re.compile(r"^(?P<method>[^_/]+)_(?P<dataset>[A-Za-z0-9]+)-(?P<split>[A-Za-z0-9_]+)\.csv$")


@dataclass
class PoseEstimate:
    """One estimate: rotation ``R`` (3, 3) and translation ``t_mm`` (3,), model -> camera."""
    scene_id: int
    im_id: int
    obj_id: int
    score: float
    R: np.ndarray
    t_mm: np.ndarray
    time_s: float = -1.0


def results_filename(method: str, dataset: str, split: str = "test") -> str:
    """``METHOD_DATASET-SPLIT.csv``; BOP splits the name at the first ``_``, so METHOD has none."""
    if not method or "_" in method or "/" in method:
        raise ValueError(f"method name {method!r} must be non-empty and contain no '_' or '/' (BOP naming)")
    return f"{method}_{dataset}-{split}.csv"


def parse_results_filename(name: str | Path) -> tuple[str, str, str]:
    """``(method, dataset, split)`` from a results file name; error if it breaks BOP's pattern."""
    m = _NAME_RE.match(Path(name).name)
    if m is None:
        raise BopFormatError(name, None, "results files must be named METHOD_DATASET-SPLIT.csv "
                                         "(e.g. dltpose_icbin-test.csv; METHOD without '_')")
    return m["method"], m["dataset"], m["split"]


def _fmt(x: float) -> str:
    return repr(float(x))


def dumps_results(estimates: Iterable[PoseEstimate]) -> str:
    buf = io.StringIO()
    buf.write(",".join(HEADER) + "\n")
    for e in estimates:
        R = " ".join(_fmt(x) for x in np.asarray(e.R, dtype=np.float64).ravel())
        t = " ".join(_fmt(x) for x in np.asarray(e.t_mm, dtype=np.float64).ravel())
        buf.write(f"{int(e.scene_id)},{int(e.im_id)},{int(e.obj_id)},{_fmt(e.score)},{R},{t},{_fmt(e.time_s)}\n")
    return buf.getvalue()


def save_results(path: str | Path, estimates: Iterable[PoseEstimate]) -> None:
    """Write a results CSV atomically. Checks that each image has a single time."""
    estimates = list(estimates)
    _check_times(estimates, Path(path), {})
    write_text_atomic(path, dumps_results(estimates))


def _check_times(estimates: list[PoseEstimate], path: Path, lines: dict[int, int]) -> None:
    first: dict[tuple[int, int], tuple[float, int]] = {}
    for i, e in enumerate(estimates):
        key = (e.scene_id, e.im_id)
        if key not in first:
            first[key] = (e.time_s, i)
        elif not math.isclose(first[key][0], e.time_s, rel_tol=0, abs_tol=1e-9):
            t0, i0 = first[key]
            where = f"line {lines[i]}" if lines else f"estimate {i}"
            prev = f"line {lines[i0]}" if lines else f"estimate {i0}"
            raise BopFormatError(path, f"{where}, 'time'",
                                 f"scene {key[0]} image {key[1]} has time {e.time_s} here but {t0} on {prev}; "
                                 "BOP needs one time per image (the time of the whole image)")


def submission_split(split: str) -> str:
    """The split part of a BOP submission's file name: ``test`` for every test split folder
    (``test``, ``test_primesense``, ...: BOP names the file by the task's split, not the sensor),
    else the split itself."""
    return "test" if split == "test" or split.startswith("test_") else split


def check_submission(path: str | Path, estimates: Sequence[PoseEstimate], *,
                     images: Iterable[tuple[int, int]] | None = None, obj_ids: Iterable[int] | None = None) -> None:
    """Check estimates against BOP's submission rules before they are written to ``path``: the
    name ``METHOD_DATASET-SPLIT.csv`` (METHOD without ``_``), proper rotations, finite
    translations and scores, one time per image (>= 0, or -1 for "not measured" throughout), every
    image among ``images`` (the targets' images, when given) and every object among ``obj_ids``
    (when given). The first violation raises BopFormatError naming the estimate."""
    path = Path(path)
    parse_results_filename(path)
    estimates = list(estimates)
    _check_times(estimates, path, {})
    keep = None if images is None else {(int(s), int(i)) for s, i in images}
    known = None if obj_ids is None else {int(o) for o in obj_ids}
    unmeasured = {e.time_s == -1 for e in estimates}
    for i, e in enumerate(estimates):
        where = f"estimate {i} (scene {e.scene_id} image {e.im_id} object {e.obj_id})"
        check_rotation(np.asarray(e.R, dtype=np.float64), path, f"{where}, 'R'")
        if not (np.all(np.isfinite(e.t_mm)) and np.shape(e.t_mm) == (3,) and math.isfinite(e.score)):
            raise BopFormatError(path, where, "t must be 3 finite numbers (mm) and the score finite")
        if e.time_s < 0 and (e.time_s != -1 or len(unmeasured) > 1):
            raise BopFormatError(path, f"{where}, 'time'", f"{e.time_s}: a time is >= 0 s, or -1 for every estimate")
        if keep is not None and (e.scene_id, e.im_id) not in keep:
            raise BopFormatError(path, where, "the image is not among the test targets' images")
        if known is not None and e.obj_id not in known:
            raise BopFormatError(path, where, f"object {e.obj_id} is not in this dataset (known: {sorted(known)})")


def load_results(path: str | Path, known_obj_ids: Iterable[int] | None = None) -> list[PoseEstimate]:
    """Read and check a results CSV the way BOP's submission checker does: seven fields a line,
    integer ids, finite numbers, proper rotation matrices, one time per image and, if
    ``known_obj_ids`` is given, object ids that the dataset has."""
    path = Path(path)
    known = set(int(i) for i in known_obj_ids) if known_obj_ids is not None else None
    try:
        text = path.read_text(encoding="utf-8")
    except FileNotFoundError:
        raise BopFormatError(path, None, "file not found") from None
    rows = list(csv.reader(io.StringIO(text)))
    if not rows:
        raise BopFormatError(path, None, "empty file; expected the header " + ",".join(HEADER))
    if [c.strip() for c in rows[0]] != HEADER:
        raise BopFormatError(path, "line 1", f"expected the header {','.join(HEADER)}, got {','.join(rows[0])}")
    out: list[PoseEstimate] = []
    lines: dict[int, int] = {}
    for n, row in enumerate(rows[1:], start=2):
        if not row or all(not c.strip() for c in row):
            continue
        if len(row) != 7:
            raise BopFormatError(path, f"line {n}", f"expected 7 comma-separated fields ({','.join(HEADER)}), got {len(row)}")

        def num(i: int, integer: bool = False) -> float:
            s = row[i].strip()
            try:
                v = float(s)
            except ValueError:
                raise BopFormatError(path, f"line {n}, '{HEADER[i]}'", f"expected a number, got {s!r}") from None
            if not math.isfinite(v) or (integer and (not v.is_integer() or v < 0)):
                kind = "a non-negative integer" if integer else "a finite number"
                raise BopFormatError(path, f"line {n}, '{HEADER[i]}'", f"expected {kind}, got {s!r}")
            return v

        def vec(i: int, k: int) -> np.ndarray:
            parts = row[i].split()
            if len(parts) != k:
                raise BopFormatError(path, f"line {n}, '{HEADER[i]}'", f"expected {k} space-separated numbers, got {len(parts)}")
            try:
                v = np.array([float(p) for p in parts])
            except ValueError:
                raise BopFormatError(path, f"line {n}, '{HEADER[i]}'", f"expected numbers, got {row[i]!r}") from None
            if not np.all(np.isfinite(v)):
                raise BopFormatError(path, f"line {n}, '{HEADER[i]}'", "non-finite value")
            return v

        scene_id, im_id, obj_id = int(num(0, True)), int(num(1, True)), int(num(2, True))
        if known is not None and obj_id not in known:
            raise BopFormatError(path, f"line {n}, 'obj_id'",
                                 f"object {obj_id} is not in this dataset (known: {sorted(known)})")
        R = check_rotation(vec(4, 9).reshape(3, 3), path, f"line {n}, 'R'")
        out.append(PoseEstimate(scene_id, im_id, obj_id, num(3), R, vec(5, 3), num(6)))
        lines[len(out) - 1] = n
    _check_times(out, path, lines)
    return out
