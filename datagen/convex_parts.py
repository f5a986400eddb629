"""Convex decomposition of object models, for physics contacts that can be concave.

One job: given a model (a BOP PLY file, or an in-memory mesh), say which convex pieces it
collides as, computed once per model with CoACD (the ``coacd`` package, approximate convex
decomposition) and cached in memory and on disk.

Shapes, units and frames
------------------------
* A model's **convex parts** are a tuple of (P_i, 3) float64 arrays, **mm, in the model frame**
  (the frame of the PLY's vertices): the vertices of each part's convex hull, as CoACD returns
  them. Their union covers the model to within CoACD's concavity threshold; physics collides each
  as a convex hull (:mod:`datagen.physics`).
* A model that is nearly convex keeps **one part: its own vertices** (whose hull is the model's
  hull), so physics treats it exactly as a single hull. The rule (:func:`needs_decomposition`):
  a model is decomposed only if its mesh is closed and encloses at most ``CONVEX_VOLUME_RATIO``
  (0.9) of its convex hull's volume, or if its mesh is not closed (its volume is then unknown;
  CoACD's preprocessing repairs such meshes). IC-BIN's juice carton (ratio 0.96) and the
  generator's primitive distractors (boxes, cylinders, capsules, spheres: ~1) keep their hull;
  the coffee cup (a 0.9 mm paper wall: ratio 0.06) is decomposed.

Determinism
-----------
CoACD is seeded (``DecompositionParams.seed``) and run on **one OpenMP thread**: with several it
processes the pieces of each cutting round in parallel and appends the results in the order the
threads finish, so the parts (and their order) could change between runs. With one thread the
same mesh and parameters give the same bytes in any run and any process; the disk cache makes
that hold across machines too (a cached entry is reused as is).

Cache
-----
In memory (per process, least recently used) and on disk: one ``.npz`` per (mesh content digest,
parameters, CoACD version) in :func:`cache_dir` — ``$DLTPOSE_CACHE_DIR/convex_parts/`` if that
variable is set, else ``$XDG_CACHE_HOME/dltpose/convex_parts/``, else
``~/.cache/dltpose/convex_parts/``. Files are written through a temporary name and a rename (a
crash never leaves a partial entry; concurrent workers write the same bytes); an entry that
cannot be read or does not hold what its name promises is recomputed and rewritten. Deleting the
folder is always safe. The digest of a file is that of its bytes, of an in-memory mesh that of
its float64 vertices and int64 faces. Entries for the built-in IC-BIN models ship in
``assets/convex_parts/`` (read when the cache has none; the key is the content digest, so they
serve every copy of those models, e.g. the generator's output ``models/``), so a fresh machine
does not spend the cup's ~30 s of CoACD.

Shipped entries
---------------
An entry may also be shipped under the key of another file of the same surface
(:func:`ship_parts_as`): the built-in IC-BIN rungs' cups (``icbinnocs``, ``icbinprinted``) are
the plain cup made finer, so physics collides them as the plain cup's parts, stored under their
keys, and no CoACD run is needed for them either. :func:`ship_builtin` refreshes the folder for
the built-in models (run it after ``python -m dltpose.builtin_models`` has rewritten them)::

    python -m datagen.convex_parts --ship-builtin              # into assets/convex_parts/
    python -m datagen.convex_parts --ship-builtin --into DIR   # into another folder

``coacd`` is imported on first use (it loads its own OpenMP runtime).
"""
from __future__ import annotations

import argparse
import ctypes
import glob
import hashlib
import io
import json
from collections import OrderedDict
from dataclasses import asdict, dataclass
from functools import lru_cache
from pathlib import Path
from typing import Mapping, Sequence

import numpy as np

from dltpose import caches
from dltpose.assets import ASSETS_DIR
from dltpose.bop.fileio import write_bytes_atomic
from dltpose.cli import run_cli
from dltpose.errors import DltposeError

CONVEX_VOLUME_RATIO = 0.9      # mesh volume / hull volume above this: keep the single hull
SHIPPED_DIR = ASSETS_DIR / "convex_parts"    # read-only entries of the built-in models (same keys)
CACHE_FORMAT = 1               # bump when the file layout changes: old entries are then ignored


