"""The symmetries a ``models_info.json`` lists, checked against the object's mesh.

    check_symmetries(models_dir, infos, obj_ids, info_path)   # raises SymmetryMismatchError

Every listed element is checked, as listed (not the group they generate): each
``symmetries_discrete`` transform T (4x4, row-major, t in mm, model frame) and each
``symmetries_continuous`` axis (unit ``axis`` through ``offset`` mm), the latter as the rotations
about it by :data:`CONTINUOUS_TEST_DEG` (15°, 45°, ..., 345°: every 30°, off the multiples of 30°
so that a 12-sided prism listed as round fails at 15°; only a shape whose rotations about the axis
form a group of order divisible by 24 passes them all without being round, and a 24-gon lies
within 1 % of its radius of its circle). An element's distance is the largest distance (mm)
from a transformed model vertex ``T v`` to the model's surface, exact
(:class:`dltpose.geometry.shape.SurfaceDistance`); for an axis, the worst of its angles. It must
be at most :data:`TOLERANCE_FRACTION` (5 %) of the object's diameter.

Why 5 %: it is BOP's strictest MSSD threshold: a listed near-symmetry S that moves no vertex
farther than that from the surface gives twin poses T and T S whose surfaces lie closer to each
other than the pose errors BOP scores as correct at every MSSD threshold. Measured with this
check: YCB-V's master chef can (diameter 172.1 mm) moves 1.59 mm (0.92 %) about its axis and
3.20 mm (1.86 %) under its end-over-end half-turn; YCB-V's cracker box, a geometric box whose
three half-turns the geometric detector (:mod:`dltpose.geometry.symmetry`, 99.5 % quantile at
most 3 %) accepts, 6.38 to 9.94 mm (2.4 to 3.7 % of 269.6 mm); the built-in IC-BIN cup 0.011 mm
about its axis. The wrong half-turns of issue 29 (a 60 x 60 x 110 mm square prism's half-turns
about axes at 22.5° and 67.5° to its sides) move a corner 30 √2 - 30 = 12.43 mm off the prism,
8.9 % of its 138.9 mm diameter.

Cost: about 0.05 to 0.5 s an element on a 2-core machine (10,000-vertex scans), so the
measured distances are cached (:func:`cache_dir`), keyed by the model file's bytes and the
object's listed symmetries; a second open reads them back. The check runs where a dataset is
opened (:func:`dltpose.datasets.open_dataset`: generation, ``dataset_info``, the analysis), where
training and the oracle read a data folder's objects (:func:`dltpose.learn.samples.load_object_specs`)
and where inference reads them (``dltpose.infer``). Setting the environment variable
``DLTPOSE_TRUST_SYMMETRIES=1`` skips it, in every command and the pipeline's stages (one note line
says so): for symmetries the user knows better than the geometry (a texture that breaks a shape's
symmetry is not the problem here: that makes a listed symmetry missing, not wrong).
"""
from __future__ import annotations

import hashlib
import json
import os
from dataclasses import asdict, dataclass
from pathlib import Path
from typing import Iterable

import numpy as np

from dltpose import caches
from dltpose.bop.fields import floats
from dltpose.bop.fileio import write_text_atomic
from dltpose.bop.layout import model_path, models_info_path
from dltpose.bop.models import load_model
from dltpose.bop.models_info import ModelInfo
from dltpose.cli import note
from dltpose.errors import BopFormatError

#: An element may move a model vertex at most this fraction of the diameter off the surface.
TOLERANCE_FRACTION = 0.05
#: The rotations (degrees) about a continuous axis that are checked (module docstring).
CONTINUOUS_TEST_DEG = tuple(15.0 + 30.0 * k for k in range(12))
#: Setting this environment variable to 1 (or true, yes) skips the check.
TRUST_ENV = "DLTPOSE_TRUST_SYMMETRIES"
CACHE_FORMAT = 1

