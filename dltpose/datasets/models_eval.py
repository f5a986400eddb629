"""The evaluation models (``models_eval/``) of a dataset that has none, and the command that makes them.

    python -m dltpose.datasets.models_eval --models ROOT/NAME/models [--out ROOT/NAME/models_eval] [--edge-percent 2]

BOP scores poses on "uniformly resampled" copies of the models (``models_eval/``): the pose errors
MSSD and MSPD take a maximum over the model's vertices and VSD renders the model, so a model whose
vertices crowd in detailed parts and thin out on flat faces weights the surface unevenly. BOP's
releases ship them; a custom dataset (``ROOT/NAME/models/`` alone) does not. Here every model is
remeshed isotropically (pymeshlab's explicit isotropic remeshing, 10 iterations) to edges of
``edge_percent`` % of its bounding-box diagonal (default 2 %: a few thousand vertices per object,
about the size of BOP's own evaluation models), no edge operation moving the surface by more than
0.1 % of the diagonal. Measured on the built-in IC-BIN models: 5,733 and 3,950 vertices (from 2,306
and 165), every new vertex on the old surface, the old surface within 0.22 and 0.20 mm (Hausdorff)
of the new; without that surface check the cup's rim lost 3.5 mm. ``models_info.json`` is copied: the
diameters and symmetries are those of the object, whichever mesh stands for it.

:func:`ensure_models_eval` makes the missing ones, atomically, and leaves existing files alone, so
the folder works as a cache beside the models.
"""
from __future__ import annotations

import argparse
import shutil
from pathlib import Path
from typing import Iterable, Sequence

import numpy as np

from dltpose.bop import layout
from dltpose.bop.models import load_model
from dltpose.bop.ply import Mesh, write_ply
from dltpose.cli import note, run_cli
from dltpose.errors import DltposeError

EDGE_PERCENT = 2.0           # target edge length, % of the model's bounding-box diagonal
ITERATIONS = 10              # measured: 3 leave edges of 4-6 mm +- 4-8 mm on the built-in models, 10 are uniform
MAX_SURF_PERCENT = 0.1       # no edge operation may move the surface further (% of the diagonal): keeps thin rims


def models_eval_dir(dataset_dir: str | Path) -> Path:
    """``DATASET/models_eval``: BOP's evaluation models, or this module's."""
    return Path(dataset_dir) / "models_eval"


def resample_for_eval(mesh: Mesh, edge_percent: float = EDGE_PERCENT, iterations: int = ITERATIONS) -> Mesh:
    """The mesh remeshed isotropically to edges of ``edge_percent`` % of its bounding-box diagonal
    (vertices mm, faces counter-clockwise as given); no colours, normals or texture."""
    try:
        import bpy  # noqa: F401  -- must be loaded before pymeshlab in a process that uses both (Embree)
    except ImportError:
        pass
    import pymeshlab

    ms = pymeshlab.MeshSet()
    ms.add_mesh(pymeshlab.Mesh(np.asarray(mesh.vertices, dtype=np.float64), np.asarray(mesh.faces, dtype=np.int32)))
    ms.meshing_isotropic_explicit_remeshing(iterations=int(iterations),
                                            targetlen=pymeshlab.PercentageValue(float(edge_percent)),
                                            checksurfdist=True, maxsurfdist=pymeshlab.PercentageValue(MAX_SURF_PERCENT))
    m = ms.current_mesh()
    return Mesh(np.asarray(m.vertex_matrix(), dtype=np.float64), np.asarray(m.face_matrix(), dtype=np.int64))


def ensure_models_eval(models_dir: str | Path, out_dir: str | Path, obj_ids: Iterable[int] | None = None,
                       edge_percent: float = EDGE_PERCENT) -> list[int]:
    """Make ``out_dir/obj_OBJID.ply`` for the objects of ``models_dir`` (``obj_ids``, default all)
    that lack one, and copy ``models_info.json`` when it is missing; returns the ids made."""
    models_dir, out_dir = Path(models_dir), Path(out_dir)
    ids = layout.model_ids(models_dir) if obj_ids is None else sorted(set(int(i) for i in obj_ids))
    made = []
    for obj_id in ids:
        dst = layout.model_path(out_dir, obj_id)
        if dst.is_file():
            continue
        src = layout.model_path(models_dir, obj_id)
        mesh = resample_for_eval(load_model(src), edge_percent)
        write_ply(dst, mesh, comments=[f"evaluation model of {src.name}: isotropic remeshing to edges of "
                                       f"{edge_percent:g} % of the bounding-box diagonal (dltpose.datasets.models_eval)"])
        made.append(obj_id)
    info_src, info_dst = layout.models_info_path(models_dir), layout.models_info_path(out_dir)
    if info_src.is_file() and not info_dst.is_file():
        tmp = info_dst.with_suffix(".json.tmp")
        shutil.copyfile(info_src, tmp)
        tmp.replace(info_dst)
    return made


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dltpose.datasets.models_eval", description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", type=Path, required=True, help="folder of obj_OBJID.ply (mm) and models_info.json")
    ap.add_argument("--out", type=Path, help="output folder (default: models_eval beside --models)")
    ap.add_argument("--edge-percent", type=float, default=EDGE_PERCENT,
                    help=f"edge length, %% of each model's bounding-box diagonal (default {EDGE_PERCENT:g})")
    args = ap.parse_args(argv)
    if not layout.model_ids(args.models):
        raise DltposeError(f"--models {args.models}: no obj_OBJID.ply files")
    if not 0.1 <= args.edge_percent <= 20:
        ap.error("--edge-percent must be within [0.1, 20]")
    out = args.out or models_eval_dir(args.models.parent)
    made = ensure_models_eval(args.models, out, edge_percent=args.edge_percent)
    for obj_id in made:
        m = load_model(layout.model_path(out, obj_id), check_units=False)
        print(f"obj {obj_id}: {len(m.vertices)} vertices, {len(m.faces)} faces -> {layout.model_path(out, obj_id)}")
    if not made:
        note(f"{out}: every object already has its evaluation model")
    return 0


if __name__ == "__main__":
    run_cli(main)