@dataclass(frozen=True)
class DecompositionParams:
    """CoACD's settings (see ``help(coacd.run_coacd)``); every field is part of the cache key.

    ``threshold``: the largest concavity a part may keep, in CoACD's measure (a distance between
    the part and its hull, relative to the model's size). At 0.05 (CoACD's default) and 0.1 the
    cup's hollow stays free, at 0.2 a part reaches into it, at 0.3 it is filled; at 0.05 the
    wall becomes strips of 33-67 degrees (docs/datagen.md). ``max_parts`` caps the part count
    (CoACD then merges past the threshold): Bullet's cost grows with the parts in contact (IC-BIN
    bin scenes: 1.49x the single-hull CPU time with 24 parts, 1.35x with 12, which nest a cup
    9 mm less deep). ``resolution``, ``mcts_*``: CoACD's sampling and cutting-plane search, below
    its defaults (2000; 150, 20, 3) for speed: for the cup (threshold 0.05, 32 parts, 2 threads)
    27 s instead of 64 s, the same free hollow. ``preprocess_mode`` "auto": repair (manifold
    conversion) only meshes that are not closed manifolds. ``seed``: CoACD's random seed."""
    threshold: float = 0.05
    max_parts: int = 24
    resolution: int = 1000
    mcts_iterations: int = 60
    mcts_nodes: int = 10
    mcts_max_depth: int = 2
    preprocess_mode: str = "auto"
    seed: int = 0


DEFAULT_PARAMS = DecompositionParams()


class ConvexPartsError(ValueError):
    """A model could not be decomposed (the message names the model)."""


# ---------------------------------------------------------------------------------------------
# The rule: which models are decomposed

def _is_closed(vertices_mm: np.ndarray, faces: np.ndarray) -> bool:
    """Every edge shared by exactly two faces, in opposite directions (a closed, consistently
    oriented surface), after welding vertices at identical positions (BOP models split vertices
    along texture seams)."""
    _, weld = np.unique(np.asarray(vertices_mm, dtype=np.float64), axis=0, return_inverse=True)
    f = weld.reshape(-1)[np.asarray(faces, dtype=np.int64)]
    f = f[(f[:, 0] != f[:, 1]) & (f[:, 1] != f[:, 2]) & (f[:, 2] != f[:, 0])]
    if len(f) == 0:
        return False
    a = f.reshape(-1)
    b = f[:, [1, 2, 0]].reshape(-1)
    n = int(a.max()) + 1
    directed = a * n + b
    uniq, counts = np.unique(directed, return_counts=True)
    if np.any(counts != 1):
        return False
    return bool(np.all(np.isin(b * n + a, uniq)))


def volume_ratio(vertices_mm: np.ndarray, faces: np.ndarray) -> float | None:
    """The mesh's enclosed volume over its convex hull's volume (1 for a convex solid), or None
    if the mesh is not closed (its volume is then undefined)."""
    from scipy.spatial import ConvexHull
    v = np.asarray(vertices_mm, dtype=np.float64)
    f = np.asarray(faces, dtype=np.int64).reshape(-1, 3)
    if len(f) == 0 or not _is_closed(v, f):
        return None
    a, b, c = v[f[:, 0]], v[f[:, 1]], v[f[:, 2]]
    vol = abs(float(np.einsum("ij,ij->i", a, np.cross(b, c)).sum()) / 6.0)
    try:
        hull = float(ConvexHull(v).volume)
    except Exception:       # flat: no volume either way
        return None
    return vol / hull if hull > 0 else None


def needs_decomposition(vertices_mm: np.ndarray, faces: np.ndarray | None,
                        ratio: float = CONVEX_VOLUME_RATIO) -> bool:
    """Whether a model is decomposed (the rule in the module docstring): a closed mesh enclosing
    at most ``ratio`` of its hull's volume, or a mesh that is not closed; never a mesh without
    faces (a point set has no inside to be concave about)."""
    if faces is None or len(faces) == 0:
        return False
    r = volume_ratio(vertices_mm, faces)
    return r is None or r <= ratio


# ---------------------------------------------------------------------------------------------
# CoACD

