"""DLTPose inference: RGB-D images to BOP'19 pose estimates.

    python -m dltpose.infer --run RUN --data DIR_OR_BOP_ROOT --dataset icbin --split test
        [--targets FILE] [--oracle-masks | --detections FILE] [--no-icp] [--also-without-icp] [--max-images N]
        [--points DIR] [--overlays DIR] [--device auto|cpu|cuda[:N]] --out RESULTS.csv
    python -m dltpose.infer --oracle-radial --data DIR --dataset icbin --split test [--crop-size 128] ...

``--oracle-radial`` replaces the network by the split's training targets (the radial maps of
``gt/IMID.exr``, through the canonical symmetric pose and units training applies) with the
ground-truth masks, and needs no trained run: the rest of the pose stage runs unchanged, so its
scores are the pose stage's upper bound and a check that targets and pose stage agree.

Per image: detections (the run's Mask R-CNN in ``RUN/detector``, the ground-truth visible
masks with ``--oracle-masks``, or a file of detections in the BOP challenge's format with
``--detections FILE``, :mod:`dltpose.bop.detections`) → per instance the square crop around its mask (nearest
sampling, so each crop pixel is one original pixel) → the object's network (``RUN/models``;
all instances of an image that share a network go through it as one batch) → radial maps (dm) on
the segmented pixels with depth → DLT (refined) → object-frame points, paired with the
back-projection of the same pixels' depth → RANSAC-Umeyama → ICP (point-to-plane against the
model surface, started from the RANSAC pose and from that pose turned by the shape's half-turns,
:mod:`dltpose.pose.icp_starts`; the start that fits the depth best wins) → pose. Score = detection
score × the fraction of the instance's points that the final pose explains (ICP fitness; RANSAC
inlier ratio with ``--no-icp``). The CSV's time is the wall-clock time of the whole image
(detection included, image loading excluded; with ``--detections``, the file's time for the
image is added, as BOP asks). ``--score-thresh`` applies to the detector and to ``--detections``.

``--also-without-icp`` writes a second CSV, ``METHOD-noicp_DATASET-SPLIT.csv`` beside ``--out``,
from the same network outputs (the RANSAC poses), for the paper's with/without ICP comparison.
``--points DIR`` saves, per instance, the predicted and (when ground truth exists) true object-
frame points (``.npz``, mm) for ``dltpose.analysis``; ``--overlays DIR`` draws, on each image at full
resolution, the outline of the model's rendered silhouette at the estimated pose (magenta, with
its object id) and at the ground truth (green), with a legend.

The symmetries the data folder's models_info.json lists are checked against its models first
(:func:`dltpose.datasets.symmetry_check.check_symmetries`; ``DLTPOSE_TRUST_SYMMETRIES=1`` skips it).

This module is the command line; the work is in :mod:`dltpose.infer.estimate` (per instance),
:mod:`dltpose.infer.models` (what is loaded once) and :mod:`dltpose.infer.outputs`.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path
from typing import Sequence

from tqdm import tqdm

from dltpose import runs
from dltpose.bop import layout
from dltpose.bop.camera import load_scene_camera
from dltpose.bop.detections import load_detections
from dltpose.bop.images import read_depth, read_rgb, write_rgb
from dltpose.bop.models_info import load_models_info
from dltpose.bop.results import (PoseEstimate, check_submission, parse_results_filename, results_filename,
                                 save_results)
from dltpose.bop.scene_gt import load_scene_gt, load_scene_gt_info
from dltpose.bop.targets import default_targets, read_targets
from dltpose.cli import add_device_argument, check_output_file, choose_device, note
from dltpose.datasets.symmetry_check import check_symmetries
from dltpose.detector.oracle import external_image_detections, oracle_detections
from dltpose.detector.predict import Detector
from dltpose.errors import DatasetNotFoundError, DltposeError
from dltpose.infer.estimate import STAGES, estimate_image
from dltpose.infer.models import load_pose_models, load_surfaces, oracle_radial_models
from dltpose.infer.outputs import EST_COLOUR, GT_COLOUR, draw_overlay, save_points


def image_list(split_dir: Path, targets_path: Path | None) -> list[tuple[int, int]]:
    """(scene_id, im_id) to process: those of the targets file when there is one, else every
    image of the split."""
    if targets_path is not None:
        return read_targets(targets_path)[1]
    out = []
    for sid in layout.complete_scene_ids(split_dir):
        cams = load_scene_camera(layout.scene_camera_path(layout.scene_dir(split_dir, sid)))
        out.extend((sid, im) for im in sorted(cams))
    return out


def main(argv: Sequence[str] | None = None) -> int:
    ap = argparse.ArgumentParser(prog="python -m dltpose.infer", description=__doc__.split("\n\n")[0])
    ap.add_argument("--run", type=Path, help="run folder of dltpose.train (RUN/models, RUN/detector); not needed "
                    "with --oracle-radial")
    ap.add_argument("--data", type=Path, required=True, help="BOP root or the folder given to datagen.render --out")
    ap.add_argument("--dataset", default="icbin")
    ap.add_argument("--split", default="test")
    ap.add_argument("--targets", type=Path, help="test_targets_bop19.json or _bop24.json-style file naming the images")
    ap.add_argument("--oracle-masks", action="store_true", help="use the ground-truth visible masks instead of the detector")
    ap.add_argument("--detections", type=Path, metavar="FILE",
                    help="2D detections in the BOP challenge's JSON format (e.g. BOP's default detections) instead of "
                         "the run's detector; their per-image time is added to the CSV's")
    ap.add_argument("--oracle-radial", action="store_true",
                    help="radial maps from the split's gt/*.exr (the training targets) instead of a network: the pose "
                         "stage's upper bound; implies --oracle-masks")
    ap.add_argument("--crop-size", type=int, default=128,
                    help="crop side (px) of the oracle radial maps (with --oracle-radial; default 128)")
    ap.add_argument("--detector", type=Path, help="detector checkpoint (default RUN/detector/best.pt)")
    ap.add_argument("--score-thresh", type=float, default=0.3, help="detector score threshold")
    ap.add_argument("--no-icp", action="store_true", help="skip ICP (RANSAC-Umeyama poses)")
    ap.add_argument("--also-without-icp", action="store_true", help="also write METHOD-noicp_DATASET-SPLIT.csv")
    ap.add_argument("--max-images", type=int, help="process at most this many images")
    ap.add_argument("--points", type=Path, help="folder for per-instance surface points (.npz)")
    ap.add_argument("--overlays", type=Path, help="folder for pose overlay images")
    add_device_argument(ap)
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, required=True, help="results CSV, named METHOD_DATASET-SPLIT.csv")
    args = ap.parse_args(argv)
    if args.run is None and not args.oracle_radial:
        ap.error("--run is required (or --oracle-radial, which needs no trained run)")
    if args.oracle_radial and args.crop_size < 1:
        ap.error("--crop-size must be >= 1")
    args.oracle_masks = args.oracle_masks or args.oracle_radial
    if args.detections is not None and args.oracle_masks:
        ap.error("--detections and --oracle-masks (or --oracle-radial) are two sources of masks: give one")
    method, _, _ = parse_results_filename(args.out)
    check_output_file(args.out)

    dataset_dir = args.data / args.dataset
    split_dir = dataset_dir / args.split
    if not split_dir.is_dir():
        raise DatasetNotFoundError(f"{split_dir} not found: --data is a BOP root (or datagen.render's --out) holding "
                                   f"{args.dataset}/{args.split}/")
    device = choose_device(args.device)
    if args.oracle_radial:
        models = oracle_radial_models(dataset_dir, args.split, args.crop_size)
    else:
        models = load_pose_models(args.run, device)
    models_dir = dataset_dir / "models"
    infos = {}                   # models_info: symmetries for ICP's starts and the surface-point frames
    if layout.models_info_path(models_dir).is_file():
        infos = load_models_info(layout.models_info_path(models_dir))
        check_symmetries(models_dir, infos, sorted(models))     # the symmetries ICP's starts and points use
    surfaces = load_surfaces(models_dir, sorted(models), seed=args.seed, infos=infos) if not args.no_icp else {}
    outline = {}                 # object id -> the renderer of its model, for the overlays' outlines
    if args.overlays is not None:
        from dltpose.bop.models import load_model
        from dltpose.eval.depth_render import DepthRenderer
        for obj_id in sorted(models):
            m = load_model(layout.model_path(models_dir, obj_id))
            outline[obj_id] = DepthRenderer(m.vertices, m.faces)
    detector = external = None
    if args.detections is not None:
        external = load_detections(args.detections)
    elif not args.oracle_masks:
        det_path = args.detector or runs.best_or_last(runs.detector_dir(args.run))
        if not det_path.is_file():
            raise DatasetNotFoundError(f"{det_path}: no detector checkpoint; train one with python -m dltpose.detector.train "
                                       f"--out {args.run / 'detector'}, or pass --oracle-masks")
        detector = Detector.load(det_path, device=str(device))
    targets_path = args.targets if args.targets is not None else default_targets(dataset_dir, args.split)
    images = image_list(split_dir, targets_path)
    if args.max_images is not None:
        images = images[:args.max_images]
    ests, ests0 = [], []
    totals = dict.fromkeys(STAGES, 0.0)
    n_inst = failed = 0
    skipped_objects: dict[int, int] = {}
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
        rgb = read_rgb(layout.image_path(sdir, im))
        depth = read_depth(layout.depth_path(sdir, im), cam.depth_scale)
        t_img = time.perf_counter()
        t_external = 0.0
        if external is not None:
            entries = external.get((sid, im), [])
            dets = external_image_detections(entries, rgb.shape[:2], args.detections, set(models),
                                             args.score_thresh, skipped_objects)
            t_external = max((e.time_s for e in entries), default=0.0)
        elif detector is None:
            if gt is None:
                raise DltposeError(f"--oracle-masks needs ground truth: {layout.scene_gt_path(sdir)} not found")
            dets = oracle_detections(sdir, im, gt, gi)
        else:
            dets = detector.detect(rgb, score_thresh=args.score_thresh)
        t_det = time.perf_counter() - t_img + t_external
        poses, tm = estimate_image(rgb, depth, cam.K, dets, models, surfaces, device, use_icp=not args.no_icp,
                                   seed=args.seed, image=(sid, im))
        dt = time.perf_counter() - t_img + t_external
        tm["detect"] = t_det
        for k in STAGES:
            totals[k] += tm[k]
        failed += int(tm.get("failed", 0))
        n_inst += len(poses)
        for p in poses:
            ests.append(PoseEstimate(sid, im, p.obj_id, p.score, p.R, p.t_mm, dt))
            ests0.append(PoseEstimate(sid, im, p.obj_id, p.score_noicp, p.R_noicp, p.t_noicp_mm, dt))
        if args.points is not None:
            save_points(args.points, sid, im, poses, gt[im] if gt else None, infos)
        if args.overlays is not None:
            drawn = []
            if gt is not None:
                drawn += [(outline[g.obj_id], g.R, g.t_mm, GT_COLOUR, "") for g in gt[im] if g.obj_id in outline]
            drawn += [(outline[p.obj_id], p.R, p.t_mm, EST_COLOUR, f"obj {p.obj_id}") for p in poses
                      if p.obj_id in outline]
            write_rgb(args.overlays / f"{sid:06d}_{im:06d}.png", draw_overlay(rgb, cam.K, drawn))
    rules = {"images": images if targets_path is not None else None, "obj_ids": set(infos) or None}
    check_submission(args.out, ests, **rules)
    save_results(args.out, ests)
    if args.also_without_icp:
        _, ds_name, split_name = parse_results_filename(args.out)
        p0 = args.out.parent / results_filename(f"{method}-noicp", ds_name, split_name)
        check_submission(p0, ests0, **rules)
        save_results(p0, ests0)
        note(f"wrote {p0} (poses before ICP)")
    if skipped_objects:
        note(f"{sum(skipped_objects.values())} detections of objects without a trained network were skipped "
             f"(object: count {dict(sorted(skipped_objects.items()))})")
    n = max(len(images), 1)
    per = ", ".join(f"{k} {1000 * v / n:.0f}" for k, v in totals.items())
    print(f"wrote {len(ests)} estimates for {len(images)} images to {args.out}; ms per image: {per}; "
          f"{n_inst / n:.1f} instances per image" + (f"; RANSAC found no consistent points for {failed} "
                                                     "detections (fallback start pose, low score)" if failed else ""))
    return 0
