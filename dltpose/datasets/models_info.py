"""Compute BOP's ``models_info.json`` for a folder of PLY models.

    python -m dltpose.models_info --models DIR [--out FILE] [--symmetries]

diameter = the largest distance between two vertices (exact: the farthest pair of a point set lies
on its convex hull, so only hull vertices are compared); min_* and size_* = the axis-aligned
bounding box of the vertices. All values in mm, as the models are.

Symmetries: without ``--symmetries`` the ones an existing output file records are kept (e.g.
BOP's published ones); with it they are detected from each mesh's geometry
(:func:`dltpose.geometry.symmetry.detect_symmetries`, tolerances ``--symmetry-tol`` and
``--symmetry-peak-tol``, fractions of the diameter) and replace what the file recorded.
Geometry cannot see texture: check the result for textured objects.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np

from dltpose.bop.layout import model_ids, model_path, models_info_path
from dltpose.bop.models import load_model
from dltpose.bop.models_info import ModelInfo, load_models_info, save_models_info
from dltpose.bop.ply import Mesh
from dltpose.cli import run_cli
from dltpose.errors import BopFormatError, DltposeError
from dltpose.geometry.shape import max_pairwise_distance


def compute_model_info(mesh: Mesh) -> ModelInfo:
    """models_info entry of one mesh (mm in, mm out); symmetries are left empty."""
    v = np.asarray(mesh.vertices, dtype=np.float64)
    lo, hi = v.min(0), v.max(0)
    return ModelInfo(diameter_mm=max_pairwise_distance(v), min_mm=lo, size_mm=hi - lo)


def compute_models_info(models_dir: str | Path, symmetries: bool = False,
                        symmetry_options: dict | None = None) -> dict[int, ModelInfo]:
    """``{obj_id: ModelInfo}`` for every ``obj_OBJID.ply`` in ``models_dir``; with
    ``symmetries``, each entry's symmetries are detected from the mesh
    (``dltpose.geometry.symmetry.detect_symmetries(mesh, **symmetry_options)``), else left empty."""
    models_dir = Path(models_dir)
    if not models_dir.is_dir():
        raise BopFormatError(models_dir, None, "models folder not found")
    ids = model_ids(models_dir)
    if not ids:
        raise BopFormatError(models_dir, None, "no object models (obj_OBJID.ply with six-digit ids) in this folder")
    infos = {}
    for i in ids:
        mesh = load_model(model_path(models_dir, i))
        infos[i] = info = compute_model_info(mesh)
        if symmetries:
            from dltpose.geometry.symmetry import detect_symmetries  # lazy: it imports trimesh
            sym = detect_symmetries(mesh, diameter_mm=info.diameter_mm, **(symmetry_options or {}))
            info.symmetries_discrete, info.symmetries_continuous = sym.discrete, sym.continuous
    return infos


def describe_symmetries(info: ModelInfo) -> str:
    """One line for the table: e.g. ``continuous about [0, 0, 1] + 1 discrete`` or ``none``."""
    parts = [f"continuous about [{', '.join(f'{x:.3g}' for x in s.axis)}]" for s in info.symmetries_continuous]
    if info.symmetries_discrete:
        parts.append(f"{len(info.symmetries_discrete)} discrete")
    return " + ".join(parts) or "none"


def _fraction(text: str) -> float:
    v = float(text)
    if not 0.0 < v < 1.0:
        raise argparse.ArgumentTypeError(f"expected a fraction of the diameter in (0, 1), got {text}")
    return v


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dltpose.models_info", description=__doc__.split("\n\n")[0])
    ap.add_argument("--models", required=True, type=Path, help="folder of obj_OBJID.ply models in mm")
    ap.add_argument("--out", type=Path, help="output file (default: MODELS/models_info.json)")
    ap.add_argument("--symmetries", action="store_true",
                    help="detect symmetries from the geometry and write them (replacing those the file records)")
    ap.add_argument("--symmetry-tol", type=_fraction, default=None, metavar="FRACTION",
                    help="largest mean surface deviation (Chamfer) of a symmetry, fraction of the diameter "
                         "(default 0.01)")
    ap.add_argument("--symmetry-peak-tol", type=_fraction, default=None, metavar="FRACTION",
                    help="largest 99.5 %% surface deviation of a symmetry, fraction of the diameter (default 0.03)")
    args = ap.parse_args(argv)
    if (args.symmetry_tol is not None or args.symmetry_peak_tol is not None) and not args.symmetries:
        raise DltposeError("--symmetry-tol and --symmetry-peak-tol only apply with --symmetries")
    options = {k: v for k, v in (("tol", args.symmetry_tol), ("peak_tol", args.symmetry_peak_tol)) if v is not None}
    infos = compute_models_info(args.models, symmetries=args.symmetries, symmetry_options=options)
    out = args.out or models_info_path(args.models)
    if out.exists() and not args.symmetries:
        # Keep symmetries that the existing file records (e.g. BOP's published ones).
        try:
            old = load_models_info(out)
        except BopFormatError:
            old = {}
        for i, info in infos.items():
            if i in old:
                info.symmetries_discrete = old[i].symmetries_discrete
                info.symmetries_continuous = old[i].symmetries_continuous
    save_models_info(out, infos)
    print(f"{'obj_id':>6} {'diameter':>10} {'size_x':>9} {'size_y':>9} {'size_z':>9}  (mm)"
          + ("  symmetries (detected)" if args.symmetries else ""))
    for i, info in infos.items():
        print(f"{i:>6} {info.diameter_mm:>10.3f} " + " ".join(f"{s:>9.3f}" for s in info.size_mm)
              + (f"  {describe_symmetries(info)}" if args.symmetries else ""))
    print(f"wrote {out}")
    return 0


if __name__ == "__main__":
    run_cli(main)