@lru_cache(maxsize=1)
def _coacd():
    """The ``coacd`` module, quiet (errors only), and a function that pins its OpenMP runtime to
    one thread in the calling thread (None if the build has no OpenMP)."""
    import coacd
    coacd.set_log_level("error")
    # The PyPI wheels (x86_64, aarch64) bundle their own libgomp (coacd.libs/libgomp-*.so*),
    # loaded with the extension; opening the same path again returns that instance (a build
    # linked to the system's libgomp.so.1 gets that one). omp_set_num_threads sets the calling
    # thread's ICV, so it is called before every run, in the thread that runs it.
    pkg = Path(coacd.__file__).resolve().parent
    libs = sorted(glob.glob(str(pkg.parent / "coacd.libs" / "libgomp*.so*")) + glob.glob(str(pkg / "libgomp*.so*")))
    set_threads = None
    for lib in libs + ["libgomp.so.1"]:
        try:
            gomp = ctypes.CDLL(lib)
        except OSError:
            continue
        gomp.omp_set_num_threads.argtypes = [ctypes.c_int]
        set_threads = gomp.omp_set_num_threads
        break
    return coacd, set_threads


def coacd_version() -> str:
    from importlib.metadata import PackageNotFoundError, version
    try:
        return version("coacd")
    except PackageNotFoundError:
        return "unknown"


def decompose(vertices_mm: np.ndarray, faces: np.ndarray, params: DecompositionParams = DEFAULT_PARAMS,
              name: str = "mesh") -> tuple[np.ndarray, ...]:
    """Run CoACD on a mesh (mm, model frame) on one thread: its convex parts (each (P_i, 3)
    float64, mm, model frame), in CoACD's order. No cache (see :func:`mesh_parts`). Raises
    :class:`ConvexPartsError` naming ``name`` if CoACD returns nothing usable."""
    coacd, set_threads = _coacd()
    if set_threads is not None:
        set_threads(1)
    mesh = coacd.Mesh(np.ascontiguousarray(vertices_mm, dtype=np.float64),
                      np.ascontiguousarray(np.asarray(faces).reshape(-1, 3), dtype=np.int32))
    out = coacd.run_coacd(mesh, threshold=params.threshold, max_convex_hull=params.max_parts,
                          preprocess_mode=params.preprocess_mode, resolution=params.resolution,
                          mcts_nodes=params.mcts_nodes, mcts_iterations=params.mcts_iterations,
                          mcts_max_depth=params.mcts_max_depth, seed=params.seed)
    parts = tuple(np.ascontiguousarray(v, dtype=np.float64) for v, _ in out if len(v) >= 4)
    if not parts:
        raise ConvexPartsError(f"{name}: CoACD returned no convex part (threshold {params.threshold})")
    return parts


# ---------------------------------------------------------------------------------------------
# Cache

def cache_dir() -> Path:
    """Where decompositions are kept (module docstring): ``$DLTPOSE_CACHE_DIR/convex_parts``,
    else ``$XDG_CACHE_HOME/dltpose/convex_parts``, else ``~/.cache/dltpose/convex_parts``."""
    return caches.cache_dir("convex_parts")


def cache_key(mesh_digest: str, params: DecompositionParams) -> str:
    """The entry's name: a digest of the mesh's content digest, the parameters, CoACD's version
    and the file format."""
    doc = {"mesh_sha256": mesh_digest, "params": asdict(params), "coacd": coacd_version(), "format": CACHE_FORMAT}
    return hashlib.sha256(json.dumps(doc, sort_keys=True).encode()).hexdigest()


def cache_path(mesh_digest: str, params: DecompositionParams) -> Path:
    return cache_dir() / f"{cache_key(mesh_digest, params)}.npz"


def _read_entry(path: Path, key: str) -> tuple[np.ndarray, ...] | None:
    """The parts stored at ``path``, or None if the file is missing, unreadable, or not an entry
    for ``key`` (truncated, another format, non-finite values)."""
    try:
        with np.load(path, allow_pickle=False) as z:
            if str(z["key"]) != key:
                return None
            v = np.asarray(z["vertices"], dtype=np.float64)
            counts = np.asarray(z["counts"], dtype=np.int64)
    except Exception:       # missing, truncated, not a zip, a field absent: recompute
        return None
    if (v.ndim != 2 or v.shape[1] != 3 or counts.ndim != 1 or len(counts) == 0 or np.any(counts < 4)
            or int(counts.sum()) != len(v) or not np.isfinite(v).all()):
        return None
    return tuple(np.ascontiguousarray(p) for p in np.split(v, np.cumsum(counts)[:-1]))


