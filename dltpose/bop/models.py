"""Loading a dataset's object models with the checks that catch the usual mistakes: a missing
model for an object id, and a model in metres where BOP expects millimetres. A model whose PLY
names a texture image (``comment TextureFile NAME``) that is not beside it loads as untextured,
with one note line per model and process (the code reads geometry and vertex colours only)."""
from __future__ import annotations

from pathlib import Path
from typing import Iterable

import numpy as np

from dltpose.bop.layout import model_ids, model_path
from dltpose.bop.ply import Mesh, read_ply
from dltpose.cli import note
from dltpose.errors import BopFormatError

# No object of any pose dataset is smaller than 2 mm across, and a model exported in metres is
# (for objects up to 2 m) below this, so the extent alone separates the two units.
MIN_EXTENT_MM = 2.0
_untextured_noted: set[Path] = set()


def check_units_mm(mesh: Mesh, path: str | Path) -> None:
    """Raise if the mesh's bounding-box diagonal says it is not in millimetres."""
    if len(mesh.vertices) == 0:
        raise BopFormatError(path, "element 'vertex'", "the model has no vertices")
    extent = float(np.linalg.norm(mesh.vertices.max(0) - mesh.vertices.min(0)))
    if extent < MIN_EXTENT_MM:
        raise BopFormatError(path, "vertex coordinates",
                             f"the model is only {extent:.4g} units across; BOP models are in millimetres, "
                             "so this one is probably in metres: scale it by 1000")


def load_model(path: str | Path, check_units: bool = True) -> Mesh:
    """Read one BOP model (PLY, mm, object frame). A texture image the PLY names but that is not
    in its folder is dropped (``texture_file`` None) with one note line."""
    mesh = read_ply(path)
    if mesh.texture_file and not (Path(path).parent / mesh.texture_file).is_file():
        where = Path(path).resolve()
        if where not in _untextured_noted:
            _untextured_noted.add(where)
            note(f"{path} names the texture {mesh.texture_file}, which is not in {Path(path).parent}: "
                 f"using the model untextured")
        mesh.texture_file = None
    if check_units:
        check_units_mm(mesh, path)
    if len(mesh.faces) == 0:
        raise BopFormatError(path, "element 'face'", "the model has no faces (a point cloud is not a model)")
    return mesh


def load_models(models_dir: str | Path, obj_ids: Iterable[int] | None = None) -> dict[int, Mesh]:
    """Load ``obj_OBJID.ply`` for each id (default: every model in the folder)."""
    models_dir = Path(models_dir)
    present = model_ids(models_dir)
    ids = list(obj_ids) if obj_ids is not None else present
    if not ids:
        raise BopFormatError(models_dir, None, "no object models (obj_OBJID.ply, six-digit ids) in this folder")
    out = {}
    for obj_id in ids:
        p = model_path(models_dir, obj_id)
        if not p.is_file():
            raise BopFormatError(p, None, f"object {obj_id} has no model: file not found "
                                          f"(models present: {present or 'none'})")
        out[int(obj_id)] = load_model(p)
    return out
