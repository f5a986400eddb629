"""The pose of each detected instance: crop -> network -> radial maps (dm) -> DLT -> object-frame
points paired with the depth's camera-frame points -> RANSAC-Umeyama -> ICP against the model
surface (from the RANSAC pose and its half-turns). Lengths in mm, poses model -> OpenCV camera."""
from __future__ import annotations

import time
from dataclasses import dataclass, field

import numpy as np
import torch

from dltpose.infer.models import RadialModel, SurfaceModel
from dltpose.infer.settings import (ICP_COARSE_POINTS, ICP_MAX_DIST_FRACTION, ICP_MAX_DIST_RANGE_MM, ICP_MAX_ITERATIONS,
                                    ICP_MAX_POINTS, ICP_TRIM_FRACTION, RANSAC_MAX_POINTS, RANSAC_THRESH_FRACTION,
                                    RANSAC_THRESH_RANGE_MM)
from dltpose.learn.crop import apply_crop, backproject_crop, crop_box, crop_indices
from dltpose.learn.inputs import encode_image
from dltpose.pose import icp, ransac_umeyama, umeyama
from dltpose.pose.dlt import solve_dlt
from dltpose.pose.icp_starts import turned_starts

STAGES = ("detect", "network", "dlt", "ransac", "icp")


@dataclass
class InstancePose:
    obj_id: int
    score: float
    R: np.ndarray
    t_mm: np.ndarray
    R_noicp: np.ndarray
    t_noicp_mm: np.ndarray
    score_noicp: float
    obj_pts: np.ndarray = field(repr=False)         # (P, 3) mm, DLT points
    cam_pts: np.ndarray = field(repr=False)         # (P, 3) mm, back-projected depth
    pixels: np.ndarray = field(repr=False)          # (P, 2) int (row, col) in the original image


def pose_from_radial(radial_dm: np.ndarray, crop_mask: np.ndarray, cam_crop: np.ndarray, keypoints_mm: np.ndarray,
                     diameter_mm: float, surface: SurfaceModel | None, use_icp: bool, seed: int,
                     timings: dict) -> tuple | None:
    """The pose stage of one instance after the network.

    radial_dm (N_k, S, S) predicted radial maps (dm); crop_mask (S, S) bool pixels of the instance
    with depth; cam_crop (S, S, 3) their camera-frame points (mm). Returns (R, t, ratio, R0, t0,
    ratio0, obj_pts, cam_pts, sel), or None when there are fewer than 6 points. RANSAC's inlier
    threshold is ``RANSAC_THRESH_FRACTION`` of the diameter (clipped, mm); when no minimal sample
    agrees (counted in ``timings["failed"]``) the start pose is the least-squares Umeyama fit of
    all pairs, with ratio 0."""
    sel = np.flatnonzero(crop_mask.ravel())
    if len(sel) < 6:
        return None
    t0 = time.perf_counter()
    radii = radial_dm.reshape(radial_dm.shape[0], -1)[:, sel].T.astype(np.float64) * 100.0
    obj = solve_dlt(radii, keypoints_mm, method="refined")
    cam = cam_crop.reshape(-1, 3)[sel]
    t1 = time.perf_counter()
    thresh = float(np.clip(RANSAC_THRESH_FRACTION * diameter_mm, *RANSAC_THRESH_RANGE_MM))
    try:
        rr = ransac_umeyama(obj, cam, thresh, seed=seed, max_points=RANSAC_MAX_POINTS)
        R, t, ratio = rr.R, rr.t, rr.inlier_ratio
    except ValueError:
        # No minimal sample agrees (unusable radial maps, e.g. an untrained network): the
        # least-squares fit of all pairs is the start for ICP (closer than any fixed guess); ratio 0.
        timings["failed"] = timings.get("failed", 0) + 1
        ratio = 0.0
        try:
            R, t = umeyama(obj, cam)
        except ValueError:
            R = np.eye(3)
            t = cam.mean(axis=0) - (surface.pts.mean(axis=0) if surface is not None else obj.mean(axis=0))
    t2 = time.perf_counter()
    timings["dlt"] += t1 - t0
    timings["ransac"] += t2 - t1
    R0, t0_, ratio0 = R, t, ratio
    if use_icp and surface is not None:
        max_dist = float(np.clip(ICP_MAX_DIST_FRACTION * diameter_mm, *ICP_MAX_DIST_RANGE_MM))
        res = icp(surface.pts, surface.normals, cam, R0, t0_, max_dist_mm=max_dist, tree=surface.tree, seed=seed,
                  max_points=ICP_MAX_POINTS, trim_fraction=ICP_TRIM_FRACTION, max_iterations=ICP_MAX_ITERATIONS,
                  coarse_points=ICP_COARSE_POINTS,
                  alternatives=turned_starts(R0, t0_, surface.turns))
        R, t, ratio = res.R, res.t, res.fitness
        timings["icp"] += time.perf_counter() - t2
    return R, t, ratio, R0, t0_, ratio0, obj, cam, sel


def estimate_image(rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, detections: list,
                   models: dict[int, RadialModel], surfaces: dict[int, SurfaceModel], device: torch.device,
                   use_icp: bool = True, seed: int = 0, image: tuple[int, int] | None = None
                   ) -> tuple[list[InstancePose], dict]:
    """Poses of one image's detections (obj_id, score, mask (H, W) bool); returns them and the
    seconds per stage (network, dlt, ransac, icp). ``image`` (scene_id, im_id) is what an
    :class:`~dltpose.infer.models.OracleRadial` reads its targets from."""
    timings = dict.fromkeys(STAGES, 0.0)
    H, W = depth_mm.shape
    by_model: dict[str, list] = {}
    for d in detections:
        if d.obj_id in models and d.mask.any():
            by_model.setdefault(models[d.obj_id].name, []).append(d)
    out: list[InstancePose] = []
    for name, dets in by_model.items():
        pm = models[dets[0].obj_id]
        infos, inputs, masks = [], [], []
        for d in dets:
            info = crop_indices(crop_box(d.mask, pm.pad), pm.crop_size, H, W)
            infos.append(info)
            inputs.append(encode_image(rgb, depth_mm, d.mask, info, K, pm.diameter_mm[d.obj_id], pm.input_mode))
            masks.append(apply_crop(d.mask, info, fill=False) & (apply_crop(depth_mm, info) > 0))
        t0 = time.perf_counter()
        radial = pm.predict(np.stack(inputs), dets, infos, image, device)
        timings["network"] += time.perf_counter() - t0
        for k, d in enumerate(dets):
            cam_crop = backproject_crop(apply_crop(depth_mm, infos[k]), infos[k], K)
            r = pose_from_radial(radial[k], masks[k], cam_crop, pm.keypoints_mm[d.obj_id], pm.diameter_mm[d.obj_id],
                                 surfaces.get(d.obj_id), use_icp, seed, timings)
            if r is None:
                continue
            R, t, ratio, R0, t0_, ratio0, obj, cam, sel = r
            S = pm.crop_size
            rows, cols = infos[k].src_rows[sel // S], infos[k].src_cols[sel % S]
            out.append(InstancePose(d.obj_id, float(d.score) * float(ratio), R, t, R0, t0_, float(d.score) * float(ratio0),
                                    obj, cam, np.stack([rows, cols], axis=1)))
    return out, timings