_memo: dict[str, list["ElementCheck"]] = {}
_trust_noted = False


class SymmetryMismatchError(BopFormatError):
    """A symmetry models_info.json lists moves the model off itself by more than the tolerance.
    The message names the models_info file, the object, the element (its index, matrix or axis)
    and the distance in mm."""


@dataclass(frozen=True)
class ElementCheck:
    """One listed element's measurement: ``field`` (``symmetries_discrete[3]``,
    ``symmetries_continuous[0]``), ``what`` (its matrix, or axis and offset, in words),
    ``distance_mm`` (the largest vertex-to-surface distance; for an axis, at its worst angle
    ``angle_deg``)."""
    field: str
    what: str
    distance_mm: float
    angle_deg: float | None = None


def trusted() -> bool:
    """True when ``DLTPOSE_TRUST_SYMMETRIES`` is set to 1 / true / yes (the check is skipped)."""
    return os.environ.get(TRUST_ENV, "").strip().lower() in ("1", "true", "yes")


def cache_dir() -> Path:
    """``$DLTPOSE_CACHE_DIR/symmetry_checks``, else ``$XDG_CACHE_HOME/dltpose/symmetry_checks``,
    else ``~/.cache/dltpose/symmetry_checks``."""
    return caches.cache_dir("symmetry_checks")


def _num(x: float) -> str:
    """A matrix entry or coordinate as the error prints it: 4 significant digits, round-off
    (6.1e-17 for cos 90°) and -0 as 0."""
    s = f"{round(float(x), 9) + 0.0:.4g}"
    return "0" if s == "-0" else s


def _matrix_text(T: np.ndarray) -> str:
    return "[" + ", ".join("[" + ", ".join(_num(x) for x in row) + "]" for row in np.asarray(T)) + "]"


def measure_symmetries(mesh, info: ModelInfo) -> list[ElementCheck]:
    """Each listed element of ``info`` (discrete first, in order, then continuous) measured on
    ``mesh`` (a :class:`dltpose.bop.ply.Mesh`, mm, model frame): see the module docstring."""
    from dltpose.geometry.shape import SurfaceDistance
    from dltpose.geometry.symmetry import transform_about

    surface = SurfaceDistance(mesh)
    V = np.asarray(mesh.vertices, dtype=np.float64)[np.unique(np.asarray(mesh.faces))]

    def worst(T: np.ndarray) -> float:
        return float(surface(V @ T[:3, :3].T + T[:3, 3]).max())

    out = []
    for j, T in enumerate(info.symmetries_discrete):
        T = np.asarray(T, dtype=np.float64)
        out.append(ElementCheck(f"symmetries_discrete[{j}]", f"the matrix {_matrix_text(T)}", worst(T)))
    for j, s in enumerate(info.symmetries_continuous):
        dists = [worst(transform_about(s.axis, np.radians(a), s.offset_mm)) for a in CONTINUOUS_TEST_DEG]
        k = int(np.argmax(np.asarray(dists) >= max(dists) - 1e-9))     # the first worst angle
        out.append(ElementCheck(f"symmetries_continuous[{j}]",
                                f"the axis [{', '.join(_num(x) for x in s.axis)}] through "
                                f"[{', '.join(_num(x) for x in s.offset_mm)}] mm",
                                dists[k], CONTINUOUS_TEST_DEG[k]))
    return out


def _cache_key(model_file: Path, info: ModelInfo) -> str:
    doc = {"format": CACHE_FORMAT, "mesh_sha256": hashlib.sha256(model_file.read_bytes()).hexdigest(),
           "discrete": [floats(T) for T in info.symmetries_discrete],
           "continuous": [[floats(s.axis), floats(s.offset_mm)] for s in info.symmetries_continuous],
           "angles_deg": list(CONTINUOUS_TEST_DEG)}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def _read_cache(key: str) -> list[ElementCheck] | None:
    try:
        doc = json.loads((cache_dir() / f"{key}.json").read_text(encoding="utf-8"))
        if doc.get("key") != key:
            return None
        return [ElementCheck(**e) for e in doc["elements"]]
    except (OSError, ValueError, TypeError, KeyError):
        return None


