"""DLTPose inference: RGB-D images to BOP'19 pose estimates.

    python -m dltpose.infer --run RUN --data DIR_OR_BOP_ROOT --dataset icbin --split test
        [--targets FILE] [--oracle-masks] [--no-icp] [--also-without-icp] [--max-images N]
        [--points DIR] [--overlays DIR] [--device auto|cpu|cuda] --out RESULTS.csv

Per image: detections (the run's Mask R-CNN in ``RUN/detector``, or the ground-truth visible
masks with ``--oracle-masks``) → per instance the square crop around its mask (nearest
sampling, so each crop pixel is one original pixel) → the object's network (``RUN/models``;
all instances of an image that share a network go through it as one batch) → radial maps (dm) on
the segmented pixels with depth → DLT (refined) → object-frame points, paired with the
back-projection of the same pixels' depth → RANSAC-Umeyama → ICP (point-to-plane against the
model surface, started from the RANSAC pose and from that pose turned by the shape's half-turns,
:mod:`dltpose.icp_starts`; the start that fits the depth best wins) → pose. Score = detection
score × the fraction of the instance's points that the final pose explains (ICP fitness; RANSAC
inlier ratio with ``--no-icp``). The CSV's time is the wall-clock time of the whole image
(detection included, image loading excluded).

``--also-without-icp`` writes a second CSV, ``METHOD-noicp_DATASET-SPLIT.csv`` beside ``--out``,
from the same network outputs (the RANSAC poses), for the paper's with/without ICP comparison.
``--points DIR`` saves, per instance, the predicted and (when ground truth exists) true object-
frame points (``.npz``, mm) for ``dltpose.analysis``; ``--overlays DIR`` draws the model points
projected with the estimated pose (blue) and the ground truth (red) on each image.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from dataclasses import dataclass, field
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from dltpose.bop import layout
from dltpose.bop.camera import load_scene_camera
from dltpose.bop.images import read_depth, read_rgb
from dltpose.bop.models import load_model
from dltpose.bop.results import PoseEstimate, parse_results_filename, results_filename, save_results
from dltpose.bop.scene_gt import load_scene_gt, load_scene_gt_info
from dltpose.bop.targets import Target, load_targets
from dltpose.cli import note, run_cli
from dltpose.errors import DatasetNotFoundError, DltposeError

STAGES = ("detect", "network", "dlt", "ransac", "icp")
SURFACE_SAMPLES = 20_000
ICP_MAX_POINTS = 2000      # observed points ICP uses per instance (a seeded subset beyond that)
# RANSAC's inlier threshold and ICP's correspondence distance: fractions of the object's diameter,
# clipped to ranges in mm. Chosen on a generated validation split (seed 2000, not the test split)
# with a ResNet-18 trained for 30 min: 10 % / 20 % gave AR 0.435 there, 5 % / 10 % 0.411.
RANSAC_THRESH_FRACTION = 0.1
RANSAC_THRESH_RANGE_MM = (3.0, 30.0)
RANSAC_MAX_POINTS = 500       # pairs that score the hypotheses (all pairs refit)
ICP_MAX_DIST_FRACTION = 0.2
ICP_MAX_DIST_RANGE_MM = (10.0, 40.0)
# ICP also starts from the RANSAC pose turned by the shape's half-turns (dltpose.icp_starts) and
# keeps the start that fits the depth best; all matches within the distance count (no trimming).
# Both chosen on the same validation split with the 24-min ResNet-18: AR 0.41 -> 0.48 (no trim)
# -> 0.61 (and the turns; differences under ~0.03 are noise there); the test split was not used.
ICP_HALF_TURNS = True
ICP_TRIM_FRACTION = 1.0
ICP_MAX_ITERATIONS = 30
ICP_COARSE_POINTS = 500
# Nearest-sample lookup voxels: the diagonal of the model samples' box / 100, clipped to this range (mm).
GRID_VOXELS_PER_DIAGONAL = 100.0
GRID_VOXEL_RANGE_MM = (1.0, 20.0)   # a 1 m object gets 10 mm voxels, still 1/100 of its size


# --- the run's networks -------------------------------------------------------------------------

@dataclass
class PoseModel:
    """One trained network and the objects it serves (from ``RUN/models/NAME``)."""
    name: str
    net: torch.nn.Module
    obj_ids: list[int]
    crop_size: int
    pad: float
    keypoints_mm: dict[int, np.ndarray]
    diameter_mm: dict[int, float]

    def obj_index(self, obj_id: int) -> int:
        return self.obj_ids.index(obj_id)


def load_pose_models(run: Path, device: torch.device) -> dict[int, PoseModel]:
    """``{obj_id: PoseModel}`` from every ``RUN/models/*/`` with a ``model.json`` (``best.pt``,
    else ``last.pt``)."""
    from dltpose.checkpoint import load_checkpoint
    from dltpose.network import build_network
    out: dict[int, PoseModel] = {}
    mdir = run / "models"
    folders = sorted(p for p in mdir.glob("*") if (p / "model.json").is_file()) if mdir.is_dir() else []
    if not folders:
        raise DatasetNotFoundError(f"{mdir}: no trained models (RUN/models/NAME/model.json); train with python -m dltpose.train --out {run}")
    for f in folders:
        meta = json.loads((f / "model.json").read_text())
        ck_path = f / "best.pt" if (f / "best.pt").is_file() else f / "last.pt"
        ck = load_checkpoint(ck_path, map_location=device)
        net = build_network(ck["network"]).to(device)
        net.load_state_dict(ck["model"])
        net.eval()
        objs = meta["objects"]
        pm = PoseModel(f.name, net, [int(o) for o in meta["obj_ids"]], int(meta["crop_size"]), float(meta["pad"]),
                       {int(o): np.asarray(v["keypoints_mm"], dtype=np.float64) for o, v in objs.items()},
                       {int(o): float(v["diameter_mm"]) for o, v in objs.items()})
        for o in pm.obj_ids:
            out[o] = pm
    return out


@dataclass
class SurfaceModel:
    """Model surface samples and normals (object frame, mm), their nearest-sample lookup
    (:class:`dltpose.nearest_grid.NearestGrid`) for ICP and the half-turns whose ICP starts are
    tried too (:func:`dltpose.icp_starts.half_turns`)."""
    pts: np.ndarray
    normals: np.ndarray
    tree: object
    turns: list = field(default_factory=list)


def load_surfaces(models_dir: Path, obj_ids, seed: int = 0, infos: dict | None = None) -> dict[int, SurfaceModel]:
    """``{obj_id: SurfaceModel}`` from ``models_dir`` (BOP models, mm); ``infos`` the parsed
    models_info (symmetries decide the half-turns; None: read ``models_info.json`` when there)."""
    from dltpose.icp_starts import half_turns
    from dltpose.nearest_grid import NearestGrid
    from dltpose.shape import sample_surface
    if infos is None and (Path(models_dir) / "models_info.json").is_file():
        from dltpose.bop.models_info import load_models_info
        infos = load_models_info(Path(models_dir) / "models_info.json")
    out = {}
    for o in obj_ids:
        mesh = load_model(layout.model_path(models_dir, o))
        p, n = sample_surface(mesh, SURFACE_SAMPLES, seed=seed, return_normals=True)
        span = float(np.linalg.norm(p.max(axis=0) - p.min(axis=0)))
        voxel = float(np.clip(span / GRID_VOXELS_PER_DIAGONAL, *GRID_VOXEL_RANGE_MM))
        grid = NearestGrid(p, voxel, ICP_MAX_DIST_RANGE_MM[1] + voxel)
        out[o] = SurfaceModel(p, n, grid, half_turns(p, (infos or {}).get(o)) if ICP_HALF_TURNS else [])
    return out


# --- one instance -------------------------------------------------------------------------------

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
    from dltpose.dlt import solve_dlt
    from dltpose.pose import icp, ransac_umeyama, umeyama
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
        from dltpose.icp_starts import turned_starts
        res = icp(surface.pts, surface.normals, cam, R0, t0_, max_dist_mm=max_dist, tree=surface.tree, seed=seed,
                  max_points=ICP_MAX_POINTS, trim_fraction=ICP_TRIM_FRACTION, max_iterations=ICP_MAX_ITERATIONS,
                  coarse_points=ICP_COARSE_POINTS,
                  alternatives=turned_starts(R0, t0_, surface.turns))
        R, t, ratio = res.R, res.t, res.fitness
        timings["icp"] += time.perf_counter() - t2
    return R, t, ratio, R0, t0_, ratio0, obj, cam, sel


def estimate_image(rgb: np.ndarray, depth_mm: np.ndarray, K: np.ndarray, detections: list, models: dict[int, PoseModel],
                   surfaces: dict[int, SurfaceModel], device: torch.device, use_icp: bool = True,
                   seed: int = 0) -> tuple[list[InstancePose], dict]:
    """Poses of one image's detections (obj_id, score, mask (H, W) bool); returns them and the
    seconds per stage (network, dlt, ransac, icp)."""
    from dltpose.crop import apply_crop, backproject_crop, crop_box, crop_indices, make_input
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
            inputs.append(make_input(rgb, depth_mm, d.mask, info))
            masks.append(apply_crop(d.mask, info, fill=False) & (apply_crop(depth_mm, info) > 0))
        t0 = time.perf_counter()
        with torch.no_grad():
            x = torch.from_numpy(np.stack(inputs)).to(device)
            idx = torch.tensor([pm.obj_index(d.obj_id) for d in dets], device=device) if len(pm.obj_ids) > 1 else None
            radial = pm.net(x, idx)["radial"].float().cpu().numpy()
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


# --- images of a split --------------------------------------------------------------------------

def image_list(split_dir: Path, targets_path: Path | None, dataset_dir: Path, split: str) -> list[tuple[int, int]]:
    """(scene_id, im_id) to process: those of the targets file (given, or the dataset's
    test_targets_bop19.json for split "test"), else every image of the split."""
    if targets_path is None and split == "test" and (dataset_dir / "test_targets_bop19.json").is_file():
        targets_path = dataset_dir / "test_targets_bop19.json"
    if targets_path is not None:
        ts: list[Target] = load_targets(targets_path)
        return sorted({(t.scene_id, t.im_id) for t in ts})
    out = []
    for sid in layout.scene_ids(split_dir):
        cams = load_scene_camera(layout.scene_camera_path(layout.scene_dir(split_dir, sid)))
        out.extend((sid, im) for im in sorted(cams))
    return out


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


def main(argv: Sequence[str] | None = None) -> int:
    from tqdm import tqdm

    from dltpose.bop.images import write_rgb
    from dltpose.train import _device

    ap = argparse.ArgumentParser(prog="python -m dltpose.infer", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, required=True, help="run folder of dltpose.train (RUN/models, RUN/detector)")
    ap.add_argument("--data", type=Path, required=True, help="BOP root or the folder given to datagen.render --out")
    ap.add_argument("--dataset", default="icbin")
    ap.add_argument("--split", default="test")
    ap.add_argument("--targets", type=Path, help="test_targets_bop19.json-style file naming the images")
    ap.add_argument("--oracle-masks", action="store_true", help="use the ground-truth visible masks instead of the detector")
    ap.add_argument("--detector", type=Path, help="detector checkpoint (default RUN/detector/best.pt)")
    ap.add_argument("--score-thresh", type=float, default=0.3, help="detector score threshold")
    ap.add_argument("--no-icp", action="store_true", help="skip ICP (RANSAC-Umeyama poses)")
    ap.add_argument("--also-without-icp", action="store_true", help="also write METHOD-noicp_DATASET-SPLIT.csv")
    ap.add_argument("--max-images", type=int, help="process at most this many images")
    ap.add_argument("--points", type=Path, help="folder for per-instance surface points (.npz)")
    ap.add_argument("--overlays", type=Path, help="folder for pose overlay images")
    ap.add_argument("--device", default="auto", choices=("auto", "cpu", "cuda"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True, help="results CSV, named METHOD_DATASET-SPLIT.csv")
    args = ap.parse_args(argv)
    method, _, _ = parse_results_filename(args.out)

    dataset_dir = args.data / args.dataset
    split_dir = dataset_dir / args.split
    if not split_dir.is_dir():
        raise DatasetNotFoundError(f"{split_dir} not found: --data is a BOP root (or datagen.render's --out) holding "
                                   f"{args.dataset}/{args.split}/")
    device = _device(args.device)
    models = load_pose_models(args.run, device)
    models_dir = dataset_dir / "models"
    infos = {}                   # models_info: symmetries for ICP's starts and the surface-point frames
    if (models_dir / "models_info.json").is_file():
        from dltpose.bop.models_info import load_models_info
        infos = load_models_info(models_dir / "models_info.json")
    surfaces = load_surfaces(models_dir, sorted(models), seed=args.seed, infos=infos) if not args.no_icp else {}
    shown = load_surfaces(models_dir, sorted(models), seed=args.seed, infos=infos) if args.overlays and args.no_icp else surfaces
    detector = None
    if not args.oracle_masks:
        from dltpose.detector.predict import Detector
        det_path = args.detector or args.run / "detector" / "best.pt"
        if not det_path.is_file():
            raise DatasetNotFoundError(f"{det_path}: no detector checkpoint; train one with python -m dltpose.detector.train "
                                       f"--out {args.run / 'detector'}, or pass --oracle-masks")
        detector = Detector.load(det_path, device=str(device))
    images = image_list(split_dir, args.targets, dataset_dir, args.split)
    if args.max_images is not None:
        images = images[:args.max_images]
    ests, ests0 = [], []
    totals = dict.fromkeys(STAGES, 0.0)
    n_inst = failed = 0
    cache: dict[int, tuple] = {}
    for sid, im in tqdm(images, unit="image", desc=f"infer {args.dataset} {args.split}", file=sys.stderr, disable=None):
        sdir = layout.scene_dir(split_dir, sid)
        if sid not in cache:
            gt_p, gi_p = layout.scene_gt_path(sdir), layout.scene_gt_info_path(sdir)
            cache = {sid: (load_scene_camera(layout.scene_camera_path(sdir)),
                           load_scene_gt(gt_p) if gt_p.is_file() else None,
                           load_scene_gt_info(gi_p) if gi_p.is_file() else None)}
        cams, gt, gi = cache[sid]
        cam = cams[im]
        rgb_path = layout.rgb_path(sdir, im)
        if not rgb_path.is_file() and layout.rgb_path(sdir, im, ".jpg").is_file():
            rgb_path = layout.rgb_path(sdir, im, ".jpg")
        rgb = read_rgb(rgb_path)
        depth = read_depth(layout.depth_path(sdir, im), cam.depth_scale)
        t_img = time.perf_counter()
        if detector is None:
            if gt is None:
                raise DltposeError(f"--oracle-masks needs ground truth: {layout.scene_gt_path(sdir)} not found")
            from dltpose.detector.oracle import oracle_detections
            dets = oracle_detections(sdir, im, gt, gi)
        else:
            dets = detector.detect(rgb, score_thresh=args.score_thresh)
        t_det = time.perf_counter() - t_img
        poses, tm = estimate_image(rgb, depth, cam.K, dets, models, surfaces, device, use_icp=not args.no_icp,
                                   seed=args.seed)
        dt = time.perf_counter() - t_img
        tm["detect"] = t_det
        for k in STAGES:
            totals[k] += tm[k]
        failed += int(tm.get("failed", 0))
        n_inst += len(poses)
        for p in poses:
            ests.append(PoseEstimate(sid, im, p.obj_id, p.score, p.R, p.t_mm, dt))
            ests0.append(PoseEstimate(sid, im, p.obj_id, p.score_noicp, p.R_noicp, p.t_noicp_mm, dt))
        if args.points is not None:
            _save_points(args.points, sid, im, poses, gt[im] if gt else None, infos)
        if args.overlays is not None:
            drawn = []
            if gt is not None:
                drawn += [(shown[g.obj_id].pts[::20], g.R, g.t_mm, (255, 0, 0)) for g in gt[im] if g.obj_id in shown]
            drawn += [(shown[p.obj_id].pts[::20], p.R, p.t_mm, (0, 0, 255)) for p in poses if p.obj_id in shown]
            write_rgb(args.overlays / f"{sid:06d}_{im:06d}.png", draw_overlay(rgb, cam.K, drawn))
    save_results(args.out, ests)
    if args.also_without_icp:
        _, ds_name, split_name = parse_results_filename(args.out)
        p0 = args.out.parent / results_filename(f"{method}-noicp", ds_name, split_name)
        save_results(p0, ests0)
        note(f"wrote {p0} (poses before ICP)")
    n = max(len(images), 1)
    per = ", ".join(f"{k} {1000 * v / n:.0f}" for k, v in totals.items())
    print(f"wrote {len(ests)} estimates for {len(images)} images to {args.out}; ms per image: {per}; "
          f"{n_inst / n:.1f} instances per image" + (f"; RANSAC found no consistent points for {failed} "
                                                     "detections (fallback start pose, low score)" if failed else ""))
    return 0


def _save_points(folder: Path, sid: int, im: int, poses: list[InstancePose], gt_poses, infos=None) -> None:
    """Per instance: predicted object points (DLT), camera points and, with ground truth, the
    true object points R^T (cam - t) of the GT instance whose translation is nearest, in the frame
    the network was trained in (:func:`dltpose.canonical_pose.target_pose` of ``infos[obj_id]``,
    models_info; the GT pose for objects it does not list)."""
    from dltpose.canonical_pose import target_pose
    from dltpose.bop.fileio import atomic_path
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


if __name__ == "__main__":
    run_cli(main)