def _write_entry(path: Path, key: str, parts: tuple[np.ndarray, ...]) -> None:
    buf = io.BytesIO()
    np.savez(buf, key=np.array(key), vertices=np.concatenate(parts).astype(np.float64),
             counts=np.array([len(p) for p in parts], dtype=np.int64))
    write_bytes_atomic(path, buf.getvalue())


def _cached(mesh_digest: str, vertices_mm: np.ndarray, faces: np.ndarray, params: DecompositionParams,
            name: str) -> tuple[np.ndarray, ...]:
    key = cache_key(mesh_digest, params)
    path = cache_dir() / f"{key}.npz"
    parts = _read_entry(path, key)
    if parts is None:
        parts = _read_entry(SHIPPED_DIR / f"{key}.npz", key)
    if parts is None:
        parts = decompose(vertices_mm, faces, params, name)
        try:
            _write_entry(path, key, parts)
        except OSError:      # a read-only or full cache folder costs time, never the result
            pass
    for p in parts:
        p.setflags(write=False)          # shared through the in-memory caches
    return parts


def _single(vertices_mm: np.ndarray) -> tuple[np.ndarray, ...]:
    v = np.array(vertices_mm, dtype=np.float64)
    v.setflags(write=False)
    return (v,)


@lru_cache(maxsize=64)
def _file_parts(path: str, mtime_ns: int, size: int, params: DecompositionParams,
                ratio: float) -> tuple[np.ndarray, ...]:
    from dltpose.bop import load_model
    m = load_model(path)
    if not needs_decomposition(m.vertices, m.faces, ratio):
        return _single(m.vertices)
    digest = hashlib.sha256(Path(path).read_bytes()).hexdigest()
    return _cached(digest, m.vertices, m.faces, params, path)


def file_parts(path: str | Path, params: DecompositionParams = DEFAULT_PARAMS,
               ratio: float = CONVEX_VOLUME_RATIO) -> tuple[np.ndarray, ...]:
    """The convex parts of a BOP model file (mm, model frame; module docstring): one part (the
    model's vertices) for a nearly convex model, else CoACD's, from the memory cache (keyed by
    path, modification stamp, size and parameters), else the disk cache (keyed by the file's
    content digest and the parameters), else computed and stored in both."""
    p = Path(path).resolve()
    st = p.stat()
    return _file_parts(str(p), st.st_mtime_ns, st.st_size, params, float(ratio))


_MESH_PARTS: OrderedDict = OrderedDict()       # in-memory meshes: (digest, params, ratio) -> parts (LRU)
_MESH_PARTS_MAX = 64


def mesh_parts(vertices_mm: np.ndarray, faces: np.ndarray | None, params: DecompositionParams = DEFAULT_PARAMS,
               ratio: float = CONVEX_VOLUME_RATIO, name: str = "mesh") -> tuple[np.ndarray, ...]:
    """:func:`file_parts` for an in-memory mesh (vertices (V, 3) mm, faces (F, 3) or None),
    keyed by the digest of its float64 vertices and int64 faces; ``name`` appears in errors."""
    v = np.ascontiguousarray(vertices_mm, dtype=np.float64)
    f = np.ascontiguousarray(np.zeros((0, 3)) if faces is None else faces, dtype=np.int64).reshape(-1, 3)
    h = hashlib.sha256()
    for a in (v, f):
        h.update(str(a.shape).encode())
        h.update(a.tobytes())
    digest = h.hexdigest()
    key = (digest, params, float(ratio))
    if key in _MESH_PARTS:
        _MESH_PARTS.move_to_end(key)
        return _MESH_PARTS[key]
    parts = _cached(digest, v, f, params, name) if needs_decomposition(v, f, ratio) else _single(v)
    _MESH_PARTS[key] = parts
    while len(_MESH_PARTS) > _MESH_PARTS_MAX:
        _MESH_PARTS.popitem(last=False)
    return parts


def clear_memory_cache() -> None:
    """Forget the in-memory decompositions (the disk cache stays)."""
    _file_parts.cache_clear()
    _MESH_PARTS.clear()