def _write_cache(key: str, checks: list[ElementCheck]) -> None:
    try:
        write_text_atomic(cache_dir() / f"{key}.json",
                          json.dumps({"key": key, "elements": [asdict(c) for c in checks]}, indent=1))
    except OSError:
        pass                                     # an unwritable cache only costs the next open the time


def object_checks(model_file: Path, info: ModelInfo) -> list[ElementCheck]:
    """The measured elements of one object (:func:`measure_symmetries`), from the cache when its
    model file and listed symmetries were measured before."""
    if not info.is_symmetric:
        return []
    key = _cache_key(model_file, info)
    if key not in _memo:
        checks = _read_cache(key)
        if checks is None:
            checks = measure_symmetries(load_model(model_file), info)
            _write_cache(key, checks)
        _memo[key] = checks
    return _memo[key]


def mismatch_message(obj_id: int, model_file: Path, info: ModelInfo, bad: list[ElementCheck]) -> tuple[str, str]:
    """(field, message) of the error for the failing elements ``bad`` of one object."""
    tol = TOLERANCE_FRACTION * info.diameter_mm
    first = bad[0]
    turned = f", turned by {first.angle_deg:g}°," if first.angle_deg is not None else ""
    also = "".join(f"; so does {b.field} ({b.distance_mm:.2f} mm)" for b in bad[1:])
    msg = (f"{first.what}{turned} is not a symmetry of {model_file}: it moves a model vertex {first.distance_mm:.2f} mm "
           f"from the model's surface, more than {tol:.2f} mm ({TOLERANCE_FRACTION:.0%} of the diameter "
           f"{info.diameter_mm:.2f} mm){also}. Fix the list (python -m dltpose.models_info --models "
           f"{model_file.parent} --symmetries detects them from the mesh) or set {TRUST_ENV}=1 to skip this check")
    return f"object {obj_id}, {first.field}", msg


def check_symmetries(models_dir: str | Path, infos: dict[int, ModelInfo], obj_ids: Iterable[int] | None = None,
                     info_path: str | Path | None = None) -> dict[int, list[ElementCheck]]:
    """Check every symmetry ``infos`` (parsed from ``info_path``, default
    ``models_dir/models_info.json``) lists for the objects ``obj_ids`` (None: all) against
    ``models_dir/obj_OBJID.ply``. Returns ``{obj_id: [ElementCheck]}`` (objects without
    symmetries have an empty list); raises :class:`SymmetryMismatchError` for the first object
    with an element farther than the tolerance. Skipped (returns {}) when
    ``DLTPOSE_TRUST_SYMMETRIES`` is set."""
    global _trust_noted
    models_dir = Path(models_dir)
    info_path = Path(info_path) if info_path is not None else models_info_path(models_dir)
    ids = sorted(infos) if obj_ids is None else sorted(int(i) for i in obj_ids)
    if trusted():
        if not _trust_noted and any(i in infos and infos[i].is_symmetric for i in ids):
            _trust_noted = True
            note(f"{TRUST_ENV} is set: the symmetries in {info_path} are not checked against the models")
        return {}
    out = {}
    for obj_id in ids:
        info = infos.get(obj_id)
        if info is None:
            continue
        model_file = model_path(models_dir, obj_id)
        if not model_file.is_file():
            continue                             # the callers' own checks name a missing model
        out[obj_id] = checks = object_checks(model_file, info)
        bad = [c for c in checks if not c.distance_mm <= TOLERANCE_FRACTION * info.diameter_mm]
        if bad:
            field, msg = mismatch_message(obj_id, model_file, info, bad)
            raise SymmetryMismatchError(info_path, field, msg)
    return out
