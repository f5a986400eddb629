"""What inference writes besides the CSV: pose overlays and per-instance surface points."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dltpose.bop.fileio import atomic_path
from dltpose.geometry.canonical_pose import target_pose
from dltpose.infer.estimate import InstancePose


def draw_overlay(rgb: np.ndarray, K: np.ndarray, poses: list[tuple[np.ndarray, np.ndarray, np.ndarray, tuple]]) -> np.ndarray:
    """RGB copy with each (pts (N, 3) mm, R, t, colour) projected as dots."""
    img = rgb.copy()
    H, W = img.shape[:2]
    for pts, R, t, colour in poses:
        c = pts @ np.asarray(R).T + np.asarray(t).reshape(1, 3)
        c = c[c[:, 2] > 1]
        uv = np.rint(c[:, :2] / c[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]).astype(int)
        ok = (uv[:, 0] >= 0) & (uv[:, 0] < W) & (uv[:, 1] >= 0) & (uv[:, 1] < H)
        img[uv[ok, 1], uv[ok, 0]] = colour
    return img


def save_points(folder: Path, sid: int, im: int, poses: list[InstancePose], gt_poses, infos=None) -> None:
    """Per instance: predicted object points (DLT), camera points and, with ground truth, the
    true object points R^T (cam - t) of the GT instance whose translation is nearest, in the frame
    the network was trained in (:func:`dltpose.geometry.canonical_pose.target_pose` of ``infos[obj_id]``,
    models_info; the GT pose for objects it does not list)."""
    folder.mkdir(parents=True, exist_ok=True)
    for k, p in enumerate(poses):
        d = {"obj_id": p.obj_id, "obj_pts_mm": p.obj_pts, "cam_pts_mm": p.cam_pts, "pixels": p.pixels,
             "R": p.R, "t_mm": p.t_mm}
        if gt_poses:
            same = [g for g in gt_poses if g.obj_id == p.obj_id]
            if same:
                g = min(same, key=lambda g: float(np.linalg.norm(g.t_mm - p.t_mm)))
                info = (infos or {}).get(p.obj_id)
                R_g, t_g = (g.R, g.t_mm) if info is None else target_pose(info, g.R, g.t_mm)
                d["true_obj_pts_mm"] = (p.cam_pts - t_g) @ R_g
        with atomic_path(folder / f"{sid:06d}_{im:06d}_{k:03d}.npz") as tmp:
            with open(tmp, "wb") as fh:
                np.savez_compressed(fh, **d)
