"""Recompute the radial channels of generated data for another keypoint set, without re-rendering.

    python -m datagen.regt --data OUT/DATASET --keypoints DIR [--split train_pbr]

For every frame the object-frame points are recovered from the EXR's depth and instance
channels, the scene_camera intrinsics and the scene_gt poses (:func:`dltpose.gt.frame_maps`),
and the EXR is rewritten with the new ``radial.*`` channels (the other channels unchanged).
The new keypoints are copied to ``OUT/DATASET/keypoints/``.
"""
from __future__ import annotations

import argparse
from pathlib import Path
from typing import Sequence

import numpy as np

from dltpose.bop import layout
from dltpose.bop.camera import load_scene_camera
from dltpose.bop.gt_exr import GtFrame, read_gt_exr, write_gt_exr
from dltpose.bop.models_info import load_models_info
from dltpose.bop.scene_gt import load_scene_gt
from dltpose.cli import run_cli
from dltpose.errors import BopFormatError
from dltpose.geometry.dense_maps import frame_maps
from dltpose.geometry.keypoints import load_keypoints, save_keypoints


def regt_scene(scene: Path, keypoints: dict, infos: dict) -> int:
    """Rewrite the radial channels of one scene's EXRs; returns the number of frames."""
    cams = load_scene_camera(layout.scene_camera_path(scene))
    gts = load_scene_gt(layout.scene_gt_path(scene))
    for im_id, poses in gts.items():
        path = layout.gt_exr_path(scene, im_id)
        g = read_gt_exr(path)
        missing = {p.obj_id for p in poses} - set(keypoints)
        if missing:
            raise BopFormatError(path, None, f"no keypoints for objects {sorted(missing)}")
        maps = frame_maps(g.depth_mm, g.instance, cams[im_id].K, poses, keypoints, infos, dtype=np.float32)
        write_gt_exr(path, GtFrame(g.depth_mm, g.instance, maps["radial"], g.nocs))
    return len(gts)


def main(argv: Sequence[str] | None = None) -> int:
    from tqdm import tqdm

    ap = argparse.ArgumentParser(prog="python -m datagen.regt", description=__doc__.split("\n\n")[0])
    ap.add_argument("--data", required=True, type=Path, help="OUT/DATASET folder written by datagen.render")
    ap.add_argument("--keypoints", required=True, type=Path, help="folder of obj_OBJID.json keypoint files")
    ap.add_argument("--split", default="train_pbr")
    args = ap.parse_args(argv)
    infos = load_models_info(layout.models_info_path(args.data / "models"))
    kps = {}
    for obj_id in infos:
        p = layout.keypoints_path(args.keypoints, obj_id)
        if p.is_file():
            kps[obj_id] = load_keypoints(p)
    if not kps:
        raise BopFormatError(args.keypoints, None, "no keypoint files obj_OBJID.json for this dataset's objects")
    scenes = layout.complete_scene_ids(args.data / args.split)
    if not scenes:
        raise BopFormatError(args.data / args.split, None, "no complete scene folders (six-digit ids with a "
                             ".complete marker) in this split")
    frames = 0
    for sid in tqdm(scenes, unit="scene", desc="regt", disable=None):
        frames += regt_scene(layout.scene_dir(args.data / args.split, sid), {i: k.keypoints for i, k in kps.items()}, infos)
    for obj_id, ks in kps.items():
        save_keypoints(layout.keypoints_path(layout.keypoints_dir(args.data), obj_id), ks)
    print(f"recomputed the radial channels of {frames} frames in {len(scenes)} scenes with the keypoints of {args.keypoints}")
    return 0


if __name__ == "__main__":
    run_cli(main)
