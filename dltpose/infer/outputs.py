"""What inference writes besides the CSV: pose overlays (model outlines) and per-instance surface points."""
from __future__ import annotations

from pathlib import Path

import numpy as np

from dltpose.bop.fileio import atomic_path
from dltpose.geometry.canonical_pose import target_pose
from dltpose.infer.estimate import InstancePose


# The overlays' colours, the one owner: role -> (the colour's name, RGB 0-255). The drawing, its
# in-picture legend and the report's caption (pipelines.report) all read them from here.
OVERLAY_COLOURS: dict[str, tuple[str, tuple[int, int, int]]] = {
    "estimate": ("magenta", (255, 0, 255)),
    "truth": ("green", (0, 220, 0)),
}
OVERLAY_LABELS = {"estimate": "estimate", "truth": "ground truth"}   # role -> what the legend and caption call it
GT_COLOUR = OVERLAY_COLOURS["truth"][1]          # RGB: the true pose's outline
EST_COLOUR = OVERLAY_COLOURS["estimate"][1]      # RGB: the estimate's outline


def overlay_key() -> str:
    """The overlays' colour key in words, from :data:`OVERLAY_COLOURS`: ``magenta: estimate,
    green: ground truth``."""
    return ", ".join(f"{OVERLAY_COLOURS[r][0]}: {OVERLAY_LABELS[r]}" for r in ("estimate", "truth"))


def draw_overlay(rgb: np.ndarray, K: np.ndarray, outlines: list[tuple], legend: bool = True) -> np.ndarray:
    """RGB copy of the image (H, W, 3) uint8 at full resolution with each model drawn as the
    outline of its rendered silhouette: ``outlines`` holds (renderer, R (3, 3), t_mm (3,), RGB
    colour, label), ``renderer`` a :class:`dltpose.eval.depth_render.DepthRenderer` of the model
    (mm, model frame), the pose model -> camera with intrinsics K (3, 3) px. Each outline is 2 px
    wide (the silhouette's boundary, as BOP's visualisation draws them) with its label beside its
    top-left; ``legend`` adds the key (ground truth, estimate; colours from :data:`OVERLAY_COLOURS`) in
    the top-left corner."""
    import cv2

    img = np.ascontiguousarray(rgb.copy())
    H, W = img.shape[:2]
    for renderer, R, t, colour, label in outlines:
        mask = (renderer.render(R, t, K, W, H) > 0).astype(np.uint8)
        if not mask.any():
            continue
        contours, _ = cv2.findContours(mask, cv2.RETR_EXTERNAL, cv2.CHAIN_APPROX_NONE)
        cv2.drawContours(img, contours, -1, tuple(int(c) for c in colour), 2)
        if label:
            ys, xs = np.nonzero(mask)
            org = (int(max(xs.min(), 0)), int(max(ys.min() - 4, 10)))
            cv2.putText(img, str(label), org, cv2.FONT_HERSHEY_SIMPLEX, 0.4, tuple(int(c) for c in colour), 1,
                        cv2.LINE_AA)
    if legend:
        for k, role in enumerate(("truth", "estimate")):
            text, colour = OVERLAY_LABELS[role], OVERLAY_COLOURS[role][1]
            y = 16 + 18 * k
            cv2.rectangle(img, (4, y - 12), (130, y + 5), (0, 0, 0), -1)
            cv2.line(img, (8, y - 4), (26, y - 4), colour, 2)
            cv2.putText(img, text, (32, y), cv2.FONT_HERSHEY_SIMPLEX, 0.45, (255, 255, 255), 1, cv2.LINE_AA)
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