# ---------------------------------------------------------------------------------------------
# Shipped entries: assets/convex_parts/

def file_key(path: str | Path, params: DecompositionParams = DEFAULT_PARAMS) -> str:
    """The cache key of a model file: that of its bytes' digest and ``params``."""
    return cache_key(hashlib.sha256(Path(path).read_bytes()).hexdigest(), params)


def ship_parts_as(source: str | Path, target: str | Path, shipped_dir: str | Path = SHIPPED_DIR,
                  params: DecompositionParams = DEFAULT_PARAMS) -> Path:
    """Store the convex parts of the model file ``source`` (:func:`file_parts`: from the caches,
    else CoACD) in ``shipped_dir`` under the key of the model file ``target``, so that
    :func:`file_parts` of ``target`` reads them there. Meant for files of the same surface (a
    finer mesh, other colours): the parts are the source's, whatever the target's shape. Raises
    :class:`ConvexPartsError` if either model keeps its own hull (no entry is ever read for it).
    Returns the entry's path (the same bytes for the same parts: ``np.savez`` stamps no time)."""
    from dltpose.bop import load_model
    for p in (source, target):
        m = load_model(p)
        if not needs_decomposition(m.vertices, m.faces):
            raise ConvexPartsError(f"{p}: nearly convex, physics collides it as its own hull: "
                                   "there are no convex parts to ship")
    parts = file_parts(source, params)
    key = file_key(target, params)
    path = Path(shipped_dir) / f"{key}.npz"
    _write_entry(path, key, parts)
    return path


def ship_builtin(shipped_dir: str | Path = SHIPPED_DIR, models_dirs: Mapping[str, Path] | None = None,
                 params: DecompositionParams = DEFAULT_PARAMS) -> list[Path]:
    """Refresh ``shipped_dir`` for the built-in IC-BIN models: every plain model that is
    decomposed (the cup) ships its parts under its own key and under the key of the same object
    in every other rung (``models_dirs``: rung -> models folder, default
    :data:`dltpose.datasets.builtin_models.RUNG_MODELS_DIRS`; the plain rung's folder is the
    source). An entry of ``shipped_dir`` under no current model's key (a model regenerated since
    it was shipped) is removed. Returns the entries' paths, sorted."""
    from dltpose.bop import load_model
    from dltpose.bop.layout import model_ids, model_path
    from dltpose.datasets.builtin_models import RUNG_MODELS_DIRS
    dirs = dict(RUNG_MODELS_DIRS if models_dirs is None else models_dirs)
    plain = Path(dirs["plain"])
    shipped_dir = Path(shipped_dir)
    shipped_dir.mkdir(parents=True, exist_ok=True)
    written = set()
    for obj_id in model_ids(plain):
        source = model_path(plain, obj_id)
        m = load_model(source)
        if not needs_decomposition(m.vertices, m.faces):
            continue
        for d in dirs.values():
            if model_path(d, obj_id).is_file():
                written.add(ship_parts_as(source, model_path(d, obj_id), shipped_dir, params))
    for old in shipped_dir.glob("*.npz"):
        if old not in written:
            old.unlink()
    return sorted(written)


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(
        prog="python -m datagen.convex_parts",
        description="The convex-parts entries shipped in assets/convex_parts/ (physics' collision "
                    "shapes of concave models, read when the cache has none).")
    ap.add_argument("--ship-builtin", action="store_true",
                    help="refresh them for the built-in IC-BIN models: the plain cup's parts under its own key "
                         "and under the rung cups' keys (icbinnocs, icbinprinted); entries of no current model "
                         "are removed. Run it after python -m dltpose.builtin_models")
    ap.add_argument("--into", type=Path, default=SHIPPED_DIR, metavar="DIR",
                    help="the folder of shipped entries (default: assets/convex_parts)")
    args = ap.parse_args(argv)
    if not args.ship_builtin:
        ap.error("nothing to do: add --ship-builtin")
    try:
        paths = ship_builtin(args.into)
    except ConvexPartsError as e:
        raise DltposeError(str(e)) from e
    for p in paths:
        print(f"shipped {p}")
    return 0


if __name__ == "__main__":
    run_cli(main)
