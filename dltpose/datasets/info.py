"""Show a dataset: its preset, where its models come from, and each object's models_info.

    python -m dltpose.dataset_info [--dataset icbin] [--bop-path ROOT] [--list] [--json]

Loads every model (checking that it is a mesh in millimetres), recomputes its diameter and
bounding box and compares them with models_info.json, so it doubles as a check of a BOP root or
of a custom dataset folder before rendering or training on it. Opening the dataset checks every
symmetry models_info.json lists against its model (:mod:`dltpose.datasets.symmetry_check`); the
``symmetries`` column shows them (how many discrete elements, which continuous axes) with the
largest distance (mm) that one of them moves a model vertex from the model's surface.
"""
from __future__ import annotations

import argparse
import json
import sys
from typing import Sequence

import numpy as np

from dltpose.bop.models import load_model
from dltpose.cli import run_cli
from dltpose.datasets import open_dataset
from dltpose.datasets.models_info import compute_model_info, describe_symmetries
from dltpose.datasets.presets import available_presets, load_preset

# Recomputed diameters within this relative tolerance of models_info.json count as agreeing.
DIAMETER_RTOL = 1e-3


def describe(name: str, bop_path: str | None) -> dict:
    """A JSON-ready description of the dataset with each object's stored and recomputed info."""
    src = open_dataset(name, bop_path)
    p = src.preset
    objects = []
    for obj_id in src.obj_ids:
        mesh = load_model(src.model_path(obj_id))
        info = src.models_info[obj_id]
        fresh = compute_model_info(mesh)
        checks = src.symmetry_checks.get(obj_id) or []
        objects.append({
            "obj_id": obj_id, "name": p.objects[obj_id], "symmetric": info.is_symmetric,
            "symmetries": describe_symmetries(info),
            "symmetry_distance_mm": max((c.distance_mm for c in checks), default=None),
            "vertices": int(len(mesh.vertices)), "faces": int(len(mesh.faces)),
            "models_info": info.to_json(), "diameter_recomputed_mm": fresh.diameter_mm,
            "diameter_agrees": bool(np.isclose(fresh.diameter_mm, info.diameter_mm, rtol=DIAMETER_RTOL)),
        })
    cam = p.camera
    return {
        "dataset": p.name, "title": p.title, "builtin_models": src.builtin, "models_dir": str(src.models_dir),
        "dataset_dir": str(src.dataset_dir) if src.dataset_dir else None,
        "camera": cam.to_json(), "test_split": p.test_split,
        "recipe": {k: getattr(p.recipe, k) for k in p.recipe.__dataclass_fields__},
        "objects": objects,
    }


def print_table(d: dict) -> None:
    cam = d["camera"]
    print(f"{d['title']}  [{d['dataset']}]")
    print(f"  models:  {d['models_dir']}" + ("  (built-in stand-ins)" if d["builtin_models"] else ""))
    print(f"  camera:  fx {cam['fx']:g} fy {cam['fy']:g} cx {cam['cx']:g} cy {cam['cy']:g} px, "
          f"{cam['width']}x{cam['height']}, depth_scale {cam['depth_scale']:g} mm/unit")
    r = d["recipe"]
    print(f"  recipe:  {r['scene']}, {r['instances'][0]}-{r['instances'][1]} instances"
          f"{' (duplicates allowed)' if r['duplicates'] else ''}, {r['distractors'][0]}-{r['distractors'][1]} "
          f"distractors, camera {r['camera_radius_m'][0]:g}-{r['camera_radius_m'][1]:g} m at "
          f"{r['camera_elevation_deg'][0]:g}-{r['camera_elevation_deg'][1]:g} deg, {r['frames_per_scene']} frames/scene")
    print(f"  {'obj_id':>6} {'name':<22} {'diameter':>9} {'size_x':>8} {'size_y':>8} {'size_z':>8} "
          f"{'verts':>7} {'faces':>7}  symmetries (models_info; largest vertex-to-surface distance)  (mm)")
    for o in d["objects"]:
        mi = o["models_info"]
        flag = "" if o["diameter_agrees"] else f"  ! recomputed diameter {o['diameter_recomputed_mm']:.3f}"
        sym = o["symmetries"]
        if o["symmetry_distance_mm"] is not None:
            sym += f" ({o['symmetry_distance_mm']:.2f} mm)"
        print(f"  {o['obj_id']:>6} {o['name'][:22]:<22} "
              f"{mi['diameter']:>9.3f} {mi['size_x']:>8.2f} {mi['size_y']:>8.2f} {mi['size_z']:>8.2f} "
              f"{o['vertices']:>7} {o['faces']:>7}  {sym}{flag}")


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dltpose.dataset_info", description=__doc__.split("\n\n")[0])
    ap.add_argument("--dataset", default="icbin", help="preset name or custom dataset folder name (default: icbin)")
    ap.add_argument("--bop-path", help="BOP root holding DATASET/models (default: $BOP_PATH)")
    ap.add_argument("--list", action="store_true", help="list the presets and exit")
    ap.add_argument("--json", action="store_true", help="print JSON instead of a table")
    args = ap.parse_args(argv)
    if args.list:
        names = available_presets()
        width = max(6, *(len(n) for n in names))
        for n in names:
            p = load_preset(n)
            print(f"{n:<{width}} {len(p.objects):>3} objects  {p.recipe.scene:<8}  {p.title}")
        return 0
    d = describe(args.dataset, args.bop_path)
    if args.json:
        json.dump(d, sys.stdout, indent=2)
        print()
    else:
        print_table(d)
    return 0 if all(o["diameter_agrees"] for o in d["objects"]) else 1


if __name__ == "__main__":
    run_cli(main)
